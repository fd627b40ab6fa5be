"""The scalar simulator's loop: whole cycles, one vehicle at a time, in float64 scalars.

Plain Python in the subset Numba compiles (this module imports no Numba): :mod:`ems.scalar_kernel` compiles
:func:`run_cycles` for batches and long runs, and :mod:`ems.simulate_scalar` runs it as it is for a short
single-vehicle run, where it is done before Numba could load. Both read the same operations, so they give the
same numbers. Inputs are indexable sequences (NumPy arrays compiled; lists or arrays interpreted).
"""

from __future__ import annotations

import math

from ems.physics_scalar import REF_BUDGET, REF_CONSTANT
from ems.physics_scalar64 import flow64, point_tables64

KINDS = ("constant", "thermostat", "follower", "ecms", "ecms-adaptive", "dp", "ecms-budget")
TRACE_COLUMNS = ("soc", "power_demand_kw", "egu_command_kw", "egu_power_kw", "batt_power_kw", "engine_loss_kw",
                 "batt_loss_kw", "fuel_power_kw", "unmet_demand_kw", "guard_active", "batt_chem_power_kw",
                 "batt_cell_current_a", "egu_surplus_kw", "flagged")
WATCHED = ("the controller's EGU command", "soc", "fuel power")  # as the torch path's FiniteWatch names them


def lookahead_choice(soc, d, row, levels, ocv_pts, res_pts, cell, c, tab):
    """Stand-in for :func:`ems.dp_replay.lookahead_choice`, which exists compiled only: the kernel calls that one,
    and the interpreted loop never runs a DP replay."""
    raise NotImplementedError("the DP replay runs compiled (ems.scalar_kernel)")


def _budget_factor(q, table, soc, t_s, dt, demand_kJ, peak_kJ, ocv_pts, res_pts, cell, c, tab):
    """The budget ECMS's factor at ``soc`` and time ``t_s`` (s), ``demand_kJ`` asked so far and ``peak_kJ`` of it above
    the EGU's full power: twin of :meth:`ems.ecms_budget.BudgetECMSController.__call__` (``q``: duration, prior, tau,
    safety, penalty, SoC_ref, cells, cell Ah, planned demand in kJ or 0 for none, planned demand above the EGU's
    power in kJ or -1 for none, peak reserve, the EGU's full power) with :func:`ems.ecms_budget.usable_energy_kJ` and
    its table's interpolation, operation for operation."""
    if q[8] > 0.0:  # the planned rule: the plan less the demand so far, at least one step at the prior rate
        left = max(q[8] - demand_kJ, q[1] * dt)
    else:
        rate = (q[1] * q[2] + demand_kJ) / (q[2] + t_s)
        left = rate * max(q[0] - t_s, dt)
    ref = q[5]
    point_tables64((soc + ref) / 2, ocv_pts, res_pts, cell, c, tab)
    usable = (soc - ref) * q[6] * q[7] * 3.6 * tab[1]
    if q[9] >= 0.0:  # the pack's reserve for the planned demand above the EGU's power still to come
        usable = usable - q[10] * max(q[9] - peak_kJ, 0.0)
    share = q[3] * usable / left
    xs, ys = table[0], table[1]
    n = len(xs)
    x = min(max(share, xs[0]), xs[n - 1])
    i = 0
    while i < n and xs[i] < x:  # searchsorted, left side
        i += 1
    i = min(max(i, 1), n - 1)
    x0, x1, y0, y1 = xs[i - 1], xs[i], ys[i - 1], ys[i]
    w = min(max((x - x0) / max(x1 - x0, 1e-12), 0.0), 1.0)
    return y0 + w * (y1 - y0)


def run_cycles(kind, cp, levels, history, demand, progress, ref_mode, soc0, ocv_pts, res_pts, cell, c, sums,
               soc_end, trace, record, bad, tab, scratch):
    """The cycle ``demand`` (kW per step) for each vehicle ``b`` from ``soc0[b]``: the decision of controller
    ``kind`` (index into :data:`KINDS`; parameters ``cp[b]``, or ``cp[0]`` for all), the step
    (:func:`~ems.physics_scalar64.flow64`), the running sums ``sums[b]`` of :data:`ems.metrics.METRIC_SUMS` in time
    order, the end SoC, the first non-finite ``(step, WATCHED index)`` into ``bad[b]`` and, when ``record``, the
    step's :data:`TRACE_COLUMNS` into ``trace[t][b]``. The decisions are the twins of the ``__call__`` of
    :mod:`ems.controllers`' rules, :class:`ems.ecms.ECMSController`, its adaptive form (SoC reference from
    ``progress`` by ``ref_mode``, :data:`ems.physics_scalar.REF_MODES`), :class:`ems.dp_replay.DPController` (``history``: its
    cost-to-go) and :class:`ems.ecms_budget.BudgetECMSController` (``history``: its calibration table, the shares
    ascending and their factors). ``tab`` and ``scratch`` are two work sequences of 6 floats."""
    n_steps = len(demand)
    dt, target = c[4], c[15]
    last = len(history) - 2
    for b in range(len(soc0)):
        q = cp[b] if len(cp) > 1 else cp[0]
        soc = soc0[b]
        on = False
        demand_kJ = 0.0  # the budget ECMS's demand so far
        peak_kJ = 0.0  # and its part above the EGU's full power
        row = sums[b]
        for t in range(n_steps):
            d = demand[t]
            if kind == 0:
                command = q[0]
            elif kind == 1:  # thermostat: on below low, off above high, unchanged between
                if soc < q[0]:
                    on = True
                if soc > q[1]:
                    on = False
                command = q[2] if on else 0.0
            elif kind == 2:  # power follower
                peak = d > q[4]
                if soc < q[0] or peak:
                    on = True
                if soc > q[1] and not peak:
                    on = False
                follow = min(max(d + q[3], q[2]), q[5])
                command = follow if on else 0.0
            elif kind == 5:  # DP replay by lookahead on the cost-to-go
                command = levels[lookahead_choice(soc, d, history[min(t, last) + 1], levels, ocv_pts, res_pts, cell,
                                                  c, scratch)[0]]
            else:  # ECMS: the first level minimizing fuel + s * chemical power + a penalty on unmet demand
                if kind == 3:
                    s, penalty = q[0], q[1]
                elif kind == 6:  # budget: the factor at which the pack's share of the demand left is the usable one
                    s, penalty = _budget_factor(q, history, soc, t * dt, dt, demand_kJ, peak_kJ, ocv_pts, res_pts,
                                                cell, c, scratch), q[4]
                    demand_kJ += d * dt
                    peak_kJ += max(d - q[11], 0.0) * dt
                else:
                    if ref_mode == REF_CONSTANT:
                        ref = target
                    elif ref_mode == REF_BUDGET:
                        ref = target + progress[t]
                    else:
                        ref = soc0[b] + (target - soc0[b]) * progress[t]
                    s, penalty = q[0] + q[1] * (ref - soc), q[2]
                point_tables64(soc, ocv_pts, res_pts, cell, c, tab)
                best = math.inf
                arg = 0
                for a in range(len(levels)):
                    _, _, _, fuel, chem, _, _, unmet, _ = flow64(tab[5], levels[a], d, soc, tab[1], tab[2], tab[3],
                                                                 tab[4], c)
                    cost = (fuel + s * chem) + penalty * unmet
                    if cost < best:
                        best = cost
                        arg = a
                command = levels[arg]
            point_tables64(soc, ocv_pts, res_pts, cell, c, tab)
            g = tab[5]
            soc_next, _, egu, fuel, chem, loss, current, unmet, surplus = flow64(g, command, d, soc, tab[1], tab[2],
                                                                                 tab[3], tab[4], c)
            flagged = 1.0 if unmet + surplus > 0.0 else 0.0
            row[0] += fuel * dt
            row[1] += chem * dt
            row[2] += (d - unmet) * dt
            row[3] += unmet * dt
            row[4] += surplus * dt
            row[5] += (fuel - egu) * dt
            row[6] += loss * dt
            row[7] += g
            row[8] += flagged
            if bad[b][0] < 0:  # the first quantity of the first step that is not finite (FiniteWatch's order)
                k = (0 if not math.isfinite(command) else 1 if not math.isfinite(soc_next)
                     else 2 if not math.isfinite(fuel) else -1)
                if k >= 0:
                    bad[b][0] = t
                    bad[b][1] = k
            if record:
                out = trace[t][b]
                out[0], out[1], out[2], out[3], out[4] = soc, d, command, egu, chem - loss
                out[5], out[6], out[7], out[8], out[9] = fuel - egu, loss, fuel, unmet, g
                out[10], out[11], out[12], out[13] = chem, current, surplus, flagged
            soc = soc_next
        soc_end[b] = soc
