"""The scalar simulator: whole cycles of the rules, ECMS and DP replays in float64 scalars, one vehicle at a time.

:func:`ems.simulate.simulate` takes this path on the CPU in float64 for a controller with a scalar twin
(``scalar_twin()``, :class:`~ems.controllers.ScalarTwin`); everything else stays on the torch path. The loop
(:func:`ems.scalar_loop.run_cycles`) is the controller's decision, the step
(:func:`ems.physics_scalar64.flow64`) and the terms of :meth:`ems.metrics.MetricAccumulator.add` summed in time
order as the torch path sums them. It runs compiled (:mod:`ems.scalar_kernel`) unless the run is short enough to
be done as plain Python before Numba could load (:data:`INTERPRETED_STEPS`).
"""

from __future__ import annotations

import sys
from typing import NamedTuple

import numpy as np
import torch

from ems import scalar_loop
from ems.controllers import ScalarTwin
from ems.metrics import N_SUMS
from ems.physics import Powertrain
from ems.physics_scalar import REF_CLOCK, REF_MODES
from ems.physics_scalar64 import cell_limits64, constants64
from ems.scalar_loop import KINDS, TRACE_COLUMNS, WATCHED

__all__ = ["INTERPRETED_STEPS", "KINDS", "ScalarRun", "TRACE_COLUMNS", "WATCHED", "run", "twin_for"]

INTERPRETED_STEPS = 30_000
"""Vehicle steps (an ECMS step counted 5 times) up to which a run goes interpreted while the kernel is not loaded
in this process: about 20 us a rule step, 100 us an ECMS one, against a second or two for Numba to load the
compiled loop (both measured on 2 shared cores)."""


class ScalarRun(NamedTuple):
    """What the loop hands back for ``B`` vehicles."""

    sums: np.ndarray  # [9, B] float64, ems.metrics.METRIC_SUMS
    soc_end: np.ndarray  # [B]
    traces: np.ndarray | None  # [T, B, 14] float64 in TRACE_COLUMNS order (flags 1.0 / 0.0)
    bad: np.ndarray  # [B, 2] int64: the first non-finite (step, WATCHED index) of each vehicle, (-1, -1) if none
    compiled: bool


def twin_for(controller, params, batch: int) -> ScalarTwin | None:
    """The controller's scalar twin when this path can run it for ``batch`` vehicles under ``params``, else None."""
    make = getattr(controller, "scalar_twin", None)
    twin = make() if callable(make) else None
    if twin is None or twin.kind not in KINDS:
        return None
    if twin.tractor is not None and twin.tractor != params:
        return None
    rows = twin.params.shape[0] if isinstance(twin.params, torch.Tensor) else 1
    return twin if rows in (1, batch) else None


def run(twin: ScalarTwin, powertrain: Powertrain, demand_kw: np.ndarray, progress: np.ndarray, soc0: np.ndarray,
        record_traces: bool, compiled: bool | None = None) -> ScalarRun:
    """Every vehicle from its ``soc0`` over the cycle of ``demand_kw`` (kW per step; ``progress``: the fraction of
    the cycle done at each step, for the SoC reference). ``compiled`` None: by :data:`INTERPRETED_STEPS`."""
    p = powertrain.params
    cp = twin.params.detach().cpu().double().numpy() if isinstance(twin.params, torch.Tensor) else twin.params
    cp = np.atleast_2d(np.asarray(cp, dtype=np.float64))
    if twin.kind == "dp":
        from ems.dp_replay import lookahead_args

        history, levels, ocv_pts, res_pts, cell, c = lookahead_args(twin.source)
    else:
        history = (np.stack([t.detach().cpu().double().numpy() for t in twin.source]) if twin.kind == "ecms-budget"
                   else np.zeros((2, 1)))
        levels = np.zeros(1) if twin.levels_kw is None else twin.levels_kw.detach().to("cpu", torch.float64).numpy()
        ocv, res = powertrain.cell_table_points()
        ocv_pts, res_pts, cell, c = ocv.cpu().numpy(), res.cpu().numpy(), cell_limits64(p), constants64(powertrain)
    b, n_steps = soc0.shape[0], demand_kw.shape[0]
    if compiled is None:
        work = b * n_steps * (5 if twin.kind.startswith("ecms") else 1)
        compiled = twin.kind == "dp" or work > INTERPRETED_STEPS or "ems.scalar_kernel" in sys.modules
    elif not compiled and twin.kind == "dp":
        raise ValueError("the DP replay runs compiled only")
    width = len(TRACE_COLUMNS)
    inputs = (KINDS.index(twin.kind), cp, levels, history, demand_kw, progress,
              REF_MODES.get(p.reward.soc_reference, REF_CLOCK), soc0, ocv_pts, res_pts, cell, c)
    if compiled:
        from ems import scalar_kernel
        from ems.jit import compile_notice

        sums, soc_end = np.zeros((b, N_SUMS)), np.zeros(b)
        trace = np.zeros((n_steps, b, width) if record_traces else (1, 1, width))
        bad = np.full((b, 2), -1, dtype=np.int64)
        args = tuple(np.ascontiguousarray(x, dtype=np.float64) if isinstance(x, np.ndarray) else x for x in inputs)
        with compile_notice("the scalar simulator", scalar_kernel.run_cycles):
            scalar_kernel.run_cycles(*args, sums, soc_end, trace, record_traces, bad, np.empty(6), np.empty(6))
    else:  # Python floats and lists: several times faster interpreted than NumPy scalars
        sums, soc_end = [[0.0] * N_SUMS for _ in range(b)], [0.0] * b
        trace = [[[0.0] * width for _ in range(b)] for _ in range(n_steps)] if record_traces else []
        bad = [[-1, -1] for _ in range(b)]
        args = tuple(x.tolist() if isinstance(x, np.ndarray) else x for x in inputs)
        scalar_loop.run_cycles(*args, sums, soc_end, trace, record_traces, bad, [0.0] * 6, [0.0] * 6)
    return ScalarRun(sums=np.array(sums, dtype=np.float64).T.copy(), soc_end=np.array(soc_end, dtype=np.float64),
                     traces=np.array(trace, dtype=np.float64) if record_traces else None,
                     bad=np.array(bad, dtype=np.int64), compiled=compiled)
