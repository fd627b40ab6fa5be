"""The ensemble agent: base-learner groups whose proposals the LAM combines into one executed action.

A *group* is any object with ``n_learners``, ``propose(state, theta, explore_u, random_action)`` returning
``([R, l] proposals, [R, l] own values)``, ``learn(state, executed, reward, next_state, lr, gamma, proposals,
episode=, step=)``, ``theta(episode)`` and ``state_dict``; ``state`` is an :class:`AgentState`. Tabular
learners of one batch form one group with one stacked table; DQN learners (:mod:`agents.dqn`) form another,
and the LAM combines them all alike.
"""

from __future__ import annotations

import torch
from torch import Tensor

from typing import NamedTuple

from agents import rng
from agents.lam import LamMethod, combine, weighted_table


class AgentState(NamedTuple):
    """What the learners see of each run: the tabular state code and the raw quantities behind it (all ``[R]``)."""

    index: Tensor  # int64 tabular state
    power_demand_kw: Tensor
    soc: Tensor
    soc_reference: Tensor | None = None  # the reward's SoC target at this step (priced reward, deviation feature)
    progress: Tensor | None = None  # the cycle's time (or distance) fraction at this step, a scalar


class StepDraws(NamedTuple):
    explore_u: Tensor  # [..., R, L] float64 in [0, 1)
    random_action: Tensor  # [..., R, L] int32 (int64 arithmetic is several times slower on the CPU)
    lam_y: Tensor  # [..., R] float64 in [0, 1)


def draw_block(episode_hash: Tensor, steps: Tensor, plan: tuple[tuple[int, int], ...], n_learners: int,
               n_actions: int) -> StepDraws:
    """The draws of ``steps`` from the episode hashes; ``plan`` lists the exploration lanes, the random-action
    lanes and the LAM lane. Each lane is converted on its contiguous tensor, then they are stacked."""
    h = rng.hashes_of_steps(episode_hash, steps, plan)
    n = n_learners
    return StepDraws(explore_u=torch.stack([rng.to_uniform(x, torch.float64) for x in h[:n]], -1),
                     random_action=torch.stack([rng.to_index(x, n_actions, torch.int32) for x in h[n:2 * n]], -1),
                     lam_y=rng.to_uniform(h[2 * n], torch.float64))


class EnsembleAgent:
    """Groups of base learners plus the LAM's per-run parameters.

    Args:
        groups: learner groups, in ensemble order (learner A first).
        lam_method: ``[R]`` :class:`~agents.lam.LamMethod` per run.
        weights: ``[R, L]`` proportions of the weighted method.
        threshold: ``[R]`` deciding variable T of the random method.
        levels_kw: ``[A]`` EGU power of each action.
    """

    def __init__(self, groups: list, lam_method: Tensor, weights: Tensor, threshold: Tensor, levels_kw: Tensor):
        self.groups = groups
        self.lam_method = lam_method
        self.weights = weights
        self.threshold = threshold
        self.levels_kw = levels_kw
        self.n_learners = sum(g.n_learners for g in groups)
        self.n_actions = levels_kw.numel()
        if weights.shape[-1] != self.n_learners:
            raise ValueError(f"{weights.shape[-1]} LAM weights for {self.n_learners} learners")
        self.methods_present = frozenset(int(m) for m in lam_method.unique().tolist())
        self._plan: list[tuple[int, int]] | None = None
        self._episode_key: tuple | None = None
        self._episode_hash: Tensor | None = None
        # the weighted method's snap of every proposal combination, when it is small enough to precompute
        self.lam_table = (weighted_table(levels_kw, weights)
                          if LamMethod.WEIGHTED in self.methods_present and self.n_learners > 1 else None)
        self._draw_block = draw_block

    def draws(self, seeds: Tensor, episode: int, step_start: int, step_stop: int) -> StepDraws:
        """Every random number of a block of steps: ``[T, R, L]`` exploration draws and actions, ``[T, R]`` LAM draws."""
        n = self.n_learners
        if self._plan is None:
            lanes = list(range(n))
            self._plan = ([(int(rng.Purpose.EXPLORE), i) for i in lanes]
                          + [(int(rng.Purpose.RANDOM_ACTION), i) for i in lanes] + [(int(rng.Purpose.LAM), 0)])
        if self._episode_key != (episode, seeds.data_ptr(), seeds.numel(), seeds.device):
            self._episode_hash = rng.episode_hash(seeds, episode)
            self._episode_key = (episode, seeds.data_ptr(), seeds.numel(), seeds.device)
        steps = torch.arange(step_start, step_stop, device=seeds.device, dtype=torch.int32)
        return self._draw_block(self._episode_hash, steps, tuple(self._plan), n, self.n_actions)

    def compile(self) -> None:
        """Run the draws through ``torch.compile`` (one fused loop instead of ~100 integer ops per block)."""
        self._draw_block = torch.compile(draw_block, dynamic=False)

    def act(self, state: AgentState, theta: Tensor | None, explore_u: Tensor, random_action: Tensor, lam_y: Tensor):
        """Executed action ``[R]`` and the learners' proposals ``[R, L]`` (``theta=None``: greedy learners)."""
        props, values = [], []
        start = 0
        for g in self.groups:
            stop = start + g.n_learners
            sl = slice(start, stop)
            if theta is None:
                p, v = g.propose(state)
            else:
                p, v = g.propose(state, theta[:, sl], explore_u[:, sl], random_action[:, sl])
            props.append(p)
            values.append(v)
            start = stop
        proposals = props[0] if len(props) == 1 else torch.cat(props, dim=-1)
        proposal_q = values[0] if len(values) == 1 else torch.cat(values, dim=-1)
        action = combine(self.lam_method, proposals, proposal_q, self.levels_kw, self.weights, self.threshold, lam_y,
                         methods=self.methods_present, table=self.lam_table)
        return action, proposals

    def learn(self, state: AgentState, executed: Tensor, reward: Tensor, next_state: AgentState, lr: Tensor,
              gamma: Tensor, proposals: Tensor, *, episode: int = 0, step: int = 0, active: Tensor | None = None) -> None:
        """Every group's update; ``active`` (``[R]`` bool, tabular groups only) leaves the other runs' tables as
        they are (their cycle has ended)."""
        start = 0
        masked = {} if active is None else {"active": active}
        for g in self.groups:
            stop = start + g.n_learners
            g.learn(state, executed, reward, next_state, lr, gamma, proposals[:, start:stop], episode=episode,
                    step=step, **masked)
            start = stop

    def take_episode_stats(self) -> dict[str, Tensor]:
        """The learners' own per-episode figures for the logs (DQN loss, TD error, gradient norm, max-Q), each
        ``[R]`` and averaged over the groups that report it; empty for tabular ensembles."""
        found: dict[str, list[Tensor]] = {}
        for g in self.groups:
            take = getattr(g, "take_episode_stats", None)
            for k, v in (take() if take is not None else {}).items():
                found.setdefault(k, []).append(v)
        return {k: torch.stack(v).mean(0) for k, v in found.items()}

    def theta(self, episode: int) -> Tensor:
        """Exploration probability ``[R, L]`` of every learner at ``episode``."""
        return torch.cat([g.theta(episode) for g in self.groups], dim=-1)

    def state_dict(self) -> dict:
        return {f"group{i}": g.state_dict() for i, g in enumerate(self.groups)}

    def first_nonfinite_run(self) -> int | None:
        """The first run whose learners (tables or network weights) hold a NaN or an infinity, else ``None``."""
        bad = torch.nonzero(torch.stack([g.nonfinite_runs() for g in self.groups]).any(0)).flatten()
        return int(bad[0]) if bad.numel() else None

    def load_weights(self, state: dict) -> None:
        """What acting greedily needs (tables, network weights) from a saved policy's learner states."""
        for i, g in enumerate(self.groups):
            (g.load_weights if hasattr(g, "load_weights") else g.load_state_dict)(state[f"group{i}"])

    def load_state_dict(self, state: dict) -> None:
        for i, g in enumerate(self.groups):
            g.load_state_dict(state[f"group{i}"])
