"""``--cycle generated[:RECIPE]``: a fresh cycle from ems.cycles.generate for every (run, episode), a pure function
of (seed, episode), never one of the shipped cycles (held-out ones included), made as the shipped files are."""

import json

import numpy as np
import pytest
import torch
from conftest import one_error_line

import ems.cycles
from agents import rng
from ems.controllers import ThermostatController
from ems.cycles import generate
from ems.params import TractorParams
from ems.simulate import simulate
from experiments.cli import main
from experiments.training import RunBatch, TrainConfig, Trainer
from experiments.training.cycle_draws import CycleDraws, generated_keys
from experiments.training.fields import GENERATED_RECIPES

SHIPPED = generate.RECIPES + generate.HELDOUT_RECIPES


def test_the_recipes_named_on_the_command_line_are_the_generators():
    assert GENERATED_RECIPES == tuple(generate.TRAINING_RECIPES)


def test_generated_training_seeds_cannot_be_a_shipped_cycles():
    shipped = {r.seed for r in SHIPPED}
    assert max(shipped) < generate.TRAINING_SEED_BASE and {9000 + 17 * i for i in range(10)} <= shipped
    for key in (0, 1, 9000, 9000 + 17 * 3, 2**32 - 1):  # the keys that would hit a shipped seed without the base
        assert generate.training_recipe("tow1", key).seed == 2**32 + key
    for bad in (-1, 2**32):
        with pytest.raises(ValueError):
            generate.training_recipe("tow1", bad)
    keys = generated_keys(torch.arange(50), 1)  # the draws' keys are 32-bit, so every seed lies above the base
    assert int(keys.min()) >= 0 and int(keys.max()) < 2**32
    assert int(keys[7]) == rng.hash_int(7, 1, 0, rng.Purpose.CYCLE, 1)


def test_a_generated_cycle_is_made_as_the_shipped_files_are_and_is_none_of_them():
    # the path a training cycle takes (rows to a cycle, without the CSV text) gives a shipped cycle's file exactly
    rows = generate.generate(generate.RECIPES[2])
    made = ems.cycles.from_rows(rows, ems.cycles.SPEED_COLUMNS, source="tow3", name="tow3")
    shipped = ems.cycles.load("tow3")
    for k in ("time_s", "speed_mps", "towed_mass_kg", "grade_pct", "power_demand_kw"):
        assert np.array_equal(getattr(made, k), getattr(shipped, k)), k
    drawn = generate.training_cycle("tow1", int(generated_keys(torch.tensor([0]), 1)[0]))
    again = generate.training_cycle("tow1", int(generated_keys(torch.tensor([0]), 1)[0]))
    assert np.array_equal(drawn.power_demand_kw, again.power_demand_kw) and len(drawn) == 3600
    assert float(drawn.power_demand_kw.max()) <= 253.0
    for name in ems.cycles.BUILTIN_CYCLES + ems.cycles.HELDOUT_CYCLES:
        other = ems.cycles.load(name)
        assert len(other) != len(drawn) or not np.array_equal(other.speed_mps, drawn.speed_mps), name


def test_a_heavy_tow_up_a_ramp_over_the_cap_at_any_steady_speed_is_held_at_the_fastest_one_under_it():
    """generated:tow4 key 680850571 (run seed 4, episode 6) tows 227 t up a 1.34 % ramp, where the driver's wobble
    asks more than the cap at a speed held before: smaller steps alone could not soften it, so the generator raised
    and the training run stopped. The climb is now held under the cap, and every shipped cycle (tests/test_cycles.py)
    still comes out as its file."""
    cycle = generate.training_cycle("tow4", 680850571)
    assert len(cycle) == 3600 and float(cycle.power_demand_kw.max()) <= generate.DEMAND_CAP_KW
    assert float(cycle.speed_mps.max()) > 0.0


def test_each_run_and_episode_gets_a_fresh_cycle_and_runs_of_one_seed_share_it():
    cfg = TrainConfig(cycle="tow1", cycle_draw=("generated:tow1", "tow3"))
    draws = CycleDraws(cfg.cycle_draw, Trainer(RunBatch.build([cfg], [0])).params)
    seeds = torch.tensor([11, 12, 11, 13, 14, 15])
    first, second = draws.episodes(seeds, 1), draws.episodes(seeds, 2)
    assert int(first.of[0, 0]) == int(first.of[0, 2])  # the same seed: the same cycle
    entry = [rng.hash_int(s, 1, 0, rng.Purpose.CYCLE, 0) % 2 for s in seeds.tolist()]
    assert [int(i) > 0 for i in first.of[0]] == [e == 0 for e in entry]  # row 0 is tow3, generated ones follow
    n_generated = len({s for s, e in zip(seeds.tolist(), entry) if e == 0})
    assert first.stack.start.numel() - 1 == 1 + n_generated  # one generated cycle per seed that drew one
    assert not torch.equal(first.stack.demand_kw, second.stack.demand_kw)  # a new episode, new cycles
    alone = draws.episodes(torch.tensor([12]), 1)
    row = lambda ep, r: ep.stack.demand_kw[ep.stack.start[ep.of[0, r]]:ep.stack.start[ep.of[0, r] + 1]]  # noqa: E731
    assert torch.equal(row(alone, 0), row(first, 1))


def test_training_on_generated_cycles_is_the_same_alone_or_in_a_batch_and_evaluates_on_the_recipes_cycle(
        capsys, tmp_path):
    common = ["train", "--json", "--no-tensorboard", "--learner", "exd", "--episodes", "2", "--cycle",
              "generated:tow3"]
    assert main([*common, "--seed", "5", "--runs", "1", "--out", str(tmp_path / "a")]) == 0
    alone = json.loads(capsys.readouterr().out)
    assert main([*common, "--seed", "4", "--runs", "2", "--out", str(tmp_path / "b")]) == 0
    batch = json.loads(capsys.readouterr().out)
    assert alone["runs"][0]["episodes"] == batch["runs"][1]["episodes"]
    assert alone["config"]["cycle"] == "tow3" and alone["config"]["cycle_draw"] == ["generated:tow3"]
    policy = torch.load(tmp_path / "a" / "policy.pt", weights_only=True)
    assert policy["configs"][0]["cycle_draw"] == ["generated:tow3"]
    assert len({ep["oec_MJ"] for ep in alone["runs"][0]["episodes"]}) == 2  # two episodes, two cycles
    # the greedy evaluation and the thermostat beside it drive tow3
    rule = ThermostatController(on_power_kw=TractorParams().egu.max_power_kw)
    thermostat = simulate(ems.cycles.load("tow3"), rule, 0.5, record_traces=False).metrics.row(0)
    assert alone["thermostat"]["oec_MJ"] == pytest.approx(thermostat["oec_MJ"], rel=1e-12)


def test_dqn_learners_refuse_generated_recipes_of_different_durations(capsys):
    assert main(["train", "--learner", "dqn", "--dqn-hidden", "8", "--cycle", "generated", "--cycle",
                 "generated:tow2", "--episodes", "1", "--no-tensorboard"]) == 2  # 3600 and 4800 steps
    one_error_line(capsys, "--cycle", "one length")
