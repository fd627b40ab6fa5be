"""Sizes that parse but cannot fit, inputs that are not regular files, study files nested or sized past reason.

Each case asserts exit 2, one ``error:`` line naming the culprit, no traceback, and that nothing was written.
"""

import os
import signal
import socket

import pytest
from conftest import write_cycle_slice, write_small_study, one_error_line

from ems.errors import InputError
from ems.resources import Need, format_bytes, require
from experiments.cli import main


@pytest.fixture(autouse=True)
def no_hang():
    """A refusal must come before any read: a reader of /dev/zero or a FIFO would hang, so bound each case."""
    def boom(*_):
        raise TimeoutError("the command hung: it read an input that it should have refused")

    old = signal.signal(signal.SIGALRM, boom)
    signal.alarm(60)
    yield
    signal.alarm(0)
    signal.signal(signal.SIGALRM, old)


@pytest.mark.parametrize("flags, words", [
    (["--runs", "1000000000"], ("--runs 1000000000", "the Q-tables alone need", "TB", "available")),
    (["--episodes", "1000000000"], ("--episodes 1000000000", "history",)),
    (["--learner", "dqn", "--dqn-buffer", "1000000000", "--runs", "64"], ("--dqn-buffer 1000000000", "replay")),
    (["--learner", "dqn", "--dqn-hidden", "100000", "100000"], ("--dqn-hidden 100000", "DQN networks")),
])
def test_training_that_cannot_fit_is_refused_before_any_work(tmp_path, capsys, flags, words):
    out = tmp_path / "run"
    assert main(["train", *flags, "--out", str(out), "--quiet", "--no-tensorboard"]) == 2
    err = one_error_line(capsys, *words, "--force")
    assert not out.exists(), err  # refused before the run folder was made


def test_a_study_whose_batch_cannot_fit_names_the_field(tmp_path, capsys):
    cycle = write_cycle_slice(tmp_path, 200)
    study = tmp_path / "big.toml"
    study.write_text(f'[study]\nname = "big"\nseeds = 2\n[base]\ncycle = "{cycle}"\nepisodes = 1\n'
                     "soc_bins = 100000000\n[grid]\nlr = [0.5]\n")
    out = tmp_path / "out"
    assert main(["sweep", "--config", str(study), "--out", str(out), "--quiet"]) == 2
    one_error_line(capsys, "soc_bins = 100000000", "Q-tables")
    assert not out.exists()


@pytest.mark.parametrize("body, words", [
    ("[study]\nname = \"g\"\n[grid]\n" + "".join(f"f{k} = [{', '.join(str(i) for i in range(10))}]\n"
                                               for k in range(6)), ("1000000 points", "at most 10000")),
    ('[study]\nname = "s"\nseeds = 1000000000\n', ("1000000000 seeds", "study.seeds")),
    ("[study]\nname = \"n\"\n[base]\nweights = " + "[" * 500 + "]" * 500 + "\n", ("nested",)),
])
def test_study_files_are_bounded_in_size_seeds_and_nesting(tmp_path, capsys, body, words):
    study = tmp_path / "s.toml"
    study.write_text(body)
    assert main(["sweep", "--config", str(study), "--out", str(tmp_path / "out"), "--quiet"]) == 2
    one_error_line(capsys, str(study), *words)


def test_a_deeply_nested_yaml_study_is_refused(tmp_path, capsys):
    study = tmp_path / "deep.yaml"
    study.write_text("study:\n  name: d\nbase:\n  weights: " + "[" * 5000 + "]" * 5000 + "\n")
    assert main(["sweep", "--config", str(study), "--out", str(tmp_path / "out"), "--quiet"]) == 2
    one_error_line(capsys, str(study), "nested")


def test_a_dp_grid_that_cannot_fit_is_refused(capsys):
    assert main(["simulate", "--controller", "dp:1e-9"]) == 2
    one_error_line(capsys, "dp:1e-09", "DP cost-to-go of every stage", "available")


def _special_files(tmp_path):
    fifo = tmp_path / "fifo.csv"
    os.mkfifo(fifo)
    link = tmp_path / "zero.csv"
    link.symlink_to("/dev/zero")
    sock_path = tmp_path / "sock.csv"
    sock = socket.socket(socket.AF_UNIX)
    sock.bind(str(sock_path))
    big = tmp_path / "huge.csv"
    with open(big, "wb") as f:  # sparse: 65 MiB long, no disk used
        f.truncate(65 * 1024 * 1024)
    return {"/dev/zero": ("/dev/zero", "character device"), "fifo": (str(fifo), "FIFO"),
            "symlink": (str(link), "character device"), "socket": (str(sock_path), "socket"),
            "directory": (str(tmp_path), "directory"), "huge": (str(big), "MiB limit")}, sock


@pytest.mark.parametrize("kind", ["/dev/zero", "fifo", "symlink", "socket", "directory", "huge"])
def test_a_cycle_that_is_not_a_regular_file_is_refused_before_reading(tmp_path, capsys, kind):
    files, sock = _special_files(tmp_path)
    path, words = files[kind]
    try:
        assert main(["simulate", "--cycle", path]) == 2
    finally:
        sock.close()
    one_error_line(capsys, path, words)


def test_policies_and_study_files_that_are_not_regular_files_are_refused(tmp_path, capsys):
    fifo = tmp_path / "p.pt"
    os.mkfifo(fifo)
    assert main(["simulate", "--controller", f"policy:{fifo}"]) == 2
    one_error_line(capsys, str(fifo), "FIFO")
    assert main(["sweep", "--config", "/dev/zero", "--out", str(tmp_path / "o"), "--quiet"]) == 2
    one_error_line(capsys, "/dev/zero", "character device")


def test_require_refuses_only_past_the_headroom_and_force_skips():
    needs = [Need("the Q-tables", 80.0, "--runs 8"), Need("the history", 10.0, "--episodes 5")]
    require(needs, available=100)  # 90 of 100: fits
    with pytest.raises(InputError, match=r"^--runs 8: the Q-tables alone need 80 B; this machine has 100 B"):
        require(needs + [Need("a bit", 1.0, "x")], available=100)
    require(needs * 10, available=100, force=True)
    assert format_bytes(8.8e12) == "8.8 TB" and format_bytes(21e9) == "21 GB"


def test_a_small_training_passes_the_preflight(tmp_path, capsys):
    cycle = write_cycle_slice(tmp_path, 120)
    assert main(["train", "--episodes", "1", "--runs", "2", "--cycle", cycle, "--out", str(tmp_path / "r"),
                 "--quiet", "--no-tensorboard"]) == 0
    study = write_small_study(tmp_path, "ok", seconds=120, episodes=1, seeds=2)
    assert main(["sweep", "--config", str(study), "--out", str(tmp_path / "s"), "--quiet"]) == 0
