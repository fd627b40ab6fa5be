"""One vehicle's powertrain step in float64 scalars: the twin of :meth:`ems.physics.Powertrain.step` in float64
that the fused DP engine (:mod:`ems.dp`), its replay (:mod:`ems.dp_replay`) and the scalar simulator
(:mod:`ems.scalar_loop`) share, compiled by Numba there (or run as plain Python by the simulator).

Plain Python in the subset Numba compiles; this module imports no Numba. Each function is its original's
operations in the same order in float64 (no fastmath), so on finite inputs the results equal a float64
:class:`~ems.physics.Powertrain`'s, but for one: torch's float64 ``sqrt`` on the CPU (MKL's ``vdSqrt``) is not
always correctly rounded, so the cell current can differ from the original's in the last bit (about 1 % of
steps; ``tests/test_simulate_scalar.py``). The constants come in one float64 vector (:func:`constants64`, the
DP kernels' layout); ``cell`` holds the cell's discharge and charge current limits (A).
"""

from __future__ import annotations

import math

import numpy as np

# indices into constants64's vector
(C_GUARD_KW, C_EGU_MAX_KW, C_INV_SCALE, C_SCALE, C_DT_S, C_CAP_AS, C_B2, C_B1, C_B0_KW, C_SOC_MIN, C_SOC_STEP,
 C_UNMET_COST, C_INFEASIBLE, C_GRID_N, C_SPLIT, C_SOC_REF, C_EXTRAP_KJ) = range(17)


def constants64(powertrain, soc_min: float = 0.0, soc_step: float = 1.0, unmet_cost: float = 0.0,
                infeasible: float = 0.0, n: int = 0, split: int = -1, extrap_kJ: float = 0.0) -> np.ndarray:
    """The float64 constants of the twins from a :class:`~ems.physics.Powertrain`; the DP grid's fields
    (``soc_min`` .. ``split``, ``extrap_kJ``: the bound of :func:`ems.dp._interp`'s extrapolation per grid cell) are read
    by the DP kernels only."""
    p = powertrain.params
    return np.array([p.supervisor.guard_power_kw, p.egu.max_power_kw, 1000.0 / p.battery.n_cells,
                     p.battery.n_cells / 1000.0, p.vehicle.dt_s, powertrain.cell_capacity_As, p.egu.fuel_b2_per_kw,
                     p.egu.fuel_b1, p.egu.fuel_b0_kw, soc_min, soc_step, unmet_cost, infeasible, n, split,
                     p.supervisor.soc_ref, extrap_kJ], dtype=np.float64)


def cell_limits64(params) -> np.ndarray:
    """The cell's largest discharge and charge currents (A), float64."""
    bat = params.battery
    return np.array([bat.max_discharge_c_rate * bat.cell_capacity_Ah, bat.max_charge_c_rate * bat.cell_capacity_Ah],
                    dtype=np.float64)


def point_tables64(soc, ocv_pts, res_pts, cell, c, out):
    """Cell voltage and resistance, pack power limits and the guard at one SoC into ``out[0..5]`` (as
    :meth:`ems.physics.Powertrain.cell_tables`, :meth:`~ems.physics.Powertrain.pack_power_limits_kw` and the guard
    of :meth:`~ems.physics.Powertrain.step`, operation for operation in float64)."""
    m = len(ocv_pts) - 1
    x = min(max(soc, 0.0), 1.0) * m
    fi = min(math.floor(x), m - 1.0)
    f = x - fi
    i = int(fi)
    ocv = ocv_pts[i] + f * (ocv_pts[i + 1] - ocv_pts[i])
    res = res_pts[i] + f * (res_pts[i + 1] - res_pts[i])
    dt, cap, scale = c[4], c[5], c[3]
    i_dis = min((max(soc, 0.0) * cap) / dt, cell[0])
    i_dis = min(i_dis, ocv / (2.0 * res))
    i_chg = min((max(1.0 - soc, 0.0) * cap) / dt, cell[1])
    out[0], out[1] = soc, ocv
    out[2] = res
    out[3] = (ocv * i_dis - (res * i_dis) * i_dis) * scale
    out[4] = (ocv * i_chg + (res * i_chg) * i_chg) * scale
    out[5] = 1.0 if soc < c[15] else 0.0


def flow64(g, command, d, soc, ocv, res, p_dis, p_chg, c):
    """One step of :meth:`ems.physics.Powertrain.step` from ``soc`` at demand ``d`` (kW) and EGU command (kW),
    given the step's guard ``g`` (1.0 / 0.0), cell tables and pack limits (:func:`point_tables64`):
    ``(soc_next, egu_request, egu, fuel, chem, batt_loss, current, unmet, surplus)``, powers in kW."""
    guard_kw, egu_max, inv_scale, scale, dt, cap = c[0], c[1], c[2], c[3], c[4], c[5]
    b2, b1, b0 = c[6], c[7], c[8]
    egu_req = command * (1.0 - g) + g * guard_kw
    egu_req = min(max(egu_req, 0.0), egu_max)
    batt_req = d - egu_req
    batt = min(max(batt_req, -p_chg), p_dis)
    unmet = max(batt_req - p_dis, 0.0)
    surplus = max(-p_chg - batt_req, 0.0)
    egu = egu_req - surplus
    p_cell = batt * inv_scale
    disc = max(ocv * ocv - (4.0 * res) * p_cell, 0.0)
    current = (2.0 * p_cell) / (ocv + math.sqrt(disc))
    soc_next = min(max(soc - (current * dt) / cap, 0.0), 1.0)
    chem = (ocv * current) * scale
    loss = ((res * current) * current) * scale
    fuel = ((b2 * egu + b1) * egu + b0) if egu > 0.0 else 0.0
    return soc_next, egu_req, egu, fuel, chem, loss, current, unmet, surplus
