"""Values that load but make no sense: non-finite or mismatched policies and checkpoints, diverging learners."""

import pytest
import torch
from conftest import write_cycle_slice, edited_copy, one_error_line

from experiments.cli import main


@pytest.fixture(scope="module")
def short_cycle(tmp_path_factory):
    return write_cycle_slice(tmp_path_factory.mktemp("cycles"), 400, start=1500)


@pytest.fixture(scope="module")
def trained(tmp_path_factory, short_cycle):
    out = tmp_path_factory.mktemp("run") / "r"
    args = ["train", "--learner", "exd", "--episodes", "2", "--runs", "2", "--cycle", short_cycle, "--out", str(out),
            "--no-tensorboard", "--quiet"]
    assert main(args) == 0
    return out, args


@pytest.mark.parametrize("edit, words", [
    (lambda s: s["groups"][0]["q"].view(-1)[7].fill_(float("nan")), ("NaN or infinite", "run 0")),
    (lambda s: s["groups"][0].update(q=s["groups"][0]["q"][:, :, :10].contiguous()), ("states", "grid")),
    (lambda s: s.update(levels_kw=s["levels_kw"] * 10), ("EGU levels",)),
    (lambda s: s.update(lam_method=s["lam_method"] + 7), ("LAM methods",)),
])
def test_a_policy_that_makes_no_sense_is_refused_inone_error_line(trained, tmp_path, capsys, short_cycle, edit, words):
    out, _ = trained
    bad = edited_copy(out / "policy.pt", tmp_path / "bad.pt", edit)
    assert main(["simulate", "--cycle", short_cycle, "--controller", f"policy:{bad}"]) == 2
    one_error_line(capsys, str(bad), *words)


@pytest.mark.parametrize("edit, words", [
    (lambda s: s["agent"]["group0"]["q"].view(-1)[3].fill_(float("inf")), ("NaN or infinite",)),
    (lambda s: s.update(episodes_done=-5), ("-5 episodes done",)),
    (lambda s: s["history"].update(oec_MJ=s["history"]["oec_MJ"][:1]), ("history",)),
])
def test_a_checkpoint_that_makes_no_sense_is_not_resumed(trained, tmp_path, capsys, edit, words):
    out, args = trained
    copy = tmp_path / "copy"
    copy.mkdir()
    for f in out.iterdir():
        if f.is_file():
            (copy / f.name).write_bytes(f.read_bytes())
    edited_copy(copy / "checkpoint.pt", copy / "checkpoint.pt", edit)
    before = {f.name: f.read_bytes() for f in copy.iterdir() if f.is_file() and f.name != ".lock"}
    resume = [a if a != str(out) else str(copy) for a in args] + ["--resume"]
    assert main(resume) == 2
    one_error_line(capsys, "checkpoint.pt", *words)
    assert {f.name: f.read_bytes() for f in copy.iterdir() if f.is_file() and f.name != ".lock"} == before


def test_a_diverging_dqn_stops_with_a_located_line_and_writes_no_policy(tmp_path, capsys, short_cycle):
    out = tmp_path / "div"
    assert main(["train", "--learner", "dqn", "--dqn-lr", "1e30", "--dqn-learning-starts", "10", "--episodes", "2",
                 "--cycle", short_cycle, "--out", str(out), "--no-tensorboard", "--quiet"]) == 2
    one_error_line(capsys, "numerical failure at run 0", "episode 1", "network weights")
    assert not (out / "policy.pt").exists()
