"""benchmarks/e7_every_start.py: its verdicts on the issue's goals, and that training's draws stay out of the frozen
evaluation (the tables judged are the tables trained; the greedy pass starts where it is told)."""

import argparse
import importlib.util
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from experiments.training import RunBatch, TrainConfig, Trainer, frozen_trainer

PATH = Path(__file__).resolve().parents[1] / "benchmarks" / "e7_every_start.py"


@pytest.fixture(scope="module")
def study():
    spec = importlib.util.spec_from_file_location("e7_every_start", PATH)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _cells(study, pct: float, diff: float, p: float) -> dict:
    return {study.cell(n, s): {"pct_of_dp": {"mean": pct}, "vs_rule": {"mean_diff": diff, "p_value": p,
                                                                       "p_wilcoxon": 1.0}}
            for n in study.JUDGED for s in study.SOCS}


def test_goals_cell_by_cell_need_every_held_cell_below_the_rule_and_every_low_start_within_one_percent(study):
    cells = _cells(study, 100.5, -0.3, 1e-4)
    cells["tow2@0.7"]["pct_of_dp"]["mean"] = 103.0  # 70 % counts for the moonshot only
    g = study.goals(cells)
    assert g["must_show_met_per_cell"] and not g["moonshot_met"] and g["over_goal"] == ["tow2@0.7"]
    assert "must_show_met" not in g  # the set reading needs the rule's figures
    cells["held3@0.7"]["vs_rule"]["p_value"] = 0.02  # below, but not at p < 0.01
    cells["held5@0.5"]["vs_rule"]["mean_diff"] = 0.1  # above the rule, however small the p
    cells["tow4@0.3"]["pct_of_dp"]["mean"] = 101.2
    g = study.goals(cells)
    assert not g["must_show_met_per_cell"]
    assert sorted(g["held_50_70_not_below_rule"]) == ["held3@0.7", "held5@0.5"]
    assert g["over_goal_at_30_50"] == ["tow4@0.3"]


def test_the_must_show_reads_the_held_out_cycles_as_a_set(study):
    """Each seed's mean over held0..held9 against the rule's mean there: a learner above the rule on one cell (where
    the rule is at DP) can still be below it on the set; one above it on average is not, whatever its cells."""
    rng = np.random.default_rng(0)
    rule = {study.cell(n, s): 101.0 for n in study.JUDGED for s in study.SOCS}
    rule["held2@0.7"] = 100.0  # the pack covers the shift: the rule is at DP, no controller is below it
    cells = _cells(study, 100.5, -0.3, 1e-4)
    for c, v in cells.items():
        v["pct_per_seed"] = (rule[c] - 0.3 + 0.05 * rng.standard_normal(25)).tolist()
    cells["held2@0.7"]["pct_per_seed"] = [100.0] * 25
    cells["held2@0.7"]["vs_rule"] = {"mean_diff": 0.0, "p_value": float("nan"), "p_wilcoxon": 1.0}
    g = study.goals(cells, rule)
    assert g["rule_at_dp"] == ["held2@0.7"] and "held2@0.7" in g["held_50_70_not_below_rule"]
    assert g["held_set_below_rule"] and g["must_show_met"] and not g["must_show_met_per_cell"]
    assert g["held_set"]["0.5"]["vs_rule"]["mean_diff"] == pytest.approx(-0.3, abs=0.02)
    assert g["held_set"]["0.5"]["rule_mean_pct"] == pytest.approx(101.0)
    for n in study.cycles.HELDOUT_CYCLES[:4]:  # four cycles far above the rule outweigh six a little below
        c = cells[study.cell(n, 0.7)]
        c["pct_per_seed"] = (np.asarray(c["pct_per_seed"]) + 2.0).tolist()
    g = study.goals(cells, rule)
    assert g["held_set"]["0.7"]["vs_rule"]["mean_diff"] > 0 and not g["held_set_below_rule"]
    assert not g["must_show_met"]


def test_identical_seeds_are_judged_by_the_sign_test(study):
    cells = _cells(study, 100.5, -0.3, float("nan"))
    assert study.goals(cells)["held_50_70_not_below_rule"]  # p_wilcoxon 1.0: not shown below
    for c in cells.values():
        c["vs_rule"]["p_wilcoxon"] = 2 * 0.5**25
    assert not study.goals(cells)["held_50_70_not_below_rule"]


def test_every_configuration_draws_starts_and_cycles_and_none_draws_the_failing_recipe(study):
    args = argparse.Namespace(episodes=3, dqn_episodes=2, seeds=2, gamma=[0.99], dqn=True, only=None,
                              budget_share=0.4, budget_k=10.0)
    by_key = {v["key"]: v["config"] for v in study.variants(args)}
    assert by_key["table_e7"].soc0 == 0.5 and not by_key["table_e7"].soc0_draw and not by_key["table_e7"].cycle_draw
    for key in ("table_every", "table_every_g0.99", "dqn_every", "table_every_budget", "dqn_every_budget"):
        assert by_key[key].soc0_draw == study.START_DRAW and "generated:tow4" not in by_key[key].cycle_draw
    assert by_key["table_every_g0.99"].gamma == 0.99 and by_key["table_every"].gamma == 0.0
    for key in ("table_every_budget", "dqn_every_budget"):
        c = by_key[key]
        assert (c.soc_reference, c.budget_share, c.equivalence_k) == ("budget", 0.4, 10.0)
    assert by_key["table_every"].soc_reference == "linear"


def test_frozen_evaluation_ignores_training_draws(study):
    args = argparse.Namespace(episodes=2, dqn_episodes=1, seeds=2, gamma=[], dqn=False, only=["table_every"],
                              budget_share=0.4, budget_k=10.0)
    config: TrainConfig = study.variants(args)[0]["config"]
    tr, _ = study.train(config, 2, "test")
    got = study.frozen_charged(tr, config, "held0")
    plain = replace(config, soc0_draw="", cycle_draw=())
    want = frozen_trainer(plain, [0, 1], tr.learners.q, "held0", study.SOCS).evaluate_greedy()
    assert got.shape == (3, 2)
    np.testing.assert_array_equal(got.reshape(-1), [r["charged_oec_MJ"] for r in want])
    assert not np.allclose(got[0], got[2])  # the starts differ: 30 % and 70 % are not the same pass


def test_frozen_greedy_drives_a_general_engine_ensemble_on_its_own_vehicles_cycle():
    """The fallback of :func:`experiments.training.frozen_greedy` (an ensemble the fused kernels did not train)
    loads the cycle for the batch's vehicle: the car's trip1, not the tractor's demand for the same speed trace."""
    import ems.cycles
    import ems.vehicles
    from ems.simulate import simulate
    from experiments.training import frozen_greedy

    config = TrainConfig(vehicle="car", learners=("dqn",), cycle="trip1", episodes=1, dqn_hidden=(8,),
                         dqn_learning_starts=10, dqn_buffer=200)
    tr = Trainer(RunBatch.build([config] * 2, [0, 1]), engine="general")
    tr.train_episode()
    rows = frozen_greedy(tr, config, "trip1", (0.5,))
    car, _ = ems.vehicles.load("car")
    want = simulate(ems.cycles.load("trip1", vehicle=car), tr.policy(), torch.full((2,), 0.5, dtype=tr.dtype),
                    params=car, dtype=tr.dtype, record_traces=False).metrics.rows()
    assert [r["charged_oec_MJ"] for r in rows] == [r["charged_oec_MJ"] for r in want]
