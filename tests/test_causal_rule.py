"""The energy-budget ECMS (ems.ecms_budget): causal, a different rule from the adaptive ECMS where the pack can cover
the shift, and reachable from the command line."""

import json
from dataclasses import replace

import numpy as np
import pytest
import torch

import ems.cycles as cycles
from ems.ecms import AdaptiveECMSController
from ems.ecms_budget import BudgetECMSController, calibration_table, usable_energy_kJ
from ems.params import TractorParams
from ems.physics import Powertrain
from ems.simulate import simulate
from experiments.cli import main

SOC0 = torch.tensor([0.3, 0.5, 0.7], dtype=torch.float64)


def test_the_calibration_table_is_a_strictly_monotone_map():
    share, factor = calibration_table("tow1", TractorParams())
    assert bool((share[1:] > share[:-1]).all()) and bool((factor[1:] < factor[:-1]).all())
    assert float(share[0]) < 0.0 < 1.0 < float(share[-1])  # from charging to the pack covering every step


def test_usable_energy_is_zero_at_soc_ref_and_about_2_6_MJ_per_point():
    e = usable_energy_kJ(torch.tensor([0.28, 0.29, 0.27], dtype=torch.float64),
                         Powertrain(TractorParams(), dtype=torch.float64))
    assert float(e[0]) == 0.0 and float(e[2]) < 0.0
    assert 2.4e3 < float(e[1]) < 2.8e3  # 8200 cells x 2.45 Ah x 3.6 V over one SoC point


def test_its_decisions_never_read_the_demand_ahead():
    base = cycles.load("tow1")
    n, cut = 900, 450
    short = replace(base, time_s=base.time_s[:n], power_demand_kw=base.power_demand_kw[:n].copy(),
                    speed_mps=None, towed_mass_kg=None, grade_pct=None)
    other = replace(short, power_demand_kw=short.power_demand_kw.copy())
    other.power_demand_kw[cut:] = np.clip(other.power_demand_kw[cut:] * 1.7 + 20.0, None, 240.0)

    def commands(cycle):
        rule = BudgetECMSController(float(n), prior_kw=24.4, safety=1.5)
        return simulate(cycle, rule, SOC0, dtype=torch.float64).traces["egu_command_kw"]

    a, b = commands(short), commands(other)
    assert torch.equal(a[:cut], b[:cut])
    assert not torch.equal(a[cut:], b[cut:])  # the test can fail: the altered demand does change later steps


def test_it_spends_the_pack_where_the_time_linear_rule_saves_it():
    """tow1 from SoC0 70 %: the pack nearly covers the shift; the adaptive ECMS (time-linear target) ends near 31 %."""
    cycle = cycles.load("tow1")
    soc0 = torch.tensor([0.7], dtype=torch.float64)
    budget = simulate(cycle, BudgetECMSController(float(len(cycle))), soc0, dtype=torch.float64,
                      record_traces=False).metrics
    adaptive = simulate(cycle, AdaptiveECMSController(), soc0, dtype=torch.float64, record_traces=False).metrics
    assert float(budget.end_soc[0]) < 0.29 < float(adaptive.end_soc[0])
    assert float(budget.charged_oec_MJ[0]) < 0.95 * float(adaptive.charged_oec_MJ[0])


def test_the_command_line_runs_it_and_refuses_bad_arguments(capsys):
    assert main(["simulate", "--cycle", "held3", "--soc0", "0.5", "--controller", "ecms-budget:24.4,1.5",
                 "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["ecms_prior_kw"] == 24.4 and out["ecms_safety"] == 1.5 and out["charged_oec_MJ"] > 0
    for bad in ("ecms-budget:x", "ecms-budget:0,1.5", "ecms-budget:24.4,-1", "ecms-budget:1,2,3"):
        assert main(["simulate", "--controller", bad]) == 2
        err = capsys.readouterr().err
        assert err.startswith("error: ") and err.count("\n") == 1


def test_the_lowest_full_pack_factor_drives_a_high_power_cycle_on_the_pack(capsys):
    """``ecms-budget:PRIOR,SAFETY,lowest``: where the pack covers the whole calibration cycle the factor is the grid's
    lowest (s0 - 0.65), not the plateau's highest. On the car (calibrated on UDDS) from SoC0 50 %, US06's shorter,
    harder drive then runs on the pack (the default runs the EGU at 3.40); the rest of the table is the default's."""
    import ems.vehicles

    car, _ = ems.vehicles.load("car")
    c = ems.cycles.load("us06", vehicle=car)
    high = BudgetECMSController(len(c) * car.vehicle.dt_s, params=car)
    low = BudgetECMSController(len(c) * car.vehicle.dt_s, params=car, full_pack="lowest")
    assert torch.equal(low._share, high._share) and torch.equal(low._factor[:-1], high._factor[:-1])
    assert float(high._factor[-1]) == pytest.approx(3.40) and float(low._factor[-1]) == pytest.approx(3.40 - 0.65)
    soc0 = torch.tensor([0.5], dtype=torch.float64)
    runs = {k: simulate(c, ctl, soc0, params=car, dtype=torch.float64, record_traces=True)
            for k, ctl in (("high", high), ("low", low))}
    assert float(runs["low"].traces["egu_power_kw"].sum()) < 0.2 * float(runs["high"].traces["egu_power_kw"].sum())
    assert float(runs["low"].metrics.charged_oec_MJ[0]) < 0.75 * float(runs["high"].metrics.charged_oec_MJ[0])
    assert main(["simulate", "--vehicle", "car", "--cycle", "us06", "--soc0", "0.5", "--controller",
                 "ecms-budget:4.88,1.5,lowest", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["ecms_full_pack"] == "lowest"
    assert out["charged_oec_MJ"] == pytest.approx(float(runs["low"].metrics.charged_oec_MJ[0]), rel=1e-9)
    with pytest.raises(ValueError, match="full_pack"):
        BudgetECMSController(10.0, full_pack="middle")


def test_the_planned_rule_expects_the_plan_less_the_demand_so_far():
    """``planned_demand_kJ``: at every step the rule expects the plan's total less what it has delivered (with the
    exact plan, the demand from this step to the end); its decisions still never read the demand ahead."""
    base = cycles.load("tow4")
    n = 600
    c = replace(base, time_s=base.time_s[:n], power_demand_kw=base.power_demand_kw[-n:].copy(), speed_mps=None,
                towed_mass_kg=None, grade_pct=None)
    demand = torch.as_tensor(c.power_demand_kw, dtype=torch.float64)
    total_kJ = float(demand.sum())
    seen = []

    class Spy(BudgetECMSController):
        def expected_left_kJ(self, obs):
            left = super().expected_left_kJ(obs)
            seen.append(float(left[0]))
            return left

    spy = Spy(float(n), planned_demand_kJ=total_kJ)
    assert spy.scalar_twin() is None  # a subclass with its own estimate has no twin: it would ignore the estimate
    with pytest.raises(ValueError, match="scalar engine"):
        simulate(c, spy, SOC0, dtype=torch.float64, engine="scalar")
    simulate(c, spy, SOC0[:1], dtype=torch.float64, record_traces=False)
    suffix = demand.flip(0).cumsum(0).flip(0)
    assert np.allclose(seen, suffix.clamp(min=24.4).numpy(), rtol=1e-12)
    # the plan changes the decisions (the twin reads it: tests/test_simulate_scalar.py holds the engines equal)
    planned = BudgetECMSController(float(n), planned_demand_kJ=total_kJ)
    causal = BudgetECMSController(float(n))
    assert planned.scalar_twin().params[8] == total_kJ and causal.scalar_twin().params[8:10] == (0.0, -1.0)
    runs = [simulate(c, ctl, SOC0, dtype=torch.float64, record_traces=False).metrics.charged_oec_MJ
            for ctl in (planned, causal)]
    assert not torch.equal(runs[0], runs[1])
    # a plan that falls short leaves one step at the prior rate, never zero or a negative budget
    short = BudgetECMSController(float(n), planned_demand_kJ=0.5 * total_kJ)
    m = simulate(c, short, SOC0, dtype=torch.float64, record_traces=False).metrics
    assert bool(torch.isfinite(m.charged_oec_MJ).all())


def test_the_peak_reserve_holds_back_the_planned_demand_above_the_egu():
    """``planned_peak_kJ``: the usable energy the rule shares out is less ``peak_reserve`` of the plan's demand above
    the EGU's full power still to come; with a reserve of 0 it is the plain planned rule, decision for decision."""
    c = cycles.load("tow4")
    total_kJ = c.demand_energy_MJ * 1000.0
    peak_kJ = c.demand_energy_above_MJ(86.2) * 1000.0
    assert peak_kJ == pytest.approx(float(np.maximum(c.power_demand_kw - 86.2, 0.0).sum()), rel=1e-12) and peak_kJ > 0

    def run(**kwargs):
        ctl = BudgetECMSController(c.duration_s, planned_demand_kJ=total_kJ, **kwargs)
        return simulate(c, ctl, SOC0, dtype=torch.float64).traces["egu_command_kw"]

    plain_plan = run()
    assert torch.equal(run(planned_peak_kJ=peak_kJ, peak_reserve=0.0), plain_plan)
    held = run(planned_peak_kJ=peak_kJ)  # the default reserve, 0.375
    assert float(held.sum()) > float(plain_plan.sum())  # less energy to share out: the EGU runs more
    twin = BudgetECMSController(c.duration_s, planned_demand_kJ=total_kJ, planned_peak_kJ=peak_kJ).scalar_twin()
    assert twin.params[-3:] == (peak_kJ, 0.375, 86.2)
    for bad in (dict(planned_peak_kJ=1.0), dict(planned_demand_kJ=10.0, planned_peak_kJ=-1.0),
                dict(planned_demand_kJ=10.0, planned_peak_kJ=1.0, peak_reserve=11.0)):
        with pytest.raises(ValueError, match="peak reserve"):
            BudgetECMSController(10.0, **bad)


def test_the_command_line_runs_the_planned_rule(capsys):
    c = cycles.load("tow3")
    total_kWh = float(np.sum(c.power_demand_kw)) * c.dt_s / 3600.0
    assert main(["simulate", "--cycle", "tow3", "--soc0", "0.5", "--controller", "ecms-budget:planned", "--json"]) == 0
    bare = json.loads(capsys.readouterr().out)
    assert bare["ecms_planned_demand_kWh"] == pytest.approx(total_kWh, rel=1e-12)
    assert bare["ecms_planned_source"] == "cycle" and ",planned=cycle:" in bare["controller"]  # hindsight, said so
    assert bare["ecms_planned_peak_kWh"] == pytest.approx(c.demand_energy_above_MJ(86.2) / 3.6, rel=1e-12)
    assert bare["ecms_peak_reserve"] == 0.375
    peak_kWh = bare["ecms_planned_peak_kWh"]
    assert main(["simulate", "--cycle", "tow3", "--soc0", "0.5", "--controller",
                 f"ecms-budget:24.4,1.5,planned={total_kWh!r}:{peak_kWh!r}", "--json"]) == 0
    given = json.loads(capsys.readouterr().out)
    assert given["charged_oec_MJ"] == pytest.approx(bare["charged_oec_MJ"], rel=1e-9)
    assert given["ecms_planned_source"] == "given" and ",planned=cycle:" not in given["controller"]
    assert main(["simulate", "--cycle", "tow3", "--soc0", "0.5", "--controller", "ecms-budget", "--json"]) == 0
    causal = json.loads(capsys.readouterr().out)
    assert "ecms_planned_demand_kWh" not in causal and causal["charged_oec_MJ"] != bare["charged_oec_MJ"]
    for bad in ("ecms-budget:planned=0", "ecms-budget:planned=x", "ecms-budget:24.4,planned", "ecms-budget:planned=",
                "ecms-budget:planned=30:", "ecms-budget:planned=30:40", "ecms-budget:planned=30:-1"):
        assert main(["simulate", "--controller", bad]) == 2
        err = capsys.readouterr().err
        assert err.startswith("error: ") and err.count("\n") == 1


def test_a_cycle_without_demand_gives_no_plan(tmp_path, capsys):
    path = tmp_path / "still.csv"
    path.write_text("time_s,power_demand_kw\n" + "".join(f"{t},0\n" for t in range(100)))
    assert main(["simulate", "--cycle", str(path), "--controller", "ecms-budget:planned", "--json"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and "planned=KWH" in err and err.count("\n") == 1
    assert main(["simulate", "--cycle", str(path), "--controller", "ecms-budget:planned=5", "--json"]) == 0


def test_the_unmet_penalty_is_the_decisions_and_both_engines_read_it():
    """tow3 from 70 %: DP leaves 0.45 kWh unmet where the pack is at its power limit in the last five minutes. The
    rule delivers it at its default penalty; priced as the metric prices it (a diagnostic), it leaves demand unmet
    too, on both engines alike."""
    from ems.metrics import unmet_price_per_kJ

    c = cycles.load("tow3")
    soc0 = torch.tensor([0.7], dtype=torch.float64)
    default = BudgetECMSController(c.duration_s)
    priced = BudgetECMSController(c.duration_s, unmet_penalty=unmet_price_per_kJ(TractorParams()))
    runs = {k: simulate(c, ctl, soc0, dtype=torch.float64, record_traces=False, engine="scalar").metrics
            for k, ctl in (("default", default), ("priced", priced))}
    torch_run = simulate(c, priced, soc0, dtype=torch.float64, record_traces=False, engine="torch").metrics
    assert float(runs["default"].unmet_demand_kWh[0]) == 0.0 < float(runs["priced"].unmet_demand_kWh[0])
    assert float(torch_run.charged_oec_MJ[0]) == pytest.approx(float(runs["priced"].charged_oec_MJ[0]), rel=1e-12)
    with pytest.raises(ValueError, match="unmet-demand penalty"):
        BudgetECMSController(10.0, unmet_penalty=-1.0)


@pytest.mark.parametrize("kwargs", [dict(duration_s=0.0), dict(duration_s=10.0, safety=0.0),
                                    dict(duration_s=10.0, prior_kw=-1.0), dict(duration_s=10.0, tau_s=float("nan")),
                                    dict(duration_s=10.0, planned_demand_kJ=0.0),
                                    dict(duration_s=10.0, planned_demand_kJ=float("inf")),
                                    dict(duration_s=10.0, planned_demand_kJ=5.0, plan_source="guess")])
def test_impossible_settings_are_refused(kwargs):
    with pytest.raises(ValueError):
        BudgetECMSController(**kwargs)
