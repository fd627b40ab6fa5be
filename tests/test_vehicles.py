"""Vehicles as data: the shipped files load to the right parameters, and every malformed file is refused in one
located line naming the key and the rule it breaks."""

import dataclasses
import math
import struct
import tomllib
from importlib import resources

import pytest

import ems.vehicles
from ems.errors import InputError
from ems.params import TractorParams

TRACTOR_TEXT = resources.files("ems.vehicles").joinpath("tractor.toml").read_text()


def _floats(obj, prefix=""):
    """Every number of a parameter bundle, by dotted name (tuples item by item)."""
    for f in dataclasses.fields(obj):
        v = getattr(obj, f.name)
        name = f"{prefix}{f.name}"
        if dataclasses.is_dataclass(v):
            yield from _floats(v, name + ".")
        elif isinstance(v, tuple):
            for i, x in enumerate(v):
                yield f"{name}[{i}]", x
        elif isinstance(v, (int, float)):
            yield name, v


def test_tractor_file_equals_the_default_parameters_to_the_bit():
    params, info = ems.vehicles.load("tractor")
    assert params == TractorParams()
    got, want = dict(_floats(params)), dict(_floats(TractorParams()))
    assert got.keys() == want.keys()
    for name, x in want.items():
        assert type(got[name]) is type(x), name
        if isinstance(x, float):
            assert struct.pack("<d", got[name]) == struct.pack("<d", x), name
        else:
            assert got[name] == x, name
    assert info.name == "tractor" and len(info.sha256) == 64
    assert ems.vehicles.resolve(None) == (params, info)


def test_shipped_vehicles_and_the_car():
    assert {"tractor", "car"} <= set(ems.vehicles.available())
    car, info = ems.vehicles.load("car")
    assert info.name == "car" and info.sha256 != ems.vehicles.load("tractor")[1].sha256
    assert 1300 <= car.vehicle.tractor_mass_kg <= 1450 and car.vehicle.drag_coefficient == 0.29
    assert car.egu.max_power_kw < 30 and car.supervisor.guard_power_kw <= car.egu.max_power_kw
    assert 0.25 < car.egu.best_efficiency < 0.35
    # the pack between 80 % and SoC_ref holds well under a 100 km day at the wheel (>= 0.12 kWh/km)
    usable_kWh = car.battery.chemical_energy_MJ(0.80, car.supervisor.soc_ref) / 3.6
    assert usable_kWh < 0.12 * 100


def test_every_value_names_its_source_and_every_key_its_unit():
    for name in ems.vehicles.available():
        doc = tomllib.loads(resources.files("ems.vehicles").joinpath(f"{name}.toml").read_text())
        for section, schema in ems.vehicles.SECTIONS.items():
            for key in schema:
                assert doc[section][key]["source"].strip(), (name, section, key)


def test_a_path_loads_and_hashes_its_bytes(tmp_path):
    path = tmp_path / "mine.toml"
    path.write_text(TRACTOR_TEXT.replace('name = "tractor"', 'name = "mine"'))
    params, info = ems.vehicles.load(path)
    assert params == TractorParams() and info.name == "mine" and info.path == str(path)
    import hashlib

    assert info.sha256 == hashlib.sha256(path.read_bytes()).hexdigest()


def _edit(old: str, new: str) -> str:
    assert old in TRACTOR_TEXT, old
    return TRACTOR_TEXT.replace(old, new, 1)


MASS = 'mass_kg = { value = 16000.0, source = "[paper]" }'
OCV = "[3.00, 3.30, 3.45, 3.53, 3.60, 3.67, 3.76, 3.86, 3.96, 4.07, 4.18]"
BAD_FILES = {
    "missing key": (_edit(MASS + "\n", ""), "chassis.mass_kg", "missing key"),
    "missing section": (_edit("[supervisor]", "[supervisor_x]"), "supervisor_x", "unknown key"),
    "unknown key": (_edit(MASS, MASS + "\nmass_lb = { value = 1.0, source = \"x\" }"), "chassis.mass_lb",
                    "unknown key"),
    "missing source": (_edit(MASS, "mass_kg = { value = 16000.0 }"), "chassis.mass_kg.source", "missing key"),
    "wrong type": (_edit(MASS, 'mass_kg = { value = "heavy", source = "[paper]" }'), "chassis.mass_kg",
                   "wrong type"),
    "wrong type int": (_edit("value = 8200,", "value = 8200.5,"), "battery.n_cells", "wrong type"),
    "bare value": (_edit(MASS, "mass_kg = 16000.0"), "chassis.mass_kg", "expected a table"),
    "non-positive mass": (_edit("value = 16000.0", "value = -1.0"), "chassis.mass_kg", "must be > 0"),
    "zero gear": (_edit("value = 25.0", "value = 0.0"), "chassis.gear_ratio", "must be > 0"),
    "non-positive cells": (_edit("value = 8200,", "value = 0,"), "battery.n_cells", "must be > 0"),
    "efficiency above 1": (_edit("value = 0.97", "value = 1.2"), "chassis.driveline_efficiency",
                           "efficiency must lie in (0, 1]"),
    "efficiency zero": (_edit("value = 0.97", "value = 0.0"), "chassis.driveline_efficiency",
                        "efficiency must lie in (0, 1]"),
    "soc_ref outside": (_edit("value = 0.28", "value = 1.5"), "supervisor.soc_ref", "must lie in (0, 1)"),
    "non-monotone OCV": (_edit(OCV, OCV.replace("3.53", "3.40")), "battery.ocv_V", "rise strictly"),
    "mismatched curves": (_edit("0.054, 0.056]", "0.054]"), "battery.resistance_ohm", "mismatched curve lengths"),
    "fuel table length": (_edit("[13.00, 18.60, 24.10]", "[13.00, 18.60]"), "egu.fuel_table_rate_L_per_h",
                          "mismatched curve lengths"),
    "fuel efficiency": (_edit("[13.00, 18.60, 24.10]", "[1.30, 1.86, 2.41]"), "egu.fuel_table_rate_L_per_h",
                        "efficiency outside (0, 1]"),
    "guard above EGU": (_edit("guard_power_kw = { value = 86.20", "guard_power_kw = { value = 90.0"),
                        "supervisor.guard_power_kw", "must be <="),
    "schema version": (_edit("schema_version = 1", "schema_version = 2"), "schema_version",
                       "unsupported schema version"),
    "no schema version": (_edit("schema_version = 1\n", ""), "schema_version", "missing key"),
    "not finite": (_edit("value = 6.8", "value = inf"), "chassis.frontal_area_m2", "must be finite"),
    "zero budget share": (_edit("budget_share = { value = 0.4,", "budget_share = { value = 0.0,"),
                          "energy_management.budget_share", "must be > 0"),
}


def test_a_file_written_before_an_optional_key_existed_loads_at_its_default(tmp_path):
    """``energy_management.budget_share`` came after schema 1's first files: one without it loads at 0.4."""
    lines = [line for line in TRACTOR_TEXT.splitlines(keepends=True) if not line.startswith("budget_share")]
    path = tmp_path / "older.toml"
    path.write_text("".join(lines))
    params, _ = ems.vehicles.load(path)
    assert params == TractorParams() and params.reward.budget_share == 0.4
    car, _ = ems.vehicles.load("car")
    assert car.reward.budget_share == 0.25


@pytest.mark.parametrize("case", sorted(BAD_FILES))
def test_a_malformed_file_is_refused_naming_the_key_and_rule(tmp_path, case):
    text, key, rule = BAD_FILES[case]
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(InputError) as caught:
        ems.vehicles.load(path)
    message = str(caught.value)
    assert "\n" not in message and message.startswith(str(path)), message
    assert caught.value.field == key, message
    assert rule in message, message


def test_toml_syntax_error_names_the_line(tmp_path):
    path = tmp_path / "bad.toml"
    lines = TRACTOR_TEXT.splitlines()
    k = next(i for i, line in enumerate(lines) if line.startswith("frontal_area_m2"))
    lines[k] = "frontal_area_m2 = { value = 6.8, source = }"
    path.write_text("\n".join(lines))
    with pytest.raises(InputError) as caught:
        ems.vehicles.load(path)
    assert caught.value.line == k + 1 and "TOML syntax error" in str(caught.value)
    assert str(caught.value).startswith(f"{path}, line {k + 1}: ")


def test_unknown_name_lists_the_shipped_vehicles():
    with pytest.raises(InputError, match="built-in vehicles: .*car.*tractor"):
        ems.vehicles.load("no_such_vehicle")


def test_the_fuel_fit_of_a_file_follows_its_table(tmp_path):
    path = tmp_path / "v.toml"
    path.write_text(_edit("[13.00, 18.60, 24.10]", "[13.50, 18.60, 24.10]"))
    params, _ = ems.vehicles.load(path)
    rate = 13.50 * params.egu.kw_per_L_per_h
    assert math.isclose(params.egu.fuel_power_kw(43.10), rate, rel_tol=1e-12)
