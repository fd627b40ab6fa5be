"""Our traction model against NREL's FASTSim 3.1.0 (the optional extra ``.[fastsim]``): FASTSim drives UDDS and
HWFET with its 2016 Prius and 2012 Fusion files, and our ``traction_demand``, built from the same chassis values
(through ``tools/fastsim_chassis.py``) and FASTSim's constants, gives the same wheel power on every step.

Both models are backward-facing with the interval-mean speed and a backward difference; the compared quantity is
the wheel (tractive) power, before any driveline loss: FASTSim's ``pwr_tractive`` and our ``wheel_power_kw``.
"""

import importlib.util
import warnings
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml

import ems.cycles as cycles
from ems.physics import traction_demand

fsim = pytest.importorskip("fastsim", minversion="3.1",
                           reason="FASTSim 3 is an optional extra: pip install -e '.[fastsim]' (fastsim==3.1.0)")

ROOT = Path(__file__).resolve().parents[1]
VEHICLES = ("2016_TOYOTA_Prius_Two.yaml", "2012_Ford_Fusion.yaml")
CYCLES = ("udds", "hwfet")
TOLERANCE_KW = 1e-6


def _converter():
    spec = importlib.util.spec_from_file_location("fastsim_chassis", ROOT / "tools" / "fastsim_chassis.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


conv = _converter()


def _fastsim_run(vehicle_file: str, cycle: str) -> dict:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # FASTSim's deprecation notes
        veh = fsim.Vehicle.from_resource(vehicle_file)
        veh.set_save_interval(1)
        sd = fsim.SimDrive(veh, fsim.Cycle.from_resource(f"{cycle}.csv"))
        sd.walk()
        return sd.to_dict()


def _ours(vehicle_file: str, cycle: str, **change):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        data = yaml.safe_load(fsim.Vehicle.from_resource(vehicle_file).to_yaml())
    vehicle = replace(conv.vehicle_params(conv.convert(data, vehicle_file, gear_ratio=1.0)), **change)
    c = cycles.load(cycle, vehicle=vehicle)
    z = torch.zeros(len(c), dtype=torch.float64)
    return c, traction_demand(torch.from_numpy(c.speed_mps), z, z, vehicle).wheel_power_kw.numpy()


def test_the_converter_uses_fastsims_constants():
    assert conv.AIR_DENSITY_KG_PER_M3 == fsim.Air.get_density(None, None)
    assert conv.GRAVITY_M_PER_S2 == 9.8


@pytest.mark.parametrize("cycle", CYCLES)
@pytest.mark.parametrize("vehicle_file", VEHICLES)
def test_per_step_wheel_power_equals_fastsims(vehicle_file, cycle):
    run = _fastsim_run(vehicle_file, cycle)
    history = run["veh"]["history"]
    speed = np.asarray(run["cyc"]["speed_meters_per_second"])
    # FASTSim met the trace, so both models see the same speeds; our shipped cycle is that same trace
    assert np.array_equal(np.asarray(history["speed_ach_meters_per_second"]), speed)
    c, ours = _ours(vehicle_file, cycle)
    assert np.array_equal(c.speed_mps, speed)
    theirs = np.asarray(history["pwr_tractive_watts"]) / 1000.0
    # gravity as FASTSim uses it: its rolling resistance over m f_r v_mean
    moving = np.flatnonzero(0.5 * (speed[1:] + speed[:-1]) > 1.0) + 1
    v_mean = 0.5 * (speed[moving] + speed[moving - 1])
    f_r = run["veh"]["chassis"]["wheel_rr_coef"]
    g = np.asarray(history["pwr_rr_watts"])[moving] / (run["veh"]["mass_kilograms"] * f_r * v_mean)
    assert np.allclose(g, 9.8, rtol=1e-12, atol=0.0)
    diff = np.abs(ours - theirs)
    assert len(ours) == len(theirs) and np.abs(theirs).max() > 25.0
    assert diff.max() <= TOLERANCE_KW, f"max per-step difference {diff.max():.3g} kW at step {diff.argmax()}"


@pytest.mark.parametrize("cycle", CYCLES)
def test_without_the_rotating_mass_we_would_be_low(cycle):
    # the check can fail: leaving out the wheels' inertia takes 0.3-1.3 % off the positive wheel energy
    run = _fastsim_run(VEHICLES[0], cycle)
    theirs = np.asarray(run["veh"]["history"]["pwr_tractive_watts"]) / 1000.0
    _, ours = _ours(VEHICLES[0], cycle, rotating_inertia_kg_m2=0.0)
    assert np.abs(ours - theirs).max() > 0.1
    low = 1.0 - np.clip(ours, 0.0, None).sum() / np.clip(theirs, 0.0, None).sum()
    assert 0.003 < low < 0.02
