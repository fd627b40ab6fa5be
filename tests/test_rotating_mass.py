"""The wheels' rotating-mass term of ``ems.physics.traction_demand``: zero for the tractor (to the bit), an
equivalent mass ``J / r**2`` on the acceleration otherwise, and no net energy over a drive from rest to rest."""

import hashlib
from dataclasses import replace

import numpy as np
import pytest
import torch

import ems.cycles as cycles
from ems.params import VehicleParams
from ems.physics import traction_demand, wheel_inertia_power_kw

# sha256 of the four built-in cycles' float64 demand, taken before the term existed (commit 69d4c7a)
TOW_DEMAND_SHA256 = "3b7be10bed8b475385564aca796d36747e99d1dc67dbf1f95c0e792bc7bc2cec"


def _trace(n=400, seed=0):
    rng = np.random.default_rng(seed)
    v = np.clip(np.cumsum(rng.normal(0.0, 0.6, n)), 0.0, 30.0)
    v[0] = v[-1] = 0.0
    z = torch.zeros(n, dtype=torch.float64)
    return torch.from_numpy(v), z, z


def test_the_tractor_has_no_rotating_mass_and_its_cycles_are_unchanged_to_the_bit():
    assert VehicleParams().rotating_inertia_kg_m2 == 0.0
    h = hashlib.sha256()
    for name in cycles.BUILTIN_CYCLES:
        h.update(cycles.load(name).power_demand_kw.tobytes())
    assert h.hexdigest() == TOW_DEMAND_SHA256


def test_rotating_inertia_is_an_equivalent_mass_on_the_acceleration():
    speed, towed, grade = _trace()
    car = replace(VehicleParams(), tractor_mass_kg=1400.0, wheel_radius_m=0.35, rotating_inertia_kg_m2=4 * 0.815)
    with_j = traction_demand(speed, towed, grade, car).wheel_power_kw
    m_eq = car.rotating_inertia_kg_m2 / car.wheel_radius_m**2
    heavier = traction_demand(speed, towed, grade, replace(car, rotating_inertia_kg_m2=0.0)).wheel_power_kw
    prev = torch.cat([speed[:1], speed[:-1]])
    expected = heavier + m_eq * (speed - prev) * 0.5 * (speed + prev) / 1000.0
    assert torch.allclose(with_j, expected, rtol=0.0, atol=1e-12)
    assert float((with_j - heavier).abs().max()) > 0.1  # the term is there, and not small
    # the motor sees it too: more demand where the car speeds up
    d_with = traction_demand(speed, towed, grade, car).power_demand_kw
    d_without = traction_demand(speed, towed, grade, replace(car, rotating_inertia_kg_m2=0.0)).power_demand_kw
    assert bool((d_with[1:][speed[1:] > prev[1:]] > d_without[1:][speed[1:] > prev[1:]]).all())


def test_the_wheels_kinetic_energy_telescopes():
    speed, *_ = _trace()
    car = replace(VehicleParams(), wheel_radius_m=0.3, rotating_inertia_kg_m2=3.0)
    prev = torch.cat([speed[:1], speed[:-1]])
    kw = wheel_inertia_power_kw(speed, prev, car)
    # from rest to rest the wheels give back what they took; up to a speed it is 0.5 J (v / r)^2
    assert float(kw.sum()) == pytest.approx(0.0, abs=1e-9)
    k = int(torch.argmax(speed))
    assert float(kw[: k + 1].sum() * car.dt_s) == pytest.approx(0.5 * 3.0 * (float(speed[k]) / 0.3) ** 2 / 1000.0)
