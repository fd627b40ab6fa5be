"""Fused fast path for tabular ensembles: schedules, LAM, physics and Q update in one Numba kernel.

The kernel runs whole episodes per call, in parallel over runs, each run's Q-tables staying in cache
while it loops over time. It mirrors the general pipeline operation by operation in the same float
precision and draws the same counter-based random numbers (``agents.rng``), so on the same seeds its
Q-tables and metrics equal the general pipeline's bit for bit (a test checks it). Anything it does not
cover (neural learners, a GPU device, float64 Q-tables) goes through the general pipeline.
"""

from __future__ import annotations

import numpy as np
import torch

from agents import rng
from ems.jit import compile_notice
from ems.jit import numba as nb  # the project's threading layer (see ems.jit)

_M = np.uint64(0xFFFFFFFF)
_G = np.uint64(0x9E3779B9)
_C1 = np.uint64(0x7FEB352D)
_C2 = np.uint64(0x846CA68B)
N_SUMS = 9  # the order of ems.metrics._SUMS

# indices into the float32 constants vector
(K_SOC_REF, K_GUARD_KW, K_EGU_MAX, K_IDIS_MAX, K_ICHG_MAX, K_CAP_AS, K_DT, K_SCALE, K_INV_SCALE, K_B2, K_B1, K_B0,
 K_R_INI, K_MU_SOC, K_UNMET_PEN, K_GRID_N, K_P_MIN, K_P_SCALE, K_S_MIN, K_S_SCALE, K_PRICED, K_EQ_S0, K_EQ_K,
 K_REF_CONSTANT, K_DEVIATION, K_TIME_BINS) = range(26)
N_CONSTANTS = 26


def physics_constants(powertrain, grid) -> np.ndarray:
    """The float32 constants of the kernel, each cast exactly as torch casts a Python scalar."""
    p = powertrain.params
    bat, egu, sup, rew = p.battery, p.egu, p.supervisor, p.reward
    values = [0.0] * N_CONSTANTS
    values[K_SOC_REF] = sup.soc_ref
    values[K_GUARD_KW] = sup.guard_power_kw
    values[K_EGU_MAX] = egu.max_power_kw
    values[K_IDIS_MAX] = bat.max_discharge_c_rate * bat.cell_capacity_Ah
    values[K_ICHG_MAX] = bat.max_charge_c_rate * bat.cell_capacity_Ah
    values[K_CAP_AS] = powertrain.cell_capacity_As
    values[K_DT] = p.vehicle.dt_s
    values[K_SCALE] = bat.n_cells / 1000.0
    values[K_INV_SCALE] = 1000.0 / bat.n_cells
    values[K_B2], values[K_B1], values[K_B0] = egu.fuel_b2_per_kw, egu.fuel_b1, egu.fuel_b0_kw
    values[K_R_INI], values[K_MU_SOC], values[K_UNMET_PEN] = rew.r_ini_kw, rew.mu_soc_kw, rew.unmet_penalty
    values[K_GRID_N] = len(bat.ocv_V) - 1
    values[K_P_MIN] = grid.power_min_kw
    values[K_P_SCALE] = grid.power_bins / (grid.power_max_kw - grid.power_min_kw)
    lo, hi = grid.soc_axis
    values[K_S_MIN] = lo
    values[K_S_SCALE] = grid.soc_bins / (hi - lo)
    values[K_PRICED] = 1.0 if rew.priced else 0.0
    values[K_EQ_S0], values[K_EQ_K] = rew.equivalence_s0, rew.equivalence_k
    values[K_REF_CONSTANT] = 1.0 if rew.soc_reference == "constant" else 0.0
    values[K_DEVIATION] = 1.0 if grid.soc_feature == "deviation" else 0.0
    values[K_TIME_BINS] = grid.time_bins
    return np.array(values, dtype=np.float32)


@nb.njit(inline="always")
def _mix32(x):
    x = x & _M
    x = x ^ (x >> np.uint64(16))
    x = (x * _C1) & _M
    x = x ^ (x >> np.uint64(15))
    x = (x * _C2) & _M
    return x ^ (x >> np.uint64(16))


@nb.njit(inline="always")
def _absorb(h, v):
    return _mix32((h ^ (np.uint64(v) & _M)) + _G)


@nb.njit(inline="always")
def _uniform(h):
    return np.float64(h >> np.uint64(8)) * (1.0 / 16777216.0)


@nb.njit(inline="always")
def _index(h, n_f):
    """``h % n`` for a 32-bit ``h``, as ``agents.rng.to_index`` computes it (exact in float64; no integer
    division on the step's path)."""
    v = np.float64(h)
    return np.int64(v - np.floor(v / n_f) * n_f)


@nb.njit(inline="always")
def _state_index(p_dem, soc, ref, prog, k, power_bins, soc_bins):
    """Twin of :meth:`envs.spaces.StateGrid.index` (the same float32 operations)."""
    x = soc - ref if k[K_DEVIATION] == 1.0 else soc
    pb = np.floor((p_dem - k[K_P_MIN]) * k[K_P_SCALE])
    sb = np.floor((x - k[K_S_MIN]) * k[K_S_SCALE])
    pb = min(max(pb, np.float32(0.0)), np.float32(power_bins - 1))
    sb = min(max(sb, np.float32(0.0)), np.float32(soc_bins - 1))
    code = np.int64(pb) * soc_bins + np.int64(sb)
    n_time = k[K_TIME_BINS]
    if n_time > 1.0:
        tb = min(max(np.floor(prog * n_time), np.float32(0.0)), n_time - np.float32(1.0))
        code = code * np.int64(n_time) + np.int64(tb)
    return code


@nb.njit(inline="always")
def _step(soc, p_dem, cmd, ref, k, ocv_tab, res_tab):
    """One powertrain step in float32, operation for operation as ``ems.physics.Powertrain.step``, and its reward
    as ``Powertrain.reward`` (``ref``: the step's SoC reference, read by the equivalent-fuel reward).

    Returns the next SoC, the reward, the guard flag and the step's nine metric terms (float64, in the
    order of ``ems.metrics._SUMS``)."""
    zero = np.float32(0.0)
    one = np.float32(1.0)
    guard = soc < k[K_SOC_REF]
    egu_req = k[K_GUARD_KW] if guard else cmd
    egu_req = min(max(egu_req, zero), k[K_EGU_MAX])
    n = k[K_GRID_N]
    x = min(max(soc, zero), one) * n
    fi = min(np.floor(x), n - one)
    f = x - fi
    i = np.int64(fi)
    ocv = ocv_tab[i] + f * (ocv_tab[i + 1] - ocv_tab[i])
    res = res_tab[i] + f * (res_tab[i + 1] - res_tab[i])
    i_dis = min(k[K_IDIS_MAX], (max(soc, zero) * k[K_CAP_AS]) / k[K_DT])
    i_dis = min(i_dis, ocv / (np.float32(2.0) * res))
    i_chg = min(k[K_ICHG_MAX], (max(one - soc, zero) * k[K_CAP_AS]) / k[K_DT])
    p_dis = (ocv * i_dis - (res * i_dis) * i_dis) * k[K_SCALE]
    p_chg = (ocv * i_chg + (res * i_chg) * i_chg) * k[K_SCALE]
    batt_req = p_dem - egu_req
    batt = min(max(batt_req, -p_chg), p_dis)
    unmet = max(batt_req - p_dis, zero)
    surplus = max(-p_chg - batt_req, zero)
    egu = egu_req - surplus
    p_cell = batt * k[K_INV_SCALE]
    disc = max(ocv * ocv - (np.float32(4.0) * res) * p_cell, zero)
    # a float32 square root is correctly rounded, so it equals the general pipeline's float64 root rounded back
    current = (np.float32(2.0) * p_cell) / (ocv + np.sqrt(disc))
    soc_next = min(max(soc - (current * k[K_DT]) / k[K_CAP_AS], zero), one)
    chem = (ocv * current) * k[K_SCALE]
    loss_b = ((res * current) * current) * k[K_SCALE]
    fuel = ((k[K_B2] * egu + k[K_B1]) * egu + k[K_B0]) if egu > zero else zero
    loss_e = fuel - egu
    below = max(k[K_SOC_REF] - soc, zero)
    if k[K_PRICED] == 1.0:
        cost = fuel + (k[K_EQ_S0] + k[K_EQ_K] * (ref - soc)) * chem
    else:
        cost = loss_e + loss_b
    reward = ((k[K_R_INI] - cost) - k[K_MU_SOC] * below) - k[K_UNMET_PEN] * unmet
    dt = k[K_DT]
    return (soc_next, reward, guard, np.float64(fuel * dt), np.float64(chem * dt), np.float64((p_dem - unmet) * dt),
            np.float64(unmet * dt), np.float64(surplus * dt), np.float64(loss_e * dt), np.float64(loss_b * dt),
            1.0 if soc < k[K_SOC_REF] else 0.0, 1.0 if (unmet > zero or surplus > zero) else 0.0)


@nb.njit(parallel=True, cache=True, nogil=True)
def _episodes(q, demand, progress, soc_drop, seeds, soc0, gamma, lam_method, weights, threshold, theta, lr, episode0,
              levels, k, ocv_tab, res_tab, power_bins, soc_bins, guard_action, explore, learn, literal, lam_table, use_table,
              out_sums, out_soc_end, out_reward, out_bad):
    n_runs, n_learners, _, n_actions = q.shape
    n_actions_f = np.float64(n_actions)
    n_episodes = theta.shape[0]
    n_steps = demand.shape[0]
    for r in nb.prange(n_runs):
        props = np.empty(n_learners, dtype=np.int64)
        pq = np.empty(n_learners, dtype=np.float32)
        greedy = np.empty(n_learners, dtype=np.int64)  # first argmax of each learner's row at ``state``
        qr = q[r]
        h_seed = _mix32(np.uint64(seeds[r]) + _G)
        for e in range(n_episodes):
            h_ep = _absorb(h_seed, episode0 + e)
            soc = soc0[r]
            s0 = s1 = s2 = s3 = s4 = s5 = s6 = s7 = s8 = 0.0  # the metric sums, in registers
            reward_sum = 0.0
            lr_e = lr[e, r]
            theta_e = theta[e, r]
            # the SoC reference of Powertrain.soc_reference: SoC0 + (SoC_ref - SoC0) * progress, or SoC_ref
            ref_const = k[K_REF_CONSTANT] == 1.0
            ref = k[K_SOC_REF] if ref_const else soc0[r] + soc_drop[r] * progress[0]
            state = _state_index(demand[0], soc, ref, progress[0], k, power_bins, soc_bins)
            for l in range(n_learners):
                greedy[l] = _first_argmax(qr[l, state], n_actions)
            for t in range(n_steps):
                h_t = _absorb(h_ep, t)
                for l in range(n_learners):
                    a_l = greedy[l]
                    if explore:
                        u = _uniform(_absorb(_absorb(h_t, 1), l))  # Purpose.EXPLORE
                        # the random action is drawn every step and selected without a branch: exploring is a
                        # coin flip, which a branch predictor cannot learn
                        a_rand = _index(_absorb(_absorb(h_t, 2), l), n_actions_f)  # Purpose.RANDOM_ACTION
                        a_l = a_rand if u < theta_e[l] else a_l
                    props[l] = a_l
                    pq[l] = qr[l, state, a_l]
                if n_learners == 1:
                    action = props[0]
                else:
                    method = lam_method[r]
                    if method == 0:  # maximum
                        best = 0
                        for l in range(1, n_learners):
                            if pq[l] > pq[best]:
                                best = l
                        action = props[best]
                    elif method == 1:  # random
                        y = _uniform(_absorb(_absorb(h_t, 3), 0))  # Purpose.LAM
                        if n_learners == 2:
                            action = props[0] if y >= threshold[r] else props[1]
                        else:
                            action = props[min(np.int64(y * n_learners), n_learners - 1)]
                    elif use_table:  # weighted, from agents.lam.weighted_table: one load instead of a snap
                        code = props[0]
                        for l in range(1, n_learners):
                            code = code * n_actions + props[l]
                        action = np.int64(lam_table[r, code])
                    else:  # weighted
                        power = levels[props[0]] * weights[r, 0]
                        for l in range(1, n_learners):
                            power = power + levels[props[l]] * weights[r, l]
                        # the nearest level lies next to the first level >= power (levels increase), as in
                        # agents.lam.snap_to_level: the same index as a full argmin over the levels
                        hi = 1
                        while hi < n_actions - 1 and levels[hi] < power:
                            hi += 1
                        action = hi if abs(power - levels[hi]) < abs(power - levels[hi - 1]) else hi - 1
                p_dem = demand[t]
                (soc_next, reward, guard, m0, m1, m2, m3, m4, m5, m6, m7, m8) = _step(
                    soc, p_dem, levels[action], ref, k, ocv_tab, res_tab)
                s0 += m0
                s1 += m1
                s2 += m2
                s3 += m3
                s4 += m4
                s5 += m5
                s6 += m6
                s7 += m7
                s8 += m8
                if not (np.isfinite(soc_next) and np.isfinite(reward)):
                    out_bad[r] = e * n_steps + t  # stop this run before the value reaches its tables
                    break
                executed = guard_action if guard else action
                t_next = (t + 1) % n_steps
                ref_next = k[K_SOC_REF] if ref_const else soc0[r] + soc_drop[r] * progress[t_next]
                next_state = _state_index(demand[t_next], soc_next, ref_next, progress[t_next], k, power_bins,
                                          soc_bins)
                for l in range(n_learners):
                    nrow = qr[l, next_state]
                    nbest = _first_argmax(nrow, n_actions)
                    if learn:
                        next_max = nrow[nbest]
                        target = reward + gamma[r] * next_max
                        current = qr[l, state, executed]
                        cell = props[l] if literal else executed
                        value = (qr[l, state, cell] if literal else current) + lr_e * (target - current)
                        qr[l, state, cell] = value
                        if next_state == state:  # the written cell is in the next row: keep its first argmax exact
                            if cell == nbest:
                                if value < next_max:
                                    nbest = _first_argmax(nrow, n_actions)
                            elif value > next_max or (value == next_max and cell < nbest):
                                nbest = cell
                    greedy[l] = nbest
                reward_sum += np.float64(reward)
                soc = soc_next
                state = next_state
                ref = ref_next
            sums = out_sums[e, r]
            sums[0], sums[1], sums[2], sums[3], sums[4] = s0, s1, s2, s3, s4
            sums[5], sums[6], sums[7], sums[8] = s5, s6, s7, s8
            out_soc_end[e, r] = np.float64(soc)
            out_reward[e, r] = reward_sum
            if out_bad[r] >= 0:
                break


@nb.njit(inline="always")
def _first_argmax(row, n_actions):
    """Index of the first maximum of ``row``: four interleaved scans (four short dependency chains instead of
    one long one), each keeping its own first maximum, then combined with ties going to the lower index.
    Q-values are always finite here (a run stops before a non-finite value reaches its tables), so NaN
    ordering does not arise."""
    if n_actions < 8:
        best = 0
        value = row[0]
        for a in range(1, n_actions):
            x = row[a]
            better = x > value
            best = a if better else best  # written as selects so that the compiler can avoid branches
            value = x if better else value
        return best
    v0, v1, v2, v3 = row[0], row[1], row[2], row[3]
    b0, b1, b2, b3 = 0, 1, 2, 3
    a = 4
    while a + 3 < n_actions:
        x0, x1, x2, x3 = row[a], row[a + 1], row[a + 2], row[a + 3]
        c0, c1, c2, c3 = x0 > v0, x1 > v1, x2 > v2, x3 > v3
        b0 = a if c0 else b0
        v0 = x0 if c0 else v0
        b1 = a + 1 if c1 else b1
        v1 = x1 if c1 else v1
        b2 = a + 2 if c2 else b2
        v2 = x2 if c2 else v2
        b3 = a + 3 if c3 else b3
        v3 = x3 if c3 else v3
        a += 4
    while a < n_actions:  # the rest into the first scan, whose indices stay increasing
        x0 = row[a]
        c0 = x0 > v0
        b0 = a if c0 else b0
        v0 = x0 if c0 else v0
        a += 1
    c = v1 > v0 or (v1 == v0 and b1 < b0)
    b0 = b1 if c else b0
    v0 = v1 if c else v0
    c = v3 > v2 or (v3 == v2 and b3 < b2)
    b2 = b3 if c else b2
    v2 = v3 if c else v2
    c = v2 > v0 or (v2 == v0 and b2 < b0)
    return b2 if c else b0


def supported(trainer) -> tuple[bool, str]:
    """Whether the fused kernel can run this trainer's batch, and why not."""
    if trainer.device.type != "cpu":
        return False, f"device {trainer.device} (the fused kernel runs on the CPU)"
    if trainer.dtype != torch.float32:
        return False, "float64 (the fused kernel is float32)"
    if any(kind != "tabular" for kind in trainer.batch.base.learner_kinds):
        return False, "non-tabular learners"
    return True, ""


def run_episodes(trainer, episode0: int, n_episodes: int, explore: bool = True, learn: bool = True):
    """Run ``n_episodes`` episodes starting at 1-based ``episode0`` in place on the trainer's Q-tables.

    Returns ``(sums [E, R, 9] float64, soc_end [E, R], reward_sum [E, R])``. A run whose SoC or reward stops
    being finite stops at that step, before the value reaches its tables, and raises
    :class:`~ems.errors.NumericalError`.
    """
    ok, why = supported(trainer)
    if not ok:
        raise ValueError(f"the fused path cannot run this batch: {why}")
    b = trainer.batch
    agent = trainer.agent
    learners = agent.groups[0]
    pt = trainer.stepper.powertrain
    n_runs = trainer.n_runs
    theta = torch.stack([agent.theta(episode0 + e) for e in range(n_episodes)]).numpy()
    lr = torch.stack([b.lr_schedule(episode0 + e).to(torch.float32) for e in range(n_episodes)]).numpy()
    if learners.layout != "run":
        raise ValueError("the fused path needs the run-major Q-table layout (Trainer(backend='fused') builds it)")
    learners.forget_rows()  # the kernel writes the table behind torch's back
    q = learners.q.numpy()  # shares memory with the torch table
    sums = np.zeros((n_episodes, n_runs, N_SUMS), dtype=np.float64)
    soc_end = np.zeros((n_episodes, n_runs), dtype=np.float64)
    reward = np.zeros((n_episodes, n_runs), dtype=np.float64)
    bad = np.full(n_runs, -1, dtype=np.int64)
    table = agent.lam_table  # the weighted method's precomputed snaps (None when not built)
    use_table = table is not None and table.dtype == torch.uint8
    lam_table = table.numpy() if use_table else np.zeros((n_runs, 1), dtype=np.uint8)
    target = pt.params.supervisor.soc_ref
    soc_drop = (target - b.soc0).numpy()  # as Powertrain.soc_reference computes it
    with compile_notice("the fused training kernel", _episodes):
        _episodes(q, trainer.stepper.demand_kw.numpy(), trainer.stepper.progress.numpy(), soc_drop, b.seeds.numpy(),
                  b.soc0.numpy(), b.gamma.numpy(), b.lam_method.numpy(), agent.weights.numpy(), b.threshold.numpy(),
                  theta, lr, episode0,
                  trainer.stepper.egu_levels_kw.numpy(), physics_constants(pt, trainer.grid), pt._ocv_V.numpy(),
                  pt._resistance_ohm.numpy(), trainer.grid.power_bins, trainer.grid.soc_bins,
                  trainer.stepper.guard_action, explore, learn, learners.update_rule == "literal", lam_table,
                  use_table, sums, soc_end, reward, bad)
    hit = np.flatnonzero(bad >= 0)
    if hit.size:
        from ems.errors import NumericalError

        i = int(hit[0])
        e, t = divmod(int(bad[i]), trainer.stepper.cycle_steps)
        raise NumericalError(i, t, "soc or reward", episode0 + e, seed=int(b.seeds[i]))
    return torch.from_numpy(sums), torch.from_numpy(soc_end), torch.from_numpy(reward)


assert int(rng.Purpose.EXPLORE) == 1 and int(rng.Purpose.RANDOM_ACTION) == 2 and int(rng.Purpose.LAM) == 3
