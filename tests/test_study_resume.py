import json
import os
import random
import signal
import subprocess
import sys
import time

from conftest import write_small_study


def _study(tmp_path):
    return write_small_study(tmp_path, "kill_me", seconds=500, episodes=6)


def _sweep(study, out, engine, resume):
    cmd = [sys.executable, "-m", "experiments.cli", "sweep", "--config", str(study), "--out", str(out), "--quiet",
           "--engine", engine]
    return cmd + (["--resume"] if resume else [])


def _wait_for_folder(out, proc, limit_s: float = 120.0) -> None:
    deadline = time.monotonic() + limit_s
    while not out.exists() and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.05)


def test_a_study_killed_several_times_resumes_to_identical_results(tmp_path):
    study = _study(tmp_path)
    ref = tmp_path / "ref"
    subprocess.run(_sweep(study, ref, "fused", False), check=True, capture_output=True)
    out = tmp_path / "killed"
    rng = random.Random(7)
    kills = 0
    for _ in range(3):
        # --resume continues a study folder, and is refused before the first launch has made one
        proc = subprocess.Popen(_sweep(study, out, "general", out.exists()), stdout=subprocess.DEVNULL,
                                stderr=subprocess.DEVNULL)
        _wait_for_folder(out, proc)  # past the imports, so that the kill lands in the study
        time.sleep(rng.uniform(1.0, 5.0))
        if proc.poll() is None:
            os.kill(proc.pid, signal.SIGKILL)
            kills += 1
        proc.wait()
    assert kills >= 2 and out.exists(), "the study finished before it could be killed"
    done = subprocess.run(_sweep(study, out, "general", True), capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    a = json.loads((ref / "results.json").read_text())
    b = json.loads((out / "results.json").read_text())
    assert a["summary"] == b["summary"]
    assert a["curves"] == b["curves"]
