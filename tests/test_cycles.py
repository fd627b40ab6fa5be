import subprocess
import sys

import numpy as np
import pytest
import torch

import ems.cycles as cycles
from ems.controllers import ConstantController
from ems.cycles import generate
from ems.errors import InputError
from ems.simulate import simulate
from experiments.cli import main


@pytest.mark.parametrize("name", cycles.BUILTIN_CYCLES + cycles.HELDOUT_CYCLES)
def test_builtin_cycle_is_a_towing_duty_cycle(name):
    c = cycles.load(name)
    assert len(c) >= 1800
    assert c.power_demand_kw.min() >= 0 and c.power_demand_kw.max() <= 253
    assert c.speed_mps.max() <= 32 / 3.6 + 5e-4  # 32 km/h, written to the mm/s
    assert c.towed_mass_kg.max() >= 40e3  # it tows aircraft
    assert (c.towed_mass_kg == 0).any()  # and drives solo
    # the paper's energy scale: OEC roughly 100-400 MJ for SoC0 30-70 % (engine only when guarded)
    res = simulate(c, ConstantController(0.0), torch.tensor([0.3, 0.7], dtype=torch.float64), record_traces=False)
    oec = res.metrics.oec_MJ
    # the held-out cycles draw the same recipes with other seeds; some are heavier shifts (held7: 77 kW mean)
    low, high = (100, 420) if name in cycles.BUILTIN_CYCLES else (50, 1000)
    assert low <= float(oec[1]) < float(oec[0]) <= high


@pytest.mark.parametrize("recipe", generate.RECIPES + generate.HELDOUT_RECIPES, ids=lambda r: r.name)
def test_shipped_cycles_are_what_the_seeded_generator_makes(recipe):
    shipped = (generate.DATA_DIR / f"{recipe.name}.csv").read_text()
    assert generate.to_csv(generate.generate(recipe)) == shipped


def _write(tmp_path, text, name="bad.csv"):
    p = tmp_path / name
    p.write_text(text)
    return p


MALFORMED = {
    "missing column": ("time_s,towed_mass_kg\n0,0\n1,0\n", 1, "speed_mps"),
    "unknown column": ("time_s,speed_mps,colour\n0,0,1\n1,0,1\n", 1, "colour"),
    "non-numeric": ("time_s,speed_mps\n0,0\n1,fast\n2,1\n", 3, "speed_mps"),
    "nan": ("time_s,speed_mps\n0,0\n1,nan\n2,1\n", 3, "speed_mps"),
    "negative speed": ("time_s,speed_mps\n0,0\n1,1\n2,-1\n", 4, "speed_mps"),
    "time not rising by the step": ("time_s,speed_mps\n0,0\n1,1\n3,1\n", 4, "time_s"),
    "time not starting at 0": ("time_s,speed_mps\n5,0\n6,1\n", 2, "time_s"),
    "demand above 253 kW": ("time_s,power_demand_kw\n0,10\n1,300\n", 3, "power_demand_kw"),
    "negative demand": ("time_s,power_demand_kw\n0,10\n1,-3\n", 3, "power_demand_kw"),
    "speed implying demand above 253 kW": ("time_s,speed_mps,towed_mass_kg\n0,0,0\n1,0,80000\n2,6,80000\n", 4,
                                           "speed_mps"),
}


@pytest.mark.parametrize("case", MALFORMED, ids=list(MALFORMED))
def test_malformed_cycle_exits_2_naming_file_line_and_column(tmp_path, capsys, case):
    text, line, column = MALFORMED[case]
    path = _write(tmp_path, text)
    rc = main(["simulate", "--cycle", str(path), "--controller", "thermostat"])
    err = capsys.readouterr().err
    assert rc == 2
    assert err.count("\n") == 1 and err.startswith("error: ")
    assert str(path) in err and f"line {line}" in err and f"column '{column}'" in err


def test_wrong_field_count_and_empty_file(tmp_path):
    with pytest.raises(InputError, match="line 3"):
        cycles.load(_write(tmp_path, "time_s,speed_mps\n0,0\n1,2,3\n"))
    with pytest.raises(InputError, match="empty file"):
        cycles.load(_write(tmp_path, ""))


def test_malformed_cycle_through_the_console_script_gives_no_traceback(tmp_path):
    path = _write(tmp_path, "time_s,speed_mps\n0,0\n1,x\n")
    proc = subprocess.run([sys.executable, "-m", "experiments.cli", "simulate", "--cycle", str(path)],
                          capture_output=True, text=True)
    assert proc.returncode == 2
    assert proc.stderr.strip().splitlines() == [
        f"error: {path}, line 3, column 'speed_mps': non-numeric value 'x' (expected a plain decimal number)"]


def test_both_formats_load(tmp_path):
    speed = cycles.load(_write(tmp_path, "time_s,speed_mps,towed_mass_kg,grade_pct\n0,0,0,0\n1,1,0,0\n2,2,0,1\n"))
    assert speed.power_demand_kw[0] == 0 and speed.power_demand_kw[2] > speed.power_demand_kw[1] > 0
    demand = cycles.load(_write(tmp_path, "time_s,power_demand_kw\n0,10\n1,20.5\n", "d.csv"))
    np.testing.assert_allclose(demand.power_demand_kw, [10, 20.5])
    assert demand.name == "d"


@pytest.mark.parametrize("body, line, column, words", [
    ("0,1_0\n1,2\n", 2, "power_demand_kw", "plain decimal"),
    ("0,0x10\n1,2\n", 2, "power_demand_kw", "plain decimal"),
    ("0,1\n1,NaN\n", 3, "power_demand_kw", "not a finite number"),
    ("0,1\n1,-inf\n", 3, "power_demand_kw", "not a finite number"),
])
def test_only_plain_decimal_numbers_are_read(body, line, column, words):
    with pytest.raises(InputError) as err:
        cycles.parse_csv("time_s,power_demand_kw\n" + body, source="c.csv", name="c")
    assert err.value.line == line and err.value.column == column and words in str(err.value)


def test_a_byte_order_mark_is_accepted():
    c = cycles.parse_csv("\ufefftime_s,power_demand_kw\n0,1.5\n1,2e1\n", source="c.csv", name="c")
    assert c.power_demand_kw.tolist() == [1.5, 20.0]


@pytest.mark.parametrize("header, body, column", [
    ("time_s,speed_mps", "0,1\n1,60\n", "speed_mps"),
    ("time_s,speed_mps,towed_mass_kg", "0,1,2e6\n1,1,0\n", "towed_mass_kg"),
    ("time_s,speed_mps", "0,1\n1,1e300\n", "speed_mps"),
])
def test_speed_and_mass_have_upper_bounds(header, body, column):
    with pytest.raises(InputError) as err:
        cycles.parse_csv(f"{header}\n{body}", source="c.csv", name="c")
    assert err.value.column == column and "outside" in str(err.value)


def test_range_checks_catch_nan_in_derived_demand(monkeypatch):
    """A derived demand that is NaN is outside the range (``x > hi`` alone is false for NaN)."""
    import types

    real = cycles.traction_demand

    def nan_demand(*args, **kwargs):
        chain = real(*args, **kwargs)
        p = chain.power_demand_kw.clone()
        p[1] = float("nan")
        return types.SimpleNamespace(power_demand_kw=p)

    monkeypatch.setattr(cycles, "traction_demand", nan_demand)
    with pytest.raises(InputError) as err:
        cycles.parse_csv("time_s,speed_mps\n0,1\n1,2\n2,2\n", source="c.csv", name="c")
    assert err.value.line == 3 and err.value.column == "speed_mps"


@pytest.mark.parametrize("cell", ["\uff11", "\u0663", "\u0967.5", "1\u00a0", "\uff10.\uff15", "1\u2007"])
def test_only_ascii_digits_are_numbers(tmp_path, cell):
    # Python's float() reads '１' (U+FF11) and other scripts' digits and spaces; a cycle file may not
    path = tmp_path / "wide.csv"
    path.write_text(f"time_s,power_demand_kw\n0,1\n1,{cell}\n2,3\n", encoding="utf-8")
    with pytest.raises(InputError) as err:
        cycles.load(path)
    assert (err.value.source, err.value.line, err.value.column) == (str(path), 3, "power_demand_kw")
    assert "plain decimal number" in str(err.value) and "ASCII" in str(err.value)
    with pytest.raises(InputError, match="line 2, column 'time_s'"):
        cycles.parse_csv(f"time_s,power_demand_kw\n{cell},1\n1,2\n", source="c.csv", name="c")


def test_a_large_cycle_is_read_whole_and_exactly(tmp_path):
    rng = np.random.default_rng(3)
    n = 480_000  # about 8 MiB
    demand = np.round(rng.uniform(0, 253, n), 6)
    path = tmp_path / "big.csv"
    with open(path, "w", newline="") as f:
        f.write("time_s,power_demand_kw\r\n")
        f.write("".join(f"{t},{repr(float(d))}\r\n" for t, d in enumerate(demand)))
    assert path.stat().st_size > 8 * 2**20
    c = cycles.load(path)
    assert len(c) == n and np.array_equal(c.time_s, np.arange(n, dtype=np.float64))
    assert np.array_equal(c.power_demand_kw, demand)  # float() of each cell, to the bit
    text = path.read_text()  # with '\n' line ends
    cut = text.rfind("\n", 0, -1) + 1  # the start of the last row
    with pytest.raises(InputError) as err:  # an empty line before it: the physical lines still count
        cycles.parse_csv(text[:cut] + f"\n{n},1\n", source="big.csv", name="big")
    assert err.value.line == n + 2 and err.value.column == "time_s"
    with pytest.raises(InputError) as err:  # an overflow, found by the fast reader
        cycles.parse_csv(text[:cut] + f"{n - 1},1e999\n", source="big.csv", name="big")
    assert err.value.line == n + 1 and "not a finite number" in str(err.value)
    cut = text.index(f"\n{20_000},") + 1  # what the fast reader declines, the row reader finds (slower: 20 k rows)
    for bad, words in (("x", "non-numeric"), ("1,2", "expected 2 fields")):
        with pytest.raises(InputError) as err:
            cycles.parse_csv(text[:cut] + f"20000,{bad}\n", source="big.csv", name="big")
        assert err.value.line == 20_002 and words in str(err.value)

CELLS = ["0", "1", "5.", ".5", "+.5e-3", "\f1\v", "1e5", "1E+05", "-0", " 7 ", "\t8", "1e999", "1e", "1.2.3", "+-1",
         ".", "", " ", "e5", "1 2", "0x10", "1_0", "nan", "inf", "\uff11", "\"3\"", "1,", "250.75", "00012.50"]


@pytest.mark.parametrize("cell", CELLS, ids=repr)
@pytest.mark.parametrize("sep", ["\n", "\r\n", "\n\n"], ids=["lf", "crlf", "empty-lines"])
def test_the_fast_reader_agrees_with_the_row_reader(cell, sep):
    # the NumPy path must give the row reader's values, lines and first problem for every cell it takes
    text = "time_s,power_demand_kw" + sep + sep.join(f"{t},{v}" for t, v in enumerate(["1", cell, "2.5"])) + sep

    def outcome(fast: bool):
        rows = cycles._rows(text)
        line, header = next(rows)
        try:
            got = cycles._parse_plain(text, header, line, "c") if fast else cycles._parse_rows(rows, header, line, "c")
        except InputError as exc:
            return str(exc)
        return None if got is None else (got[0]["power_demand_kw"].tolist(), got[1].tolist())

    fast, slow = outcome(True), outcome(False)
    assert fast is None or fast == slow
    if cell in ("0", "5.", ".5", "+.5e-3", "\f1\v", "1E+05", "-0", " 7 ", "250.75", "1e999"):
        assert fast is not None  # the fast reader took it


def test_ems_train_parses_a_cycle_file_once(tmp_path, monkeypatch):
    """``ems train --cycle PATH`` checks the file, then its environment loads it: one parse (issue 27)."""
    from experiments.cli import main

    path = tmp_path / "short.csv"
    path.write_text(generate.to_csv(generate.generate(generate.RECIPES[0])[:400]))
    calls = []
    real = cycles.parse_csv
    monkeypatch.setattr(cycles, "parse_csv", lambda text, **kw: calls.append(kw["source"]) or real(text, **kw))
    rc = main(["train", "--cycle", str(path), "--episodes", "1", "--engine", "general", "--no-tensorboard", "--quiet",
               "--out", str(tmp_path / "run")])
    assert rc == 0
    assert calls == [str(path)]


def test_a_loaded_cycle_is_the_callers_own():
    a = cycles.load("tow1")
    a.power_demand_kw[:] = 0.0
    assert cycles.load("tow1").power_demand_kw.max() > 0.0
