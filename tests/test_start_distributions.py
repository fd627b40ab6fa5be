"""Training over initial SoCs: ``--soc0 A,B,C`` (each episode of each run draws one) and ``--soc0 A:B``
(uniform), through the counter RNG in every engine."""

import json

import pytest
import torch
from conftest import write_cycle_slice

from experiments.cli import main
from experiments.training import RunBatch, TrainConfig, Trainer


@pytest.fixture(scope="module")
def short_cycle(tmp_path_factory):
    return write_cycle_slice(tmp_path_factory.mktemp("cycles"), 300)


@pytest.fixture(scope="module")
def two_minutes(tmp_path_factory):
    """The first two minutes of ``short_cycle``, for the slow engines (the general pipeline's and the DQN's cost is
    per step): a start is drawn per episode, and one drawn wrong shows in the episode's end SoC at any length."""
    return write_cycle_slice(tmp_path_factory.mktemp("cycles"), 120)


def _train_json(capsys, *args):
    assert main(["train", "--json", "--no-tensorboard", *args]) == 0
    return json.loads(capsys.readouterr().out)


@pytest.mark.parametrize("spelling,kind", [("0.3,0.5,0.7", "choice"), ("0.3:0.7", "range")])
def test_each_episode_draws_its_start_from_the_runs_seed(spelling, kind):
    cfg = TrainConfig.from_dict({"soc0": spelling, "episodes": 40})
    assert cfg.soc0 == pytest.approx(0.5) and cfg.soc0_draw == spelling
    batch = RunBatch.build([cfg] * 3, [0, 1, 2])
    starts = torch.stack([batch.start_soc(e) for e in range(1, 41)])  # [episodes, runs]
    if kind == "choice":
        assert set(torch.round(starts * 10).long().unique().tolist()) == {3, 5, 7}
    else:
        assert float(starts.min()) >= 0.3 - 1e-6 and float(starts.max()) <= 0.7 + 1e-6
        assert len(starts.unique()) > 100
    assert not torch.equal(starts[:, 0], starts[:, 1])  # runs draw apart
    alone = RunBatch.build([cfg], [2])
    assert torch.equal(torch.stack([alone.start_soc(e) for e in range(1, 41)])[:, 0], starts[:, 2])
    assert torch.equal(batch.soc0, torch.full((3,), 0.5))  # the evaluation start stays the middle


def test_a_single_start_draws_nothing_and_old_configurations_are_unchanged():
    cfg = TrainConfig(soc0=0.45)
    assert cfg.soc0_draw == "" and "soc0_draw" not in cfg.to_dict()
    assert torch.equal(RunBatch.build([cfg], [0]).start_soc(7), RunBatch.build([cfg], [0]).soc0)


@pytest.mark.parametrize("engine", ["fused", "general"])
def test_a_drawn_start_run_is_the_same_alone_or_inside_a_batch(capsys, tmp_path, two_minutes, engine):
    common = ["--learner", "exd", "--episodes", "4", "--cycle", two_minutes, "--engine", engine, "--soc0",
              "0.3,0.5,0.7"]
    alone = _train_json(capsys, *common, "--seed", "2", "--runs", "1", "--out", str(tmp_path / "a"))
    batch = _train_json(capsys, *common, "--seed", "0", "--runs", "4", "--out", str(tmp_path / "b"))
    assert alone["runs"][0]["episodes"] == batch["runs"][2]["episodes"]
    assert alone["config"]["soc0_draw"] == "0.3,0.5,0.7"


def test_fused_and_general_engines_train_the_same_over_drawn_starts(short_cycle):
    cfg = TrainConfig(learners=("sbd", "exd"), episodes=5, cycle=short_cycle, soc0=0.5, soc0_draw="0.3:0.7")
    out = {}
    for engine in ("fused", "general"):
        tr = Trainer(RunBatch.build([cfg] * 3, [4, 5, 6]), engine=engine)
        for _ in range(cfg.episodes):
            tr.train_episode()
        out[engine] = (tr.history_tensors(), tr.learners.q.clone())
    hf, qf = out["fused"]
    hg, qg = out["general"]
    assert torch.equal(qf, qg)
    for k in hf:
        assert torch.allclose(hf[k], hg[k], rtol=1e-6, equal_nan=True), k
    # the starts differ between episodes: the SoC-corrected metric follows each episode's own start
    assert len(torch.unique(hf["oec_MJ"][:, 0])) == cfg.episodes


def test_the_dqn_kernel_follows_the_drawn_starts(two_minutes):
    cfg = TrainConfig(learners=("dqn",), episodes=3, cycle=two_minutes, soc0_draw="0.3,0.7", soc0=0.5,
                      dqn_hidden=(8,), dqn_learning_starts=10, dqn_buffer=200)
    out = {}
    for engine in ("fused", "general"):
        tr = Trainer(RunBatch.build([cfg] * 2, [1, 2]), engine=engine)
        for _ in range(cfg.episodes):
            tr.train_episode()
        out[engine] = tr.history_tensors()["end_soc"]
    assert torch.allclose(out["fused"], out["general"], atol=1e-4)


@pytest.mark.parametrize("bad", ["0.3,abc", "0.7:0.3", "0.3:0.5:0.7", "1.2,0.5", "nan:0.5"])
def test_a_bad_spelling_is_refused_in_one_line(capsys, bad, short_cycle):
    assert main(["train", "--soc0", bad, "--cycle", short_cycle, "--episodes", "1"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and err.count("\n") == 1 and "--soc0" in err


def test_a_study_file_takes_the_same_spellings(tmp_path):
    from experiments.training import TrainConfig as T

    assert T.from_dict({"soc0": [0.3, 0.5, 0.7]}).soc0_draw == "0.3,0.5,0.7"
    with pytest.raises(Exception, match="soc0"):
        T.from_dict({"soc0": "0.9:0.1"}, source="study.toml")
