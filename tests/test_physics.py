import math

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from ems.controllers import ConstantController
from ems.params import EGUParams, MotorParams, TractorParams, VehicleParams
from ems.physics import Powertrain, traction_demand
from ems.simulate import simulate


@pytest.mark.parametrize("power_kw, litres", [(43.10, 13.0), (64.65, 18.6), (86.20, 24.1)])
def test_one_hour_at_constant_egu_power_burns_table_2_fuel(demand_cycle, power_kw, litres):
    # the link absorbs exactly the EGU output, so the battery idles and nothing is curtailed
    cycle = demand_cycle([power_kw] * 3600)
    res = simulate(cycle, ConstantController(power_kw), 0.5, record_traces=False)
    fuel = res.metrics.row()["fuel_L"]
    assert abs(fuel - litres) / litres < 0.005
    assert res.metrics.row()["flagged_steps"] == 0


def test_fuel_fit_matches_spec_coefficients_and_efficiencies():
    egu = EGUParams()
    assert egu.fuel_b2_per_kw == pytest.approx(-1.14484e-3, rel=1e-4)
    assert egu.fuel_b1 == pytest.approx(2.88654, rel=1e-5)
    assert egu.fuel_b0_kw == pytest.approx(15.950, rel=1e-4)
    for p, eff in [(43.10, 0.312), (64.65, 0.327), (86.20, 0.336)]:
        assert p / egu.fuel_power_kw(p) == pytest.approx(eff, abs=5e-4)
    assert egu.fuel_power_kw(0.0) == 0.0
    assert egu.best_efficiency == pytest.approx(0.336, abs=5e-4)


def test_motor_efficiency_is_92_percent_at_rated_and_peaks_near_94_at_mid_torque():
    m = MotorParams()

    def eff(torque):
        p = torque * m.rated_speed_rpm / 9550.0
        return p / (p + m.loss_k0_kw + m.loss_k1_kw_per_nm * torque + m.loss_k2_kw_per_nm2 * torque**2)

    assert eff(m.rated_torque_nm) == pytest.approx(0.92, abs=2e-3)
    grid = [m.rated_torque_nm * k / 100 for k in range(1, 101)]
    best = max(grid, key=eff)
    assert 0.938 <= eff(best) <= 0.95
    assert 0.35 <= best / m.rated_torque_nm <= 0.6


def test_traction_chain_cruise_and_braking():
    v = VehicleParams()
    speed = torch.tensor([5.0, 5.0, 4.0], dtype=torch.float64)
    chain = traction_demand(speed, torch.zeros(3, dtype=torch.float64), torch.zeros(3, dtype=torch.float64))
    # sample 1: steady 5 m/s on the flat: rolling + aero resistance only
    force = v.tractor_mass_kg * v.gravity_m_per_s2 * v.rolling_friction + 0.5 * v.air_density_kg_per_m3 * \
        v.drag_coefficient * v.frontal_area_m2 * 25.0
    assert float(chain.wheel_power_kw[1]) == pytest.approx(force * 5.0 / 1000.0)
    assert float(chain.trm_power_kw[1]) == pytest.approx(force * 5.0 / 1000.0 / v.driveline_efficiency)
    assert float(chain.power_demand_kw[1]) > float(chain.trm_power_kw[1])
    # sample 2: braking from 5 to 4 m/s at 1 m/s^2 goes to the friction brakes: no demand
    assert float(chain.wheel_power_kw[2]) < 0
    assert float(chain.power_demand_kw[2]) == 0.0


def test_guard_forces_full_power_below_soc_ref():
    pt = Powertrain(dtype=torch.float64)
    soc = torch.tensor([0.27, 0.29], dtype=torch.float64)
    flow = pt.step(soc, torch.tensor([50.0, 50.0], dtype=torch.float64), torch.zeros(2, dtype=torch.float64))
    assert flow.guard_active.tolist() == [True, False]
    assert flow.egu_request_kw.tolist() == [86.2, 0.0]
    assert float(flow.soc_next[0]) > 0.27  # charging
    assert float(flow.soc_next[1]) < 0.29  # discharging


def test_unmet_demand_and_surplus_are_recorded_not_hidden():
    pt = Powertrain(dtype=torch.float64)
    soc = torch.tensor([0.5, 0.5], dtype=torch.float64)
    # 253 kW with the engine off exceeds the 3C discharge limit; 86.2 kW into an idle link exceeds 1C charge
    flow = pt.step(soc, torch.tensor([253.0, 0.0], dtype=torch.float64), torch.tensor([0.0, 86.2], dtype=torch.float64))
    assert float(flow.unmet_demand_kw[0]) > 0 and float(flow.egu_surplus_kw[0]) == 0
    assert float(flow.egu_surplus_kw[1]) > 0 and float(flow.unmet_demand_kw[1]) == 0
    assert flow.flagged.tolist() == [True, True]
    assert float(flow.egu_power_kw[1]) == pytest.approx(86.2 - float(flow.egu_surplus_kw[1]))


finite = dict(allow_nan=False, allow_infinity=False)


@settings(max_examples=300, deadline=None)
@given(
    soc=st.lists(st.floats(0.0, 1.0, **finite), min_size=1, max_size=16),
    demand=st.lists(st.floats(0.0, 253.0, **finite), min_size=16, max_size=16),
    command=st.lists(st.floats(-50.0, 150.0, **finite), min_size=16, max_size=16),
)
def test_step_invariants(soc, demand, command):
    n = len(soc)
    pt = Powertrain(dtype=torch.float64)
    s = torch.tensor(soc, dtype=torch.float64)
    d = torch.tensor(demand[:n], dtype=torch.float64)
    c = torch.tensor(command[:n], dtype=torch.float64)
    f = pt.step(s, d, c)
    # DC-link balance: P_egu + P_batt = P_dem - unmet, with P_batt recomputed from the cell current
    residual = (f.egu_power_kw + f.batt_power_kw - f.demand_met_kw).abs()
    assert bool((residual <= 1e-6 * torch.clamp(d.abs(), min=1.0)).all())
    assert bool(((f.soc_next >= 0) & (f.soc_next <= 1)).all())
    for q in (f.fuel_power_kw, f.engine_loss_kw, f.batt_loss_kw, f.unmet_demand_kw, f.egu_surplus_kw, f.egu_power_kw):
        assert bool((q >= 0).all())
    assert bool((f.egu_power_kw <= EGUParams().max_power_kw + 1e-12).all())
    assert bool((f.flagged == ((f.unmet_demand_kw > 0) | (f.egu_surplus_kw > 0))).all())
    assert all(math.isfinite(x) for x in f.soc_next.tolist())


def test_batched_step_equals_single_steps():
    g = torch.Generator().manual_seed(0)
    n = 256
    soc = torch.rand(n, generator=g, dtype=torch.float64)
    dem = torch.rand(n, generator=g, dtype=torch.float64) * 253
    cmd = torch.rand(n, generator=g, dtype=torch.float64) * 86.2
    pt = Powertrain(dtype=torch.float64)
    batch = pt.step(soc, dem, cmd)
    for i in range(n):
        one = pt.step(soc[i:i + 1], dem[i:i + 1], cmd[i:i + 1])
        for name, value in one._asdict().items():
            assert torch.equal(value[0], getattr(batch, name)[i]), name


def test_reward_is_minus_losses_above_soc_ref_and_penalized_below():
    params = TractorParams()
    pt = Powertrain(params, dtype=torch.float64)
    soc = torch.tensor([0.5, 0.25], dtype=torch.float64)
    flow = pt.step(soc, torch.tensor([30.0, 30.0], dtype=torch.float64), torch.tensor([43.1, 43.1], dtype=torch.float64))
    r = pt.reward(soc, flow)
    loss = flow.engine_loss_kw + flow.batt_loss_kw
    assert float(r[0]) == pytest.approx(params.reward.r_ini_kw - float(loss[0]))
    assert float(r[1]) == pytest.approx(params.reward.r_ini_kw - float(loss[1]) - params.reward.mu_soc_kw * 0.03)
