"""Every copy of the counter hash and of the state index that is not a kernel twin, checked against its original.

The kernel's twins are ``tests/test_twins.py``'s (``agents.fused.TWINS``). The copies here live in other
languages or for other speeds: a Python-int hash, the single-vehicle policy, the CSV and C header of ``ems
export``, its ONNX graph, the DQN kernel's inputs and the C reference of ``benchmarks/``. :data:`COPIES` names
each one, its language and its original; each test says with :func:`checks` which copies it compares, on
seeded random inputs and at and beside every bin edge, bit for bit (the ONNX graph: as values, a zero's sign
aside). A copy in :data:`COPIES` without a test, a test of an unlisted copy, or a file that spells the hash's
constants without a listed copy in it fails the first tests.
"""

from __future__ import annotations

import ctypes
import math
import re
import shutil
import subprocess
from pathlib import Path
from typing import Callable, NamedTuple

import numpy as np
import pytest
import torch

from agents import rng
from agents.frozen import network_input
from agents.lam import LamMethod, combine
from agents.policy import GREEDY_EPISODE, SingleVehiclePolicy, TabularEnsemblePolicy
from envs.spaces import StateGrid, egu_levels_kw
from experiments.export.policy import PolicyTable, table_c_header, table_csv

ROOT = Path(__file__).resolve().parents[1]
C_REFERENCE = ROOT / "benchmarks" / "c_reference" / "tabular_step.c"
CC = shutil.which("cc")
needs_cc = pytest.mark.skipif(CC is None, reason="no C compiler (cc) on PATH")
HEADER = "experiments.export.policy.table_c_header"


def _header_text() -> str:
    """A random-LAM header, which holds all three of the header's copies."""
    return table_c_header(_table(StateGrid(), torch.float32, 2), "EMS_TEST_H")


class Copy(NamedTuple):
    language: str
    original: str  # its dotted name
    file: str  # where the copy's code lives (relative to the repository)
    text: Callable[[], str]  # the copy's docstring or comment, which names the original ...
    calls_original: str  # ... so
    original_calls_it: str  # and the original's docstring names the copy so
    via: str | None = None  # the original's one-line wrapper that the copy names instead (its docstring names it)


def _doc(dotted: str) -> Callable[[], str]:
    return lambda: _resolve(dotted).__doc__ or ""


def _c_reference_text() -> str:
    return C_REFERENCE.read_text()


COPIES: dict[str, Copy] = {
    "agents.rng._mix32_int": Copy("Python ints", "agents.rng.mix32", "agents/rng.py", _doc("agents.rng._mix32_int"),
                                  "mix32", "_mix32_int"),
    "agents.rng.hash_int": Copy("Python ints", "agents.rng.hash_keys", "agents/rng.py", _doc("agents.rng.hash_int"),
                                "hash_keys", "hash_int"),
    "agents.policy.SingleVehiclePolicy.action": Copy(
        "Python/NumPy float32", "envs.spaces.StateGrid.index", "agents/policy.py",
        _doc("agents.policy.SingleVehiclePolicy.action"), "StateGrid.index", "SingleVehiclePolicy.action"),
    "experiments.export.policy.table_csv": Copy(
        "Python (CSV rows)", "envs.spaces.StateGrid.index", "experiments/export/policy.py",
        _doc("experiments.export.policy.table_csv"), "StateGrid.index", "table_csv"),
    f"{HEADER}:ems_policy_level": Copy("C text", "envs.spaces.StateGrid.index", "experiments/export/policy.py",
                                       _header_text, "envs.spaces.StateGrid.index", "ems_policy_level"),
    f"{HEADER}:ems_mix32": Copy("C text", "agents.rng.mix32", "experiments/export/policy.py", _header_text,
                                "agents.rng.mix32", "ems_mix32"),
    f"{HEADER}:ems_lam_y": Copy("C text", "agents.rng.uniform", "experiments/export/policy.py", _header_text,
                                "agents.rng.uniform", "ems_lam_y"),
    "experiments.export.policy.dqn_onnx": Copy(
        "ONNX graph", "agents.frozen.network_input", "experiments/export/policy.py",
        _doc("experiments.export.policy.dqn_onnx"), "agents.frozen.network_input", "dqn_onnx"),
    "agents.dqn_kernel._features": Copy(
        "Numba", "agents.frozen.network_input", "agents/dqn_kernel.py", _doc("agents.dqn_kernel._features"),
        "DQNLearners.features", "agents.dqn_kernel._features", via="agents.dqn.DQNLearners.features"),
    **{f"benchmarks/c_reference/tabular_step.c:{name}": Copy(
        "C reference", original, "benchmarks/c_reference/tabular_step.c", _c_reference_text, f"/* {original}",
        "tabular_step.c") for name, original in (
        ("mix32", "agents.rng.mix32"), ("absorb", "agents.rng._absorb"), ("seed_hash", "agents.rng.seed_hash"),
        ("uniform", "agents.rng.to_uniform"), ("draw_index", "agents.rng.to_index"),
        ("state_index", "envs.spaces.StateGrid.index"))},
}
TESTED: set[str] = set()


def checks(*names: str):
    """Mark a test as the check of the copies ``names`` (each must be in :data:`COPIES`)."""
    def mark(test):
        TESTED.update(names)
        return test
    return mark


def _resolve(dotted: str):
    """The object of a dotted name: the longest importable module, then attributes."""
    parts = dotted.split(".")
    for cut in range(len(parts), 0, -1):
        try:
            obj = __import__(".".join(parts[:cut]), fromlist=["_"])
        except ImportError:
            continue
        for attr in parts[cut:]:
            obj = getattr(obj, attr)
        return obj
    raise ImportError(dotted)


def test_every_copy_is_tested_here_and_it_and_its_original_name_each_other():
    assert set(COPIES) == TESTED, "a copy without its test here (or a test of an unlisted copy)"
    for name, c in COPIES.items():
        original = _resolve(c.original)
        assert c.original_calls_it in original.__doc__, f"{c.original}'s docstring does not name {name}"
        named = c.via or c.original
        assert named.endswith(c.calls_original.removeprefix("/* ")), f"{name} is said to name {c.calls_original}"
        assert c.calls_original in c.text(), f"{name} does not name its original {c.original}"
        if c.via is not None:
            assert c.original.rsplit(".", 1)[1] in _resolve(c.via).__doc__, f"{c.via} does not name {c.original}"


def test_every_file_that_spells_the_hash_holds_a_listed_copy():
    """A new copy of the hash shows by its constants (or by the names that ``agents.rng`` gives them)."""
    spelled = re.compile(r"0x9E3779B9|0x7FEB352D|0x846CA68B|\brng\._(?:GOLDEN|C1|C2)\b", re.IGNORECASE)
    found = {str(p.relative_to(ROOT)) for folder in ("agents", "envs", "ems", "experiments", "benchmarks", "tools")
             for p in (ROOT / folder).rglob("*") if p.suffix in (".py", ".c", ".h") and spelled.search(p.read_text())}
    assert found, "the search found no copy at all: the pattern is wrong"
    assert found <= {"agents/rng.py"} | {c.file for c in COPIES.values()}, sorted(found)


# ---- inputs ---------------------------------------------------------------------------------------------------

GEN = np.random.default_rng(27)
U32_EDGES = np.array([0, 1, 2**31 - 1, 2**31, 2**32 - 2, 2**32 - 1], dtype=np.int64)


def u32(n: int) -> np.ndarray:
    return np.concatenate([U32_EDGES, GEN.integers(0, 2**32, n, dtype=np.int64)])


def keys(n: int = 3000) -> tuple[np.ndarray, ...]:
    """Random keys: 32-bit seeds, episodes and steps (their extremes too), every purpose, lanes 0-7."""
    seed, episode, step = u32(n), u32(n), u32(n)
    purpose = GEN.choice([int(p) for p in rng.Purpose], seed.size)
    lane = GEN.integers(0, 8, seed.size)
    return seed, GEN.permutation(episode), GEN.permutation(step), purpose, lane


GRIDS = [StateGrid(), StateGrid(power_bins=7, soc_bins=5, power_min_kw=10.0, power_max_kw=190.0,
                                soc_feature="deviation", deviation_range=0.07, time_bins=3),
         StateGrid(power_bins=1, soc_bins=1), StateGrid(power_bins=30, soc_bins=25, power_min_kw=-12.5, time_bins=4),
         StateGrid(power_bins=13, soc_bins=9, power_max_kw=86.2, soc_min=0.28, soc_max=0.71)]
PAPER_GRIDS = [g for g in GRIDS if not g.needs_reference]
grid_ids = lambda g: f"{g.power_bins}x{g.soc_bins}x{g.time_bins}-{g.soc_feature}"  # noqa: E731


def probes(lo: float, hi: float, n: int) -> list[float]:
    """Each nominal bin edge (and one bin past each end), its float64 and float32 neighbours, values between."""
    out = []
    for e in (lo + (hi - lo) * i / n for i in range(-1, n + 2)):
        f = np.float32(e)
        out += [e, math.nextafter(e, -math.inf), math.nextafter(e, math.inf), float(f),
                float(np.nextafter(f, np.float32(-np.inf))), float(np.nextafter(f, np.float32(np.inf)))]
    return out + GEN.uniform(lo - (hi - lo) * 0.3, hi + (hi - lo) * 0.3, 200).tolist()


FAR = [-3e38, -1e30, -1e6, 1e6, 1e30, 3e38]  # finite in float32, far past every edge
ODD = [math.nan, math.inf, -math.inf, 1e300, -1e300]  # for the copies that take anything


def states(grid: StateGrid, n: int = 4000, odd: bool = False) -> dict[str, np.ndarray]:
    """``n`` float64 states drawn from each axis's probes; on the deviation axis ``soc - soc_reference`` is the probe."""
    extra = FAR + (ODD if odd else [])
    p = GEN.choice(probes(grid.power_min_kw, grid.power_max_kw, grid.power_bins) + extra, n)
    x = GEN.choice(probes(*grid.soc_axis, grid.soc_bins) + extra, n)
    ref = GEN.uniform(0.1, 0.9, n) if grid.soc_feature == "deviation" else np.zeros(n)
    progress = GEN.choice(probes(0.0, 1.0, grid.time_bins) + [-1e30, 1e30], n)
    return {"power_demand_kw": p, "soc": x + ref, "soc_reference": ref, "progress": progress}


def index_of(grid: StateGrid, s: dict, dtype=torch.float32) -> np.ndarray:
    """The original: :meth:`StateGrid.index` of the states, binned in ``dtype`` as the policies bin them."""
    t = [torch.from_numpy(s[k]).to(dtype) for k in ("power_demand_kw", "soc", "soc_reference", "progress")]
    return grid.index(*t).numpy()


# ---- Python copies --------------------------------------------------------------------------------------------

@checks("agents.rng._mix32_int")
def test_mix32_int():
    x = np.concatenate([u32(5000), GEN.integers(2**32, 2**62, 100)])  # the bits above 32 are dropped
    expected = rng.as_uint32(rng.mix32(rng.as_pattern(torch.from_numpy(x)))).tolist()
    assert [rng._mix32_int(int(v)) for v in x] == expected


def chain(seed, episode, step, purpose, lane) -> np.ndarray:
    """The original chain, :func:`agents.rng.hash_keys`, as plain 32-bit values (one call per purpose)."""
    out = np.zeros(seed.size, dtype=np.int64)
    for p in np.unique(purpose):
        at = purpose == p
        t = [torch.from_numpy(a[at]) for a in (seed, episode, step, lane)]
        out[at] = rng.as_uint32(rng.hash_keys(t[0], t[1], t[2], int(p), t[3])).numpy()
    return out


@checks("agents.rng.hash_int")
def test_hash_int():
    k = keys()
    assert [rng.hash_int(*(int(a) for a in row)) for row in zip(*k)] == chain(*k).tolist()


def _single(grid: StateGrid, n_learners: int = 1, lam: LamMethod = LamMethod.MAXIMUM, seed: int = 0,
            threshold: float = 0.5) -> SingleVehiclePolicy:
    """A one-run policy whose greedy action is the state itself (one learner) or the learner (several)."""
    if n_learners == 1:
        n = max(2, grid.n_states)
        q = torch.eye(grid.n_states, n).reshape(1, 1, grid.n_states, n)
    else:
        q = torch.eye(n_learners).reshape(1, n_learners, 1, n_learners).expand(1, n_learners, grid.n_states, -1)
    n_actions = q.shape[-1]
    return SingleVehiclePolicy(TabularEnsemblePolicy(
        q.contiguous(), egu_levels_kw(n_actions), grid, torch.tensor([int(lam)]),
        torch.full((1, n_learners), 1 / n_learners), torch.tensor([threshold], dtype=torch.float64),
        torch.tensor([seed])))


@checks("agents.policy.SingleVehiclePolicy.action")
@pytest.mark.parametrize("grid", PAPER_GRIDS, ids=grid_ids)
def test_the_single_vehicle_policys_state(grid):
    """Its index at and beside every edge, far outside, NaN and infinite; its Y (random LAM) at every step."""
    s = states(grid, 3000, odd=True)
    pol = _single(grid)
    got = [pol.action(a, b) for a, b in zip(s["power_demand_kw"].tolist(), s["soc"].tolist())]
    assert got == index_of(grid, s).tolist()


@checks("agents.policy.SingleVehiclePolicy.action")
@pytest.mark.parametrize("n_learners, threshold", [(2, 0.5), (2, 0.3), (3, 0.5)])
def test_the_single_vehicle_policys_random_lam_draw(n_learners, threshold):
    grid = StateGrid(power_bins=3, soc_bins=2)
    for seed in (0, 2**31, 2**32 - 1, 12345):
        pol = _single(grid, n_learners, LamMethod.RANDOM, seed, threshold)
        steps = u32(300)
        y = rng.uniform(torch.tensor([seed]), GREEDY_EPISODE, torch.from_numpy(steps), rng.Purpose.LAM, 0,
                        dtype=torch.float64)
        b = steps.size
        expected = combine(torch.full((b,), int(LamMethod.RANDOM)), torch.arange(n_learners).expand(b, -1),
                           torch.zeros(b, n_learners), egu_levels_kw(n_learners), torch.full((b, n_learners), 0.5),
                           torch.full((b,), threshold, dtype=torch.float64), y)
        assert [pol.action(100.0, 0.5, int(t)) for t in steps] == expected.tolist()


def _table(grid: StateGrid, dtype: torch.dtype, n_learners: int, seed: int = 5, threshold: float = 0.3) -> PolicyTable:
    """A table whose level is the state (one learner), or ``state + learner * n_states`` (a random LAM)."""
    s = grid.n_states
    learner = torch.arange(s) + s * torch.arange(n_learners).unsqueeze(-1)  # [L, S]
    return PolicyTable(grid=grid, dtype=dtype, levels_kw=torch.arange(s * n_learners, dtype=dtype),
                       learner_levels=learner, egu_level=learner[0] if n_learners == 1 else None,
                       lam="maximum" if n_learners == 1 else "random", threshold=threshold, seed=seed,
                       learners=("exd",) * n_learners, source="test", run=0)


@checks("experiments.export.policy.table_csv")
@pytest.mark.parametrize("grid", GRIDS, ids=grid_ids)
def test_csv_rows_are_in_the_state_order(grid):
    """Each row's bin centres index back to the row's state, which is its executed level."""
    rows = [line.split(",") for line in table_csv(_table(grid, torch.float32, 1)).splitlines()]
    head, rows = rows[0], rows[1:]
    col = lambda name: np.array([float(r[head.index(name)]) for r in rows])  # noqa: E731
    centre = lambda name, unit="": (col(f"{name}_from{unit}") + col(f"{name}_to{unit}")) / 2  # noqa: E731
    soc = centre("soc" if grid.soc_feature == "soc" else "soc_deviation")
    s = {"power_demand_kw": centre("power_demand", "_kw"), "soc": soc, "soc_reference": np.zeros(len(rows)),
         "progress": centre("progress") if grid.time_bins > 1 else np.zeros(len(rows))}
    assert col("state").tolist() == col("egu_level").tolist() == index_of(grid, s).tolist() == list(range(len(rows)))


# ---- C text -------------------------------------------------------------------------------------------------

HARNESS = """#include <stddef.h>
#include "policy.h"

void levels(size_t n, const double *p, const double *s, const double *r, const double *g, const uint32_t *step,
            int32_t *out) {
    for (size_t i = 0; i < n; i++) out[i] = ems_policy_level(p[i], s[i], r[i], g[i], step[i]);
}
#if EMS_LAM_RANDOM
void mix32(size_t n, const uint32_t *x, uint32_t *out) { for (size_t i = 0; i < n; i++) out[i] = ems_mix32(x[i]); }
void lam_y(size_t n, const uint32_t *step, double *out) { for (size_t i = 0; i < n; i++) out[i] = ems_lam_y(step[i]); }
#endif
"""


def compile_library(folder: Path, source: str, include: Path, name: str) -> ctypes.CDLL:
    """``source`` built by cc as C99 (warnings are errors, no contraction) into a shared library, loaded."""
    path, lib = folder / f"{name}.c", folder / f"{name}.so"
    path.write_text(source)
    subprocess.run([CC, "-std=c99", "-O2", "-Wall", "-Wextra", "-Werror", "-ffp-contract=off", "-shared", "-fPIC",
                    "-pthread", "-I", str(include), "-o", str(lib), str(path), "-lm"], check=True, capture_output=True)
    return ctypes.CDLL(str(lib))


def call(fn, n: int, *arrays: np.ndarray, out_dtype) -> np.ndarray:
    """``fn(n, *arrays, out)`` on C-contiguous copies; returns ``out``."""
    out = np.zeros(n, dtype=out_dtype)
    args = [np.ascontiguousarray(a) for a in arrays]
    fn(ctypes.c_size_t(n), *(a.ctypes.data_as(ctypes.c_void_p) for a in args), out.ctypes.data_as(ctypes.c_void_p))
    return out


@needs_cc
@checks(f"{HEADER}:ems_policy_level", f"{HEADER}:ems_mix32", f"{HEADER}:ems_lam_y")
@pytest.mark.parametrize("n_learners", [1, 2, 3])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64], ids=["float32", "float64"])
@pytest.mark.parametrize("grid", GRIDS[:2], ids=grid_ids)
def test_the_c_header(tmp_path, grid, dtype, n_learners):
    """The state of every input (NaN and infinite ones too), the random LAM's Y at 32-bit steps and the hash."""
    seed = 2**32 - 7
    table = _table(grid, dtype, n_learners, seed=seed)
    (tmp_path / "policy.h").write_text(table_c_header(table, "EMS_TEST_H"))
    lib = compile_library(tmp_path, HARNESS, tmp_path, "harness")
    s = states(grid, 4000, odd=True)
    step = u32(s["soc"].size - U32_EDGES.size).astype(np.uint32)
    got = call(lib.levels, step.size, *(s[k] for k in ("power_demand_kw", "soc", "soc_reference", "progress")), step,
               out_dtype=np.int32)
    state = index_of(grid, s, dtype)
    if n_learners == 1:
        np.testing.assert_array_equal(got, state)
        return
    y = rng.uniform(torch.tensor([seed]), GREEDY_EPISODE, torch.from_numpy(step.astype(np.int64)), rng.Purpose.LAM, 0,
                    dtype=torch.float64)
    np.testing.assert_array_equal(call(lib.lam_y, step.size, step, out_dtype=np.float64), y.numpy())
    b = step.size
    learner = combine(torch.full((b,), int(LamMethod.RANDOM)), torch.arange(n_learners).expand(b, -1),
                      torch.zeros(b, n_learners), egu_levels_kw(n_learners), torch.full((b, n_learners), 0.5),
                      torch.full((b,), table.threshold, dtype=torch.float64), y).numpy()
    np.testing.assert_array_equal(got, state + learner * grid.n_states)
    x = u32(5000).astype(np.uint32)
    expected = rng.as_uint32(rng.mix32(rng.as_pattern(torch.from_numpy(x.astype(np.int64))))).numpy()
    np.testing.assert_array_equal(call(lib.mix32, x.size, x, out_dtype=np.uint32), expected)
