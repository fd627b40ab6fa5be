"""E8, the car (issue 26): DP's yardstick on the car's held-out cells, and the study file's set-up."""

from dataclasses import replace

import pytest
import torch

import ems.cycles
import ems.vehicles
from ems import dp, ecms
from ems.errors import InputError
from ems.simulate import simulate
from experiments.paper import e8
from experiments.paper.studies import builtin_study

CAR, _ = ems.vehicles.load("car")


@pytest.fixture(scope="module")
def trip5():
    return ems.cycles.load("trip5", vehicle=CAR)


def test_no_controller_reads_below_dp_on_the_long_trip(trip5):
    """trip5 is the cell where a controller read below DP at the step 2e-4 (the adaptive ECMS at 99.0 %): DP at E8's
    step is below the adaptive ECMS from both SoC0, and its replay costs what its cost-to-go promises."""
    sol = dp.solve(trip5, params=CAR, soc_step=e8.DP_STEP)
    rep = sol.require_consistent(list(e8.SOCS), "trip5")
    adaptive = ecms.AdaptiveECMSController(CAR.reward.equivalence_s0, CAR.reward.equivalence_k, params=CAR)
    rows = simulate(trip5, adaptive, torch.tensor(e8.SOCS, dtype=torch.float64), params=CAR,
                    record_traces=False).metrics.rows()
    for soc, row, dp_charged in zip(e8.SOCS, rows, rep["charged_oec_MJ"]):
        assert row["charged_oec_MJ"] >= float(dp_charged), soc
        assert float(dp_charged) == pytest.approx(sol.optimal_oec_MJ(soc), rel=2e-4)


def test_a_runaway_cost_to_go_is_refused(trip5):
    """At 2e-4 the cost-to-go at the guard's threshold feeds on its own extrapolation: its value lies 2.2 % under its
    replay from SoC0 80 % (191.7 against 195.9 MJ) and 9.5 % from 50 % (233 against 258 MJ), so DP refuses it and
    names a finer grid."""
    sol = dp.solve(trip5, params=CAR, soc_step=2e-4)
    with pytest.raises(InputError, match=r"trip5: its replay from SoC0 0.8 costs .* above the optimum .* dp:0\.0001"):
        sol.require_consistent([0.8, 0.5], "trip5")


def test_the_study_trains_on_standard_cycles_only_with_e7s_priced_set():
    study = builtin_study(e8.STUDY)
    e7 = builtin_study("e7_priced")
    assert study.sets["priced"] == e7.sets["priced"]
    held_out = set(e8.HELD_OUT_CYCLES)
    for config in study.configs:
        assert config.vehicle == "car" and config.soc0_draw == "0.5,0.8"
        assert not held_out & set(config.cycle_draw)
    # day_mixed would hold two held-out cycles (docs/cycles.md): the day trips of the mix are built from UDDS and HWFET
    assert set(study.configs[0].cycle_draw) == {"udds", "hwfet", "day_city", "day_highway"}
    assert [key for key, *_ in e8.entries()] == ["priced_exd", "budget_exd", "budget_dqn"]  # reproduce: not priced_dqn
    (_, _, exd, _), (_, _, dqn, _), (_, _, budget_exd, _), (_, _, budget_dqn, _) = e8.entries(dqn=True)
    assert study.sets["dqn"] == e7.sets["dqn"]
    e7_dqn = e7.configs[e7.names.index("priced_dqn")]
    assert dqn.cycle_draw_by == "episode" and dqn.cycle_draw == exd.cycle_draw and dqn.episodes == e7_dqn.episodes
    # the budget pair: the same learners, their reward priced around the budget reference that E8's rule row follows
    for plain, budget in ((exd, budget_exd), (dqn, budget_dqn)):
        assert replace(budget, soc_reference="linear", budget_share=plain.budget_share, equivalence_k=5.0,
                       episodes=plain.episodes) == plain
        assert (budget.soc_reference, budget.budget_share, budget.equivalence_k) == ("budget", e8.BUDGET_SHARE,
                                                                                      e8.BUDGET_K)


def test_the_dqn_trains_over_the_mix_and_is_judged_frozen_on_the_car():
    """``python -m experiments.paper.e8 --dqn`` on a tiny budget: the DQN trains over cycles of 766 to 17130 steps
    (one drawn cycle per episode in all runs) in the fused DQN kernel and is judged frozen from both SoC0."""
    out = e8.run_e8(episodes=1, seeds=2, cycles=("trip1",), dqn=True)
    entry = out["entries"]["priced_dqn"]
    assert entry["engine"] == "fused" and entry["episodes"] == 1
    for soc in e8.SOCS:
        cell = entry["cells"][f"trip1@{soc:g}"]
        assert len(cell["charged_MJ"]) == 2
        assert min(cell["charged_MJ"]) >= out["dp"]["trip1"][f"{soc:g}"]["charged_oec_MJ"]  # none below DP
    assert "The priced DQN is left out" not in "\n".join(e8.report_lines(out))
