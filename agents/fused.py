"""Fused fast path for tabular ensembles: schedules, LAM, physics and Q update in one Numba kernel.

The kernel runs whole episodes per call, in parallel over runs, each run's Q-tables staying in cache
while it loops over time. It holds no arithmetic of its own: every step is a chain of scalar twins that
live beside their tensor originals and are compiled here (:data:`TWINS`), in the same float precision, with
the same counter-based random numbers (``agents.rng``), so on the same seeds its Q-tables and metrics equal
the general pipeline's bit for bit (tested, and each twin against its original in ``tests/test_twins.py``).
Its inputs are one :class:`KernelBatch` of plain arrays. DQN learners run in its sibling,
:mod:`agents.dqn.kernel`; anything neither covers (a GPU device, float64 Q-tables) goes through the general
pipeline.
"""

from __future__ import annotations

import hashlib
import types
from pathlib import Path
from typing import NamedTuple

import numpy as np
import torch

from agents import lam, rng, tabular
from ems import metrics, physics_scalar
from ems.jit import compile_notice
from ems.jit import numba as nb  # the project's threading layer (see ems.jit)
from ems.physics_scalar import K_DT_S
from envs import spaces

_EXPLORE, _RANDOM_ACTION, _LAM = int(rng.Purpose.EXPLORE), int(rng.Purpose.RANDOM_ACTION), int(rng.Purpose.LAM)
_RANDOM = int(lam.LamMethod.RANDOM)
N_SUMS = metrics.N_SUMS


def _inline(fn, *callees):
    """``fn`` (a twin in plain Python) compiled for inlining into the kernel, its calls to the twins it uses
    going to their compiled versions ``callees`` (the plain originals cannot be called from compiled code)."""
    scope = dict(fn.__globals__)
    scope.update({c.py_func.__name__: c for c in callees})
    clone = types.FunctionType(fn.__code__, scope, fn.__name__, fn.__defaults__, fn.__closure__)
    clone.__qualname__, clone.__doc__ = fn.__qualname__, fn.__doc__
    return nb.njit(inline="always")(clone)


_mix32 = _inline(rng.mix32_scalar)
_absorb = _inline(rng.absorb_scalar, _mix32)
_seed_hash = _inline(rng.seed_hash_scalar, _mix32)
_uniform = _inline(rng.uniform_scalar)
_draw_index = _inline(rng.index_scalar)
_state_code = _inline(spaces.state_index_scalar)
_cell_tables = _inline(physics_scalar.cell_tables_scalar)
_pack_limits = _inline(physics_scalar.pack_power_limits_scalar)
_fuel_power = _inline(physics_scalar.fuel_power_scalar)
_power_step = _inline(physics_scalar.step_scalar, _cell_tables, _pack_limits, _fuel_power)
_reward = _inline(physics_scalar.reward_scalar)
_soc_reference = _inline(physics_scalar.soc_reference_scalar)
_step_sums = _inline(metrics.step_sums_scalar)
_snap = _inline(lam.snap_to_level_scalar)
_combine = _inline(lam.combine_scalar, _snap)
_first_argmax = _inline(tabular.first_argmax_scalar)
_q_update = _inline(tabular.q_update_scalar, _first_argmax)

TWINS = {f"{d.py_func.__module__}.{d.py_func.__name__}": d for d in (
    _mix32, _absorb, _seed_hash, _uniform, _draw_index, _state_code, _cell_tables, _pack_limits, _fuel_power, _power_step,
    _reward, _soc_reference, _step_sums, _snap, _combine, _first_argmax, _q_update)}
"""Every twin the kernel runs, compiled, by the dotted name of its plain-Python source."""


@nb.njit(inline="always")
def vehicle_step(b, k, levels, demand, progress, method, weights, threshold, table, t, h_t, props, pq, n_learners, soc,
                 ref, soc0, soc_drop, s0, s1, s2, s3, s4, s5, s6, s7, s8):
    """One step of a run once its learners have proposed (``props``, values ``pq``): the LAM's choice, the physics,
    the reward, the step's metric terms, and what the learners see next. Shared by this kernel and the DQN kernel
    (``agents.dqn.kernel``). ``k`` .. ``progress`` are ``b``'s physics constants and levels and the episode's cycle's
    demand and progress, and
    ``method`` .. ``table`` the run's LAM parameters, all taken out of ``b`` once per call or run by the caller
    (a per-step array view costs a reference-count pair, about 5 % of the step). ``s0..s8`` are the episode's metric sums so far (scalars, so that they
    stay in registers; the parallel loop's analysis fails on a nested tuple). Returns ``(finite, executed,
    soc_next, reward, ref_next, next_state, t_next)`` and the nine sums with this step's terms added; ``finite``
    is False when the SoC or the reward stopped being finite."""
    y = 0.0  # the LAM's Y, drawn for the random method only
    if n_learners > 1 and method == _RANDOM:
        y = _uniform(_absorb(_absorb(h_t, _LAM), 0))
    action = _combine(method, props, pq, n_learners, levels, weights, threshold, y, table, b.use_table)
    (soc_next, _, _, fuel, loss_e, _, chem, loss_b, _, met, unmet, surplus, guard,
     flagged) = _power_step(soc, demand[t], levels[action], k, b.ocv_V, b.resistance_ohm)
    reward = _reward(soc, ref, fuel, chem, loss_e, loss_b, unmet, k)
    m0, m1, m2, m3, m4, m5, m6, m7, m8 = _step_sums(fuel, chem, met, unmet, surplus, loss_e, loss_b, guard, flagged,
                                                    k[K_DT_S])
    finite = np.isfinite(soc_next) and np.isfinite(reward)
    executed = b.guard_action if guard else action
    t_next = (t + 1) % demand.shape[0]
    ref_next = _soc_reference(soc0, soc_drop, progress[t_next], k)
    next_state = _state_code(demand[t_next], soc_next, ref_next, progress[t_next], b.grid, b.power_bins, b.soc_bins)
    return (finite, executed, soc_next, reward, ref_next, next_state, t_next, s0 + m0, s1 + m1, s2 + m2, s3 + m3,
            s4 + m4, s5 + m5, s6 + m6, s7 + m7, s8 + m8)


@nb.njit(inline="always")
def store_episode(r, e, s0, s1, s2, s3, s4, s5, s6, s7, s8, soc, reward_sum, out_sums, out_soc_end,
                  out_reward) -> None:
    """An episode's results of run ``r``: its nine metric sums, end SoC and reward sum."""
    row = out_sums[e, r]
    row[0], row[1], row[2], row[3], row[4] = s0, s1, s2, s3, s4
    row[5], row[6], row[7], row[8] = s5, s6, s7, s8
    out_soc_end[e, r] = np.float64(soc)
    out_reward[e, r] = reward_sum


class KernelBatch(NamedTuple):
    """Everything the kernel reads: ``R`` runs of ``L`` learners, ``S`` states, ``A`` actions, ``T`` steps, ``E``
    episodes. Arrays are C-contiguous NumPy, mostly views of the trainer's tensors (:func:`kernel_batch`)."""

    q: np.ndarray  # [R, L, S, A] float32: the Q-tables, learnt in place
    demand_kw: np.ndarray  # [C] float32: the cycles' DC-link demand, end to end (one cycle: its T steps)
    progress: np.ndarray  # [C] float32: each cycle's fraction done at each step (the SoC reference's clock)
    cycle_start: np.ndarray  # [K + 1] int64: cycle k is demand_kw[cycle_start[k]:cycle_start[k + 1]]
    cycle_of: np.ndarray  # [E, R] int64: the cycle each run drives in each episode
    seeds: np.ndarray  # [R] int64
    soc0: np.ndarray  # [R] float32: initial SoC
    soc_drop: np.ndarray  # [R] float32: SoC_ref - SoC0, as Powertrain.soc_reference computes it
    gamma: np.ndarray  # [R] float32
    lam_method: np.ndarray  # [R] int64, an agents.lam.LamMethod each
    weights: np.ndarray  # [R, L] float32: the weighted method's proportions
    threshold: np.ndarray  # [R] float64: the random method's T
    lam_table: np.ndarray  # [R, A ** L] uint8 (agents.lam.weighted_table), or [R, 1] zeros when not used
    use_table: bool
    episode0: int  # the 1-based episode of theta[0] and lr[0] (it keys the draws)
    theta: np.ndarray  # [E, R, L] float64: exploration probability of every learner
    lr: np.ndarray  # [E, R] float32: learning rate
    levels_kw: np.ndarray  # [A] float32: EGU power of each action
    guard_action: int  # the action the SoC guard runs
    literal: bool  # the paper's literal update (agents.tabular)
    physics: np.ndarray  # [20] float32: ems.physics_scalar.step_constants
    ocv_V: np.ndarray  # [G + 1] float32: Powertrain.cell_table_points
    resistance_ohm: np.ndarray  # [G + 1] float32
    grid: np.ndarray  # [6] float32: envs.spaces.StateGrid.scalar_constants
    power_bins: int
    soc_bins: int


_F32, _F64, _I64 = np.dtype(np.float32), np.dtype(np.float64), np.dtype(np.int64)
_DTYPES = tuple((KernelBatch._fields.index(name), name, dtype) for name, dtype in (
    ("q", _F32), ("demand_kw", _F32), ("progress", _F32), ("cycle_start", _I64), ("cycle_of", _I64), ("seeds", _I64),
    ("soc0", _F32), ("soc_drop", _F32),
    ("gamma", _F32), ("lam_method", _I64), ("weights", _F32), ("threshold", _F64), ("lam_table", np.dtype(np.uint8)),
    ("theta", _F64), ("lr", _F32), ("levels_kw", _F32), ("physics", _F32), ("ocv_V", _F32), ("resistance_ohm", _F32),
    ("grid", _F32)))


def supported(device, dtype, learner_kinds) -> tuple[bool, str]:
    """Whether the fused kernel can run a batch on ``device`` in ``dtype`` with these learner kinds, and why not."""
    device = torch.device(device)
    if device.type != "cpu":
        return False, f"device {device} (the fused kernel runs on the CPU)"
    if dtype != torch.float32:
        return False, "float64 (the fused kernel is float32)"
    if any(kind != "tabular" for kind in learner_kinds):
        return False, "non-tabular learners"
    return True, ""


def kernel_batch(agent, stepper, grid, seeds, soc0, gamma, lr_schedule, episode0: int,
                 n_episodes: int = 1, cycles=None) -> KernelBatch:
    """The :class:`KernelBatch` of an all-tabular :class:`~agents.ensemble.EnsembleAgent` on a
    :class:`~envs.core.CycleStepper` and :class:`~envs.spaces.StateGrid`, for ``n_episodes`` episodes from 1-based
    ``episode0``: per-run ``seeds``, ``soc0`` and ``gamma`` tensors and the learning-rate schedule. Every run drives
    the stepper's cycle, or with ``cycles`` (:class:`~envs.core.EpisodeCycles`, ``of`` ``[E, R]``) the cycle it
    drew for each episode. Its ``q`` shares the learners' memory; build it right before the run (it drops the
    learners' kept rows)."""
    if len(agent.groups) != 1 or agent.groups[0].kind != "tabular":
        raise ValueError("the fused path runs one group of tabular learners")
    learners = agent.groups[0]
    if learners.layout != "run":
        raise ValueError("the fused path needs the run-major Q-table layout (Trainer(engine='fused') builds it)")
    learners.forget_rows()  # the kernel writes the table behind torch's back
    return batch_arrays(agent, stepper, grid, seeds, soc0, gamma, lr_schedule, episode0, n_episodes, learners.q.numpy(),
                        learners.update_rule == "literal", cycles)


def batch_arrays(agent, stepper, grid, seeds, soc0, gamma, lr_schedule, episode0: int, n_episodes: int, q: np.ndarray,
                 literal: bool, cycles=None) -> KernelBatch:
    """:func:`kernel_batch` around given tabular tables ``q`` ``[R, Lt, S, A]`` (``Lt`` may be 0 or fewer than the
    agent's learners: the DQN kernel, :mod:`agents.dqn.kernel`, takes the other members from elsewhere)."""
    pt = stepper.powertrain
    if cycles is None:  # the stepper's one cycle (the same arrays as before cycles could be drawn)
        demand, progress = stepper.demand_kw.numpy(), stepper.progress.numpy()
        start = np.array([0, demand.shape[0]], dtype=np.int64)
        cycle_of = np.zeros((n_episodes, seeds.numel()), dtype=np.int64)
    else:
        st = cycles.stack
        demand, progress, start = st.demand_kw.numpy(), st.progress.numpy(), st.start.numpy()
        cycle_of = np.ascontiguousarray(cycles.of.numpy().reshape(n_episodes, seeds.numel()))
    episodes = range(episode0, episode0 + n_episodes)
    table = agent.lam_table  # the weighted method's precomputed snaps (None when not built)
    use_table = table is not None and table.dtype == torch.uint8
    ocv, res = pt.cell_table_points()
    return KernelBatch(
        q=q, demand_kw=demand, progress=progress, cycle_start=start, cycle_of=cycle_of, seeds=seeds.numpy(),
        soc0=soc0.numpy(), soc_drop=(pt.params.supervisor.soc_ref - soc0).numpy(),
        gamma=gamma.numpy(), lam_method=agent.lam_method.numpy(), weights=agent.weights.numpy(),
        threshold=agent.threshold.numpy(),
        lam_table=table.numpy() if use_table else np.zeros((seeds.numel(), 1), dtype=np.uint8), use_table=use_table,
        episode0=episode0, theta=torch.stack([agent.theta(e) for e in episodes]).numpy(),
        lr=torch.stack([lr_schedule(e).to(torch.float32) for e in episodes]).numpy(),
        levels_kw=stepper.egu_levels_kw.numpy(), guard_action=int(stepper.guard_action),
        literal=literal, physics=physics_scalar.step_constants(pt), ocv_V=ocv.numpy(),
        resistance_ohm=res.numpy(), grid=grid.scalar_constants(), power_bins=grid.power_bins, soc_bins=grid.soc_bins)


def _check(b: KernelBatch) -> None:
    """Refuse a bundle the kernel was not compiled for (another dtype or layout would compile a new kernel)."""
    for i, name, dtype in _DTYPES:
        a = b[i]
        if not isinstance(a, np.ndarray) or a.dtype != dtype or not a.flags.c_contiguous:
            raise ValueError(f"KernelBatch.{name} must be a C-contiguous {dtype.name} array")
    n_runs, n_learners, _, n_actions = b.q.shape
    if b.theta.shape[1:] != (n_runs, n_learners) or b.lr.shape != b.theta.shape[:2] or b.levels_kw.shape != (n_actions,):
        raise ValueError("KernelBatch: theta, lr and levels_kw do not match the Q-tables")
    check_cycles(b)


def check_cycles(b: KernelBatch) -> None:
    """Refuse cycle indices out of range: the kernels read the cycles without bounds checks."""
    start, n_cycles = b.cycle_start, b.cycle_start.shape[0] - 1
    if (n_cycles < 1 or start[0] != 0 or start[-1] != b.demand_kw.shape[0] or b.progress.shape[0] < start[-1]
            or bool((np.diff(start) < 1).any()) or b.cycle_of.shape != b.lr.shape
            or (b.cycle_of.size and not 0 <= int(b.cycle_of.min()) <= int(b.cycle_of.max()) < n_cycles)):
        raise ValueError("KernelBatch: cycle_start and cycle_of do not describe the cycles of demand_kw")


def run_episodes(batch, episode0: int | None = None, n_episodes: int | None = None, explore: bool = True,
                 learn: bool = True):
    """Run the episodes of ``batch`` (a :class:`KernelBatch`) in place on its Q-tables.

    Returns ``(sums [E, R, N_SUMS] float64, soc_end [E, R], reward_sum [E, R])``, the sums in the order of
    :data:`ems.metrics.METRIC_SUMS`. A run whose SoC or reward stops being finite stops at that step, before
    the value reaches its tables, and raises :class:`~ems.errors.NumericalError`. An object with a
    ``kernel_batch(episode0, n_episodes)`` method (a Trainer) may stand for ``batch``, with ``episode0`` and
    ``n_episodes`` then naming the episodes (``experiments.speed.bench`` calls it so).
    """
    if not isinstance(batch, KernelBatch):
        batch = batch.kernel_batch(1 if episode0 is None else episode0, n_episodes or 1)
    elif episode0 is not None or n_episodes is not None:
        raise ValueError("a KernelBatch carries its episodes (episode0, theta, lr)")
    _check(batch)
    out = episode_outputs(*batch.lr.shape)
    with compile_notice("the fused training kernel", _episodes):
        _episodes(batch, explore, learn, *out)
    return episode_results(batch, *out)


def episode_outputs(n_episodes: int, n_runs: int) -> tuple[np.ndarray, ...]:
    """The arrays a kernel fills: metric sums ``[E, R, N_SUMS]``, end SoCs and reward sums ``[E, R]``, and each
    run's first non-finite step (``-1``: none)."""
    return (np.zeros((n_episodes, n_runs, N_SUMS), dtype=np.float64), np.zeros((n_episodes, n_runs), dtype=np.float64),
            np.zeros((n_episodes, n_runs), dtype=np.float64), np.full(n_runs, -1, dtype=np.int64))


def episode_results(batch: KernelBatch, sums, soc_end, reward, bad):
    """:func:`episode_outputs` as tensors, or :class:`~ems.errors.NumericalError` at the first run that stopped."""
    hit = np.flatnonzero(bad >= 0)
    if hit.size:
        from ems.errors import NumericalError

        i = int(hit[0])
        e, t = divmod(int(bad[i]), batch.demand_kw.shape[0])
        raise NumericalError(i, t, "soc or reward", batch.episode0 + e, seed=int(batch.seeds[i]))
    return torch.from_numpy(sums), torch.from_numpy(soc_end), torch.from_numpy(reward)


@nb.njit(parallel=True, cache=True, nogil=True)
def _episodes(b, explore, learn, out_sums, out_soc_end, out_reward, out_bad):
    q, k, levels = b.q, b.physics, b.levels_kw
    n_runs, n_learners, _, n_actions = q.shape
    n_actions_f = np.float64(n_actions)
    n_episodes = b.theta.shape[0]
    stride = b.demand_kw.shape[0]  # out_bad's steps per episode: every cycle's, end to end
    for r in nb.prange(n_runs):
        props = np.empty(n_learners, dtype=np.int64)
        pq = np.empty(n_learners, dtype=np.float32)
        greedy = np.empty(n_learners, dtype=np.int64)  # first argmax of each learner's row at ``state``
        qr = q[r]
        method, weights, threshold, table = b.lam_method[r], b.weights[r], b.threshold[r], b.lam_table[r]
        soc0, soc_drop, gamma = b.soc0[r], b.soc_drop[r], b.gamma[r]
        h_seed = _seed_hash(b.seeds[r])
        for e in range(n_episodes):
            c = b.cycle_of[e, r]  # this episode's cycle, as views of its steps
            lo, hi = b.cycle_start[c], b.cycle_start[c + 1]
            demand, progress = b.demand_kw[lo:hi], b.progress[lo:hi]
            n_steps = hi - lo
            h_ep = _absorb(h_seed, b.episode0 + e)
            soc = soc0
            s0 = s1 = s2 = s3 = s4 = s5 = s6 = s7 = s8 = 0.0  # the metric sums, in registers
            reward_sum = 0.0
            lr_e = b.lr[e, r]
            theta_e = b.theta[e, r]
            ref = _soc_reference(soc0, soc_drop, progress[0], k)
            state = _state_code(demand[0], soc, ref, progress[0], b.grid, b.power_bins, b.soc_bins)
            for l in range(n_learners):
                greedy[l] = _first_argmax(qr[l, state], n_actions)
            for t in range(n_steps):
                h_t = _absorb(h_ep, t)
                for l in range(n_learners):
                    a_l = greedy[l]
                    if explore:
                        u = _uniform(_absorb(_absorb(h_t, _EXPLORE), l))
                        # the random action is drawn every step and selected without a branch: exploring is a
                        # coin flip, which a branch predictor cannot learn
                        a_rand = _draw_index(_absorb(_absorb(h_t, _RANDOM_ACTION), l), n_actions_f)
                        a_l = a_rand if u < theta_e[l] else a_l
                    props[l] = a_l
                    pq[l] = qr[l, state, a_l]
                (finite, executed, soc_next, reward, ref_next, next_state, t_next, s0, s1, s2, s3, s4, s5, s6, s7,
                 s8) = vehicle_step(b, k, levels, demand, progress, method, weights, threshold, table, t, h_t, props,
                                    pq, n_learners, soc, ref, soc0, soc_drop, s0, s1, s2, s3, s4, s5, s6, s7, s8)
                if not finite:
                    out_bad[r] = e * stride + t  # stop this run before the value reaches its tables
                    break
                for l in range(n_learners):
                    if learn:
                        greedy[l] = _q_update(qr, l, state, next_state, executed, props[l], reward, gamma, lr_e,
                                              b.literal)
                    else:
                        greedy[l] = _first_argmax(qr[l, next_state], n_actions)
                reward_sum += np.float64(reward)
                soc = soc_next
                state = next_state
                ref = ref_next
            store_episode(r, e, s0, s1, s2, s3, s4, s5, s6, s7, s8, soc, reward_sum, out_sums, out_soc_end,
                          out_reward)
            if out_bad[r] >= 0:
                break


def _stamp_dependencies(kernel, modules) -> None:
    """Make the kernel's on-disk cache depend on the twins' source files too.

    Numba checks only the kernel's own file before reusing its cached machine code, so an edited twin in another
    module would otherwise run stale (a limit its caching notes state); the contents of those files are folded
    into the stamp it compares. Without Numba's cache internals, caching stays as Numba made it."""
    digest = hashlib.sha256()
    for m in modules:
        digest.update(Path(m.__file__).read_bytes())
    try:
        cache_file = kernel._cache._cache_file  # noqa: SLF001 - Numba has no public hook for this
        cache_file._source_stamp = (cache_file._source_stamp, digest.hexdigest())
    except AttributeError:
        pass


_stamp_dependencies(_episodes, (rng, lam, tabular, physics_scalar, metrics, spaces))
