"""DQN base learners built from TorchRL's parts, many independent runs trained as one batch.

Each of the ``R`` runs of a batch has its own Q-network, target network, replay buffer, optimizer state
and exploration schedule; they are held as stacked tensors so that one call serves all runs:

* the Q-network is TorchRL's :class:`~torchrl.modules.MLP` whose layers are
  :class:`~agents.dqn.network.StackedLinear` (weights ``[R, out, in]``, evaluated with batched matrix products),
  wrapped in a :class:`~torchrl.modules.QValueActor`;
* the update is :meth:`DQNLearners.gradient_step`, CleanRL's step written out: the TD target as
  :class:`~torchrl.objectives.DQNLoss` computes it (double DQN optional; the ``DQNLoss`` holds the online and
  target parameters), and the objective ``sum over runs of mean over the run's minibatch of (Q - y)^2 / 2``, so
  each run's gradient is exactly the gradient of its own loss, whatever else is in the batch;
* the replay memory is one :class:`~torchrl.data.LazyTensorStorage` of time slots, each holding every run's
  transition ``[R]``, shared by the members (they store the same transitions; :mod:`agents.dqn.replay`); each
  member samples it through its own :class:`~torchrl.data.ReplayBuffer`, whose
  :class:`~agents.dqn.replay.RunSampler` draws each run's minibatch from its own column with the counter-based
  random numbers of :mod:`agents.rng` (purpose ``REPLAY``);
* the target network follows :class:`~torchrl.objectives.SoftUpdate` or
  :class:`~torchrl.objectives.HardUpdate` (or is absent);
* exploration is epsilon-greedy with epsilon from the same :class:`~agents.schedules.BatchedSchedule` as
  the tabular learners and the same draws (the ensemble passes them in), so the LAM and the trainer treat
  a DQN learner exactly like a tabular one.

Initial weights come from a generator seeded by ``hash(seed, INIT, lane)``, so a run's numbers do not
depend on the batch around it.

The tabular learner is the special case of a one-hot input, no hidden layer, no bias, zero initial
weights, no target network, a replay of one and SGD at the tabular learning rate (a test checks that the
two make the same updates).
"""

from __future__ import annotations

import logging
import warnings

import torch
import torch.nn.functional as F
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import Tensor
from torchrl.data import ReplayBuffer
from torchrl.modules import QValueActor
from torchrl.objectives import DQNLoss, HardUpdate, SoftUpdate

from agents import rng
from agents.dqn import checkpoint
from agents.dqn.network import StackedLinear, make_q_network
from agents.dqn import replay
from agents.dqn.replay import RunSampler
from agents.dqn.settings import DQNSettings
from agents.frozen import network_input
from agents.schedules import BatchedSchedule

# TorchRL logs storage initializations at INFO on stdout, which would corrupt ``--json`` outputs
logging.getLogger("torchrl").setLevel(max(logging.WARNING, logging.getLogger("torchrl").level))


def make_optimizer(params, settings: DQNSettings) -> torch.optim.Optimizer:
    """The members' optimizer at ``settings.lr``: :class:`torch.optim.Adam` at its default betas and eps, or plain
    :class:`torch.optim.SGD`. Its twin in the fused kernel is ``agents.dqn.kernel._optimize``."""
    if settings.optimizer == "adam":
        return torch.optim.Adam(params, lr=settings.lr)
    return torch.optim.SGD(params, lr=settings.lr)


class DQNLearners:
    """``L`` DQN learners for each of ``R`` runs: the ensemble's group interface (see :mod:`agents.ensemble`).

    Args:
        schedule: E2E exploration schedule ``[R, L]``.
        seeds: ``[R]`` run seeds (initialization and replay sampling).
        n_states: size of the tabular state code (for the one-hot input).
        n_actions: EGU levels.
        gamma: ``[R]`` discount factors.
        lane_offset: index of the first of these learners in the ensemble.
        demand_scale_kw: demand that maps to 1 in the normalized input.
        extra_inputs: continuous inputs after (demand, SoC) (:func:`dqn_extra_inputs`): ``"deviation"``,
            ``(SoC - SoC_target) / deviation_range``, and ``"progress"``, the cycle's fraction in [0, 1].
        episodes: the training's number of episodes, where a ``linear`` learning-rate schedule ends (required
            by that schedule).
    """

    kind = "dqn"

    def __init__(self, schedule: BatchedSchedule, seeds: Tensor, n_states: int, n_actions: int, gamma: Tensor,
                 settings: DQNSettings = DQNSettings(), *, lane_offset: int = 0, demand_scale_kw: float = 253.0,
                 soc_range: tuple[float, float] = (0.0, 1.0), extra_inputs: tuple[str, ...] = (),
                 deviation_range: float = 0.1, episodes: int | None = None, device=None):
        self.schedule = schedule
        self.settings = s = settings
        self.n_runs, self.n_learners = schedule.shape
        self.n_states, self.n_actions = n_states, n_actions
        self.lane_offset = lane_offset
        self.device = torch.device(device) if device is not None else torch.device("cpu")
        self.seeds = seeds.to(self.device)
        self.demand_scale_kw = demand_scale_kw
        self.soc_range = soc_range
        unknown = set(extra_inputs) - {"deviation", "progress"}
        if unknown:
            raise ValueError(f"unknown DQN inputs {sorted(unknown)}; expected deviation, progress")
        self.extra_inputs = tuple(extra_inputs)
        self.deviation_range = float(deviation_range)
        if s.lr_schedule not in ("constant", "linear"):
            raise ValueError(f"unknown DQN learning-rate schedule {s.lr_schedule!r}; expected constant or linear")
        if s.lr_schedule == "linear" and episodes is None:
            raise ValueError("the linear DQN learning-rate schedule needs the training's number of episodes")
        self.episodes = 1 if episodes is None else int(episodes)  # the linear rate reaches lr_end there
        self._lr_episode = None  # the episode whose rate the optimizers hold (set_episode_lr)
        self.in_features = n_states if s.input == "one_hot" else 2 + len(self.extra_inputs)
        self.env_steps = 0
        self.updates = 0
        self._reset_stats()
        self.gamma = gamma.to(self.device, torch.float32).view(self.n_runs, 1, 1)  # [R, 1, 1], per run
        self.storage = replay.shared_storage(s.buffer_size, self.device)  # [time] slots of [R] runs, every member's
        self.members = [self._make_member(l) for l in range(self.n_learners)]
        self.writer = self.members[0]["buffer"]  # the buffer that writes the shared storage

    # --- construction ------------------------------------------------------------------------------------
    def _make_member(self, l: int) -> dict:
        s, R = self.settings, self.n_runs
        net = make_q_network(R, self.in_features, self.n_actions, s, device=self.device)
        lane = self.lane_offset + l
        layers = [m for m in net.modules() if isinstance(m, StackedLinear)]
        for r, seed in enumerate(self.seeds.tolist()):
            g = torch.Generator().manual_seed(rng.hash_int(seed, 0, 0, rng.Purpose.INIT, lane))
            for layer in layers:
                if s.init == "zeros":
                    with torch.no_grad():
                        layer.weight[r].zero_()
                        if layer.bias is not None:
                            layer.bias[r].zero_()
                else:
                    layer.reset_run(r, g)
        actor = QValueActor(TensorDictModule(net, in_keys=["observation"], out_keys=["action_value"]),
                            in_keys=["observation"], action_space="categorical")
        loss = DQNLoss(actor, loss_function="l2", delay_value=s.target != "none", double_dqn=s.double_dqn,
                       action_space="categorical", reduction="none")
        with warnings.catch_warnings():  # TorchRL copies the per-run gamma tensor with torch.tensor()
            warnings.simplefilter("ignore", UserWarning)
            loss.make_value_estimator(gamma=self.gamma)
        params = list(loss.value_network_params.values(True, True))
        opt = make_optimizer(params, s)
        updater = None
        if s.target == "soft":
            with warnings.catch_warnings():  # TorchRL warns about any tau > 0.5, which is valid here
                warnings.simplefilter("ignore", UserWarning)
                updater = SoftUpdate(loss, tau=s.tau)
        elif s.target == "hard":
            updater = HardUpdate(loss, value_network_update_interval=s.target_every)
        sampler = RunSampler(self.seeds, s.batch_size, lane_base=lane * s.batch_size)
        buffer = ReplayBuffer(storage=self.storage, sampler=sampler, batch_size=R * s.batch_size)
        return {"net": net, "actor": actor, "loss": loss, "opt": opt, "updater": updater, "buffer": buffer,
                "sampler": sampler}

    # --- inputs ------------------------------------------------------------------------------------------
    def features(self, state) -> Tensor:
        """Network input ``[R, in]`` of an :class:`~agents.ensemble.AgentState` (:func:`agents.frozen.network_input`)."""
        return network_input(state, self.settings.input, self.n_states, self.soc_range, self.demand_scale_kw,
                             self.extra_inputs, self.deviation_range)

    def q_values(self, x: Tensor, member: int) -> Tensor:
        """``[R, A]`` unscaled Q-values of member ``member`` at inputs ``x [R, in]``."""
        with torch.no_grad():
            return self.members[member]["net"](x.unsqueeze(1)).squeeze(1) / self.settings.reward_scale

    # --- the group interface -----------------------------------------------------------------------------
    def theta(self, episode: int) -> Tensor:
        return self.schedule(episode)

    def lr_at(self, episode: int) -> float:
        """The optimizer's learning rate during 1-based ``episode``: ``settings.lr``, or under the ``linear``
        schedule ``lr + (lr_end - lr) * (episode - 1) / (episodes - 1)``, held at ``lr_end`` after ``episodes``.

        Why [decision]: at ``gamma = 0`` a DQN regresses the step's reward, and at a constant rate its greedy
        policy keeps moving with the last minibatches (E7: one seed's greedy OEC on ``tow1`` jumped between
        100.2 % and 108 % of DP from one episode to the next); a rate decaying to ``lr_end`` lets it settle."""
        s = self.settings
        if s.lr_schedule == "constant":
            return s.lr
        f = min(1.0, max(0.0, (episode - 1) / max(1, self.episodes - 1)))
        return s.lr + (s.lr_end - s.lr) * f

    def set_episode_lr(self, episode: int) -> None:
        """Every member's optimizer at :meth:`lr_at` ``(episode)`` (what the fused kernel uses for that episode)."""
        lr = self.lr_at(episode)
        self._lr_episode = episode
        for m in self.members:
            for group in m["opt"].param_groups:
                group["lr"] = lr

    def propose(self, state, theta: Tensor | None = None, explore_u: Tensor | None = None,
                random_action: Tensor | None = None):
        x = self.features(state)
        props, values = [], []
        for l in range(self.n_learners):
            q = self.q_values(x, l)
            greedy_q, greedy = q.max(-1)
            if theta is not None:  # a training step: the episode's mean max-Q (the greedy evaluation is not counted)
                self._stats["max_q"] += greedy_q.double() / self.n_learners
                self._stat_steps += 1.0 / self.n_learners
            if theta is None:
                a = greedy
            else:
                a = torch.where(explore_u[:, l] < theta[:, l], random_action[:, l], greedy)
            props.append(a)
            values.append(q.gather(-1, a.unsqueeze(-1)).squeeze(-1))
        return torch.stack(props, -1), torch.stack(values, -1)

    def learn(self, state, executed: Tensor, reward: Tensor, next_state, lr: Tensor, gamma: Tensor,
              proposals: Tensor, *, episode: int = 0, step: int = 0) -> None:
        """Store the transition of every run and, on schedule, take one gradient step per member.

        ``lr`` (the tabular learning-rate schedule) and ``gamma`` (fixed in the loss) are not used here; the
        optimizer's own rate follows :meth:`lr_at` ``(episode)``.
        """
        s, R = self.settings, self.n_runs
        if episode != self._lr_episode:
            self.set_episode_lr(episode)
        x, x_next = self.features(state), self.features(next_state)
        replay.allocate(self.writer, R, self.in_features, self.device)  # once: a no-op after the first write
        self.writer.extend(replay.transition(x, executed, reward.to(torch.float32) * s.reward_scale, x_next))
        self.env_steps += 1
        ready = self.env_steps >= max(1, s.learning_starts) and self.env_steps % s.train_every == 0
        if ready:
            for m in self.members:
                self.gradient_step(m, episode, step)
            self.updates += 1
            self._stat_updates += 1

    # --- the update ----------------------------------------------------------------------------------------
    def gradient_step(self, m: dict, episode: int, step: int) -> None:
        """One DQN update of member ``m`` in every run at once: CleanRL's ``dqn.py`` update, batched over runs.

        The objective is the sum over runs of each run's mean over its minibatch of ``(Q(s, a) - y)^2 / 2``, so a
        run's gradient is that of its own loss whatever else is in the batch. The fused kernel's twin of this step
        is ``agents.dqn.kernel._update_member``, of its backward pass ``_backward``."""
        # a minibatch per run, from the run's own column of the replay memory: [R, B] transitions
        m["sampler"].key = (episode, step)
        batch = m["buffer"].sample().reshape(self.n_runs, self.settings.batch_size)
        # the TD target y = r + gamma * Q_target(s', a'), no gradient through it
        y = self.td_target(m, batch)
        # the loss: the squared TD error at the action taken (TorchRL's "l2" distance), [R, B]
        q_taken = m["net"](batch["observation"]).gather(-1, batch["action"].unsqueeze(-1)).squeeze(-1)  # Q(s, a)
        td_loss = F.mse_loss(q_taken, y, reduction="none")
        objective = 0.5 * td_loss.mean(-1).sum()
        # backward; the logs read the gradients before the optimizer moves the weights
        m["opt"].zero_grad(set_to_none=True)
        objective.backward()
        self._record_update(td_loss.detach(), m["opt"], len(self.members))
        m["opt"].step()
        # the target network follows: soft, target += tau * (online - target); hard, a copy every target_every
        if m["updater"] is not None:
            m["updater"].step()

    def td_target(self, m: dict, batch: TensorDict) -> Tensor:
        """``[R, B]`` TD(0) targets of a minibatch, as TorchRL's ``DQNLoss`` computes them (tested bit for bit):
        ``y = r + gamma * not_terminated * Q_target(s', a')``, ``a'`` the target network's greedy action at ``s'``
        (the online network's under double DQN; without a target network the online network is the target). A
        drive cycle's end is a truncation, not a termination: every stored transition bootstraps. The fused kernel's
        twin (one transition): ``agents.dqn.kernel._td_target``."""
        x_next = batch["next", "observation"]
        with torch.no_grad():
            with m["loss"].target_value_network_params.to_module(m["actor"]):
                q_next = m["net"](x_next)
            chooser = m["net"](x_next) if self.settings.double_dqn else q_next
            v_next = q_next.gather(-1, chooser.argmax(-1, keepdim=True))
            not_terminated = (~batch["next", "terminated"]).int()
            return (batch["next", "reward"] + self.gamma * not_terminated * v_next).squeeze(-1)

    # --- what the logs show: per-run means over an episode's updates (read-only: no number changes) ---------
    def _reset_stats(self) -> None:
        zeros = lambda: torch.zeros(self.n_runs, dtype=torch.float64, device=self.device)  # noqa: E731
        self._stats = {"loss": zeros(), "td_error": zeros(), "grad_norm": zeros(), "max_q": zeros()}
        self._stat_updates = 0
        self._stat_steps = 0.0

    def _record_update(self, loss: Tensor, opt: torch.optim.Optimizer, n_members: int) -> None:
        """One gradient step's figures per run: loss (the network's scaled units), |TD error| (unscaled, kW of
        reward) and the gradient norm of the run's own parameters, before the optimizer step."""
        self._stats["loss"] += loss.mean(-1).double() / n_members
        self._stats["td_error"] += loss.sqrt().mean(-1).double() / self.settings.reward_scale / n_members
        sq = torch.zeros(self.n_runs, dtype=torch.float64, device=self.device)
        for p in (p for group in opt.param_groups for p in group["params"]):  # what the step will move
            if p.grad is not None and p.dim() >= 1 and p.shape[0] == self.n_runs:
                sq += p.grad.detach().double().flatten(1).pow(2).sum(1)
        self._stats["grad_norm"] += sq.sqrt() / n_members

    def take_episode_stats(self) -> dict[str, Tensor]:
        """``dqn_loss``, ``dqn_td_error``, ``dqn_grad_norm`` (means over the episode's updates, absent before
        the first) and ``dqn_max_q`` (mean over its training steps), each ``[R]``; then starts afresh."""
        out = {}
        if self._stat_updates:
            for k in ("loss", "td_error", "grad_norm"):
                out[f"dqn_{k}"] = self._stats[k] / self._stat_updates
        if self._stat_steps:
            out["dqn_max_q"] = self._stats["max_q"] / self._stat_steps
        self._reset_stats()
        return out

    def nonfinite_runs(self) -> Tensor:
        """``[R]`` bool: runs any of whose members' network weights (online or target) hold a NaN or infinity."""
        bad = torch.zeros(self.n_runs, dtype=torch.bool, device=self.device)
        for m in self.members:
            for p in m["loss"].parameters():
                if p.dim() >= 1 and p.shape[0] == self.n_runs:
                    bad |= ~torch.isfinite(p.detach()).flatten(1).all(1)
                elif not bool(torch.isfinite(p.detach()).all()):
                    bad |= True
        return bad

    # --- checkpoints: plain tensors only -----------------------------------------------------------------
    def state_dict(self) -> dict:
        out = {"env_steps": torch.tensor(self.env_steps), "updates": torch.tensor(self.updates)}
        for l, m in enumerate(self.members):
            for k, v in m["loss"].state_dict().items():
                out[f"m{l}/loss/{k}"] = v.detach().clone()
            checkpoint.flatten_into(out, f"m{l}/opt", m["opt"].state_dict())
            # the shared replay memory under every member's keys, as when each member held its own copy
            out[f"m{l}/rb/cursor"] = torch.tensor(replay.cursor(self.writer))
            out[f"m{l}/rb/len"] = torch.tensor(len(self.writer))
            if len(self.writer):
                for k, v in replay.held(self.writer).flatten_keys("/").items():
                    out[f"m{l}/rb/data/{k}"] = v.clone()
            if isinstance(m["updater"], HardUpdate):
                out[f"m{l}/hard_counter"] = torch.tensor(int(m["updater"].counter))
        return out

    def load_weights(self, state: dict) -> None:
        """The networks only (online and target), from a :meth:`state_dict` without replay or optimizer
        entries (a saved ``policy.pt``): enough to act greedily, not to resume training."""
        for l, m in enumerate(self.members):
            prefix = f"m{l}/loss/"
            m["loss"].load_state_dict({k[len(prefix):]: v.to(self.device) for k, v in state.items()
                                       if k.startswith(prefix)})

    def load_state_dict(self, state: dict) -> None:
        self.env_steps = int(state["env_steps"])
        self.updates = int(state["updates"])
        self._lr_episode = None  # the loaded optimizers hold the saved rate; the next learn() sets its episode's
        for l, m in enumerate(self.members):
            prefix = f"m{l}/loss/"
            m["loss"].load_state_dict({k[len(prefix):]: v for k, v in state.items() if k.startswith(prefix)})
            m["opt"].load_state_dict(checkpoint.unflatten(state, f"m{l}/opt"))
            if isinstance(m["updater"], HardUpdate) and f"m{l}/hard_counter" in state:
                m["updater"].counter = int(state[f"m{l}/hard_counter"])
        # the members' replay memories were saved alike (one shared storage): the first member's is loaded
        n = int(state["m0/rb/len"])
        self.writer.empty()
        if n:
            replay.allocate(self.writer, self.n_runs, self.in_features, self.device)
            data = TensorDict({k[len("m0/rb/data/"):]: v.to(self.device) for k, v in state.items()
                               if k.startswith("m0/rb/data/")}).unflatten_keys("/")
            data.batch_size = [n, self.n_runs]
            self.writer.extend(data)
        replay.set_cursor(self.writer, int(state["m0/rb/cursor"]))
