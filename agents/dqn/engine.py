"""The fused DQN engine: a batch's DQN learners trained by the Numba kernel of :mod:`agents.dqn.kernel`.

The learners stay :class:`~agents.dqn.learners.DQNLearners` (TorchRL modules, a TorchRL replay buffer, a torch
optimizer). The kernel reads and writes their replay memory in place: the members' one shared storage, as NumPy
views (:func:`agents.dqn.replay.kernel_views`), so no call copies it. The networks and optimizer state are small:
before each call they are packed into the kernel's arrays (:func:`pack`), and after it they are put back
(:func:`unpack`) with the replay's fill and cursor, the step and update counters and the logs' sums.
Checkpoints, policy files, greedy evaluation and ``ems simulate`` therefore see the same objects whichever engine
trained them, and a run can resume on the other engine.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import torch

from agents.dqn import kernel as K
from agents.dqn import replay
from agents import fused
from agents.dqn.network import StackedLinear
from ems.jit import compile_notice

MAX_BUFFER = 1 << 20  # the kernel draws replay indices with the float remainder, exact up to here (agents.rng)


class NetBatch(NamedTuple):
    """The DQN members of ``R`` runs for the kernel: ``M`` members, ``P`` flat weights each, ``N`` replay slots of
    ``F`` inputs. The ``learner_*`` arrays map each ensemble learner to its kind (0 tabular, 1 DQN) and slot."""

    params: np.ndarray  # [R, M, P] float32
    target: np.ndarray  # [R, M, P] float32 (unused without a target network)
    adam_m: np.ndarray  # [R, M, P] float32
    adam_v: np.ndarray  # [R, M, P] float32
    sizes: np.ndarray  # [layers + 1] int64: inputs, hidden widths, actions
    settings_f: np.ndarray  # float64, agents.dqn.kernel.F_*
    lr: np.ndarray  # [E] float64: the optimizer's learning rate in each episode (DQNLearners.lr_at)
    settings_i: np.ndarray  # int64, agents.dqn.kernel.I_*
    replay_obs: np.ndarray  # [N, R, F] float32
    replay_next: np.ndarray  # [N, R, F] float32
    replay_action: np.ndarray  # [N, R] int64
    replay_reward: np.ndarray  # [N, R] float32 (scaled)
    member_lane: np.ndarray  # [M] int64: ensemble lane of each member (keys its replay draws)
    learner_kind: np.ndarray  # [L] int64
    learner_slot: np.ndarray  # [L] int64


def supported(groups_kinds: list[str], settings) -> tuple[bool, str]:
    """Whether the kernel runs an ensemble whose learner groups have these kinds, with these DQN settings."""
    if groups_kinds.count("tabular") > 1 or groups_kinds.count("dqn") > 1:
        return False, "tabular and DQN learners interleaved (the fused DQN kernel takes one group of each)"
    if settings.input != "features":
        return False, "the one-hot DQN input (the fused DQN kernel takes the normalized features)"
    if settings.buffer_size > MAX_BUFFER:
        return False, f"a replay memory over {MAX_BUFFER} steps"
    return True, ""


def _layers(member) -> list[StackedLinear]:
    return [m for m in member["net"].modules() if isinstance(m, StackedLinear)]


def _targets(member) -> list[tuple[torch.Tensor, torch.Tensor | None]]:
    """The target network's (weight, bias) per layer, in the online layers' order."""
    params = member["loss"].target_value_network_params.flatten_keys(".")
    weights = [k for k in params.keys() if k.endswith("weight")]
    return [(params[k], params.get(k[: -len("weight")] + "bias", None)) for k in weights]


def _flat(pairs, n_runs: int) -> np.ndarray:
    """``[R, P]`` float32 from per-layer (``[R, out, in]`` weight, ``[R, out]`` bias or None) pairs."""
    parts = []
    for w, b in pairs:
        parts.append(w.detach().transpose(1, 2).reshape(n_runs, -1))
        if b is not None:
            parts.append(b.detach())
    return torch.cat(parts, 1).to(torch.float32).contiguous().numpy()


def _unflat(flat: np.ndarray, pairs) -> None:
    """Write ``[R, P]`` back into the (weight, bias) tensors in place."""
    src = torch.from_numpy(flat)
    o = 0
    with torch.no_grad():
        for w, b in pairs:
            n_runs, n_out, n_in = w.shape
            w.copy_(src[:, o:o + n_in * n_out].reshape(n_runs, n_in, n_out).transpose(1, 2))
            o += n_in * n_out
            if b is not None:
                b.copy_(src[:, o:o + n_out])
                o += n_out


def _adam_pairs(member, key: str):
    """Adam's ``key`` state of every (weight, bias), or None before the optimizer's first step."""
    opt = member["opt"]
    out = []
    for layer in _layers(member):
        states = [opt.state.get(p) for p in (layer.weight, layer.bias) if p is not None]
        if not all(states):
            return None
        out.append((states[0][key], states[1][key] if layer.bias is not None else None))
    return out


def settings_arrays(dqn) -> tuple[np.ndarray, np.ndarray]:
    """``NetBatch.settings_f`` and ``settings_i`` of :class:`~agents.dqn.learners.DQNLearners` ``dqn``: its
    settings, input scales and (under Adam) its optimizer's betas and eps, at the kernel's ``F_*`` / ``I_*``."""
    s = dqn.settings
    lo, hi = dqn.soc_range
    settings_f = np.array([0.9, 0.999, 1e-8, 1.0 - (1.0 - s.tau), s.reward_scale, dqn.demand_scale_kw, lo, hi - lo,
                           dqn.deviation_range], dtype=np.float64)
    if s.optimizer == "adam":
        group = dqn.members[0]["opt"].param_groups[0]
        settings_f[K.F_BETA1], settings_f[K.F_BETA2] = group["betas"]
        settings_f[K.F_EPS] = group["eps"]
    target_mode = {"none": K.TARGET_NONE, "soft": K.TARGET_SOFT, "hard": K.TARGET_HARD}[s.target]
    settings_i = np.array([s.optimizer == "adam", s.batch_size, s.buffer_size, s.learning_starts, s.train_every,
                           target_mode, s.target_every, s.double_dqn, "deviation" in dqn.extra_inputs,
                           "progress" in dqn.extra_inputs, s.bias], dtype=np.int64)
    return settings_f, settings_i


def pack(trainer, episode0: int, n_episodes: int = 1, learn: bool = True
         ) -> tuple[fused.KernelBatch, NetBatch, np.ndarray]:
    """The kernel's inputs for ``n_episodes`` from 1-based ``episode0`` and its counters. Without ``learn`` the
    kernel does not touch the replay memory, and an empty one is not allocated for it."""
    agent, b = trainer.agent, trainer.batch
    tab = [g for g in agent.groups if g.kind == "tabular"]
    dqn = next(g for g in agent.groups if g.kind == "dqn")
    n_runs, s = b.n_runs, dqn.settings
    if tab:
        if tab[0].layout != "run":
            raise ValueError("the fused path needs the run-major Q-table layout (Trainer(engine='fused') builds it)")
        tab[0].forget_rows()
        q, literal = tab[0].q.numpy(), tab[0].update_rule == "literal"
    else:
        q, literal = np.zeros((n_runs, 0, 1, trainer.stepper.n_actions), dtype=np.float32), False
    kb = fused.batch_arrays(agent, trainer.stepper, trainer.grid, b.seeds, b.soc0, b.gamma, b.lr_schedule, episode0,
                            n_episodes, q, literal, trainer.episode_cycles)  # a training episode's cycles, if drawn
    members = dqn.members
    stack = lambda arrays: np.ascontiguousarray(np.stack(arrays, 1))  # noqa: E731 - [R, M, P]
    params = stack([_flat([(l.weight, l.bias) for l in _layers(m)], n_runs) for m in members])
    target = stack([_flat(_targets(m), n_runs) for m in members]) if s.target != "none" else params.copy()
    moments = [(_adam_pairs(m, "exp_avg"), _adam_pairs(m, "exp_avg_sq")) for m in members]
    adam_m = stack([_flat(a, n_runs) if a else np.zeros_like(params[:, 0]) for a, _ in moments])
    adam_v = stack([_flat(v, n_runs) if v else np.zeros_like(params[:, 0]) for _, v in moments])
    step = 0
    if moments[0][0] is not None and s.optimizer == "adam":
        step = int(members[0]["opt"].state[_layers(members[0])[0].weight]["step"])
    sizes = np.array([dqn.in_features, *s.hidden, dqn.n_actions], dtype=np.int64)
    settings_f, settings_i = settings_arrays(dqn)
    if learn or dqn.storage.initialized:
        obs, nxt, act, rew = replay.kernel_views(dqn.writer, n_runs, dqn.in_features)  # the kernel writes them
    else:
        obs = nxt = np.zeros((0, n_runs, dqn.in_features), dtype=np.float32)
        act, rew = np.zeros((0, n_runs), dtype=np.int64), np.zeros((0, n_runs), dtype=np.float32)
    hard = members[0]["updater"].counter if s.target == "hard" else 0
    counters = np.array([dqn.env_steps, dqn.updates, replay.cursor(dqn.writer), len(dqn.writer), step, hard, 0, 0],
                        dtype=np.int64)
    kinds, slots, seen = [], [], {"tabular": 0, "dqn": 0}
    for g in agent.groups:
        for _ in range(g.n_learners):
            kinds.append(0 if g.kind == "tabular" else 1)
            slots.append(seen[g.kind])
            seen[g.kind] += 1
    lr = np.array([dqn.lr_at(episode0 + e) for e in range(n_episodes)], dtype=np.float64)
    nb_ = NetBatch(params=params, target=target, adam_m=adam_m, adam_v=adam_v, sizes=sizes, settings_f=settings_f,
                   lr=lr, settings_i=settings_i, replay_obs=obs, replay_next=nxt, replay_action=act, replay_reward=rew,
                   member_lane=np.arange(len(members), dtype=np.int64) + dqn.lane_offset,
                   learner_kind=np.array(kinds, dtype=np.int64), learner_slot=np.array(slots, dtype=np.int64))
    return kb, nb_, counters


def unpack(trainer, n: NetBatch, counters: np.ndarray, stats: np.ndarray, last_episode: int) -> None:
    """Put the kernel's results back into the trainer's DQN learners (see the module's docstring), their
    optimizers at ``last_episode``'s learning rate, as :meth:`DQNLearners.learn` leaves them."""
    dqn = next(g for g in trainer.agent.groups if g.kind == "dqn")
    s = dqn.settings
    adam_step = int(counters[K.C_ADAM_STEP])
    replay.adopt_kernel_writes(dqn.writer, int(counters[K.C_FILLED]), int(counters[K.C_CURSOR]))
    for i, m in enumerate(dqn.members):
        layers = _layers(m)
        _unflat(n.params[:, i], [(l.weight, l.bias) for l in layers])
        if s.target != "none":
            _unflat(n.target[:, i], _targets(m))
        if s.optimizer == "adam" and adam_step:
            opt = m["opt"]
            for layer in layers:
                for p in (layer.weight, layer.bias):
                    if p is not None and not opt.state.get(p):
                        opt.state[p] = {"step": torch.tensor(0.0), "exp_avg": torch.zeros_like(p),
                                        "exp_avg_sq": torch.zeros_like(p)}
            _unflat(n.adam_m[:, i], _adam_pairs(m, "exp_avg"))
            _unflat(n.adam_v[:, i], _adam_pairs(m, "exp_avg_sq"))
            for layer in layers:
                for p in (layer.weight, layer.bias):
                    if p is not None:
                        opt.state[p]["step"].fill_(float(adam_step))
        if s.target == "hard":
            m["updater"].counter = int(counters[K.C_HARD])
    dqn.env_steps, dqn.updates = int(counters[K.C_ENV_STEPS]), int(counters[K.C_UPDATES])
    st = torch.from_numpy(stats)
    for j, key in enumerate(("loss", "td_error", "grad_norm", "max_q")):
        dqn._stats[key] += st[:, j]
    dqn._stat_updates += int(counters[K.C_STAT_UPDATES])
    dqn._stat_steps += float(counters[K.C_STAT_STEPS])
    dqn.set_episode_lr(last_episode)


def run_episodes(trainer, episode0: int, n_episodes: int = 1, explore: bool = True, learn: bool = True):
    """Train ``n_episodes`` of the trainer's batch in the kernel (or, without ``explore`` and ``learn``, drive its
    greedy policy; nothing is written back then); returns the tabular kernel's
    ``(sums [E, R, N_SUMS], soc_end [E, R], reward_sum [E, R])`` and raises
    :class:`~ems.errors.NumericalError` at the first run whose SoC or reward stopped being finite."""
    kb, n, counters = pack(trainer, episode0, n_episodes, learn)
    fused.check_cycles(kb)
    steps = np.diff(kb.cycle_start)[kb.cycle_of]  # [E, R]
    if (steps != steps[:, :1]).any():
        raise ValueError("the DQN kernel's runs share their step counters: in each episode every run's cycle must "
                         "have the same length")
    out = fused.episode_outputs(n_episodes, trainer.n_runs)
    stats = np.zeros((trainer.n_runs, K.N_STATS), dtype=np.float64)
    with compile_notice("the fused DQN training kernel", K.episodes):
        K.episodes(kb, n, explore, learn, *out, stats, counters)
    if learn:
        unpack(trainer, n, counters, stats, episode0 + n_episodes - 1)
    return fused.episode_results(kb, *out)
