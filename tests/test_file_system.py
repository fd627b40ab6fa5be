"""The file system's failures: a full disk, a closed pipe, stdout on /dev/full; one line, nothing half-written."""

import errno
import os
import subprocess
import sys
from pathlib import Path

import pytest

from experiments.training import io as ems_io
from experiments.cli import main

EMS = str(Path(sys.executable).with_name("ems"))


def test_stdout_on_dev_full_is_one_line_and_exit_2():
    if not os.path.exists("/dev/full"):
        pytest.skip("no /dev/full here")
    with open("/dev/full", "w") as full:
        p = subprocess.run([EMS, "simulate", "--json", "--controller", "constant:0"], stdout=full,
                           stderr=subprocess.PIPE, text=True, timeout=120)
    assert p.returncode == 2
    assert p.stderr == "error: stdout: No space left on device\n"


def test_a_closed_pipe_stops_quietly():
    # about 290 kB of JSON: more than a pipe holds, so the writer meets the closed pipe
    p = subprocess.Popen([EMS, "schedules", "--json", "--episodes", "4000"], stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE)
    p.stdout.read(10)
    p.stdout.close()
    err = p.stderr.read().decode()
    assert p.wait(timeout=120) == 141 and err == ""


def test_a_full_disk_while_writing_keeps_the_earlier_file_and_names_the_new_one(tmp_path, monkeypatch, capsys,
                                                                                  demand_cycle):
    target = tmp_path / "result.json"
    ems_io.atomic_write_json(target, {"good": 1})

    def no_space(fd):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(ems_io.os, "fsync", no_space)
    with pytest.raises(OSError) as err:
        ems_io.atomic_write_json(target, {"good": 2})
    assert err.value.filename == str(target) and err.value.errno == errno.ENOSPC
    assert target.read_text() == '{\n  "good": 1\n}\n'  # the earlier file is intact
    assert [p.name for p in tmp_path.iterdir()] == ["result.json"]  # no temporary file left
    # through the CLI: one error line naming the file, exit 2
    png = tmp_path / "trace.png"
    assert main(["simulate", "--controller", "constant:0", "--plot", str(png)]) == 2
    out = capsys.readouterr().err
    assert out == f"error: {png}: No space left on device\n" and not png.exists()


@pytest.fixture
def small_tmpfs(tmp_path):
    """A real tmpfs of a chosen size (root only; skipped cleanly where mounting is not allowed)."""
    mount_point = tmp_path / "disk"
    mount_point.mkdir()
    mounted = []

    def mount(size_bytes: int, remount: bool = False):
        size_kb = -(-size_bytes // 4096) * 4
        opts = (["-o", f"remount,size={size_kb}k"] if remount else ["-o", f"size={size_kb}k"])
        p = subprocess.run(["mount", "-t", "tmpfs", *opts, "tmpfs", str(mount_point)], capture_output=True,
                           text=True)
        if p.returncode != 0:
            pytest.skip(f"cannot mount a tmpfs here ({p.stderr.strip() or 'mount failed'})")
        mounted.append(True)
        return mount_point

    yield mount
    if mounted:
        subprocess.run(["umount", str(mount_point)], capture_output=True)


def test_enospc_on_a_real_small_disk_keeps_the_last_checkpoint_and_resume_gives_identical_results(
        tmp_path, small_tmpfs):
    from conftest import write_cycle_slice

    from agents.policy import safe_load

    cycle = write_cycle_slice(tmp_path, 240)
    base = [EMS, "train", "--episodes", "3", "--runs", "64", "--cycle", cycle, "--quiet", "--no-tensorboard",
            "--checkpoint-every", "1", "--json"]
    ref = subprocess.run([*base, "--out", str(tmp_path / "ref")], capture_output=True, text=True, timeout=300)
    assert ref.returncode == 0, ref.stderr
    ckpt_bytes = (tmp_path / "ref" / "checkpoint.pt").stat().st_size
    config_bytes = (tmp_path / "ref" / "config.json").stat().st_size
    # room for the config and one and a half checkpoints: the second checkpoint's temporary file cannot fit
    disk = small_tmpfs(config_bytes + int(1.5 * ckpt_bytes) + 16 * 4096)
    run = disk / "run"
    full = subprocess.run([*base, "--out", str(run)], capture_output=True, text=True, timeout=300)
    assert full.returncode != 0 and "Traceback" not in full.stderr, full.stderr
    assert full.stderr.startswith("error: ") and full.stderr.count("\n") == 1, full.stderr
    assert "No space left on device" in full.stderr and str(run) in full.stderr
    state = safe_load(run / "checkpoint.pt")  # the last good checkpoint, whole
    assert state["episodes_done"] == 1
    assert not [p.name for p in run.iterdir() if p.name.endswith(".tmp") or p.name.startswith(".tmp")]
    small_tmpfs(4 * ckpt_bytes + config_bytes + 64 * 4096 + 2 * 1024 * 1024, remount=True)  # space freed
    resumed = subprocess.run([*base, "--out", str(run), "--resume"], capture_output=True, text=True, timeout=300)
    assert resumed.returncode == 0, resumed.stderr
    import json

    a, b = json.loads(ref.stdout), json.loads(resumed.stdout)
    assert a["runs"] == b["runs"]


@pytest.mark.parametrize("target", ["/dev/null", "fifo", "folder"])
def test_an_output_path_that_is_a_device_fifo_or_folder_is_never_replaced(tmp_path, capsys, target):
    # the atomic rename would replace the device node itself when run as root
    if target == "fifo":
        target = str(tmp_path / "out.csv")
        os.mkfifo(target)
    elif target == "folder":
        target = str(tmp_path / "dir.csv")
        os.mkdir(target)
    before = os.stat(target)
    assert main(["simulate", "--controller", "constant:0", "--trace", target]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and err.count("\n") == 1 and "not a regular file" in err, err
    after = os.stat(target)
    assert (after.st_mode, after.st_ino, after.st_rdev) == (before.st_mode, before.st_ino, before.st_rdev)
