"""The command line answers ``--help``, ``--version`` and usage errors without loading the heavy libraries."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from experiments.cli import COMMANDS

ROOT = Path(__file__).resolve().parents[1]
HEAVY = ("torch", "torchrl", "tensordict", "numba", "numpy", "matplotlib", "gymnasium")


def _python(args: list[str], **kwargs) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])}
    return subprocess.run([sys.executable, *args], cwd=ROOT, env=env, capture_output=True, text=True, timeout=300,
                          **kwargs)


def test_help_version_and_usage_errors_load_no_heavy_library():
    helps = [["--version"], ["--help"], *[[c.removeprefix("cmd_"), "--help"] for c in COMMANDS]]
    mistakes = [["train", "--lr", "abc"], ["train", "--engine", "turbo"], ["simulate", "--soc0", "2"], ["bogus"], []]
    code = (
        "import contextlib, io, json, sys\n"
        "from experiments.cli import main\n"
        "answers = []\n"
        f"for argv in {helps + mistakes!r}:\n"
        "    out, err = io.StringIO(), io.StringIO()\n"
        "    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):\n"
        "        try:\n"
        "            rc = main(argv)\n"
        "        except SystemExit as exc:\n"
        "            rc = exc.code\n"
        "    answers.append([rc, out.getvalue(), err.getvalue()])\n"
        "print(json.dumps({'answers': answers, 'modules': sorted(sys.modules)}))\n"
    )
    done = _python(["-c", code])
    assert done.returncode == 0, done.stderr
    result = json.loads(done.stdout.strip().splitlines()[-1])
    answers = result["answers"]
    for argv, (rc, out, err) in zip(helps, answers):
        assert rc == 0 and out and not err, (argv, rc, err)
    for argv, (rc, out, err) in zip(mistakes, answers[len(helps):]):
        assert rc == 2 and not out and err.startswith("error: ") and err.count("\n") == 1, (argv, rc, err)
    loaded = sorted({m.split(".")[0] for m in result["modules"]} & set(HEAVY))
    assert not loaded, f"the parser loaded {loaded}"
    assert "experiments.commands" not in result["modules"]


def test_the_lazy_names_still_resolve():
    import experiments.cli as cli
    import experiments.commands

    assert cli.resolve_controller is experiments.commands.resolve_controller
    assert cli.train_config is experiments.commands.train_config
    assert all(getattr(cli, name) is getattr(experiments.commands, name) for name in COMMANDS)
    with pytest.raises(AttributeError):
        cli.no_such_name  # noqa: B018
