"""The file system's failures: a full disk, a closed pipe, stdout on /dev/full; one line, nothing half-written."""

import errno
import os
import subprocess
import sys
from pathlib import Path

import pytest

from experiments import io as ems_io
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
