"""The exact yardstick: DP minimizing the charged OEC (terminal mode ``charged``) and the metric that charges every
controller the same way (``charged_oec_MJ``: a standstill recharge to SoC_ref, unmet demand as fuel)."""

import itertools
import json

import numpy as np
import pytest
import torch
from conftest import SequenceController

import ems.cycles as cycles
from ems import dp, ecms
from ems.controllers import ConstantController, ThermostatController
from ems.errors import InputError
from ems.metrics import shortfall_charge_kJ, unmet_price_per_kJ
from ems.params import TractorParams
from ems.physics import Powertrain
from ems.simulate import simulate
from experiments.cli import main


def test_the_shortfall_charge_is_a_standstill_recharge_under_the_guard():
    p = TractorParams()
    pt = Powertrain(p, dtype=torch.float64)
    soc, spent_kJ = torch.tensor([0.25], dtype=torch.float64), 0.0
    while float(soc) < p.supervisor.soc_ref:  # zero demand: the guard charges at its power, curtailed by the pack
        flow = pt.step(soc, torch.zeros(1, dtype=torch.float64), torch.zeros(1, dtype=torch.float64))
        assert bool(flow.guard_active)
        step_kJ = float(flow.fuel_power_kw + flow.batt_chem_power_kw)
        if float(flow.soc_next) > p.supervisor.soc_ref:  # the part of the last step that reaches 28 %
            step_kJ *= (p.supervisor.soc_ref - float(soc)) / float(flow.soc_next - soc)
        spent_kJ += step_kJ
        soc = flow.soc_next
    charge = float(shortfall_charge_kJ(torch.tensor(0.25, dtype=torch.float64), p))
    # the charge integrates the recharge in SoC; the 1 s steps read each step's cell tables at its start (2e-5)
    assert charge == pytest.approx(spent_kJ, rel=1e-4)
    assert 10_000 < charge < 20_000  # 3 SoC points: about 5.4 MJ each (fuel at ~33 % less the energy stored)
    # zero at and above the target, never negative, and monotone below it
    values = shortfall_charge_kJ(torch.linspace(0.2, 0.5, 301, dtype=torch.float64), p)
    assert float(values[80:].abs().max()) == 0.0 and bool((values[:80].diff() < 0).all())


def test_the_charged_oec_adds_the_recharge_and_prices_unmet_demand(demand_cycle):
    c = demand_cycle([240.0] * 30 + [0.0] * 30)  # 240 kW beyond the pack's 3C at a low SoC: unmet demand
    m = simulate(c, ConstantController(0.0), torch.tensor([0.285, 0.6], dtype=torch.float64),
                 record_traces=False).metrics
    p = TractorParams()
    want = (m.oec_MJ + m.unmet_demand_kWh * 3.6 * unmet_price_per_kJ(p)
            + shortfall_charge_kJ(m.end_soc, p) / 1000.0)
    assert torch.allclose(m.charged_oec_MJ, want, rtol=1e-12)
    assert float(m.end_soc[1]) > 0.28 and float(m.charged_oec_MJ[1]) == pytest.approx(float(m.oec_MJ[1]) + float(
        m.unmet_demand_kWh[1]) * 3.6 * unmet_price_per_kJ(p))


def test_charged_dp_matches_brute_force_over_every_action_sequence(demand_cycle):
    cycle = demand_cycle([120.0, 30.0, 200.0, 10.0])
    levels = torch.linspace(0.0, 86.2, 11, dtype=torch.float64)
    seqs = torch.tensor(list(itertools.product(range(11), repeat=4)))
    soc0 = 0.2805
    brute = simulate(cycle, SequenceController(levels[seqs]), torch.full((len(seqs),), soc0, dtype=torch.float64),
                     record_traces=False).metrics
    best = float(brute.charged_oec_MJ.min())
    result = dp.solve(cycle, soc_step=1e-7, soc_min=0.27, soc_max=0.29)
    replay = simulate(cycle, result.controller(), soc0, record_traces=False).metrics
    assert float(replay.charged_oec_MJ[0]) == pytest.approx(best, rel=1e-9)
    assert result.optimal_oec_MJ(soc0) == pytest.approx(best, rel=1e-6)


def _slice(name: str, start: int, seconds: int, demand_cycle):
    return demand_cycle(cycles.load(name).power_demand_kw[start:start + seconds].tolist(), name=f"{name}-slice")


def test_the_fast_replay_is_what_the_simulator_reports(demand_cycle):
    c = _slice("tow4", 2200, 900, demand_cycle)
    sol = dp.solve(c, soc_step=1e-4, soc_min=0.2, soc_max=0.4)
    socs = [0.26, 0.3, 0.33]
    rep = sol.replay(socs)
    m = simulate(c, sol.controller(), torch.tensor(socs, dtype=torch.float64), record_traces=False).metrics
    for key in ("charged_oec_MJ", "oec_MJ", "unmet_demand_kWh", "end_soc"):
        assert np.allclose(rep[key], getattr(m, key).numpy(), rtol=1e-12, atol=1e-12), key


def test_fused_dp_engine_equals_the_torch_engine_bit_for_bit_when_charged():
    c = cycles.load("tow4")
    from ems.cycles import parse_csv

    text = "time_s,power_demand_kw\n" + "".join(f"{t},{p}\n" for t, p in enumerate(c.power_demand_kw[2400:2700]))
    short = parse_csv(text, source="slice", name="slice")
    kw = dict(soc_step=1e-3, soc_min=0.2, soc_max=0.40)
    fused = dp.solve(short, engine="fused", **kw)
    ref = dp.solve(short, engine="torch", **kw)
    # the same recursion; in this mode the two differ by an ulp in a few entries (the constrained modes are equal
    # bit for bit, tests/test_baselines.py), never in a decision
    assert torch.allclose(fused.cost_to_go_kJ, ref.cost_to_go_kJ, rtol=1e-14, atol=0.0)
    assert torch.equal(fused.policy, ref.policy)
    assert (fused.cost_to_go_start_kJ >= dp.INFEASIBLE).any()  # the strict infeasible edge is exercised


@pytest.mark.parametrize("name,start", [("tow1", 1500), ("tow4", 2200)])
def test_no_controller_is_below_dp_on_the_charged_oec(name, start, demand_cycle):
    """Every controller over the EGU levels, causal or tuned in hindsight, pays at least DP's charged OEC, from
    starts above, at and below the guard's 28 %, where falling short or leaving demand unmet is priced."""
    c = _slice(name, start, 1200, demand_cycle)
    socs = torch.tensor([0.27, 0.3, 0.36], dtype=torch.float64)
    sol = dp.solve(c, soc_step=5e-5, soc_max=0.45)
    dp_charged = torch.from_numpy(sol.replay(socs.tolist())["charged_oec_MJ"])
    s, tuned = ecms.tune_metrics(c, socs)
    rows = {"ecms tuned": tuned.charged_oec_MJ}
    levels = torch.linspace(0.0, 86.2, 11, dtype=torch.float64)
    gen = torch.Generator().manual_seed(7)
    rivals = {"battery first": ConstantController(0.0), "full power": ConstantController(86.2),
              "thermostat": ThermostatController(), "thermostat 29-31": ThermostatController(0.29, 0.31),
              "ecms adaptive": ecms.AdaptiveECMSController(),
              "random levels": SequenceController(levels[torch.randint(0, 11, (3, len(c)), generator=gen)])}
    for label, ctl in rivals.items():
        rows[label] = simulate(c, ctl, socs, record_traces=False).metrics.charged_oec_MJ
    for label, charged in rows.items():
        assert bool((charged >= dp_charged * (1 - 1e-6)).all()), (label, (100 * charged / dp_charged).tolist())
    # the tuned ECMS comes close: the comparison is not vacuous
    assert float((100 * rows["ecms tuned"] / dp_charged).min()) < 100.5


def test_simulate_and_compare_report_the_charged_oec_and_unmet_demand(tmp_path, capsys):
    path = tmp_path / "c.csv"
    path.write_text("time_s,power_demand_kw\n" + "".join(f"{t},{(t * 37) % 240}\n" for t in range(300)))
    assert main(["simulate", "--cycle", str(path), "--soc0", "0.3", "--controller", "dp:0.001", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["charged_oec_MJ"] >= out["oec_MJ"] > 0 and out["unmet_demand_kWh"] >= 0
    assert main(["compare", "--cycle", str(path), "--soc0", "0.3", "--controller", "dp:0.001", "--controller",
                 "thermostat", "--json"]) == 0
    rows = json.loads(capsys.readouterr().out)
    assert len(rows) == 2
    dp_row = next(r for r in rows if r["controller"].startswith("dp"))
    assert dp_row["charged_pct_of_dp"] == pytest.approx(100.0)
    assert all(r["charged_pct_of_dp"] >= 100.0 - 1e-9 and "unmet_demand_kWh" in r for r in rows)


def test_the_report_names_the_lowest_run_and_flags_one_below_dp():
    from experiments.paper.e7 import lowest, lowest_line

    def cells(charged, dp_charged):
        return {"tow1@0.5": {"charged_MJ": charged, "dp_charged_MJ": dp_charged}}

    e7 = {"entries": {"a": {"label": "A", "cells": cells([101.0, 100.5], 100.0)}},
          "ecms": {"tuned": {"tow1@0.5": {"charged_pct_of_dp": 100.2}}}}
    assert lowest(e7, ["tow1@0.5"]) == (pytest.approx(100.2), "ECMS tuned", "tow1@0.5")
    assert "no controller is below DP" in lowest_line(e7, ["tow1@0.5"])
    e7["entries"]["a"]["cells"] = cells([101.0, 99.9], 100.0)
    assert lowest(e7, ["tow1@0.5"])[1] == "A" and "below DP" in lowest_line(e7, ["tow1@0.5"])


def test_the_split_grids_extrapolation_is_held_near_its_cell():
    """A read beyond its cell (the last cell below SoC_ref) leaves the cell's values by at most e x extrap_kJ, e cells
    out, so no stage can amplify the next one's values (the car's DP once diverged to -3.5e25 through it)."""
    from ems.dp import _interp, extrapolation_bound_kJ, guard_split

    grid = 0.26 + 1e-3 * torch.arange(41, dtype=torch.float64)
    split = guard_split(grid, 0.2805)  # SoC_ref off the grid: points up to 0.280 lie below it
    values = torch.zeros(41, dtype=torch.float64)
    values[split - 1] = -1e9  # a steep last cell below the threshold
    soc = torch.tensor([0.2803], dtype=torch.float64)  # 0.3 cells beyond it, still below SoC_ref
    bound = 100.0
    held = _interp(values, soc, 0.26, 1e-3, split, 0.2805, bound)
    free = _interp(values, soc, 0.26, 1e-3, split, 0.2805, float("inf"))
    assert float(free[0]) < -1.2e9  # the test can fail: the free read extrapolates (-1.3e9)
    assert -1e9 - 0.3 * bound - 1e-3 <= float(held[0]) <= -1e9 + 1e-3  # within 0.3 x the bound of the cell's values
    assert extrapolation_bound_kJ(TractorParams(), 0.10, 1e-4) > 0.0


def test_a_start_that_a_coarse_grid_calls_infeasible_is_refused_not_replayed():
    # 150 kW for 300 s drains the pack even with the EGU at full power: the feasible edge lies near SoC 0.19, and
    # at a 0.025 % step the reads beside infeasible points raise it above 0.2 (it rises a step per stage at most)
    drain = cycles.Cycle("drain", np.arange(300, dtype=float), np.full(300, 150.0))
    coarse = dp.solve(drain, soc_step=2.5e-4)
    with pytest.raises(InputError, match=r"no feasible path from SoC0 0.2 on drain .* finer grid, e\.g\. dp:"):
        coarse.require_feasible([0.5, 0.2], "drain")
    fine = dp.solve(drain, soc_step=1e-4)
    fine.require_feasible(0.2, "drain")
    assert fine.replay([0.2])["end_soc"][0] >= fine.soc_min
    from experiments.cli.controller_specs import resolve_controller

    with pytest.raises(InputError, match="finer grid"):
        resolve_controller("dp:0.00025", drain, torch.tensor([0.2], dtype=torch.float64))
