"""Convert a FASTSim 3.1.0 vehicle file's chassis block to the ``[chassis]`` section of this project's vehicle file.

A tool at the top level (``tools/``), not in the ``ems`` package: it is run by hand when a vehicle is brought
over from FASTSim, and it needs no FASTSim install (it reads the YAML or JSON file itself)::

    python tools/fastsim_chassis.py 2016_TOYOTA_Prius_Two.yaml --gear-ratio 3.267 > chassis.toml

FASTSim 3.1.0's own resource files (``fsim.Vehicle.from_resource(name).to_yaml()``) carry every field read here.
Each output value is ``key = { value = X, source = "FASTSim 3.1.0 <file>: <field>" }``:

=========================  ===========================================================================
our key                    FASTSim 3.1.0
=========================  ===========================================================================
``mass_kg``                ``mass_kilograms`` (the whole vehicle), else ``chassis.mass_kilograms``
``frontal_area_m2``        ``chassis.frontal_area_square_meters``
``drag_coefficient``       ``chassis.drag_coef``
``rolling_friction``       ``chassis.wheel_rr_coef``
``wheel_radius_m``         ``chassis.wheel_radius_meters``
``gear_ratio``             none: FASTSim has no final drive ratio; given to the converter
``driveline_efficiency``   ``pt_type.<Conv|HEV|BEV|...>.transmission.eff_interp`` (a constant)
``rotating_inertia_kg_m2`` ``chassis.wheel_inertia_kilogram_square_meters`` x ``chassis.num_wheels``
``air_density_kg_per_m3``  FASTSim's constant ``fsim.Air.get_density(None, None)``: air at its defaults, 22 C
                           and 180 m elevation (NASA's standard-atmosphere pressure, ``air_properties.rs``)
``gravity_m_per_s2``       FASTSim 3.1.0's ``uc::ACC_GRAV`` = 9.8 (read back from its ``pwr_rr``, see
                           ``tests/test_fastsim_crosscheck.py``)
=========================  ===========================================================================
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from dataclasses import replace
from pathlib import Path

import yaml

FASTSIM_VERSION = "3.1.0"
# FASTSim 3.1.0's get_density_air at its default 180 m and 22 C: p = 101.29 kPa * (T_std(h) / 288.08 K)^5.256 with
# T_std(h) = 15.04 - 0.00649 h (C), then rho = p / (287 J/kg/K * 295.15 K); equal to the bit to
# fsim.Air.get_density(None, None) = 1.1728476932776806 (tests/test_fastsim_crosscheck.py)
_ELEVATION_M = 180.0
AIR_DENSITY_KG_PER_M3 = 101.29e3 * ((15.04 - 0.00649 * _ELEVATION_M + 273.15) / 288.08) ** 5.256 / 287.0 / 295.15
GRAVITY_M_PER_S2 = 9.8  # FASTSim 3.1.0's uc::ACC_GRAV
KEYS = ("mass_kg", "frontal_area_m2", "drag_coefficient", "rolling_friction", "wheel_radius_m", "gear_ratio",
        "driveline_efficiency", "rotating_inertia_kg_m2", "air_density_kg_per_m3", "gravity_m_per_s2")
# our key -> the VehicleParams field it sets (the rest have the same name)
PARAM_FIELDS = {"mass_kg": "tractor_mass_kg"}


class ConversionError(ValueError):
    """A FASTSim file that lacks a field the chassis needs, or holds one of the wrong kind."""


def _number(block: dict, key: str, where: str, file: str) -> float:
    value = block.get(key) if isinstance(block, dict) else None
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise ConversionError(f"{file}: {where}{key} must be a finite number, found {value!r}")
    return float(value)


def read_vehicle(path: str | Path) -> dict:
    """A FASTSim vehicle file (YAML, or JSON by its suffix) as a dict."""
    text = Path(path).read_text(encoding="utf-8")
    data = json.loads(text) if str(path).endswith(".json") else yaml.safe_load(text)
    if not isinstance(data, dict) or not isinstance(data.get("chassis"), dict):
        raise ConversionError(f"{path}: no chassis block (is it a FASTSim 3 vehicle file?)")
    return data


def convert(vehicle: dict, file: str, gear_ratio: float) -> dict[str, dict]:
    """``{our key: {"value": float, "source": str}}`` for every key of :data:`KEYS`, in that order.

    ``file`` names the FASTSim file in each source note; ``gear_ratio`` (motor to wheel speed) is not in FASTSim.
    """
    ch = vehicle.get("chassis")
    if not isinstance(ch, dict):
        raise ConversionError(f"{file}: no chassis block")
    src = lambda field: f"FASTSim {FASTSIM_VERSION} {file}: {field}"  # noqa: E731
    if isinstance(vehicle.get("mass_kilograms"), (int, float)) and math.isfinite(vehicle["mass_kilograms"]):
        mass, mass_src = float(vehicle["mass_kilograms"]), src("mass_kilograms")
    elif ch.get("mass_kilograms") is not None:
        mass, mass_src = _number(ch, "mass_kilograms", "chassis.", file), src("chassis.mass_kilograms")
    else:
        raise ConversionError(f"{file}: no vehicle mass (mass_kilograms); FASTSim derives it when it loads the file: "
                              f"save it again with fsim.Vehicle.from_file(...).to_file(...)")
    pt = vehicle.get("pt_type")
    kind = next(iter(pt), None) if isinstance(pt, dict) and len(pt) == 1 else None
    trans = pt[kind].get("transmission") if kind and isinstance(pt[kind], dict) else None
    eff = _number(trans, "eff_interp", f"pt_type.{kind}.transmission.", file) if isinstance(trans, dict) else None
    if eff is None:
        raise ConversionError(f"{file}: pt_type.<kind>.transmission.eff_interp must be a constant efficiency")
    wheels = _number(ch, "num_wheels", "chassis.", file)
    out = {
        "mass_kg": (mass, mass_src),
        "frontal_area_m2": (_number(ch, "frontal_area_square_meters", "chassis.", file),
                            src("chassis.frontal_area_square_meters")),
        "drag_coefficient": (_number(ch, "drag_coef", "chassis.", file), src("chassis.drag_coef")),
        "rolling_friction": (_number(ch, "wheel_rr_coef", "chassis.", file), src("chassis.wheel_rr_coef")),
        "wheel_radius_m": (_number(ch, "wheel_radius_meters", "chassis.", file), src("chassis.wheel_radius_meters")),
        "gear_ratio": (float(gear_ratio), src("none, FASTSim has no final drive ratio; [decision] --gear-ratio")),
        "driveline_efficiency": (eff, src(f"pt_type.{kind}.transmission.eff_interp")),
        "rotating_inertia_kg_m2": (_number(ch, "wheel_inertia_kilogram_square_meters", "chassis.", file) * wheels,
                                   src("chassis.wheel_inertia_kilogram_square_meters x chassis.num_wheels")),
        "air_density_kg_per_m3": (AIR_DENSITY_KG_PER_M3, src("constant Air.get_density(None, None), 22 C at 180 m")),
        "gravity_m_per_s2": (GRAVITY_M_PER_S2, src("constant uc::ACC_GRAV")),
    }
    for key, (value, _) in out.items():
        if not value > 0.0 and key != "rotating_inertia_kg_m2":
            raise ConversionError(f"{file}: {key} must be positive, found {value!r}")
    if not 0.0 < eff <= 1.0:
        raise ConversionError(f"{file}: driveline_efficiency must be in (0, 1], found {eff!r}")
    return {k: {"value": v, "source": s} for k, (v, s) in out.items()}


def to_toml(chassis: dict[str, dict], title: str = "") -> str:
    """The ``[chassis]`` section as TOML text (ASCII, every float written to read back exactly)."""
    lines = [f"# {title}"] if title else []
    lines.append("[chassis]")
    for key in KEYS:
        entry = chassis[key]
        lines.append(f"{key} = {{ value = {float(entry['value'])!r}, source = {json.dumps(entry['source'])} }}")
    return "\n".join(lines) + "\n"


def vehicle_params(chassis: dict[str, dict], base=None):
    """:class:`ems.params.VehicleParams` with the chassis' values (the other fields from ``base``)."""
    from ems.params import VehicleParams

    values = {PARAM_FIELDS.get(k, k): float(chassis[k]["value"]) for k in KEYS}
    return replace(base if base is not None else VehicleParams(), **values)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("vehicle", type=Path, help="a FASTSim 3.1.0 vehicle file (.yaml, or .json)")
    p.add_argument("--gear-ratio", type=float, required=True, help="motor speed over wheel speed (not in FASTSim)")
    args = p.parse_args(argv)
    try:
        vehicle = read_vehicle(args.vehicle)
        chassis = convert(vehicle, args.vehicle.name, args.gear_ratio)
    except (ConversionError, OSError, yaml.YAMLError, json.JSONDecodeError) as exc:
        print(f"error: {' '.join(str(exc).split())}", file=sys.stderr)
        return 2
    name = vehicle.get("name", args.vehicle.stem)
    sys.stdout.write(to_toml(chassis, f"chassis of {name}, from FASTSim {FASTSIM_VERSION} {args.vehicle.name} "
                                      f"by tools/fastsim_chassis.py"))
    return 0


if __name__ == "__main__":
    sys.exit(main())
