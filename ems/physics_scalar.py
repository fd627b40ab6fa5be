"""One vehicle's powertrain step in float32 scalars: the twin of :class:`ems.physics.Powertrain` that the fused
training kernel (``agents.fused``) compiles with Numba.

Plain Python in the subset Numba compiles (this module imports no Numba, so importing it costs nothing).
Each function is its tensor original's operations in the same order and precision, so on finite inputs the
results equal the original's bit for bit; ``tests/test_twins.py`` checks that on random states. The
constants come in one float32 vector (:func:`step_constants`), each cast exactly as torch casts a Python
scalar, and the cell tables as two float32 arrays (:meth:`~ems.physics.Powertrain.cell_table_points`).

=========================================  =====================================
original (:mod:`ems.physics`)              twin (here)
=========================================  =====================================
``Powertrain.cell_tables``                 :func:`cell_tables_scalar`
``Powertrain.pack_power_limits_kw``        :func:`pack_power_limits_scalar`
``Powertrain.fuel_power_kw``               :func:`fuel_power_scalar`
``Powertrain.step``                        :func:`step_scalar`
``Powertrain.reward``                      :func:`reward_scalar`
``Powertrain.soc_reference``               :func:`soc_reference_scalar`
=========================================  =====================================
"""

from __future__ import annotations

import numpy as np

# indices into the float32 vector of step_constants
(K_SOC_REF, K_GUARD_KW, K_EGU_MAX_KW, K_IDIS_MAX_A, K_ICHG_MAX_A, K_CAP_AS, K_DT_S, K_SCALE, K_INV_SCALE, K_B2, K_B1,
 K_B0_KW, K_R_INI_KW, K_MU_SOC_KW, K_UNMET_PENALTY, K_GRID_N, K_PRICED, K_EQ_S0, K_EQ_K, K_REF_MODE) = range(20)
N_CONSTANTS = 20
# K_REF_MODE: the SoC reference's formula: SoC0 towards SoC_ref along its clock (linear, distance, energy), SoC_ref
# throughout (constant), or SoC_ref plus the clock (budget, whose clock is the SoC it holds)
REF_CLOCK, REF_CONSTANT, REF_BUDGET = 0.0, 1.0, 2.0
REF_MODES = {"constant": REF_CONSTANT, "budget": REF_BUDGET}


def step_constants(powertrain) -> np.ndarray:
    """The float32 constants the twins read, from a :class:`~ems.physics.Powertrain` (flags as 1.0 / 0.0)."""
    p = powertrain.params
    bat, egu, sup, rew = p.battery, p.egu, p.supervisor, p.reward
    values = [0.0] * N_CONSTANTS
    values[K_SOC_REF], values[K_GUARD_KW], values[K_EGU_MAX_KW] = sup.soc_ref, sup.guard_power_kw, egu.max_power_kw
    values[K_IDIS_MAX_A] = bat.max_discharge_c_rate * bat.cell_capacity_Ah
    values[K_ICHG_MAX_A] = bat.max_charge_c_rate * bat.cell_capacity_Ah
    values[K_CAP_AS] = powertrain.cell_capacity_As
    values[K_DT_S] = p.vehicle.dt_s
    values[K_SCALE] = bat.n_cells / 1000.0
    values[K_INV_SCALE] = 1000.0 / bat.n_cells
    values[K_B2], values[K_B1], values[K_B0_KW] = egu.fuel_b2_per_kw, egu.fuel_b1, egu.fuel_b0_kw
    values[K_R_INI_KW], values[K_MU_SOC_KW], values[K_UNMET_PENALTY] = rew.r_ini_kw, rew.mu_soc_kw, rew.unmet_penalty
    values[K_GRID_N] = len(bat.ocv_V) - 1
    values[K_PRICED] = 1.0 if rew.priced else 0.0
    values[K_EQ_S0], values[K_EQ_K] = rew.equivalence_s0, rew.equivalence_k
    values[K_REF_MODE] = REF_MODES.get(rew.soc_reference, REF_CLOCK)
    return np.array(values, dtype=np.float32)


def cell_tables_scalar(soc, k, ocv_tab, res_tab):
    """Open-circuit voltage (V) and resistance (ohm) of one cell at ``soc`` (``Powertrain.cell_tables``)."""
    zero = np.float32(0.0)
    one = np.float32(1.0)
    n = k[K_GRID_N]
    x = min(max(soc, zero), one) * n
    fi = min(np.floor(x), n - one)
    f = x - fi
    i = np.int64(fi)
    ocv = ocv_tab[i] + f * (ocv_tab[i + 1] - ocv_tab[i])
    res = res_tab[i] + f * (res_tab[i + 1] - res_tab[i])
    return ocv, res


def pack_power_limits_scalar(soc, ocv, res, k):
    """Largest discharge and charge pack powers (kW, both >= 0) for one step (``Powertrain.pack_power_limits_kw``)."""
    zero = np.float32(0.0)
    one = np.float32(1.0)
    i_dis = min(k[K_IDIS_MAX_A], (max(soc, zero) * k[K_CAP_AS]) / k[K_DT_S])
    i_dis = min(i_dis, ocv / (np.float32(2.0) * res))
    i_chg = min(k[K_ICHG_MAX_A], (max(one - soc, zero) * k[K_CAP_AS]) / k[K_DT_S])
    p_dis = (ocv * i_dis - (res * i_dis) * i_dis) * k[K_SCALE]
    p_chg = (ocv * i_chg + (res * i_chg) * i_chg) * k[K_SCALE]
    return p_dis, p_chg


def fuel_power_scalar(egu_kw, k):
    """Fuel power (kW) of the EGU at ``egu_kw``; zero when it is off (``Powertrain.fuel_power_kw``)."""
    zero = np.float32(0.0)
    return ((k[K_B2] * egu_kw + k[K_B1]) * egu_kw + k[K_B0_KW]) if egu_kw > zero else zero


def step_scalar(soc, power_demand_kw, egu_command_kw, k, ocv_tab, res_tab):
    """One vehicle's step (``Powertrain.step``): the fields of :class:`~ems.physics.PowerFlow` in its order, from
    ``soc_next`` to ``flagged`` (the two bools as bools, no masks)."""
    zero = np.float32(0.0)
    one = np.float32(1.0)
    # 1. supervisor: the SoC guard, then the EGU's own range
    guard = soc < k[K_SOC_REF]
    egu_request = k[K_GUARD_KW] if guard else egu_command_kw
    egu_request = min(max(egu_request, zero), k[K_EGU_MAX_KW])
    # 2. battery limits
    ocv, res = cell_tables_scalar(soc, k, ocv_tab, res_tab)
    p_dis, p_chg = pack_power_limits_scalar(soc, ocv, res, k)
    # 3. power flow at the DC link
    batt_request = power_demand_kw - egu_request
    batt = min(max(batt_request, -p_chg), p_dis)
    unmet = max(batt_request - p_dis, zero)
    surplus = max(-p_chg - batt_request, zero)
    egu = egu_request - surplus
    p_cell = batt * k[K_INV_SCALE]
    disc = max(ocv * ocv - (np.float32(4.0) * res) * p_cell, zero)
    # a float32 square root is correctly rounded, so it equals the original's float64 root rounded back
    current = (np.float32(2.0) * p_cell) / (ocv + np.sqrt(disc))
    soc_next = min(max(soc - (current * k[K_DT_S]) / k[K_CAP_AS], zero), one)
    chem = (ocv * current) * k[K_SCALE]
    loss_b = ((res * current) * current) * k[K_SCALE]
    fuel = fuel_power_scalar(egu, k)
    return (soc_next, egu_request, egu, fuel, fuel - egu, chem - loss_b, chem, loss_b, current,
            power_demand_kw - unmet, unmet, surplus, guard, unmet > zero or surplus > zero)


def reward_scalar(soc, soc_reference, fuel_kw, chem_kw, engine_loss_kw, batt_loss_kw, unmet_kw, k):
    """Merit (kW) of the step that started at ``soc`` (``Powertrain.reward``); ``soc_reference`` is read by the
    equivalent-fuel mode only."""
    below = max(k[K_SOC_REF] - soc, np.float32(0.0))
    if k[K_PRICED] == 1.0:
        cost = fuel_kw + (k[K_EQ_S0] + k[K_EQ_K] * (soc_reference - soc)) * chem_kw
    else:
        cost = engine_loss_kw + batt_loss_kw
    return ((k[K_R_INI_KW] - cost) - k[K_MU_SOC_KW] * below) - k[K_UNMET_PENALTY] * unmet_kw


def soc_reference_scalar(soc0, soc_drop, progress, k):
    """The SoC reference at ``progress`` (``Powertrain.soc_reference``), with ``soc_drop = SoC_ref - soc0``
    computed once in float32 as the original computes it."""
    mode = k[K_REF_MODE]
    if mode == REF_CONSTANT:
        return k[K_SOC_REF]
    if mode == REF_BUDGET:
        return k[K_SOC_REF] + progress
    return soc0 + soc_drop * progress
