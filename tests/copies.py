"""The registry of the copies of the counter hash and of the state index that are not kernel twins, and the
inputs their tests (``tests/test_copies.py``, ``tests/test_copies_compiled.py``) draw.

The kernel's twins are ``tests/test_twins.py``'s (``agents.fused.TWINS``). The copies here live in other
languages or serve other speeds: a Python-int hash, the single-vehicle policy, the CSV and C header of ``ems
export``, its ONNX graph, the DQN kernel's inputs and the C reference of ``benchmarks/``. :data:`COPIES` names
each one, its language, its original and how each names the other; each test marks with :func:`checks` the
copies it compares with their originals.
"""

from __future__ import annotations

import ctypes
import math
import shutil
import subprocess
import zlib
from pathlib import Path
from typing import Callable, NamedTuple

import numpy as np
import pytest
import torch

from agents import rng
from envs.spaces import StateGrid
from experiments.export.policy import PolicyTable, table_c_header

ROOT = Path(__file__).resolve().parents[1]
C_REFERENCE = ROOT / "benchmarks" / "c_reference" / "tabular_step.c"
CC = shutil.which("cc")
HEADER = "experiments.export.policy.table_c_header"


def _header_text() -> str:
    """A random-LAM header, which holds all three of the header's copies."""
    return table_c_header(identity_table(StateGrid(), torch.float32, 2), "EMS_TEST_H")


class Copy(NamedTuple):
    """One copy: its language, its original (a dotted name) and the file that holds its code. ``text()`` is the
    copy's docstring or source, which names the original as ``names_original``; the original's docstring names
    the copy as ``named_as``."""

    language: str
    original: str
    file: str
    text: Callable[[], str]
    names_original: str
    named_as: str


def _doc(dotted: str) -> Callable[[], str]:
    return lambda: resolve(dotted).__doc__ or ""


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
    **{f"benchmarks/c_reference/tabular_step.c:{name}": Copy(
        "C reference", original, "benchmarks/c_reference/tabular_step.c", _c_reference_text, f"/* {original} */",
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


def resolve(dotted: str):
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


# ---- inputs ---------------------------------------------------------------------------------------------------

GEN = np.random.default_rng(27)


@pytest.fixture(autouse=True)
def seeded(request):
    """Each test's draws from its own seed (its name), whatever ran before it."""
    global GEN
    GEN = np.random.default_rng(zlib.crc32(request.node.name.encode()))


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
         StateGrid(power_bins=13, soc_bins=9, power_max_kw=86.2, soc_min=0.28, soc_max=0.71),
         StateGrid(power_bins=29, soc_bins=23, power_min_kw=30.0, power_max_kw=47.3),
         StateGrid(power_bins=11, soc_bins=2, power_min_kw=-12.5, power_max_kw=240.5, soc_feature="deviation",
                   deviation_range=0.37, time_bins=6)]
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


def states(grid: StateGrid, n: int = 4000, odd: bool = False, far=tuple(FAR)) -> dict[str, np.ndarray]:
    """``n`` float64 states drawn from each axis's probes, ``far`` values and (``odd``) NaN and infinities; on the
    deviation axis ``soc - soc_reference`` is the probe."""
    extra = list(far) + (ODD if odd else [])
    p = GEN.choice(probes(grid.power_min_kw, grid.power_max_kw, grid.power_bins) + extra, n)
    x = GEN.choice(probes(*grid.soc_axis, grid.soc_bins) + extra, n)
    ref = GEN.uniform(0.1, 0.9, n) if grid.soc_feature == "deviation" else np.zeros(n)
    progress = GEN.choice(probes(0.0, 1.0, grid.time_bins) + [-1e30, 1e30], n)
    return {"power_demand_kw": p, "soc": x + ref, "soc_reference": ref, "progress": progress}


def index_of(grid: StateGrid, s: dict, dtype=torch.float32) -> np.ndarray:
    """The original: :meth:`StateGrid.index` of the states, binned in ``dtype`` as the policies bin them."""
    t = [torch.from_numpy(s[k]).to(dtype) for k in ("power_demand_kw", "soc", "soc_reference", "progress")]
    return grid.index(*t).numpy()


def chain(seed, episode, step, purpose, lane) -> np.ndarray:
    """The original chain, :func:`agents.rng.hash_keys`, as plain 32-bit values (one call per purpose)."""
    out = np.zeros(seed.size, dtype=np.int64)
    for p in np.unique(purpose):
        at = purpose == p
        t = [torch.from_numpy(a[at]) for a in (seed, episode, step, lane)]
        out[at] = rng.as_uint32(rng.hash_keys(t[0], t[1], t[2], int(p), t[3])).numpy()
    return out


def identity_table(grid: StateGrid, dtype: torch.dtype, n_learners: int, seed: int = 5,
                   threshold: float = 0.3) -> PolicyTable:
    """A table whose level is the state (one learner), or ``state + learner * n_states`` (a random LAM)."""
    s = grid.n_states
    learner = torch.arange(s) + s * torch.arange(n_learners).unsqueeze(-1)  # [L, S]
    return PolicyTable(grid=grid, dtype=dtype, levels_kw=torch.arange(s * n_learners, dtype=dtype),
                       learner_levels=learner, egu_level=learner[0] if n_learners == 1 else None,
                       lam="maximum" if n_learners == 1 else "random", threshold=threshold, seed=seed,
                       learners=("exd",) * n_learners, source="test", run=0)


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
