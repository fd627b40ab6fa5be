import itertools
import json

import pytest
import torch
from conftest import SequenceController

import ems.cycles as cycles
from ems import dp, ecms
from ems.controllers import ConstantController, ControlInput, PowerFollowerController, ThermostatController
from ems.simulate import simulate
from experiments.cli import main


def test_dp_matches_brute_force_over_every_action_sequence(demand_cycle):
    cycle = demand_cycle([120.0, 30.0, 200.0, 10.0])
    levels = torch.linspace(0.0, 86.2, 11, dtype=torch.float64)
    seqs = torch.tensor(list(itertools.product(range(11), repeat=4)))
    soc0 = 0.2805
    brute = simulate(cycle, SequenceController(levels[seqs]), torch.full((len(seqs),), soc0, dtype=torch.float64),
                     record_traces=True)
    m = brute.metrics
    feasible = (m.end_soc >= 0.28) & (m.unmet_demand_kWh == 0)
    assert 0 < int(feasible.sum()) < len(seqs)  # the terminal constraint binds
    oec = torch.where(feasible, m.oec_MJ, torch.full_like(m.oec_MJ, float("inf")))
    best = int(oec.argmin())
    result = dp.solve(cycle, soc_step=1e-7, soc_min=0.275, soc_max=0.29, terminal_mode="at_least")
    replay = simulate(cycle, result.controller(), soc0, record_traces=True)
    assert float(replay.metrics.oec_MJ[0]) == pytest.approx(float(oec[best]), rel=1e-9)
    assert torch.allclose(replay.traces["egu_power_kw"][:, 0], brute.traces["egu_power_kw"][:, best], atol=1e-9)
    assert result.optimal_oec_MJ(soc0) == pytest.approx(float(oec[best]), rel=1e-6)


@pytest.fixture(scope="module")
def dp_tow1():
    c = cycles.load("tow1")
    # the constrained DP of earlier releases (the charged yardstick's refinement is in the report)
    return c, {step: dp.solve(c, soc_step=step, terminal_mode="at_least") for step in (2e-4, 1e-4)}


def test_halving_the_dp_grid_step_changes_the_cost_by_less_than_0_1_percent(dp_tow1):
    c, sols = dp_tow1
    socs = torch.tensor([0.3, 0.5, 0.7], dtype=torch.float64)
    replay = {s: simulate(c, r.controller(), socs, record_traces=False).metrics.oec_MJ for s, r in sols.items()}
    change = ((replay[2e-4] - replay[1e-4]).abs() / replay[1e-4]).tolist()
    print("replayed OEC change on halving the step:", [f"{100 * x:.3f} %" for x in change])
    assert max(change) < 1e-3
    v = {s: r.optimal_oec_MJ(0.5) for s, r in sols.items()}
    assert abs(v[2e-4] - v[1e-4]) / v[1e-4] < 1e-3
    # the value function and the replay through the real step function agree within the same bound
    assert abs(v[1e-4] - float(replay[1e-4][1])) / v[1e-4] < 1e-3


def test_dp_is_no_worse_than_any_controller_that_keeps_the_constraints(dp_tow1):
    c, sols = dp_tow1
    best = simulate(c, sols[1e-4].controller(), 0.5, record_traces=True)
    dp_oec = float(best.metrics.oec_MJ[0])
    assert float(best.metrics.end_soc[0]) >= 0.28 - 1e-6
    soc = best.traces["soc"][:, 0]
    assert float(soc.min()) >= 0.2 and float(soc.max()) <= 0.8
    # ECMS around the factor ecms.tune finds on tow1 (2.88; the tuning itself is tested on its own), three
    # factors as three vehicles of one batch
    rivals = [(ConstantController(0.0), 1), (ThermostatController(), 1), (ThermostatController(0.3, 0.5), 1),
              (PowerFollowerController(), 1), (ecms.ECMSController(torch.tensor([2.7, 2.88, 3.0])), 3)]
    compared = 0
    for ctl, n in rivals:
        res = simulate(c, ctl, torch.full((n,), 0.5, dtype=torch.float64), record_traces=True)
        for b in range(n):
            tr = res.traces["soc"][:, b]
            ok = float(res.metrics.end_soc[b]) >= 0.28 and float(tr.min()) >= 0.2 and float(tr.max()) <= 0.8
            # a rival that leaves some demand unmet delivered less energy: DP must beat it all the same
            if ok:
                compared += 1
                assert dp_oec <= float(res.metrics.oec_MJ[b]) * (1 + 1e-3), (ctl.name, b)
    assert compared >= 4


def test_dp_equal_terminal_mode_hits_the_target(demand_cycle):
    c = cycles.load("tow2")
    res = dp.solve(c, soc_step=1e-3, terminal_soc=0.40, terminal_mode="equal", terminal_tolerance=2e-3)
    out = simulate(c, res.controller(), 0.5, record_traces=False)
    assert abs(float(out.metrics.end_soc[0]) - 0.40) < 5e-3


def test_tuned_ecms_factor_minimizes_the_charged_oec_among_its_neighbours(demand_cycle):
    c = demand_cycle(cycles.load("tow2").power_demand_kw[:1500].tolist())
    soc0 = torch.tensor([0.4, 0.45], dtype=torch.float64)
    s, end = ecms.tune(c, soc0, target_soc=0.35)

    def charged(factor):
        m = simulate(c, ecms.ECMSController(factor), soc0, record_traces=False, soc_reference=0.35).metrics
        return m.oec_MJ + (m.oec_soc_corrected_MJ - m.oec_MJ).clamp(min=0.0)

    best = charged(s)
    for scale in (0.9, 1.1):
        assert bool((best <= charged(s * scale) + 1e-9).all()), scale
    assert bool((s > 0.5).all())  # not battery first
    # a shortfall is charged at the SoC correction's price (the EGU's best efficiency), not forbidden, so the
    # tuned run may end a little short of a target the guard does not hold
    assert bool((end >= 0.35 - 0.05).all())


def test_power_follower_tracks_demand_when_on():
    f = PowerFollowerController(0.3, 0.4, min_kw=10.0, charge_kw=5.0, demand_on_kw=150.0)
    f.reset(3)
    out = f(ControlInput(power_demand_kw=torch.tensor([40.0, 40.0, 200.0]), soc=torch.tensor([0.25, 0.5, 0.5]),
                         step=torch.zeros(3, dtype=torch.long)))
    assert out.tolist() == pytest.approx([45.0, 0.0, 86.2])


def test_simulate_runs_dp_and_ecms_from_the_command_line(demand_cycle, tmp_path, capsys):
    path = tmp_path / "c.csv"
    path.write_text("time_s,power_demand_kw\n" + "".join(f"{t},{(t * 37) % 200}\n" for t in range(300)))
    for spec in ("dp:0.001", "ecms", "follower"):
        assert main(["simulate", "--cycle", str(path), "--soc0", "0.3", "--controller", spec, "--json"]) == 0
        out = json.loads(capsys.readouterr().out)
        assert out["oec_MJ"] > 0 and out["end_soc"] >= 0.27


@pytest.mark.parametrize("terminal_mode", ["at_least", "equal"])
def test_fused_dp_engine_equals_the_torch_engine_bit_for_bit(terminal_mode):
    c = cycles.load("tow1")
    demand = c.power_demand_kw[1500:1800]
    from ems.cycles import parse_csv

    text = "time_s,power_demand_kw\n" + "".join(f"{t},{p}\n" for t, p in enumerate(demand))
    short = parse_csv(text, source="slice", name="slice")
    kw = dict(soc_step=1e-3, soc_min=0.25, soc_max=0.40, terminal_soc=0.30, terminal_mode=terminal_mode,
              terminal_tolerance=5e-3)
    fused = dp.solve(short, engine="fused", **kw)
    ref = dp.solve(short, engine="torch", **kw)
    assert torch.equal(fused.cost_to_go_start_kJ, ref.cost_to_go_start_kJ)
    assert torch.equal(fused.policy, ref.policy)
    # both the feasible path and the unmet-demand penalty path are exercised
    assert (fused.cost_to_go_start_kJ < 1e5).any() and (fused.cost_to_go_start_kJ > 1e9).any()


def test_tuned_runs_metrics_equal_a_fresh_simulation_of_the_tuned_factors(demand_cycle):
    c = demand_cycle(cycles.load("tow1").power_demand_kw[1500:2100].tolist())
    soc0 = torch.tensor([0.3, 0.45], dtype=torch.float64)
    s, metrics = ecms.tune_metrics(c, soc0, candidates=7)
    fresh = simulate(c, ecms.ECMSController(s), soc0, record_traces=False).metrics
    assert metrics.rows() == fresh.rows()
