"""Hostile and malformed inputs: every case is either accepted with finite results or refused with exit 2
and one line, never an unexpected exception."""

import contextlib
import io
import json
import math
import tempfile
from pathlib import Path

import pytest
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from ems.errors import InputError
from experiments.cli import main
from experiments.sweeps.study import load_study, load_train_config

TOKENS = st.sampled_from(["0", "1", "2", "-1", "3.5", "nan", "inf", "-inf", "abc", "", " ", "1e9", "250", "300",
                          "8.9", "0.0", "1,2", "\"x\"", "NaN", "1e-3"])
HEADERS = st.sampled_from(["time_s,speed_mps", "time_s,power_demand_kw", "time_s,speed_mps,towed_mass_kg",
                           "time_s,speed_mps,towed_mass_kg,grade_pct", "speed_mps", "time_s", "time_s,foo",
                           "time_s,speed_mps,speed_mps", "", "a,b,c", "time_s,power_demand_kw,speed_mps"])


def _run(argv):
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        rc = main(argv)
    return rc, out.getvalue(), err.getvalue()


@st.composite
def cycle_files(draw):
    header = draw(HEADERS)
    n = draw(st.integers(0, 12))
    lines = [header]
    regular = draw(st.booleans())
    for t in range(n):
        width = max(1, header.count(",") + 1) + (0 if regular else draw(st.integers(-1, 1)))
        cells = [str(t) if regular else draw(TOKENS)] + [draw(TOKENS) for _ in range(max(0, width - 1))]
        lines.append(",".join(cells))
    return "\n".join(lines) + draw(st.sampled_from(["\n", "", "\n\n"]))


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(text=cycle_files())
def test_random_cycle_files_are_accepted_finitely_or_refused_in_one_line(text):
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "fuzz.csv"
        path.write_text(text)
        rc, out, err = _run(["simulate", "--cycle", str(path), "--controller", "constant:20", "--json"])
    assert rc in (0, 2), err
    if rc == 2:
        assert err.startswith("error: ") and err.count("\n") == 1, err
        assert str(path) in err
    else:
        result = json.loads(out)
        assert all(math.isfinite(v) for v in result.values() if isinstance(v, float))


def test_binary_garbage_is_refused(tmp_path):
    path = tmp_path / "bin.csv"
    path.write_bytes(bytes(range(256)) * 4)
    rc, _, err = _run(["simulate", "--cycle", str(path)])
    assert rc == 2 and err.count("\n") == 1


VALUES = st.recursive(st.one_of(st.none(), st.booleans(), st.integers(-5, 200), st.floats(-2, 2), st.just(float("nan")),
                                st.sampled_from(["exd", "sbd", "rbd", "constant:0.1", "maximum", "weighted", "tow1",
                                                 "dqn", "x", "float64", "literal", ""])),
                      lambda children: st.lists(children, max_size=4), max_leaves=6)
KEYS = st.sampled_from(["learners", "lam", "mu", "episodes", "cycle", "soc0", "gamma", "lr", "weights", "dtype",
                        "update", "n_levels", "soc_bins", "bogus", "seeds", "name", "seed0"])


@st.composite
def study_files(draw):
    doc = {}
    for table in draw(st.lists(st.sampled_from(["study", "base", "grid", "extra"]), max_size=3, unique=True)):
        doc[table] = draw(st.dictionaries(KEYS, VALUES, max_size=4)) if draw(st.booleans()) else draw(VALUES)
    return doc


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(doc=study_files())
def test_random_study_files_load_or_are_refused_in_one_line(doc):
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "fuzz.yaml"
        path.write_text(yaml.safe_dump(doc))
        try:
            study = load_study(path)
        except InputError as exc:
            msg = str(exc)
            assert "\n" not in msg and str(path) in msg
            rc, _, err = _run(["sweep", "--config", str(path), "--out", str(Path(d) / "o"), "--quiet"])
            assert rc == 2 and err.startswith("error: ") and err.count("\n") == 1, err
            return
    assert study.configs and study.seeds
    for c in study.configs:
        c.validate()


def test_broken_toml_and_yaml_name_the_file(tmp_path):
    bad = tmp_path / "s.toml"
    bad.write_text("[study\nname = 1\n")
    rc, _, err = _run(["sweep", "--config", str(bad)])
    assert rc == 2 and str(bad) in err and "TOML" in err
    bad = tmp_path / "s.yaml"
    bad.write_text("study: [1, 2\n")
    rc, _, err = _run(["sweep", "--config", str(bad)])
    assert rc == 2 and str(bad) in err and "YAML" in err
    grid = tmp_path / "g.toml"
    grid.write_text('[base]\nlearners = ["sbd", "exd"]\n[grid]\nmu = [0.5, 1.5]\n')
    rc, _, err = _run(["sweep", "--config", str(grid)])
    assert rc == 2 and "field 'grid.mu'" in err


DUPLICATES = {
    "a table twice": ("study: {seeds: 2}\nbase: {lam: weighted}\nbase: {lam: maximum}\n", 3, "base"),
    "a field twice": ("base:\n  learners: [sbd, exd]\n  mu: 0.2\n  mu: 0.8\n", 4, "mu"),
    "a study key twice": ("study:\n  seeds: 2\n  seeds: 3\n", 3, "seeds"),
}


@pytest.mark.parametrize("case", DUPLICATES, ids=list(DUPLICATES))
def test_a_key_given_twice_in_yaml_is_refused_naming_it(tmp_path, case):
    # PyYAML's safe_load keeps the last of two equal keys without a word; TOML refuses them itself
    text, line, key = DUPLICATES[case]
    path = tmp_path / "dup.yaml"
    path.write_text(text)
    for load in (load_study, load_train_config):
        with pytest.raises(InputError) as err:
            load(path)
        assert (err.value.source, err.value.line, err.value.field) == (str(path), line, key)
        assert "duplicate key" in str(err.value)
    rc, _, err = _run(["sweep", "--config", str(path), "--out", str(tmp_path / "o"), "--quiet"])
    assert rc == 2 and err.count("\n") == 1 and f"field '{key}'" in err


def test_a_flat_config_with_a_key_twice_and_yaml_merges(tmp_path):
    path = tmp_path / "train.yml"
    path.write_text("episodes: 3\nlearners: [exd]\nepisodes: 5\n")
    with pytest.raises(InputError, match=r"line 3, field 'episodes': duplicate key"):
        load_train_config(path)
    path.write_text("base: {<<: {episodes: 3, mu: 0.2}, episodes: 4}\n")  # a merge key's values may be overridden
    assert load_train_config(path) == {"episodes": 4, "mu": 0.2}


@pytest.mark.parametrize("name, text", [
    ("beside.yaml", "episodes: 3\nbase:\n  episodes: 5\n"),
    ("beside.yaml", "base:\n  learners: [exd]\nepisodes: 3\n"),
    ("beside.toml", "episodes = 3\n[base]\nepisodes = 5\n"),
])
def test_a_flat_field_beside_the_base_table_is_refused(tmp_path, name, text):
    # ems train reads base alone from a study file: a field beside it was silently dropped
    path = tmp_path / name
    path.write_text(text)
    with pytest.raises(InputError) as err:
        load_train_config(path)
    assert err.value.field == "episodes" and "put it in base" in str(err.value)
    rc, _, err = _run(["train", "--config", str(path), "--out", str(tmp_path / "o")])
    assert rc == 2 and err.count("\n") == 1 and "field 'episodes'" in err
