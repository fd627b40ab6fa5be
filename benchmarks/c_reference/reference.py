"""Build and run the C reference of the tabular training step (``tabular_step.c``) through ctypes.

:func:`build` compiles the C file with ``cc`` into a temporary folder as a shared library, once per process.
:class:`CReference` takes the fused kernel's own inputs (an ``agents.fused.KernelBatch``: the cycle's demand
and progress, the run seeds and schedules, the LAM tables, the physics and grid constants and the cell
tables), copies the Q-tables, and runs the batch's episodes on the copy. ``ems bench`` times it beside the
kernel in one process (``experiments.speed.bench``).
"""

from __future__ import annotations

import ctypes
import functools
import os
import shutil
import subprocess
import tempfile
from pathlib import Path

import numpy as np

SOURCE = Path(__file__).resolve().with_name("tabular_step.c")
# tried in order: optimised for the host's instruction set (as Numba compiles the kernel), then the generic
# target; contraction off in both, so that no multiply and add fuse (Numba does not fuse them either)
FLAG_SETS = (("-O3", "-march=native", "-ffp-contract=off"), ("-O2", "-ffp-contract=off"))
N_SUMS = 9
# the constants' names in the order of the C enums; checked against the modules that define the layouts
PHYSICS_NAMES = ("K_SOC_REF", "K_GUARD_KW", "K_EGU_MAX_KW", "K_IDIS_MAX_A", "K_ICHG_MAX_A", "K_CAP_AS", "K_DT_S",
                 "K_SCALE", "K_INV_SCALE", "K_B2", "K_B1", "K_B0_KW", "K_R_INI_KW", "K_MU_SOC_KW", "K_UNMET_PENALTY",
                 "K_GRID_N", "K_PRICED", "K_EQ_S0", "K_EQ_K", "K_REF_MODE")
GRID_NAMES = ("G_P_MIN", "G_P_SCALE", "G_S_MIN", "G_S_SCALE", "G_DEVIATION", "G_TIME_BINS")
MAX_LEARNERS = 8


class Unavailable(RuntimeError):
    """The C reference cannot run here (no C compiler, a failed build, a changed constants layout)."""


_P = ctypes.c_void_p
_I64 = ctypes.c_int64
_INT = ctypes.c_int


class _Batch(ctypes.Structure):
    """The ``Batch`` struct of ``tabular_step.c``, field for field."""

    _fields_ = [
        ("n_runs", _I64), ("n_learners", _I64), ("n_states", _I64), ("n_actions", _I64), ("n_steps", _I64),
        ("q", _P), ("demand_kw", _P), ("progress", _P), ("soc_drop", _P), ("seeds", _P), ("soc0", _P), ("gamma", _P),
        ("lam_method", _P), ("threshold", _P), ("theta", _P), ("lr", _P), ("episode", _I64), ("levels_kw", _P),
        ("physics", _P), ("grid", _P), ("ocv_V", _P), ("res_ohm", _P), ("power_bins", _I64), ("soc_bins", _I64),
        ("guard_action", _I64), ("explore", _INT), ("learn", _INT), ("literal", _INT), ("lam_table", _P),
        ("lam_table_cols", _I64), ("out_sums", _P), ("out_soc_end", _P), ("out_reward", _P), ("out_bad", _P),
        ("bad_offset", _I64),
    ]


def check_layouts() -> None:
    """Raise :class:`Unavailable` when the kernel's constants no longer have the layout the C file reads."""
    from ems import physics_scalar
    from envs import spaces

    for module, names, size in ((physics_scalar, PHYSICS_NAMES, "N_CONSTANTS"), (spaces, GRID_NAMES, "N_GRID_CONSTANTS")):
        found = [getattr(module, n, None) for n in names]
        if found != list(range(len(names))) or getattr(module, size, None) != len(names):
            raise Unavailable(f"the constants of {module.__name__} changed layout; update tabular_step.c")


@functools.lru_cache(maxsize=1)
def build() -> tuple[ctypes.CDLL, str]:
    """The compiled library and the compile command (compiler and flags); raises :class:`Unavailable`."""
    cc = os.environ.get("CC") or "cc"
    if shutil.which(cc) is None:
        raise Unavailable(f"no C compiler ({cc!r} is not on PATH)")
    errors = []
    with tempfile.TemporaryDirectory(prefix="ems_c_reference_") as tmp:
        lib_path = Path(tmp) / "tabular_step.so"
        for flags in FLAG_SETS:
            cmd = [cc, *flags, "-shared", "-fPIC", "-pthread", str(SOURCE), "-o", str(lib_path), "-lm"]
            try:
                proc = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
            except (OSError, subprocess.TimeoutExpired) as exc:
                errors.append(f"{' '.join(flags)}: {exc}")
                continue
            if proc.returncode == 0:
                lib = ctypes.CDLL(str(lib_path))  # mapped now, so the folder may go
                break
            errors.append(f"{' '.join(flags)}: {proc.stderr.strip()[-300:]}")
        else:
            raise Unavailable(f"{cc} failed: " + " | ".join(errors))
    lib.tabular_episode.argtypes = [ctypes.POINTER(_Batch), _INT]
    lib.tabular_episode.restype = _INT
    lib.batch_struct_size.restype = _I64
    if lib.batch_struct_size() != ctypes.sizeof(_Batch):
        raise Unavailable("the C struct and its ctypes mirror differ in size")
    return lib, " ".join((Path(cc).name, *flags))


def _ptr(a: np.ndarray, dtype) -> int:
    if a.dtype != dtype or not a.flags.c_contiguous:
        raise ValueError(f"expected a C-contiguous {np.dtype(dtype).name} array, got {a.dtype}")
    return a.ctypes.data


class CReference:
    """The C loop on a copy of one kernel batch's Q-tables (:attr:`q`).

    ``batch``: an ``agents.fused.KernelBatch`` (e.g. ``Trainer.kernel_batch(episode0, n_episodes)``);
    ``threads``: POSIX threads that share the runs (default Numba's thread count, as the kernel uses)."""

    def __init__(self, batch, threads: int | None = None):
        check_layouts()
        self.lib, self.compile_command = build()
        self.threads = int(threads or self.default_threads())
        n_runs, n_learners, n_states, n_actions = batch.q.shape
        if n_learners > MAX_LEARNERS:
            raise ValueError(f"the C reference runs at most {MAX_LEARNERS} learners")
        if batch.cycle_start.shape[0] != 2:
            raise ValueError("the C reference runs one cycle (a batch whose runs drew cycles has several)")
        if n_learners > 1 and not batch.use_table and (batch.lam_method == 2).any():
            raise ValueError("the C reference runs the weighted LAM only through its precomputed table")
        self.batch = batch
        self.q = np.array(batch.q, dtype=np.float32, order="C")  # a copy: the kernel's tables stay untouched
        self.shape = (n_runs, n_learners, n_states, n_actions, batch.demand_kw.shape[0])

    @staticmethod
    def default_threads() -> int:
        """Numba's thread count: the threads the kernel's ``prange`` shares the runs over."""
        from ems.jit import numba

        return int(numba.get_num_threads())

    def run(self, explore: bool = True, learn: bool = True):
        """The batch's episodes (``episode0`` onwards, one per row of ``theta``), in place on :attr:`q`.

        Returns ``(sums [E, R, 9] float64, soc_end [E, R], reward_sum [E, R], bad [R])``, as the kernel's
        outputs: the sums in the order of ``ems.metrics.METRIC_SUMS``, and for each run ``e * T + t`` of the step
        where SoC or reward stopped being finite (the run then stops), or -1."""
        b = self.batch
        n_runs, n_learners, n_states, n_actions, n_steps = self.shape
        n_episodes = b.theta.shape[0]
        sums = np.zeros((n_episodes, n_runs, N_SUMS))
        soc_end = np.zeros((n_episodes, n_runs))
        reward = np.zeros((n_episodes, n_runs))
        bad = np.full(n_runs, -1, dtype=np.int64)
        f32, f64, i64 = np.float32, np.float64, np.int64
        for e in range(n_episodes):
            theta, lr = np.ascontiguousarray(b.theta[e]), np.ascontiguousarray(b.lr[e])
            batch = _Batch(
                n_runs, n_learners, n_states, n_actions, n_steps, _ptr(self.q, f32), _ptr(b.demand_kw, f32),
                _ptr(b.progress, f32), _ptr(b.soc_drop, f32), _ptr(b.seeds, i64), _ptr(b.soc0, f32),
                _ptr(b.gamma, f32), _ptr(b.lam_method, i64), _ptr(b.threshold, f64), _ptr(theta, f64), _ptr(lr, f32),
                b.episode0 + e, _ptr(b.levels_kw, f32), _ptr(b.physics, f32), _ptr(b.grid, f32), _ptr(b.ocv_V, f32),
                _ptr(b.resistance_ohm, f32), b.power_bins, b.soc_bins, b.guard_action, int(explore), int(learn),
                int(b.literal), _ptr(b.lam_table, np.uint8), b.lam_table.shape[1], _ptr(sums[e], f64),
                _ptr(soc_end[e], f64), _ptr(reward[e], f64), _ptr(bad, i64), e * n_steps,
            )
            if self.lib.tabular_episode(ctypes.byref(batch), self.threads) != 0:
                raise ValueError("the C reference refused the batch")
        return sums, soc_end, reward, bad
