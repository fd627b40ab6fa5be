"""Vehicles as data: one TOML file per vehicle, validated on load into a :class:`~ems.params.TractorParams`.

``load("tractor")`` (the default, ``ems/vehicles/tractor.toml``) equals ``TractorParams()`` to the bit; ``load``
of a path reads a user's file. Every value is a table ``{ value = ..., source = "..." }`` whose key carries its
unit; derived numbers (the motor's ``k2``, the EGU's fuel quadratic) are computed from the primary data as
:mod:`ems.params` does. The first problem is raised as one :class:`~ems.errors.InputError` naming the file, the
key and the rule broken. The format is documented in ``docs/vehicles.md``.

Light on purpose (no torch, no NumPy): the command line's parser may read it.
"""

from __future__ import annotations

import hashlib
import re
import tomllib
from dataclasses import dataclass, replace
from importlib import resources
from pathlib import Path

from ems.errors import MiB, InputError, check_input_file
from ems.params import (BatteryParams, EGUParams, MotorParams, RewardParams, SupervisorParams, TractorParams,
                        VehicleParams, _fit_fuel_quadratic)

SCHEMA_VERSION = 1
DEFAULT_VEHICLE = "tractor"
MAX_VEHICLE_FILE_BYTES = 1 * MiB  # [decision] a vehicle file is a few kB


@dataclass(frozen=True)
class VehicleInfo:
    """Which vehicle a run used: its name, the SHA-256 of its file's bytes and where the file is."""

    name: str
    sha256: str
    path: str

    def record(self) -> dict:
        """The part stored in checkpoints and policy files (the path is not: it differs between machines)."""
        return {"name": self.name, "sha256": self.sha256}


# --- the schema: per section, each key's kind and rule ----------------------------------------------------------
# kinds: "float" (a TOML float or integer), "int", "floats" (an array of numbers); rules: "positive" (> 0),
# "nonnegative" (>= 0), "efficiency" (in (0, 1]), "fraction" (in (0, 1)), None
CHASSIS = {
    "mass_kg": ("float", "positive"),
    "frontal_area_m2": ("float", "positive"),
    "drag_coefficient": ("float", "positive"),
    "rolling_friction": ("float", "nonnegative"),
    "wheel_radius_m": ("float", "positive"),
    "gear_ratio": ("float", "positive"),
    "driveline_efficiency": ("float", "efficiency"),
    "rotating_inertia_kg_m2": ("float", "nonnegative"),
    "air_density_kg_per_m3": ("float", "positive"),
    "gravity_m_per_s2": ("float", "positive"),
}
MOTOR = {
    "rated_power_kw": ("float", "positive"),
    "rated_speed_rpm": ("float", "positive"),
    "loss_k0_kw": ("float", "nonnegative"),
    "loss_k1_kw_per_nm": ("float", "nonnegative"),
    "loss_at_rated_torque_kw": ("float", "nonnegative"),
}
EGU = {
    "max_power_kw": ("float", "positive"),
    "fuel_density_kg_per_L": ("float", "positive"),
    "fuel_lhv_J_per_kg": ("float", "positive"),
    "tank_L": ("float", "positive"),
    "fuel_table_power_kw": ("floats", "positive"),
    "fuel_table_rate_L_per_h": ("floats", "positive"),
}
BATTERY = {
    "n_cells": ("int", "positive"),
    "cell_capacity_Ah": ("float", "positive"),
    "ocv_V": ("floats", "positive"),
    "resistance_ohm": ("floats", "positive"),
    "max_discharge_c_rate": ("float", "positive"),
    "max_charge_c_rate": ("float", "positive"),
}
SUPERVISOR = {
    "soc_ref": ("float", "fraction"),
    "guard_power_kw": ("float", "positive"),
    "max_demand_kw": ("float", "positive"),
}
ENERGY_MANAGEMENT = {
    "equivalence_s0": ("float", "positive"),
    "expected_demand_kw": ("float", "positive"),
    "budget_share": ("float", "positive"),
}
# keys a file may leave out (schema_version 1 files written before they existed): their RewardParams default
OPTIONAL = {"energy_management.budget_share": RewardParams.budget_share}
SECTIONS = {"chassis": CHASSIS, "motor": MOTOR, "egu": EGU, "battery": BATTERY, "supervisor": SUPERVISOR,
            "energy_management": ENERGY_MANAGEMENT}
TOP_LEVEL = ("schema_version", "name", "description", *SECTIONS)
RULES = {
    "positive": (lambda x: x > 0, "must be > 0"),
    "nonnegative": (lambda x: x >= 0, "must be >= 0"),
    "efficiency": (lambda x: 0 < x <= 1, "an efficiency must lie in (0, 1]"),
    "fraction": (lambda x: 0 < x < 1, "must lie in (0, 1)"),
}


def available() -> tuple[str, ...]:
    """Names of the vehicles shipped with the package (``ems/vehicles/*.toml``)."""
    here = resources.files("ems.vehicles")
    return tuple(sorted(p.name[:-len(".toml")] for p in here.iterdir() if p.name.endswith(".toml")))


def load(name_or_path: str | Path = DEFAULT_VEHICLE) -> tuple[TractorParams, VehicleInfo]:
    """A shipped vehicle by name or a vehicle file by path, validated: ``(params, info)``."""
    name = str(name_or_path)
    if name in available():
        resource = resources.files("ems.vehicles").joinpath(f"{name}.toml")
        return parse(resource.read_bytes(), source=name, path=str(resource))
    path = Path(name_or_path)
    if not path.exists():
        raise InputError(f"no such vehicle file (built-in vehicles: {', '.join(available())})", source=name)
    check_input_file(path, max_bytes=MAX_VEHICLE_FILE_BYTES, what="vehicle file")
    return parse(path.read_bytes(), source=str(path), path=str(path))


def parse(data: bytes, *, source: str, path: str = "") -> tuple[TractorParams, VehicleInfo]:
    """The parameters of a vehicle file's bytes (see the module docstring); ``source`` names it in errors."""
    try:
        doc = tomllib.loads(data.decode("utf-8"))
    except UnicodeDecodeError:
        raise InputError("cannot read the file as UTF-8 text", source=source) from None
    except tomllib.TOMLDecodeError as exc:
        found = re.search(r"\(at line (\d+), column \d+\)", str(exc))
        message = str(exc)[:found.start()].strip() if found else str(exc)
        raise InputError(f"TOML syntax error: {message}", source=source,
                         line=int(found.group(1)) if found else None) from None
    v = _Reader(doc, source)
    params = v.params()
    return params, VehicleInfo(name=v.name, sha256=hashlib.sha256(data).hexdigest(), path=path)


def resolve(vehicle=None) -> tuple[TractorParams, VehicleInfo]:
    """``load(vehicle)`` for a name or path, the default vehicle for ``None``."""
    return load(DEFAULT_VEHICLE if vehicle is None else vehicle)


class _Reader:
    """Reads one parsed document section by section; the first problem raises."""

    def __init__(self, doc: dict, source: str):
        self.doc, self.source = doc, source
        for key in doc:
            if key not in TOP_LEVEL:
                self.fail(key, f"unknown key; expected one of {', '.join(TOP_LEVEL)}")
        for key in ("schema_version", "name", *SECTIONS):
            if key not in doc:
                self.fail(key, "missing key")
        version = doc["schema_version"]
        if type(version) is not int or version != SCHEMA_VERSION:
            self.fail("schema_version", f"unsupported schema version {version!r}; this version reads {SCHEMA_VERSION}")
        if not isinstance(doc["name"], str) or not doc["name"].strip():
            self.fail("name", "expected a non-empty string")
        if not isinstance(doc.get("description", ""), str):
            self.fail("description", "expected a string")
        self.name = doc["name"]
        self.values = {s: self.section(s) for s in SECTIONS}

    def fail(self, key: str, message: str):
        raise InputError(message, source=self.source, field=key)

    def section(self, section: str) -> dict:
        table = self.doc[section]
        if not isinstance(table, dict):
            self.fail(section, "expected a table of keys")
        schema = SECTIONS[section]
        for key in table:
            if key not in schema:
                self.fail(f"{section}.{key}", f"unknown key; expected one of {', '.join(schema)}")
        out = {}
        for key, (kind, rule) in schema.items():
            where = f"{section}.{key}"
            if key not in table and where in OPTIONAL:
                out[key] = OPTIONAL[where]
                continue
            if key not in table:
                self.fail(where, "missing key")
            out[key] = self.value(where, table[key], kind, rule)
        return out

    def value(self, where: str, entry, kind: str, rule: str | None):
        if not isinstance(entry, dict):
            self.fail(where, "expected a table { value = ..., source = \"...\" }")
        for sub in entry:
            if sub not in ("value", "source"):
                self.fail(f"{where}.{sub}", "unknown key; expected value, source")
        if "value" not in entry:
            self.fail(f"{where}.value", "missing key")
        if not isinstance(entry.get("source"), str) or not entry["source"].strip():
            self.fail(f"{where}.source", "missing key: every value names its source ([paper], a citation or "
                                         "[decision])" if "source" not in entry else "expected a non-empty string")
        x = entry["value"]
        if kind == "int":
            if type(x) is not int:
                self.fail(where, f"wrong type: expected an integer, got {_kind(x)}")
            items = [x]
        elif kind == "float":
            if type(x) not in (int, float):
                self.fail(where, f"wrong type: expected a number, got {_kind(x)}")
            x = float(x)
            items = [x]
        else:
            if not isinstance(x, list) or any(type(e) not in (int, float) for e in x):
                self.fail(where, f"wrong type: expected an array of numbers, got {_kind(x)}")
            x = tuple(float(e) for e in x)
            items = list(x)
        if any(e != e or e in (float("inf"), float("-inf")) for e in items):
            self.fail(where, "must be finite")
        if rule is not None:
            ok, message = RULES[rule]
            bad = next((e for e in items if not ok(e)), None)
            if bad is not None:
                self.fail(where, f"{message}, got {bad!r}")
        return x

    def params(self) -> TractorParams:
        c, m, e, b, s, r = (self.values[k] for k in SECTIONS)
        self.check_curves(e, b, s)
        rated_torque_nm = m["rated_power_kw"] * 9550.0 / m["rated_speed_rpm"]
        points = tuple(zip(e["fuel_table_power_kw"], e["fuel_table_rate_L_per_h"]))
        b2, b1, b0 = _fit_fuel_quadratic(points, e["fuel_density_kg_per_L"], e["fuel_lhv_J_per_kg"])
        egu = EGUParams(max_power_kw=e["max_power_kw"], fuel_density_kg_per_L=e["fuel_density_kg_per_L"],
                        fuel_lhv_J_per_kg=e["fuel_lhv_J_per_kg"], tank_L=e["tank_L"], fuel_b2_per_kw=b2, fuel_b1=b1,
                        fuel_b0_kw=b0)
        self.check_fuel_fit(egu)
        return TractorParams(
            vehicle=VehicleParams(tractor_mass_kg=c["mass_kg"], frontal_area_m2=c["frontal_area_m2"],
                                  drag_coefficient=c["drag_coefficient"], rolling_friction=c["rolling_friction"],
                                  gear_ratio=c["gear_ratio"], wheel_radius_m=c["wheel_radius_m"],
                                  driveline_efficiency=c["driveline_efficiency"],
                                  air_density_kg_per_m3=c["air_density_kg_per_m3"],
                                  gravity_m_per_s2=c["gravity_m_per_s2"],
                                  rotating_inertia_kg_m2=c["rotating_inertia_kg_m2"]),
            motor=MotorParams(rated_power_kw=m["rated_power_kw"], rated_speed_rpm=m["rated_speed_rpm"],
                              loss_k0_kw=m["loss_k0_kw"], loss_k1_kw_per_nm=m["loss_k1_kw_per_nm"],
                              loss_k2_kw_per_nm2=m["loss_at_rated_torque_kw"] / rated_torque_nm ** 2),
            egu=egu,
            battery=BatteryParams(n_cells=b["n_cells"], cell_capacity_Ah=b["cell_capacity_Ah"], ocv_V=b["ocv_V"],
                                  resistance_ohm=b["resistance_ohm"], max_discharge_c_rate=b["max_discharge_c_rate"],
                                  max_charge_c_rate=b["max_charge_c_rate"]),
            supervisor=SupervisorParams(soc_ref=s["soc_ref"], guard_power_kw=s["guard_power_kw"],
                                        max_demand_kw=s["max_demand_kw"]),
            reward=replace(RewardParams(), equivalence_s0=r["equivalence_s0"],
                           expected_demand_kw=r["expected_demand_kw"], budget_share=r["budget_share"]),
        )

    def check_curves(self, e: dict, b: dict, s: dict) -> None:
        ocv, res = b["ocv_V"], b["resistance_ohm"]
        if len(ocv) < 2:
            self.fail("battery.ocv_V", f"a curve needs >= 2 points (a uniform SoC grid from 0 to 1), got {len(ocv)}")
        if len(res) != len(ocv):
            self.fail("battery.resistance_ohm", f"mismatched curve lengths: {len(res)} points, ocv_V has {len(ocv)} "
                                                "(both lie on the same uniform SoC grid)")
        k = next((i for i in range(1, len(ocv)) if not ocv[i] > ocv[i - 1]), None)
        if k is not None:
            self.fail("battery.ocv_V", f"the OCV curve must rise strictly with SoC; point {k} ({ocv[k]:g} V) is not "
                                       f"above point {k - 1} ({ocv[k - 1]:g} V)")
        powers, rates = e["fuel_table_power_kw"], e["fuel_table_rate_L_per_h"]
        if len(powers) != 3:
            self.fail("egu.fuel_table_power_kw", f"the fuel quadratic is fitted through exactly 3 points, got "
                                                 f"{len(powers)}")
        if len(rates) != len(powers):
            self.fail("egu.fuel_table_rate_L_per_h", f"mismatched curve lengths: {len(rates)} rates for "
                                                     f"{len(powers)} powers")
        if not powers[0] < powers[1] < powers[2]:
            self.fail("egu.fuel_table_power_kw", "the table's powers must rise strictly")
        if powers[2] > e["max_power_kw"] * (1 + 1e-12):
            self.fail("egu.fuel_table_power_kw", f"a table power ({powers[2]:g} kW) is above egu.max_power_kw "
                                                 f"({e['max_power_kw']:g} kW)")
        if s["guard_power_kw"] > e["max_power_kw"]:
            self.fail("supervisor.guard_power_kw", f"must be <= egu.max_power_kw ({e['max_power_kw']:g} kW), got "
                                                   f"{s['guard_power_kw']:g}")

    def check_fuel_fit(self, egu: EGUParams) -> None:
        """The fitted fuel power must exceed the electrical power everywhere on (0, max]: an efficiency in (0, 1]."""
        previous = 0.0
        for k in range(1, 201):
            p = egu.max_power_kw * k / 200.0
            fuel = egu.fuel_power_kw(p)
            if not (fuel > 0.0 and 0.0 < p / fuel <= 1.0):
                self.fail("egu.fuel_table_rate_L_per_h", f"the fuel quadratic fitted through the table gives an "
                                                         f"efficiency outside (0, 1] at {p:g} kW")
            if fuel < previous:
                self.fail("egu.fuel_table_rate_L_per_h", f"the fuel quadratic fitted through the table falls with "
                                                         f"power at {p:g} kW (it must not decrease on (0, max])")
            previous = fuel


def _kind(x) -> str:
    return {bool: "a boolean", str: "a string", int: "an integer", float: "a number", list: "an array",
            dict: "a table"}.get(type(x), type(x).__name__)
