"""The run's vehicle on the command line: ``--vehicle NAME|PATH``, and the check that a trained policy runs on
the vehicle it was trained on (``--allow-other-vehicle`` to run it elsewhere anyway).

Light (no torch): :mod:`experiments.cli` adds these flags while it builds the parser.
"""

from __future__ import annotations

from ems.errors import InputError

VEHICLE_HELP = ("vehicle: a shipped name (tractor, the default; car) or a vehicle file's path (TOML, "
                "docs/vehicles.md); cycles' demands come from its chassis")


def add_vehicle_flags(parser, *, policies: bool = True) -> None:
    """``--vehicle`` (and, where a controller may be a trained policy, ``--allow-other-vehicle``)."""
    parser.add_argument("--vehicle", help=VEHICLE_HELP)
    if policies:
        parser.add_argument("--allow-other-vehicle", action="store_true",
                            help="run a trained policy on a vehicle other than the one it was trained on")


def run_vehicle(args):
    """``(params, info)`` of the vehicle ``--vehicle`` names (the tractor when not given); a bad file is one
    located ``error:`` line."""
    import ems.vehicles

    return ems.vehicles.resolve(getattr(args, "vehicle", None))


def check_policy_vehicle(controller, info, allow: bool) -> None:
    """Refuse a trained policy on a vehicle whose file differs from its training vehicle's (by content)."""
    trained = getattr(controller, "vehicle", None)
    if trained is None or allow or trained.get("sha256") == info.sha256:
        return
    raise InputError(f"this policy was trained on vehicle {trained.get('name')!r} (sha256 "
                     f"{str(trained.get('sha256'))[:12]}...), not on {info.name!r} ({info.sha256[:12]}...); give "
                     "--vehicle with its vehicle, or --allow-other-vehicle to run it anyway", field="--vehicle")
