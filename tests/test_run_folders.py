"""Run folders that cannot be clobbered: the flock lock, the marker, study names."""

import json
import multiprocessing as mp
import os
import time

import pytest
from conftest import write_cycle_slice

from ems.errors import InputError
from experiments.cli import main
from experiments.training import RUN_MARKER, RunLock


@pytest.fixture(scope="module")
def short_cycle(tmp_path_factory):
    return write_cycle_slice(tmp_path_factory.mktemp("cycles"), 300)


def _contend(folder, start, results):
    while time.time() < start:
        pass
    try:
        with RunLock(folder):
            results.put(("held", os.getpid(), time.time()))
            time.sleep(0.05)
            results.put(("released", os.getpid(), time.time()))
    except InputError as exc:
        results.put(("refused", str(exc), time.time()))


@pytest.mark.parametrize("stale", [False, True])
def test_eight_processes_at_once_give_one_holder_at_a_time(tmp_path, stale):
    ctx = mp.get_context("fork")
    for round_ in range(10):
        folder = tmp_path / f"r{round_}"
        if stale:  # a lock file left by a killed job, with a dead PID in it
            folder.mkdir()
            (folder / ".lock").write_text("999999")
            (folder / RUN_MARKER).touch()
        results = ctx.Queue()
        start = time.time() + 0.3
        procs = [ctx.Process(target=_contend, args=(folder, start, results)) for _ in range(8)]
        for p in procs:
            p.start()
        for p in procs:
            p.join(20)
        events = []
        while len(events) < 8 or not results.empty():  # each process: held + released, or refused
            events.append(results.get(timeout=5))
            if sum(e[0] in ("released", "refused") for e in events) == 8:
                break
        events.sort(key=lambda e: e[2])
        holding, max_holding = 0, 0
        for kind, *_ in events:
            holding += {"held": 1, "released": -1}.get(kind, 0)
            max_holding = max(max_holding, holding)
        assert max_holding == 1
        assert any(e[0] == "held" for e in events)
        assert all("another job" in e[1] for e in events if e[0] == "refused")


def test_an_unrelated_non_empty_folder_is_never_written(tmp_path, capsys, short_cycle):
    folder = tmp_path / "mine"
    folder.mkdir()
    (folder / "config.json").write_text('{"mine": true}')
    (folder / "result.json").write_text("keep")
    before = {p.name: p.read_bytes() for p in folder.iterdir()}
    assert main(["train", "--learner", "exd", "--episodes", "1", "--cycle", short_cycle, "--out", str(folder),
                 "--no-tensorboard", "--quiet"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and "not a run folder of ours" in err and err.count("\n") == 1
    assert {p.name: p.read_bytes() for p in folder.iterdir()} == before


def test_a_lock_that_is_a_folder_is_one_line(tmp_path):
    folder = tmp_path / "run"
    (folder / ".lock").mkdir(parents=True)
    (folder / RUN_MARKER).touch()
    with pytest.raises(InputError, match="is a folder"):
        with RunLock(folder):
            pass


def test_a_run_folder_is_reused_by_its_own_resume(tmp_path, capsys, short_cycle):
    out = tmp_path / "run"
    common = ["train", "--learner", "exd", "--cycle", short_cycle, "--out", str(out), "--no-tensorboard", "--quiet"]
    assert main(common + ["--episodes", "1"]) == 0
    assert (out / RUN_MARKER).exists() and (out / ".lock").exists()
    assert main(common + ["--episodes", "1", "--resume"]) == 0  # our own folder: the lock is taken again


def test_a_study_name_cannot_leave_the_output_root(tmp_path, capsys):
    study = tmp_path / "s.toml"
    study.write_text('[study]\nname = "../../escape"\nseeds = 1\n[base]\nepisodes = 1\n[grid]\nmu = [0.5]\n')
    assert main(["sweep", "--config", str(study)]) == 2
    err = capsys.readouterr().err
    assert "study.name" in err and err.count("\n") == 1


def _hold(folder, ready, done):
    with RunLock(folder):
        ready.set()
        done.wait(20)


def test_removing_the_lock_file_does_not_free_the_folder(tmp_path):
    # the lock is on the folder itself: a second job is refused after `rm D/.lock`, and gets it once the first ends
    folder = tmp_path / "run"
    ctx = mp.get_context("fork")
    ready, done = ctx.Event(), ctx.Event()
    holder = ctx.Process(target=_hold, args=(folder, ready, done))
    holder.start()
    try:
        assert ready.wait(20)
        (folder / ".lock").unlink()
        results = ctx.Queue()
        second = ctx.Process(target=_contend, args=(folder, time.time(), results))
        second.start()
        second.join(20)
        kind, message, _ = results.get(timeout=5)
        assert kind == "refused" and "another job" in message
    finally:
        done.set()
        holder.join(20)
    with RunLock(folder):
        pass


def test_a_folder_of_another_kind_is_refused_in_one_line(tmp_path, capsys, short_cycle):
    from conftest import write_small_study

    training = tmp_path / "training"
    assert main(["train", "--learner", "exd", "--episodes", "1", "--cycle", short_cycle, "--out", str(training),
                 "--no-tensorboard", "--quiet"]) == 0
    capsys.readouterr()
    assert json.loads((training / RUN_MARKER).read_text()) == {"kind": "training"}
    before = {p.name: p.read_bytes() for p in training.iterdir() if p.is_file() and p.name != ".lock"}
    study = write_small_study(tmp_path, "kinds", 60, 1, seeds=1)
    assert main(["sweep", "--config", str(study), "--out", str(training), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and err.count("\n") == 1 and "is a training folder" in err, err
    assert {p.name: p.read_bytes() for p in training.iterdir() if p.is_file() and p.name != ".lock"} == before
    sweep = tmp_path / "sweep"
    with RunLock(sweep, kind="sweep"):
        pass
    for extra in ([], ["--resume"]):
        assert main(["train", "--learner", "exd", "--episodes", "1", "--cycle", short_cycle, "--out", str(sweep),
                     "--no-tensorboard", "--quiet", *extra]) == 2
        err = capsys.readouterr().err
        assert err.startswith("error: ") and err.count("\n") == 1 and "is a sweep folder" in err, err
    assert sorted(p.name for p in sweep.iterdir()) == [".ems-run", ".lock"]
    with pytest.raises(InputError, match="is a sweep folder"):
        with RunLock(sweep, kind="reproduce"):
            pass
