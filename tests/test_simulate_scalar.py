"""The scalar simulator (``engine="scalar"``, :mod:`ems.simulate_scalar`) gives the torch path's numbers.

Its decisions (EGU commands), guard and flag traces are compared exactly. The metrics are compared to 1e-12
relative: torch's float64 ``sqrt`` on the CPU is MKL's ``vdSqrt``, which differs from the correctly rounded
root (Numba's) by one ulp for about 1 % of arguments, so the cell current, chemical power and loss of a step can
differ in the last bit; on every case below the sums absorb that and the rows are bit for bit equal (printed).
"""

import math

import numpy as np
import pytest
import torch

import ems.cycles as cycles
from ems import dp, simulate_scalar
from ems.controllers import ConstantController, ThermostatController
from ems.ecms import ECMSController
from ems.errors import NumericalError
from ems.params import EGUParams, TractorParams
from ems.physics import Powertrain
from ems.simulate import TRACE_FIELDS, simulate
from experiments.cli.commands import resolve_controller

SOCS = torch.tensor([0.3, 0.5, 0.7], dtype=torch.float64)
EXACT = ("egu_command_kw", "power_demand_kw", "guard_active", "flagged")


def assert_same_run(fast, ref):
    rows_fast, rows_ref = fast.metrics.rows(), ref.metrics.rows()
    for a, b in zip(rows_fast, rows_ref):
        for k in b:
            if math.isnan(b[k]):
                assert math.isnan(a[k]), k
            else:
                assert a[k] == pytest.approx(b[k], rel=1e-12, abs=1e-300), k
    print("bit-for-bit rows:", sum(a == b for a, b in zip(rows_fast, rows_ref)), "of", len(rows_ref))
    assert fast.traces.keys() == ref.traces.keys()
    for k, v in ref.traces.items():
        assert fast.traces[k].dtype == v.dtype and fast.traces[k].shape == v.shape, k
        if k in EXACT:
            assert torch.equal(fast.traces[k], v), k
        else:
            assert torch.allclose(fast.traces[k], v, rtol=1e-12, atol=1e-12), k
    assert torch.equal(fast.time_s, ref.time_s)


@pytest.mark.parametrize("spec,cycle", [("thermostat", "tow1"), ("thermostat", "tow2"), ("thermostat", "tow3"),
                                        ("thermostat", "tow4"), ("follower", "tow2"), ("constant:40", "tow3"),
                                        ("ecms-fixed:2.5", "tow4"), ("ecms-adaptive", "tow1"),
                                        ("ecms-adaptive", "tow3"), ("ecms-budget", "tow2"),
                                        ("ecms-budget:planned", "tow3"), ("ecms-budget:24.4,1.5,planned=20", "tow4"),
                                        ("ecms-budget:24.4,1.5,lowest,planned", "tow4")])
def test_the_scalar_engine_equals_the_torch_engine(spec, cycle):
    c = cycles.load(cycle)
    ctl = resolve_controller(spec, c, SOCS)
    assert_same_run(simulate(c, ctl, SOCS, engine="scalar"), simulate(c, ctl, SOCS, engine="torch"))


def test_a_single_vehicle_and_a_custom_band_keep_the_hysteresis(demand_cycle):
    c = demand_cycle(cycles.load("tow2").power_demand_kw[:900].tolist())
    ctl = ThermostatController(0.45, 0.47, 60.0)
    fast, ref = simulate(c, ctl, 0.46, engine="scalar"), simulate(c, ctl, 0.46, engine="torch")
    assert_same_run(fast, ref)
    on = fast.traces["egu_command_kw"][:, 0] > 0
    assert 0 < int(on.sum()) < on.numel()  # it switched both ways


def test_the_dp_lookahead_replay_and_the_tuned_ecms(demand_cycle):
    c = demand_cycle(cycles.load("tow1").power_demand_kw[1500:2100].tolist())
    ctl = dp.solve(c, soc_step=1e-3).controller()
    assert_same_run(simulate(c, ctl, SOCS, engine="scalar"), simulate(c, ctl, SOCS, engine="torch"))
    s = torch.tensor([0.0, 2.0, 2.8], dtype=torch.float64)  # one factor per vehicle, as ems.ecms.tune gives
    ecms = ECMSController(s)
    assert_same_run(simulate(c, ecms, SOCS, engine="scalar", soc_reference=0.35),
                    simulate(c, ecms, SOCS, engine="torch", soc_reference=0.35))


def test_auto_falls_back_to_torch_where_the_scalar_engine_does_not_apply(demand_cycle):
    c = demand_cycle([50.0, 120.0, 0.0, 10.0])

    class Doubled(ConstantController):
        def __call__(self, obs):
            return 2.0 * super().__call__(obs)

    with pytest.raises(ValueError, match="scalar engine"):
        simulate(c, Doubled(10.0), 0.5, engine="scalar")
    assert simulate(c, Doubled(10.0), 0.5).traces["egu_command_kw"][0, 0] == 20.0
    with pytest.raises(ValueError, match="scalar engine"):
        simulate(c, ConstantController(10.0), 0.5, engine="scalar", dtype=torch.float32)
    other = TractorParams(egu=EGUParams(max_power_kw=70.0))
    with pytest.raises(ValueError, match="scalar engine"):  # its levels' evaluation assumes other parameters
        simulate(c, ECMSController(2.0, params=other), 0.5, engine="scalar")
    assert simulate(c, ECMSController(2.0, params=other), 0.5).metrics.oec_MJ.numel() == 1
    with pytest.raises(ValueError, match="engine"):
        simulate(c, ConstantController(10.0), 0.5, engine="turbo")


def test_a_non_finite_command_is_reported_as_the_torch_path_reports_it(demand_cycle):
    c = demand_cycle([50.0, 120.0, 0.0, 10.0])
    errors = []
    for engine in ("scalar", "torch"):
        with pytest.raises(NumericalError) as info:
            simulate(c, ConstantController(float("inf")), torch.tensor([0.5, 0.6], dtype=torch.float64),
                     engine=engine)
        errors.append(str(info.value))
    assert errors[0] == errors[1] and "EGU command" in errors[0]


@pytest.mark.parametrize("spec", ["thermostat", "follower", "constant:40", "ecms-fixed:2.5", "ecms-adaptive",
                                  "ecms-budget", "ecms-budget:planned=20", "ecms-budget:planned=30:4"])
def test_the_interpreted_loop_equals_the_compiled_one(spec):
    c = cycles.load("tow4")
    pt = Powertrain(dtype=torch.float64)
    demand = c.demand_tensor(dtype=torch.float64).numpy()
    progress = np.asarray(c.progress(pt.params.reward.progress_axis), dtype=np.float64)
    twin = simulate_scalar.twin_for(resolve_controller(spec, c, SOCS), pt.params, 3)
    slow, fast = (simulate_scalar.run(twin, pt, demand, progress, SOCS.numpy(), True, compiled=flag)
                  for flag in (False, True))
    assert not slow.compiled and fast.compiled
    for a, b in zip(slow[:4], fast[:4]):
        assert np.array_equal(a, b)
    assert simulate_scalar.TRACE_COLUMNS == TRACE_FIELDS


def test_the_budget_ecms_twin_follows_the_car():
    """The budget ECMS's twin reads the car's pack (cells, capacity, SoC_ref) and its calibration on udds."""
    import ems.vehicles
    from ems.ecms_budget import BudgetECMSController

    car, _ = ems.vehicles.load("car")
    c = cycles.load("us06", vehicle=car)
    socs = torch.tensor([0.8, 0.5, 0.3], dtype=torch.float64)
    for full in ("highest", "lowest"):
        ctl = BudgetECMSController(len(c) * car.vehicle.dt_s, params=car, full_pack=full)
        fast = simulate(c, ctl, socs, params=car, engine="scalar")
        ref = simulate(c, ctl, socs, params=car, engine="torch")
        assert_same_run(fast, ref)
    assert len(set(fast.traces["egu_command_kw"].reshape(-1).tolist())) > 1  # the EGU ran at some point
