"""Fused DQN training: the ensemble's act-and-update step for whole episodes in one Numba kernel.

The kernel extends :mod:`agents.fused` (the tabular kernel) to ensembles that hold DQN learners: per run and
time step it computes the network inputs, the Q-values of every member (a forward pass of the run's MLP),
the exploration, the LAM, the physics and the rewards with the same compiled twins, stores the transition in
the run's replay memory and, every ``train_every`` steps, takes one minibatch gradient step per member (the
TD target of :class:`torchrl.objectives.DQNLoss`, the backward pass of the MLP, Adam or SGD as in
:mod:`torch.optim`, the soft or hard target update of TorchRL). Tabular members of a mixed ensemble are
updated as in the tabular kernel.

Its arithmetic is the general pipeline's (:mod:`agents.dqn.learners`) in float32, in another summation order,
so the numbers agree to float rounding, not bit for bit (tested on the weights after training, and on the
actions taken); its own numeric pieces are twins (:data:`TWINS`, each checked against its original on random
inputs in ``tests/test_dqn_twins.py``). Runs never interact, so a run gives the same numbers alone or inside
any batch (tested bit for bit). The network helpers are compiled with the reassociation and contraction flags,
which let the compiler vectorize their sums; the physics and the LAM are the tabular kernel's twins, compiled
without them.

Weights are held flat per run and member: for each layer ``k``, ``W_k`` as ``[in_k, out_k]`` row-major (the
transpose of torch's ``[out, in]``, so that the inner loops run over contiguous outputs), then ``b_k``.
"""

from __future__ import annotations

import numpy as np

from agents import fused
from agents.fused import (_absorb, _draw_index, _first_argmax, _q_update, _seed_hash, _soc_reference, _state_code,
                          _uniform, store_episode, vehicle_step)
from ems.jit import numba as nb

_EXPLORE, _RANDOM_ACTION = fused._EXPLORE, fused._RANDOM_ACTION
_REPLAY = int(fused.rng.Purpose.REPLAY)
_FAST = {"reassoc", "contract", "nsz"}  # no 'nnan'/'ninf': a diverging network must still show as non-finite

# NetBatch.settings_f (float64) and settings_i (int64) positions (the learning rate is per episode: NetBatch.lr)
F_BETA1, F_BETA2, F_EPS, F_TARGET_W, F_REWARD_SCALE, F_DEMAND_SCALE, F_SOC_LO, F_SOC_SPAN, F_DEV_RANGE = range(9)
(I_ADAM, I_BATCH, I_BUFFER, I_STARTS, I_EVERY, I_TARGET, I_TARGET_EVERY, I_DOUBLE, I_DEVIATION, I_PROGRESS,
 I_BIAS) = range(11)
TARGET_NONE, TARGET_SOFT, TARGET_HARD = 0, 1, 2
# counters (int64, shared by all runs: every run takes the same number of steps and updates)
C_ENV_STEPS, C_UPDATES, C_CURSOR, C_FILLED, C_ADAM_STEP, C_HARD, C_STAT_UPDATES, C_STAT_STEPS = range(8)
N_COUNTERS = 8
N_STATS = 4  # loss, |TD error|, gradient norm, max-Q: per-run sums for the logs


@nb.njit(fastmath=_FAST, nogil=True, cache=True)
def _dense(w, off, n_in, n_out, bias, h_in, z_out, n_rows, relu):
    """``z = h_in @ W + b`` for ``n_rows`` rows (and ``h = relu(z)`` in place when ``relu``): one layer of
    :meth:`StackedLinear.forward <agents.dqn.network.StackedLinear.forward>` (one run's slice)."""
    b_off = off + n_in * n_out
    for s in range(n_rows):
        z = z_out[s]
        h = h_in[s]
        for j in range(n_out):
            z[j] = w[b_off + j] if bias else np.float32(0.0)
        for i in range(n_in):
            hi = h[i]
            base = off + i * n_out
            for j in range(n_out):
                z[j] += hi * w[base + j]
        if relu:  # torch.relu: a NaN stays NaN (so a diverging network still shows as non-finite)
            for j in range(n_out):
                z[j] = np.float32(0.0) if z[j] < np.float32(0.0) else z[j]


@nb.njit(nogil=True, cache=True)
def _forward(w, sizes, bias, acts, n_rows):
    """The MLP on ``acts[0, :n_rows]``; layer ``k``'s output in ``acts[k]`` (post-ReLU except the last): one run's
    network of :func:`~agents.dqn.network.make_q_network`, by :func:`_dense` (the acting pass)."""
    n_layers = sizes.shape[0] - 1
    off = 0
    for k in range(n_layers):
        n_in, n_out = sizes[k], sizes[k + 1]
        _dense(w, off, n_in, n_out, bias, acts[k], acts[k + 1], n_rows, k < n_layers - 1)
        off += n_in * n_out + (n_out if bias else 0)


@nb.njit(nogil=True, cache=True)
def _forward_rows(w, sizes, bias, acts, n_rows):
    """The MLP on ``n_rows`` rows by matrix products (BLAS): ``acts[k, :n_rows * width_k]`` is layer ``k``'s
    ``[n_rows, width_k]`` activations, row-major, ``acts[0]`` the inputs (one run's network of
    :func:`~agents.dqn.network.make_q_network` on a minibatch)."""
    n_layers = sizes.shape[0] - 1
    off = 0
    for k in range(n_layers):
        n_in, n_out = sizes[k], sizes[k + 1]
        h = acts[k, : n_rows * n_in].reshape(n_rows, n_in)
        z = acts[k + 1, : n_rows * n_out].reshape(n_rows, n_out)
        np.dot(h, w[off: off + n_in * n_out].reshape(n_in, n_out), z)
        off += n_in * n_out
        if bias:
            for s in range(n_rows):
                for j in range(n_out):
                    z[s, j] += w[off + j]
            off += n_out
        if k < n_layers - 1:  # ReLU, NaN kept as in torch.relu
            for s in range(n_rows):
                for j in range(n_out):
                    z[s, j] = np.float32(0.0) if z[s, j] < np.float32(0.0) else z[s, j]


@nb.njit(nogil=True, cache=True)
def _backward(w, sizes, bias, acts, delta, other, grad, n_rows):
    """Gradient of the loss into ``grad`` (overwritten) from ``delta[:n_rows * out]``, the ``[n_rows, out]``
    gradient at the output; ``acts`` holds :func:`_forward_rows`' pass. ``delta`` and ``other`` are flat scratch
    of the widest layer's size. What autograd's backward computes in :meth:`DQNLearners.gradient_step
    <agents.dqn.learners.DQNLearners.gradient_step>`."""
    n_layers = sizes.shape[0] - 1
    offs = np.empty(n_layers, dtype=np.int64)
    off = 0
    for k in range(n_layers):
        offs[k] = off
        off += sizes[k] * sizes[k + 1] + (sizes[k + 1] if bias else 0)
    g_flat, gp_flat = delta, other
    for k in range(n_layers - 1, -1, -1):
        n_in, n_out, o = sizes[k], sizes[k + 1], offs[k]
        g = g_flat[: n_rows * n_out].reshape(n_rows, n_out)
        h = acts[k, : n_rows * n_in].reshape(n_rows, n_in)
        np.dot(h.T, g, grad[o: o + n_in * n_out].reshape(n_in, n_out))
        if bias:
            b_off = o + n_in * n_out
            for j in range(n_out):
                grad[b_off + j] = np.float32(0.0)
            for s in range(n_rows):
                for j in range(n_out):
                    grad[b_off + j] += g[s, j]
        if k > 0:
            gp = gp_flat[: n_rows * n_in].reshape(n_rows, n_in)
            np.dot(g, w[o: o + n_in * n_out].reshape(n_in, n_out).T, gp)
            for s in range(n_rows):
                for i in range(n_in):  # ReLU's gradient, as torch's threshold_backward: zero where h <= 0
                    gp[s, i] = np.float32(0.0) if h[s, i] <= np.float32(0.0) else gp[s, i]
        g_flat, gp_flat = gp_flat, g_flat


@nb.njit(nogil=True, cache=True)
def _optimize(w, m, v, grad, adam, step, lr, beta1, beta2, eps):
    """One step of :class:`torch.optim.Adam` (its single-tensor path) or of plain SGD on flat weights: the
    optimizer of :func:`~agents.dqn.learners.make_optimizer`, ``step`` its step count after this step (1-based)."""
    if not adam:
        lr32 = np.float32(lr)
        for p in range(w.shape[0]):
            w[p] -= lr32 * grad[p]
        return
    bc1 = 1.0 - beta1 ** step
    bc2_sqrt = np.sqrt(1.0 - beta2 ** step)
    step_size = np.float32(-(lr / bc1))
    w1, b2, w2 = np.float32(1.0 - beta1), np.float32(beta2), np.float32(1.0 - beta2)
    bc2_32, eps32 = np.float32(bc2_sqrt), np.float32(eps)
    for p in range(w.shape[0]):
        g = grad[p]
        mp = m[p] + w1 * (g - m[p])
        vp = v[p] * b2 + w2 * (g * g)
        m[p], v[p] = mp, vp
        w[p] += step_size * (mp / (np.sqrt(vp) / bc2_32 + eps32))


@nb.njit(nogil=True, cache=True)
def _features(x, p_dem, soc, ref, progress, sf, si):
    """The DQN's normalized inputs in float32, as :func:`agents.frozen.network_input` builds them for
    :meth:`DQNLearners.features <agents.dqn.learners.DQNLearners.features>` (``sf``, ``si``: ``NetBatch``'s)."""
    x[0] = p_dem / np.float32(sf[F_DEMAND_SCALE])
    x[1] = (soc - np.float32(sf[F_SOC_LO])) / np.float32(sf[F_SOC_SPAN])
    c = 2
    if si[I_DEVIATION]:
        x[c] = (soc - ref) / np.float32(sf[F_DEV_RANGE])
        c += 1
    if si[I_PROGRESS]:
        x[c] = progress


@nb.njit(nogil=True, cache=True)
def _td_target(reward, gamma, q_next, chooser, n_act):
    """One transition's TD(0) target ``r + gamma * q_next[argmax chooser]`` (:meth:`DQNLearners.td_target
    <agents.dqn.learners.DQNLearners.td_target>`): ``chooser`` is ``q_next``, or under double DQN the online
    network's Q-values at the next state."""
    return reward + gamma * q_next[_first_argmax(chooser, n_act)]


@nb.njit(nogil=True, cache=True)
def _update_member(r, w, target, m_adam, v_adam, n, h_t, lane, gamma, lr, counters, acts, tacts, oacts, delta, other,
                   grad, idx, stats, n_members):
    """One minibatch gradient step of one member of run ``r`` at learning rate ``lr``
    (:meth:`DQNLearners.gradient_step <agents.dqn.learners.DQNLearners.gradient_step>`)."""
    sf, si, sizes = n.settings_f, n.settings_i, n.sizes
    bias = si[I_BIAS] != 0
    n_batch = si[I_BATCH]
    n_feat = sizes[0]
    n_layers = sizes.shape[0] - 1
    n_act = sizes[n_layers]
    filled_f = np.float64(counters[C_FILLED])
    h_rep = _absorb(h_t, _REPLAY)
    for k in range(n_batch):
        i = _draw_index(_absorb(h_rep, lane * n_batch + k), filled_f)
        idx[k] = i
        for f in range(n_feat):
            acts[0, k * n_feat + f] = n.replay_obs[i, r, f]
            tacts[0, k * n_feat + f] = n.replay_next[i, r, f]
    _forward_rows(w, sizes, bias, acts, n_batch)
    mode = si[I_TARGET]
    _forward_rows(w if mode == TARGET_NONE else target, sizes, bias, tacts, n_batch)
    if si[I_DOUBLE]:
        for f in range(n_batch * n_feat):
            oacts[0, f] = tacts[0, f]
        _forward_rows(w, sizes, bias, oacts, n_batch)
    q_out = acts[n_layers, : n_batch * n_act].reshape(n_batch, n_act)
    t_out = tacts[n_layers, : n_batch * n_act].reshape(n_batch, n_act)
    o_out = oacts[n_layers, : n_batch * n_act].reshape(n_batch, n_act)
    inv_b = np.float32(1.0) / np.float32(n_batch)
    loss_sum = np.float32(0.0)
    td_sum = np.float32(0.0)
    for k in range(n_batch):
        i = idx[k]
        y = _td_target(n.replay_reward[i, r], gamma, t_out[k], o_out[k] if si[I_DOUBLE] else t_out[k], n_act)
        diff = q_out[k, n.replay_action[i, r]] - y
        loss_sum += diff * diff
        td_sum += abs(diff)
        for a in range(n_act):
            delta[k * n_act + a] = np.float32(0.0)
        delta[k * n_act + n.replay_action[i, r]] = diff * inv_b
    _backward(w, sizes, bias, acts, delta, other, grad, n_batch)
    sq = 0.0
    for p in range(grad.shape[0]):
        sq += np.float64(grad[p]) * np.float64(grad[p])
    stats[0] += np.float64(loss_sum / np.float32(n_batch)) / n_members
    stats[1] += np.float64(td_sum / np.float32(n_batch)) / sf[F_REWARD_SCALE] / n_members
    stats[2] += np.sqrt(sq) / n_members
    _optimize(w, m_adam, v_adam, grad, si[I_ADAM] != 0, np.float64(counters[C_ADAM_STEP] + 1), lr, sf[F_BETA1],
              sf[F_BETA2], sf[F_EPS])
    if mode == TARGET_SOFT:
        tw = np.float32(sf[F_TARGET_W])
        for p in range(w.shape[0]):
            target[p] += tw * (w[p] - target[p])
    elif mode == TARGET_HARD and counters[C_HARD] + 1 >= si[I_TARGET_EVERY]:
        for p in range(w.shape[0]):
            target[p] = w[p]


@nb.njit(nogil=True, cache=True)
def _member_values(w, sizes, bias, x, acts, q_row, reward_scale):
    """``q_row`` = the member's unscaled Q-values at input ``x`` (:meth:`DQNLearners.q_values`)."""
    for f in range(x.shape[0]):
        acts[0, 0, f] = x[f]
    _forward(w, sizes, bias, acts, 1)
    out = acts[sizes.shape[0] - 1, 0]
    for a in range(q_row.shape[0]):
        q_row[a] = out[a] / reward_scale


@nb.njit(parallel=True, cache=True, nogil=True)
def episodes(b, n, explore, learn, out_sums, out_soc_end, out_reward, out_bad, out_stats, out_counters):
    """Run ``b.theta.shape[0]`` episodes of every run of a :class:`~agents.fused.KernelBatch` ``b`` (its tabular
    members, ``b.q`` ``[R, Lt, S, A]``) with the DQN members of ``n`` (:class:`agents.dqn.engine.NetBatch`):
    training ones, or, without ``explore`` and ``learn``, the greedy policy's pass."""
    counters0 = out_counters.copy()  # run 0 writes the counters back while other runs may still be starting
    # the parallel loop holds only the call: its analysis is slow on a large body, and an int64 index keeps the
    # callee to one specialization; the callee has the parallel body's error model (NumPy's), as agents.fused
    for r in nb.prange(b.seeds.shape[0]):
        _run_episodes(np.int64(r), b, n, explore, learn, out_sums, out_soc_end, out_reward, out_bad, out_stats,
                      out_counters, counters0)


@nb.njit(cache=True, nogil=True, error_model="numpy")
def _run_episodes(r, b, n, explore, learn, out_sums, out_soc_end, out_reward, out_bad, out_stats, out_counters,
                  counters0):
    """Every episode of run ``r`` (the body of :func:`episodes`' parallel loop), its counters from ``counters0``."""
    q, k, levels = b.q, b.physics, b.levels_kw
    n_learners = b.weights.shape[1]
    n_actions = levels.shape[0]
    n_actions_f = np.float64(n_actions)
    n_episodes = b.theta.shape[0]
    stride = b.demand_kw.shape[0]  # out_bad's steps per episode (agents.fused)
    sizes, sf, si = n.sizes, n.settings_f, n.settings_i
    bias = si[I_BIAS] != 0
    n_members = n.params.shape[1]
    n_layers = sizes.shape[0] - 1
    n_feat = sizes[0]
    width = sizes.max()
    n_batch, n_buffer = si[I_BATCH], si[I_BUFFER]
    starts, every = max(1, si[I_STARTS]), si[I_EVERY]
    reward_scale = np.float32(sf[F_REWARD_SCALE])
    # the replay arrays as locals (stores into a tuple field's array inside a parallel loop did not persist)
    replay_obs, replay_next, replay_action, replay_reward = n.replay_obs, n.replay_next, n.replay_action, n.replay_reward
    props = np.empty(n_learners, dtype=np.int64)
    pq = np.empty(n_learners, dtype=np.float32)
    greedy = np.empty(n_learners, dtype=np.int64)  # tabular members: first argmax of the row at ``state``
    qv = np.empty((max(n_members, 1), n_actions), dtype=np.float32)  # DQN members' Q-values at ``state``
    row = np.empty((n_layers + 1, 1, width), dtype=np.float32)  # one input's activations (acting)
    acts = np.empty((n_layers + 1, max(n_batch, 1) * width), dtype=np.float32)  # a minibatch's, per layer
    tacts, oacts = np.empty_like(acts), np.empty_like(acts)  # the next states', the online network's at them
    delta = np.empty(max(n_batch, 1) * width, dtype=np.float32)
    other = np.empty_like(delta)
    grad = np.empty(n.params.shape[2], dtype=np.float32)
    idx = np.empty(max(n_batch, 1), dtype=np.int64)
    x, x_next = np.empty(n_feat, dtype=np.float32), np.empty(n_feat, dtype=np.float32)
    counters = counters0.copy()  # every run counts the same; run 0 writes them back
    stats = out_stats[r]
    qr = q[r]
    method, weights, threshold, table = b.lam_method[r], b.weights[r], b.threshold[r], b.lam_table[r]
    soc0, soc_drop, gamma = b.soc0[r], b.soc_drop[r], b.gamma[r]
    h_seed = _seed_hash(b.seeds[r])
    for e in range(n_episodes):
        c = b.cycle_of[e, r]  # this episode's cycle (every run's has the same length: the counters are shared)
        lo, hi = b.cycle_start[c], b.cycle_start[c + 1]
        demand, progress = b.demand_kw[lo:hi], b.progress[lo:hi]
        n_steps = hi - lo
        episode = b.episode0 + e
        h_ep = _absorb(h_seed, episode)
        soc = soc0
        s0 = s1 = s2 = s3 = s4 = s5 = s6 = s7 = s8 = 0.0  # the metric sums, in registers
        reward_sum = 0.0
        lr_e = b.lr[e, r]
        theta_e = b.theta[e, r]
        ref = _soc_reference(soc0, soc_drop, progress[0], k)
        state = _state_code(demand[0], soc, ref, progress[0], b.grid, b.power_bins, b.soc_bins)
        _features(x, demand[0], soc, ref, progress[0], sf, si)
        for l in range(n_learners):
            if n.learner_kind[l] == 0:
                greedy[l] = _first_argmax(qr[n.learner_slot[l], state], n_actions)
        for m in range(n_members):
            _member_values(n.params[r, m], sizes, bias, x, row, qv[m], reward_scale)
        for t in range(n_steps):
            h_t = _absorb(h_ep, t)
            for l in range(n_learners):
                slot = n.learner_slot[l]
                if n.learner_kind[l] == 0:
                    a_l = greedy[l]
                else:
                    a_l = _first_argmax(qv[slot], n_actions)
                    if explore:  # a training step: the logs' max-Q (the greedy evaluation is not counted)
                        stats[3] += np.float64(qv[slot, a_l]) / n_members
                if explore:
                    u = _uniform(_absorb(_absorb(h_t, _EXPLORE), l))
                    a_rand = _draw_index(_absorb(_absorb(h_t, _RANDOM_ACTION), l), n_actions_f)
                    a_l = a_rand if u < theta_e[l] else a_l
                props[l] = a_l
                pq[l] = qr[slot, state, a_l] if n.learner_kind[l] == 0 else qv[slot, a_l]
            (finite, executed, soc_next, reward, ref_next, next_state, t_next, s0, s1, s2, s3, s4, s5, s6, s7,
             s8) = vehicle_step(b, k, levels, demand, progress, method, weights, threshold, table, t, h_t, props,
                                pq, n_learners, soc, ref, soc0, soc_drop, s0, s1, s2, s3, s4, s5, s6, s7, s8)
            if not finite:
                out_bad[r] = e * stride + t
                break
            _features(x_next, demand[t_next], soc_next, ref_next, progress[t_next], sf, si)
            for l in range(n_learners):
                if n.learner_kind[l] == 0:
                    if learn:
                        greedy[l] = _q_update(qr, n.learner_slot[l], state, next_state, executed, props[l],
                                              reward, gamma, lr_e, b.literal)
                    else:
                        greedy[l] = _first_argmax(qr[n.learner_slot[l], next_state], n_actions)
            if n_members and learn:
                c = counters[C_CURSOR]  # the replay memory's round-robin write, then the update on schedule
                for f in range(n_feat):
                    replay_obs[c, r, f] = x[f]
                    replay_next[c, r, f] = x_next[f]
                replay_action[c, r] = executed
                replay_reward[c, r] = reward * reward_scale
                counters[C_CURSOR] = (c + 1) % n_buffer
                counters[C_FILLED] = min(counters[C_FILLED] + 1, n_buffer)
                counters[C_ENV_STEPS] += 1
                counters[C_STAT_STEPS] += 1
                if counters[C_ENV_STEPS] >= starts and counters[C_ENV_STEPS] % every == 0:
                    for m in range(n_members):
                        _update_member(r, n.params[r, m], n.target[r, m], n.adam_m[r, m], n.adam_v[r, m], n, h_t,
                                       n.member_lane[m], gamma, n.lr[e], counters, acts, tacts, oacts, delta,
                                       other, grad, idx, stats, n_members)
                    counters[C_ADAM_STEP] += 1
                    if si[I_TARGET] == TARGET_HARD:
                        counters[C_HARD] = 0 if counters[C_HARD] + 1 >= si[I_TARGET_EVERY] else counters[C_HARD] + 1
                    counters[C_UPDATES] += 1
                    counters[C_STAT_UPDATES] += 1
            if n_members:
                for m in range(n_members):
                    _member_values(n.params[r, m], sizes, bias, x_next, row, qv[m], reward_scale)
            for f in range(n_feat):
                x[f] = x_next[f]
            reward_sum += np.float64(reward)
            soc = soc_next
            state = next_state
            ref = ref_next
        store_episode(r, e, s0, s1, s2, s3, s4, s5, s6, s7, s8, soc, reward_sum, out_sums, out_soc_end,
                      out_reward)
        if out_bad[r] >= 0:
            break
    if r == 0:
        for i in range(out_counters.shape[0]):
            out_counters[i] = counters[i]


TWINS = {f"{d.py_func.__module__}.{d.py_func.__name__}": d for d in (
    _features, _dense, _forward, _forward_rows, _backward, _optimize, _td_target)}
"""The kernel's own numeric pieces, compiled, by dotted name: each twins a piece of the general pipeline, whose
docstring names it (``tests/test_dqn_twins.py`` checks each against its original on random inputs)."""

# every function here is cached on its own, and the kernel links the cached callees: each carries the twins' stamp
for _kernel in (*TWINS.values(), _update_member, _member_values, _run_episodes, episodes):
    fused._stamp_dependencies(_kernel, (fused.rng, fused.lam, fused.tabular, fused.physics_scalar, fused.metrics,
                                        fused.spaces, fused))
