"""The command line driven with generated arguments (Hypothesis over commands, flags and values).

Whatever the arguments, the outcome is one of two: exit 0 with strict JSON on stdout, or exit 2 with one
``error:`` line on stderr. Never a traceback, never another exit code, never a run past a time bound. The
values mix sensible ones with hostile ones (negative, zero, huge, NaN, infinity, text, empty); only sizes
that would be legitimately long work (a million episodes of training) are left out, since those are slow
by request, not by fault.
"""

import contextlib
import io
import json
import signal

import pytest
from conftest import write_cycle_slice
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from experiments.cli import main

TIME_BOUND_S = 90

HOSTILE_NUMBERS = ["-1", "0", "nan", "inf", "-inf", "1e309", "", "abc", "1_0", "0x10", "1e-320", "1000000000",
                   "1e30", "-0"]


def mostly(sensible: list, hostile: list):
    """Three draws in four from the sensible values, so that many examples get past the checks and run."""
    good = st.sampled_from(sensible)
    return st.one_of(good, good, good, st.sampled_from(hostile))


def numbers(*sensible: str):
    return mostly(list(sensible), HOSTILE_NUMBERS)


@pytest.fixture(scope="module")
def cycle(tmp_path_factory):
    return write_cycle_slice(tmp_path_factory.mktemp("fuzz"), 60, start=1700)


def simulate_args(cycle):
    good = ["thermostat", "thermostat:0.3,0.7", "constant:50", "dp:0.01", "ecms", "ecms:0.4", "ecms-fixed:2.9",
            "ecms-adaptive:2.85,5", "follower:0.3,0.7", "follower"]
    bad = ["thermostat:0.7,0.3", "thermostat:a,b", "constant:-1", "constant:nan", "constant:1e9", "dp:0", "dp:1e-9",
           "dp:nan", "ecms:nan", "ecms-fixed:-3", "ecms-adaptive:inf,0", "policy:/nonexistent.pt", "policy:/dev/zero",
           "bogus", "", ":"]
    controllers = mostly(good, bad)
    return st.tuples(
        st.just(["simulate", "--json"]),
        st.sampled_from([["--cycle", cycle], ["--cycle", cycle], ["--cycle", "/nonexistent.csv"],
                         ["--cycle", ""], ["--cycle", "/dev/null"], ["--cycle", "tow9"], []]),
        st.one_of(st.just([]), numbers("0.3", "0.5", "0.9", "1").map(lambda v: ["--soc0", v])),
        controllers.map(lambda c: ["--controller", c]),
        st.sampled_from([[], [], ["--device", "cpu"], ["--device", "bogus"], ["--device", "cuda:7"],
                         ["--device", "meta"]]),
    )


def train_args(cycle, out):
    learner = mostly(["exd", "sbd", "rbd", "constant:0.1", "dqn", "dqn:sbd"], ["constant:2", "constant:nan", "foo", ""])
    optional = {
        "--lr": numbers("0.5", "1", "0.01"), "--gamma": numbers("0", "0.9"), "--soc0": numbers("0.3", "0.6"),
        "--lam": mostly(["maximum", "random", "weighted"], ["best"]), "--mu": numbers("0.9", "0.1"),
        "--reward": mostly(["paper", "equivalent-fuel"], ["priced"]),
        "--engine": mostly(["auto", "fused", "general"], ["turbo"]),
        "--dtype": mostly(["float32", "float64"], ["int8"]),
        "--dqn-lr": numbers("1e-3", "1e30"), "--dqn-batch": numbers("8", "32"),
        "--seed": numbers("0", "4294967295", "4294967296"),
        "--lr-schedule": mostly(["constant", "exd", "sbd"], ["nope"]),
        "--update": mostly(["executed", "literal"], ["other"]),
    }
    extras = st.dictionaries(st.sampled_from(sorted(optional)), st.none(), max_size=3).flatmap(
        lambda keys: st.tuples(*[optional[k].map(lambda v, k=k: [k, v]) for k in keys]) if keys else st.just(()))
    return st.tuples(
        st.just(["train", "--json", "--quiet", "--no-tensorboard", "--cycle", cycle, "--out", out]),
        st.lists(learner, min_size=1, max_size=3).map(lambda ls: [a for n in ls for a in ("--learner", n)]),
        mostly(["1", "2"], ["0", "-1", "x", "1000000000"]).map(lambda v: ["--episodes", v]),
        mostly(["1", "3"], ["0", "-3", "1.5", "1000000000"]).map(lambda v: ["--runs", v]),
        extras.map(lambda pairs: [a for p in pairs for a in p]),
    )


def other_args(cycle):
    return st.one_of(
        st.tuples(st.just(["schedules", "--json"]),
                  st.lists(st.sampled_from(["exd", "sbd", "rbd", "constant:0.3", "nope", "constant:-1"]),
                           max_size=3).map(lambda ls: [a for n in ls for a in ("--learner", n)]),
                  st.sampled_from(["1", "125", "0", "-5", "nan", "1000000000"]).map(lambda v: ["--episodes", v])),
        st.tuples(st.just(["cycles", "--json"]),
                  st.lists(st.sampled_from([cycle, "tow1", "tow9", "/dev/zero", "/nonexistent.csv", ""]),
                           max_size=2).map(lambda cs: [a for c in cs for a in ("--cycle", c)])),
        # words that are no command (a bare command would run a full default job, not a parsing check)
        st.lists(st.sampled_from(["--bogus", "x", "-v", "--json", "sweep", "--config"]), max_size=3)
        .map(lambda a: (a,)),
    )


def _run(argv):
    out, err = io.StringIO(), io.StringIO()

    def bound(*_):
        raise TimeoutError(f"ems {' '.join(argv)} ran past {TIME_BOUND_S} s")

    old = signal.signal(signal.SIGALRM, bound)
    signal.alarm(TIME_BOUND_S)
    try:
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            rc = main(argv)
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, old)
    return rc, out.getvalue(), err.getvalue()


def _check(argv):
    rc, out, err = _run(argv)
    assert "Traceback" not in err and "Traceback" not in out, (argv, err)
    if rc == 0:
        json.loads(out, parse_constant=lambda c: pytest.fail(f"{argv}: {c} in the JSON"))
    else:
        assert rc == 2, (argv, rc, err)
        lines = err.splitlines()
        assert len(lines) == 1 and lines[0].startswith("error: "), (argv, err)


def _flat(parts):
    return [a for part in parts for a in part]


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow,
                                                                 HealthCheck.function_scoped_fixture])
@given(data=st.data())
def test_simulate_with_generated_arguments(cycle, data):
    _check(_flat(data.draw(simulate_args(cycle))))


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow,
                                                                 HealthCheck.function_scoped_fixture])
@given(data=st.data())
def test_train_with_generated_arguments(cycle, tmp_path_factory, data):
    out = str(tmp_path_factory.mktemp("fuzzrun") / "run")
    _check(_flat(data.draw(train_args(cycle, out))))


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow,
                                                                 HealthCheck.function_scoped_fixture])
@given(data=st.data())
def test_other_commands_with_generated_arguments(cycle, data):
    _check(_flat(data.draw(other_args(cycle))))
