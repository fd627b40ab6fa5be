"""The command line answers ``--help``, ``--version`` and usage errors without loading the heavy libraries, and a
user's mistake stays one ``error:`` line: with stdout closed, and with NumPy warnings raised on the way."""

import json
import os
import subprocess
import sys
import warnings
from pathlib import Path

import pytest

from experiments.cli import COMMANDS, main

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
    assert "experiments.cli.commands" not in result["modules"]


def test_the_lazy_names_still_resolve():
    import experiments.cli as cli
    import experiments.cli.commands

    assert cli.resolve_controller is experiments.cli.controller_specs.resolve_controller
    assert cli.train_config is experiments.cli.commands.train_config
    assert all(getattr(cli, name) is getattr(experiments.cli.commands, name) for name in COMMANDS)
    with pytest.raises(AttributeError):
        cli.no_such_name  # noqa: B018


def test_closed_stdout_is_one_error_line():
    done = _python(["-m", "experiments.cli", "schedules", "--json"], preexec_fn=lambda: os.close(1))
    assert done.returncode == 2, done.stderr
    lines = done.stderr.splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and "stdout is closed" in lines[0], done.stderr


def test_stdout_none_or_closed_in_process(monkeypatch, capsys):
    import io

    for stream in (None, io.StringIO()):
        if stream is not None:
            stream.close()
        monkeypatch.setattr(sys, "stdout", stream)
        assert main(["schedules", "--json"]) == 2
        monkeypatch.undo()
        err = capsys.readouterr().err
        assert err.startswith("error: stdout is closed") and err.count("\n") == 1, err


def test_stdout_closed_under_the_command(monkeypatch, capsys):
    import io

    import experiments.cli.commands

    monkeypatch.setattr(sys, "stdout", io.StringIO())

    def closes_then_prints(args):
        sys.stdout.close()
        print("lost")
        return 0

    monkeypatch.setattr(experiments.cli.commands, "cmd_schedules", closes_then_prints)
    assert main(["schedules"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: stdout: ") and err.count("\n") == 1, err


@pytest.fixture
def overflowing_cycle(tmp_path):
    # np.diff of these times overflows (a RuntimeWarning) before the loader refuses the time step
    path = tmp_path / "overflow.csv"
    path.write_text("time_s,power_demand_kw\n0,10\n1.7e308,10\n-1.7e308,10\n")
    return str(path)


def test_a_warning_raised_on_bad_input_does_not_add_lines(overflowing_cycle):
    done = _python(["-m", "experiments.cli", "cycles", "--cycle", overflowing_cycle])
    assert done.returncode == 2
    lines = done.stderr.splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and "time must rise" in lines[0], done.stderr


def test_verbose_shows_that_warning_after_the_error_line(overflowing_cycle):
    done = _python(["-m", "experiments.cli", "-v", "cycles", "--cycle", overflowing_cycle])
    assert done.returncode == 2
    lines = done.stderr.splitlines()
    assert lines[0].startswith("error: ") and any("RuntimeWarning" in ln for ln in lines[1:]), done.stderr


def test_a_successful_command_still_shows_its_warnings(monkeypatch, capsys):
    import experiments.cli.commands

    def warns(args):
        warnings.warn("a warning of the command", UserWarning)
        print("done")
        return 0

    monkeypatch.setattr(experiments.cli.commands, "cmd_schedules", warns)
    with pytest.warns(UserWarning, match="a warning of the command"):
        assert main(["schedules"]) == 0
    assert capsys.readouterr().out == "done\n"


def test_a_command_ending_on_a_user_mistake_drops_its_warnings(monkeypatch, capsys):
    import experiments.cli.commands
    from ems.errors import InputError

    def warns_then_fails(args):
        warnings.warn("noise on the way", RuntimeWarning)
        raise InputError("bad value", field="--episodes")

    monkeypatch.setattr(experiments.cli.commands, "cmd_schedules", warns_then_fails)
    with warnings.catch_warnings(record=True) as seen:
        warnings.simplefilter("always")
        assert main(["schedules"]) == 2
    assert not [w for w in seen if "noise on the way" in str(w.message)]
    assert capsys.readouterr().err == "error: field '--episodes': bad value\n"
