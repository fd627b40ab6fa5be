"""Training over a distribution of cycles: ``--cycle A --cycle B`` (each training episode of each run draws one)
through the counter RNG, in every engine, after a resume, in study files and shards (issue 25). Generated cycles
(``--cycle generated``) are tested in test_generated_cycles.py."""

import json
import shutil

import pytest
import torch
from conftest import one_error_line, write_cycle_slice

import ems.cycles
from agents import rng
from experiments.cli import main
from experiments.training import RunBatch, TrainConfig, Trainer
from experiments.training.cycle_draws import CycleDraws, drawn_entries


@pytest.fixture(scope="module")
def cycles(tmp_path_factory):
    """Three demand cycles cut from tow1: 120 s and 80 s (unequal lengths), and another 120 s."""
    folder = tmp_path_factory.mktemp("cycles")
    return (write_cycle_slice(folder, 120, start=1700, name="a.csv"), write_cycle_slice(folder, 80, start=2400,
                                                                                         name="b.csv"),
            write_cycle_slice(folder, 120, start=900, name="c.csv"))


def _train_json(capsys, *args):
    assert main(["train", "--json", "--no-tensorboard", *args]) == 0
    return json.loads(capsys.readouterr().out)


def _trained(cfg, seeds, engine, episodes=None):
    tr = Trainer(RunBatch.build([cfg] * len(seeds), seeds), engine=engine)
    for _ in range(episodes or cfg.episodes):
        tr.train_episode()
    return tr


def test_each_episode_draws_one_cycle_from_the_runs_seed(cycles):
    a, b, _ = cycles
    cfg = TrainConfig.from_dict({"cycle": [a, b], "episodes": 40})
    assert (cfg.cycle, cfg.cycle_draw) == (a, (a, b)) and cfg.to_dict()["cycle_draw"] == [a, b]
    assert TrainConfig.from_dict(json.loads(json.dumps(cfg.to_dict()))) == cfg  # config.json round trip
    draws = CycleDraws(cfg.cycle_draw, Trainer(RunBatch.build([cfg], [0])).params)
    seeds = torch.tensor([0, 1, 2])
    of = torch.cat([draws.episodes(seeds, e).of for e in range(1, 41)])  # [episodes, runs]
    assert set(of.unique().tolist()) == {0, 1} and not torch.equal(of[:, 0], of[:, 1])  # both cycles, runs apart
    alone = torch.cat([draws.episodes(torch.tensor([2]), e).of for e in range(1, 41)])
    assert torch.equal(alone[:, 0], of[:, 2])  # a run draws the same alone
    expected = [rng.hash_int(2, e, 0, rng.Purpose.CYCLE, 0) % 2 for e in range(1, 41)]  # the counter RNG's draw
    assert of[:, 2].tolist() == expected == [int(drawn_entries(torch.tensor([2]), e, 2)) for e in range(1, 41)]
    assert "cycle_draw" not in TrainConfig(cycle=a).to_dict()  # one cycle: configurations as before


@pytest.mark.parametrize("engine", ["fused", "general"])
def test_a_run_over_drawn_cycles_is_the_same_alone_or_inside_a_batch(capsys, tmp_path, cycles, engine):
    a, b, _ = cycles
    common = ["--learner", "exd", "--episodes", "4", "--cycle", a, "--cycle", b, "--engine", engine]
    alone = _train_json(capsys, *common, "--seed", "2", "--runs", "1", "--out", str(tmp_path / "a"))
    batch = _train_json(capsys, *common, "--seed", "0", "--runs", "4", "--out", str(tmp_path / "b"))
    assert alone["runs"][0]["episodes"] == batch["runs"][2]["episodes"]
    assert alone["config"]["cycle"] == a and alone["config"]["cycle_draw"] == [a, b]


@pytest.mark.parametrize("setup", [dict(learners=("sbd", "exd")), dict(learners=("exd",), update="literal"),
                                   dict(learners=("exd",), reward="equivalent-fuel", gamma=0.0, time_bins=3,
                                        soc_feature="deviation", soc_reference="distance")], ids=["ensemble", "literal",
                                                                                             "priced"])
def test_fused_and_general_engines_train_the_same_over_drawn_cycles(cycles, setup):
    a, b, c = cycles
    cfg = TrainConfig(episodes=5, cycle=a, cycle_draw=(a, b, c), soc0=0.5, soc0_draw="0.3:0.7", **setup)
    seeds = [4, 5, 6, 7]
    fused, general = _trained(cfg, seeds, "fused"), _trained(cfg, seeds, "general")
    assert torch.equal(fused.learners.q, general.learners.q)
    hf, hg = fused.history_tensors(), general.history_tensors()
    for k in hf:
        assert torch.allclose(hf[k], hg[k], rtol=1e-6, equal_nan=True), k
    of = torch.cat([fused.cycles.episodes(fused.batch.seeds, e).of for e in range(1, 6)])
    steps = fused.cycles._named_stack.steps[of]  # each run's steps in each episode: 120 or 80
    assert set(steps.unique().tolist()) == {80, 120}
    assert any(len(set(row.tolist())) > 1 for row in steps)  # an episode in which runs stopped at different steps
    # the metrics follow each episode's cycle: a run's traction energy is its cycle's (a and c have the same length)
    delivered = {n: ems.cycles.load(p).demand_energy_MJ for n, p in enumerate((a, b, c))}
    traction = hf["energy_efficiency"] * hf["oec_MJ"]
    for e in range(5):
        for r in range(len(seeds)):
            if hf["unmet_demand_kWh"][e, r] == 0:
                assert float(traction[e, r]) == pytest.approx(delivered[int(of[e, r])], rel=1e-4)


def test_the_dqn_kernel_follows_the_drawn_cycles(cycles):
    a, _, c = cycles  # the same length: a batch's DQN runs share their replay clock
    cfg = TrainConfig(learners=("dqn",), episodes=3, cycle=a, cycle_draw=(a, c), dqn_hidden=(8,),
                      dqn_learning_starts=10, dqn_buffer=200)
    out = {engine: _trained(cfg, [1, 2, 3], engine) for engine in ("fused", "general")}
    assert out["fused"].engine == "fused" and out["general"].engine == "general"
    hf, hg = (out[e].history_tensors() for e in ("fused", "general"))
    assert torch.allclose(hf["end_soc"], hg["end_soc"], atol=1e-4)
    traction = hf["energy_efficiency"] * hf["oec_MJ"]
    assert torch.allclose(traction, hg["energy_efficiency"] * hg["oec_MJ"], rtol=1e-5)
    assert len(traction.round(decimals=3).unique()) == 2  # both cycles were driven
    alone = _trained(cfg, [3], "fused").history_tensors()
    assert torch.equal(alone["end_soc"][:, 0], hf["end_soc"][:, 2])


def test_dqn_learners_refuse_drawn_cycles_of_different_lengths(capsys, cycles):
    a, b, _ = cycles
    assert main(["train", "--learner", "dqn", "--cycle", a, "--cycle", b, "--episodes", "1", "--no-tensorboard",
                 "--dqn-hidden", "8"]) == 2
    one_error_line(capsys, "--cycle", "--cycle-draw-by episode")


def test_the_command_line_takes_cycle_draw_by_for_dqn_learners(capsys, tmp_path, cycles):
    a, b, _ = cycles
    out = _train_json(capsys, "--learner", "dqn", "--cycle", a, "--cycle", b, "--cycle-draw-by", "episode",
                      "--episodes", "2", "--runs", "2", "--dqn-hidden", "8", "--dqn-learning-starts", "10",
                      "--out", str(tmp_path / "run"))
    assert out["config"]["cycle_draw_by"] == "episode" and out["config"]["cycle_draw"] == [a, b]
    assert len(out["runs"]) == 2
    assert main(["train", "--learner", "dqn", "--cycle", a, "--cycle-draw-by", "season", "--no-tensorboard"]) == 2
    one_error_line(capsys, "--cycle-draw-by", "season")


def test_drawn_by_the_episode_every_run_drives_one_cycle_and_dqn_learners_take_unequal_lengths(cycles):
    """``cycle_draw_by = "episode"``: an episode's cycle is the draw of seed 0, the same in every run and alone;
    DQN learners then train over cycles of 120 and 80 steps, on both engines, and a run is the same alone."""
    a, b, _ = cycles
    cfg = TrainConfig(learners=("dqn",), episodes=4, cycle=a, cycle_draw=(a, b), cycle_draw_by="episode",
                      dqn_hidden=(8,), dqn_learning_starts=10, dqn_buffer=150, soc0_draw="0.3:0.7")
    assert TrainConfig.from_dict(json.loads(json.dumps(cfg.to_dict()))) == cfg
    assert "cycle_draw_by" not in TrainConfig(cycle=a, cycle_draw=(a, b)).to_dict()  # the default: files as before
    out = {engine: _trained(cfg, [1, 2, 3], engine) for engine in ("fused", "general")}
    assert out["fused"].engine == "fused" and out["general"].engine == "general"
    of = torch.cat([out["fused"].cycles.episodes(torch.tensor([1, 2, 3]), e).of for e in range(1, 5)])
    assert (of == of[:, :1]).all()  # one cycle per episode in every run
    assert of[:, 0].tolist() == [int(drawn_entries(torch.tensor([0]), e, 2)) for e in range(1, 5)]
    steps = out["fused"].cycles._named_stack.steps[of[:, 0]]
    assert set(steps.tolist()) == {80, 120}, "the draw should give both lengths in four episodes"
    hf, hg = (out[e].history_tensors() for e in ("fused", "general"))
    assert torch.allclose(hf["end_soc"], hg["end_soc"], atol=1e-4)
    alone = _trained(cfg, [3], "fused").history_tensors()
    assert torch.equal(alone["end_soc"][:, 0], hf["end_soc"][:, 2])
    assert not torch.equal(hf["end_soc"][:, 0], hf["end_soc"][:, 1])  # the runs still draw their own SoC0


@pytest.mark.parametrize("engine, generated", [("fused", False), ("general", False), ("fused", True)])
def test_two_chunks_with_a_checkpoint_between_equal_one(cycles, engine, generated):
    a, b, _ = cycles
    cfg = TrainConfig(learners=("sbd", "exd"), episodes=4, cycle=a,
                      cycle_draw=("generated:tow1", b) if generated else (b, a))
    whole = _trained(cfg, [0, 1, 2], engine)
    first = _trained(cfg, [0, 1, 2], engine, episodes=2)
    state = first.checkpoint_state()
    resumed = Trainer(RunBatch.build([cfg] * 3, [0, 1, 2]), engine=engine)
    resumed.load_checkpoint_state(state, "checkpoint")
    for _ in range(2):
        resumed.train_episode()
    assert torch.equal(whole.learners.q, resumed.learners.q)
    for k, v in whole.history_tensors().items():
        assert torch.equal(v, resumed.history_tensors()[k]), k


def test_a_resume_is_refused_when_any_drawn_cycle_file_changed(capsys, tmp_path, cycles):
    a, b, _ = cycles
    b_copy = tmp_path / "b.csv"
    shutil.copy(b, b_copy)
    args = ["--cycle", a, "--cycle", str(b_copy), "--episodes", "1", "--out", str(tmp_path / "run"),
            "--no-tensorboard", "--quiet"]
    assert main(["train", *args]) == 0
    inputs = json.loads((tmp_path / "run" / "config.json").read_text())["inputs"]
    assert set(inputs) == {a, str(b_copy)}
    capsys.readouterr()
    b_copy.write_text(b_copy.read_text().replace("\n1,", "\n1,1"))  # another demand at t = 1 s
    assert main(["train", *args, "--resume"]) == 2
    one_error_line(capsys, str(b_copy), "changed")


@pytest.mark.parametrize("bad", ["generated:tow9", "generated:", "generated:held0"])
def test_a_bad_cycle_spelling_is_refused_in_one_line(capsys, bad, cycles):
    assert main(["train", "--cycle", cycles[0], "--cycle", bad, "--episodes", "1"]) == 2
    one_error_line(capsys, "--cycle", "generated:RECIPE")


def test_a_missing_drawn_cycle_file_is_refused_in_one_line(capsys, tmp_path, cycles):
    assert main(["train", "--cycle", cycles[0], "--cycle", str(tmp_path / "nope.csv"), "--episodes", "1",
                 "--out", str(tmp_path / "run")]) == 2
    one_error_line(capsys, "nope.csv", "no such cycle file")
    assert not (tmp_path / "run").exists()


def test_config_and_study_files_take_a_list_of_cycles(tmp_path, cycles):
    a, b, _ = cycles
    assert TrainConfig.from_dict({"cycle": "generated"}).cycle_draw == ("generated:tow1",)
    for bad, field in (({"cycle": [a, 3]}, "cycle"), ({"cycle": [a, b], "cycle_draw": [a]}, "cycle_draw"),
                       ({"cycle": a, "cycle_draw": [a]}, "cycle_draw"), ({"cycle": []}, "cycle")):
        with pytest.raises(Exception, match=field):
            TrainConfig.from_dict(bad, source="study.toml")
    from experiments.sweeps.study import batch_groups, study_from_dict

    study = study_from_dict({"study": {"seeds": 2}, "base": {"episodes": 2, "cycle": [a, b]},
                             "grid": {"learners": [["sbd", "exd"]], "mu": [0.5, 0.9]}}, "s.toml")
    assert all(c.cycle_draw == (a, b) for c in study.configs) and len(batch_groups(study.configs)) == 1
    grid = study_from_dict({"base": {"episodes": 2}, "grid": {"cycle": [a, [a, b]]}}, "g.toml")
    assert [c.cycle_draw for c in grid.configs] == [(), (a, b)] and len(batch_groups(grid.configs)) == 2
