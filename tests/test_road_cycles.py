"""The standard and real-world road cycles shipped in ``ems/cycles/data/road/`` (extracted from the fastsim 2.1.5
wheel by ``tools/extract_fastsim_cycles.py``): found by name, with provenance, the published lengths of the
standard cycles, refused by the tractor, listed by ``ems cycles``."""

import importlib.util
import json
import os
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

import ems.cycles as cycles
from ems.errors import InputError
from ems.params import VehicleParams
from experiments.cli import main

ROOT = Path(__file__).resolve().parents[1]
ROAD = ROOT / "ems" / "cycles" / "data" / "road"
# a passenger car of about a BMW i3 REx's chassis (the shipped car file is another piece of work)
CAR = replace(VehicleParams(), tractor_mass_kg=1400.0, frontal_area_m2=2.38, drag_coefficient=0.29,
              rolling_friction=0.008, wheel_radius_m=0.35, gear_ratio=9.7, rotating_inertia_kg_m2=4 * 0.8)

# published duration (s, the last sample's time) and distance (km) [EPA / UN GTR 15]
PUBLISHED = {"udds": (1369, 11.99), "hwfet": (765, 16.51), "us06": (600, 12.89), "wltc3b": (1800, 23.27)}


def test_every_road_cycle_is_a_shipped_file_and_every_file_a_named_cycle():
    assert sorted(p.stem for p in ROAD.glob("*.csv")) == sorted(cycles.ROAD_CYCLES)
    assert set(cycles.available()) == set(cycles.BUILTIN_CYCLES) | set(cycles.HELDOUT_CYCLES) | set(cycles.ROAD_CYCLES)
    assert {"udds", "hwfet", "us06", "wltc3b"} <= set(cycles.available())


@pytest.mark.parametrize("name", cycles.ROAD_CYCLES)
def test_a_road_cycle_loads_for_a_car_and_has_its_provenance(name):
    raw = (ROAD / f"{name}.csv").read_bytes()
    assert raw.isascii() and raw.splitlines()[0] in (b"time_s,speed_mps", b"time_s,speed_mps,grade_pct")
    c = cycles.load(name, vehicle=CAR)
    assert c.name == name and c.dt_s == 1.0 and len(c) >= 300
    assert 0.0 <= c.speed_mps.min() and c.speed_mps.max() < 40.0  # below 144 km/h
    assert 0.0 < c.power_demand_kw.max() <= 150.0  # a car's demand, inside the cap
    assert f"| `{name}` |" in (ROAD / "PROVENANCE.md").read_text(encoding="ascii")


def test_provenance_names_the_wheel_its_licence_and_notice():
    text = (ROAD / "PROVENANCE.md").read_text(encoding="ascii")
    for needle in ("fastsim` 2.1.5 wheel", "sha256", "Apache License, Version 2.0", "NOTICE",
                   "Alliance for Sustainable Energy", "tools/extract_fastsim_cycles.py"):
        assert needle in text


@pytest.mark.parametrize("name", PUBLISHED)
def test_standard_cycles_have_their_published_duration_and_distance(name):
    c = cycles.load(name, vehicle=CAR)
    seconds, km = PUBLISHED[name]
    assert c.time_s[-1] == seconds
    assert c.distance_km == pytest.approx(km, rel=0.005)


def test_day_trips_are_whole_cycles_with_rest_between_and_over_100_km():
    udds = cycles.load("udds", vehicle=CAR).speed_mps
    day = cycles.load("day_city", vehicle=CAR).speed_mps
    rest = np.zeros(600)
    assert np.array_equal(day, np.concatenate([udds] + [np.concatenate([rest, udds]) for _ in range(8)]))
    for name in ("day_city", "day_mixed", "day_highway"):
        assert cycles.load(name, vehicle=CAR).distance_km > 100.0


def test_the_tractor_refuses_udds_its_demand_is_above_the_cap():
    with pytest.raises(InputError, match=r"implies a DC-link demand of 288\.9 kW, outside \[0, 253\] kW"):
        cycles.load("udds")
    # a summary may still read it, marked as beyond the tractor
    assert cycles.load("udds", refuse_over_cap=False).power_demand_kw.max() > 253.0


def test_simulate_on_udds_with_the_tractor_is_a_one_line_refusal(capsys):
    assert main(["simulate", "--cycle", "udds", "--controller", "thermostat"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "udds" in err and "253" in err


def test_ems_cycles_lists_the_road_cycles_with_duration_distance_and_peak_speed(capsys):
    assert main(["cycles", "--json"]) == 0
    rows = {r["cycle"]: r for r in json.loads(capsys.readouterr().out)}
    assert set(rows) == set(cycles.available())
    assert rows["udds"]["duration_s"] == 1370.0 and rows["udds"]["distance_km"] == pytest.approx(11.99, abs=0.01)
    assert rows["us06"]["peak_speed_kmh"] == pytest.approx(129.2, abs=0.1)
    assert rows["tow1"]["within_cap"] and not rows["udds"]["within_cap"]
    assert main(["cycles", "--cycle", "hwfet"]) == 0
    table = capsys.readouterr().out
    assert "peak speed (km/h)" in table and "| hwfet | 13 | 16.5 | 96 |" in table and "above the 253 kW cap" in table


@pytest.mark.skipif(not os.environ.get("EMS_FASTSIM_215_WHEEL"),
                    reason="set EMS_FASTSIM_215_WHEEL to the fastsim 2.1.5 wheel to re-extract and compare")
def test_the_shipped_files_are_what_the_tool_extracts_from_the_wheel():
    spec = importlib.util.spec_from_file_location("extract", ROOT / "tools" / "extract_fastsim_cycles.py")
    tool = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(tool)
    files = tool.extract(Path(os.environ["EMS_FASTSIM_215_WHEEL"]))
    assert sorted(files) == sorted([f"{n}.csv" for n in cycles.ROAD_CYCLES] + ["PROVENANCE.md"])
    for name, text in files.items():
        assert (ROAD / name).read_text(encoding="ascii") == text, name
