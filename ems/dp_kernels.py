"""The fused DP engine's Numba kernels (:mod:`ems.dp` solves with them, :mod:`ems.dp_replay` replays with their
transition): one grid point's step and stage cost, the cost-to-go read, and the backward recursion."""

from __future__ import annotations

import numpy as np

from ems import physics_scalar64
from ems.jit import numba as nb
from ems.jit import stamp_dependencies

INFEASIBLE = 1e15  # cost-to-go of an infeasible state (finite, so interpolation never makes NaN)
UNMET_PENALTY_KJ_PER_KW = 1e6  # the constrained modes: unmet demand only where every action leaves some unmet


_flow64 = nb.njit(inline="always")(physics_scalar64.flow64)


@nb.njit(inline="always")
def _transition(i, level, d, grid, ocv, res, p_dis, p_chg, guard, c):
    """Stage cost (kJ), next-SoC interpolation point ``(inside, k, f)``, the next SoC and the unmet demand of one
    grid point and action: the step of :func:`ems.physics_scalar64.flow64` (:meth:`ems.physics.Powertrain.step`
    in float64) and :func:`ems.dp._interp` in the same order."""
    dt, s_min, s_step, unmet_pen, n = c[4], c[9], c[10], c[11], c[13]
    soc_next, _, _, fuel, chem, _, _, unmet, _ = _flow64(guard[i], level, d, grid[i], ocv[i], res[i], p_dis[i],
                                                         p_chg[i], c)
    stage = (fuel + chem) * dt + unmet_pen * unmet
    x = (soc_next - s_min) / s_step
    inside = x >= -1e-9 and x <= n - 1.0 + 1e-9
    x = min(max(x, 0.0), n - 1.0)
    k = min(np.floor(x), n - 2.0)
    split = c[14]
    if split >= 0.0:  # each side of the guard's threshold from its own points (_interp)
        k = min(k, split - 2.0) if soc_next < c[15] else min(max(k, split), n - 2.0)
    return stage, inside, np.int64(k), x - k, soc_next, unmet


@nb.njit(inline="always")
def _read(j, k, f, infeasible, strict, c):
    """``j`` at the interpolation point ``(k, f)``, as :func:`_interp`; ``strict`` (the split grid of the charged
    mode): an extrapolation is held within ``c[16]`` kJ per cell of the cell's values, and a point next to an
    infeasible one is infeasible."""
    lo = j[k]
    hi = j[k + 1]
    v = lo + f * (hi - lo)
    if strict:
        if f < 0.0 or f > 1.0:  # the extrapolation's bound (_interp)
            e = max(f - 1.0, -f) * c[16]
            v = min(max(v, min(lo, hi) - e), max(lo, hi) + e)
        if max(lo, hi) >= infeasible:
            v = infeasible
    return v


@nb.njit(parallel=True, cache=True, nogil=True)
def _tabulate(d, grid, ocv, res, p_dis, p_chg, guard, levels, c, stage, inside, k, f):
    """:func:`_transition` of every grid point and action at demand ``d``, for the steps that share it."""
    for i in nb.prange(grid.shape[0]):
        for a in range(levels.shape[0]):
            stage[i, a], inside[i, a], k[i, a], f[i, a], _, _ = _transition(i, levels[a], d, grid, ocv, res, p_dis,
                                                                         p_chg, guard, c)


@nb.njit(parallel=True, cache=True, nogil=True)
def _backward_kernel(j, policy, hist, record, demand, start, stop, grid, ocv, res, p_dis, p_chg, guard, levels, c, d_tab,
                     stage_tab, inside_tab, k_tab, f_tab):
    """Stages ``stop - 1`` down to ``start`` of the recursion, in place on the cost-to-go ``j`` [N] (and, when
    ``record``, into ``hist[t]``).

    Twin of the torch engine's loop in :func:`solve` (which steps with :meth:`ems.physics.Powertrain.step`
    and interpolates with :func:`_interp`): the same float64 operations in the same order. Steps whose
    demand is ``d_tab`` (zero, about half of a towing cycle's steps) read their transitions from the
    ``*_tab`` tables made by :func:`_tabulate` instead of recomputing them."""
    infeasible = c[12]
    strict = c[14] >= 0.0
    n = grid.shape[0]
    n_act = levels.shape[0]
    j_new = np.empty_like(j)
    for t in range(stop - 1, start - 1, -1):
        d = demand[t]
        tabulated = d == d_tab
        for i in nb.prange(n):
            best = np.inf
            arg = 0
            # under the SoC guard every action runs the guard's power: all totals are equal and the first wins
            n_a = 1 if guard[i] == 1.0 else n_act
            if tabulated:
                for a in range(n_a):
                    k = k_tab[i, a]
                    v = _read(j, k, f_tab[i, a], infeasible, strict, c) if inside_tab[i, a] else infeasible
                    total = stage_tab[i, a] + v
                    if total < best:  # the first minimum, as torch's min(dim)
                        best = total
                        arg = a
            else:
                for a in range(n_a):
                    stage, inside, k, f, _, _ = _transition(i, levels[a], d, grid, ocv, res, p_dis, p_chg, guard, c)
                    v = _read(j, k, f, infeasible, strict, c) if inside else infeasible
                    total = stage + v
                    if total < best:
                        best = total
                        arg = a
            j_new[i] = min(best, infeasible)
            policy[t, i] = arg
        j[:] = j_new
        if record:
            hist[t, :] = j_new


stamp_dependencies((_tabulate, _backward_kernel), (physics_scalar64,))
