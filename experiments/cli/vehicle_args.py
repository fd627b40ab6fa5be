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


def check_policy_vehicle(controller, params, info, allow: bool):
    """The parameters to run ``controller`` with on the run's vehicle ``params`` (named ``info.name``): for a trained
    policy, the run's vehicle with the policy's reward (its SoC reference, as in training); for a rule that follows
    a SoC reference (``reference_reward``: ``ecms-adaptive``), with the rule's. A policy trained on a
    vehicle whose parameters differ from the run's is refused unless ``allow`` (``--allow-other-vehicle``)."""
    from dataclasses import replace

    trained = getattr(controller, "vehicle_params", None)
    if trained is None:  # a rule that follows a SoC reference runs on its own (ems-adaptive's budget reference)
        own = getattr(controller, "reference_reward", None)
        return params if own is None else replace(params, reward=own)
    if not allow and replace(trained, reward=params.reward) != params:
        record = getattr(controller, "vehicle", None) or {}
        raise InputError(f"this policy was trained on vehicle {record.get('name')!r}, whose parameters differ from "
                         f"{info.name!r}'s; give --vehicle with its vehicle, or --allow-other-vehicle to run it anyway",
                         field="--vehicle")
    return replace(params, reward=trained.reward)
