"""tools/fastsim_chassis.py: a FASTSim 3.1.0 vehicle file's chassis block to our ``[chassis]`` section, on a snippet
of such a file (no FASTSim install needed)."""

import importlib.util
import json
import tomllib
from pathlib import Path

import pytest

from ems.params import VehicleParams

ROOT = Path(__file__).resolve().parents[1]
spec = importlib.util.spec_from_file_location("fastsim_chassis", ROOT / "tools" / "fastsim_chassis.py")
conv = importlib.util.module_from_spec(spec)
spec.loader.exec_module(conv)

# the fields of FASTSim 3.1.0's 2016_TOYOTA_Prius_Two.yaml that the converter reads (values as that file has them)
PRIUS = """\
name: 2016 Toyota Prius Two FWD
pt_type:
  HEV:
    transmission:
      mass_kilograms: ~
      eff_interp: 0.98
chassis:
  drag_coef: 0.306
  frontal_area_square_meters: 2.22
  wheel_rr_coef: 0.0064
  wheel_inertia_kilogram_square_meters: 0.815
  num_wheels: 4
  wheel_radius_meters: 0.3175
  mass_kilograms: ~
  glider_mass_kilograms: 1250.0
  cargo_mass_kilograms: 136.8
mass_kilograms: 1635.0
"""
KEYS = ["mass_kg", "frontal_area_m2", "drag_coefficient", "rolling_friction", "wheel_radius_m", "gear_ratio",
        "driveline_efficiency", "rotating_inertia_kg_m2", "air_density_kg_per_m3", "gravity_m_per_s2"]


@pytest.fixture
def prius(tmp_path):
    path = tmp_path / "2016_TOYOTA_Prius_Two.yaml"
    path.write_text(PRIUS)
    return path


def test_the_chassis_section_has_exactly_the_keys_each_with_value_and_source(prius, capsys):
    assert conv.main([str(prius), "--gear-ratio", "3.267"]) == 0
    text = capsys.readouterr().out
    assert text.isascii()
    chassis = tomllib.loads(text)["chassis"]
    assert list(chassis) == KEYS
    for key, entry in chassis.items():
        assert set(entry) == {"value", "source"} and isinstance(entry["value"], float)
        assert entry["source"].startswith("FASTSim 3.1.0 2016_TOYOTA_Prius_Two.yaml: "), key
    values = {k: e["value"] for k, e in chassis.items()}
    assert values == {"mass_kg": 1635.0, "frontal_area_m2": 2.22, "drag_coefficient": 0.306, "rolling_friction": 0.0064,
                      "wheel_radius_m": 0.3175, "gear_ratio": 3.267, "driveline_efficiency": 0.98,
                      "rotating_inertia_kg_m2": 4 * 0.815, "air_density_kg_per_m3": 1.1728476932776806,
                      "gravity_m_per_s2": 9.8}
    assert chassis["mass_kg"]["source"].endswith(": mass_kilograms")
    assert chassis["driveline_efficiency"]["source"].endswith(": pt_type.HEV.transmission.eff_interp")
    assert "num_wheels" in chassis["rotating_inertia_kg_m2"]["source"]


def test_the_section_becomes_vehicle_params(prius, tmp_path):
    json_file = tmp_path / "prius.json"
    json_file.write_text(json.dumps(conv.read_vehicle(prius)))  # JSON reads the same
    chassis = conv.convert(conv.read_vehicle(json_file), "prius.json", gear_ratio=3.267)
    p = conv.vehicle_params(chassis)
    assert isinstance(p, VehicleParams)
    assert (p.tractor_mass_kg, p.rotating_inertia_kg_m2, p.gravity_m_per_s2) == (1635.0, 3.26, 9.8)
    assert p.dt_s == VehicleParams().dt_s  # what the chassis does not set stays as it was


@pytest.mark.parametrize("edit, message", [
    (lambda d: d.pop("chassis"), "no chassis block"),
    (lambda d: d.update(mass_kilograms=None), "no vehicle mass"),
    (lambda d: d["chassis"].update(drag_coef="high"), "chassis.drag_coef must be a finite number"),
    (lambda d: d["chassis"].update(wheel_radius_meters=0.0), "wheel_radius_m must be positive"),
    (lambda d: d["pt_type"]["HEV"]["transmission"].update(eff_interp={"data": [1, 2]}),
     "pt_type.HEV.transmission.eff_interp must be a finite number"),
    (lambda d: d["pt_type"]["HEV"]["transmission"].update(eff_interp=1.2), "driveline_efficiency must be in"),
])
def test_a_file_missing_a_field_is_refused_in_one_line_naming_it(tmp_path, capsys, edit, message):
    import yaml

    data = yaml.safe_load(PRIUS)
    edit(data)
    path = tmp_path / "bad.yaml"
    path.write_text(yaml.safe_dump(data))
    assert conv.main([str(path), "--gear-ratio", "3.0"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("error: ") and message in err and "bad.yaml" in err
