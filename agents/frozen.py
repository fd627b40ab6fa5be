"""Frozen learner groups: what a saved policy needs to act greedily, rebuilt from plain tensors, no trainer.

:class:`FrozenTabular` holds a group's Q-tables, :class:`FrozenDQN` a group's online networks as plain
``(weight, bias)`` pairs. Both have the greedy part of the ensemble's group interface (``n_learners``,
``propose(state)``, ``nonfinite_runs()``), so :class:`~agents.ensemble.EnsembleAgent` combines them as it
combines the live learners. Twins: the greedy ``propose`` of :class:`~agents.tabular.TabularLearners` and of
:class:`~agents.dqn.learners.DQNLearners` (``features`` and ``q_values`` are the same float32 operations as the
TorchRL MLP of :class:`~agents.dqn.network.StackedLinear` layers; tests compare their decisions).
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from agents.learner_kinds import LearnerKind

DQN_INPUTS = ("features", "one_hot")
DQN_EXTRA_INPUTS = ("deviation", "progress")



def network_input(state, input_kind: str, n_states: int, soc_range, demand_scale_kw: float, extra_inputs,
                  deviation_range: float) -> Tensor:
    """A DQN's input ``[R, in]`` at an :class:`~agents.ensemble.AgentState`: the state's one-hot index, or the
    demand and SoC scaled to about [0, 1] and the ``extra_inputs`` (``deviation``: SoC minus its reference over
    ``deviation_range``; ``progress``: the fraction of the cycle done). The live learners and frozen policies share it.
    Twin: ``agents.dqn.kernel._features`` (the fused DQN kernel). Copy: the ONNX graph of
    ``experiments.export.policy.dqn_onnx``."""
    if input_kind == "one_hot":
        return nn.functional.one_hot(state.index, n_states).to(torch.float32)
    lo, hi = soc_range
    soc = state.soc.to(torch.float32)
    cols = [state.power_demand_kw.to(torch.float32) / demand_scale_kw, (soc - lo) / (hi - lo)]
    for name in extra_inputs:
        if name == "deviation":
            if state.soc_reference is None:
                raise ValueError("the DQN's deviation input needs the step's SoC reference")
            cols.append((soc - state.soc_reference.to(torch.float32)) / deviation_range)
        else:
            if state.progress is None:
                raise ValueError("the DQN's progress input needs the step's progress")
            cols.append(torch.as_tensor(state.progress, dtype=torch.float32, device=soc.device).expand_as(soc))
    return torch.stack(cols, dim=-1)

class FrozenTabular:
    """``q [R, l, S, A]``: ``l`` greedy tabular learners of ``R`` runs."""

    kind = LearnerKind.TABULAR

    def __init__(self, q: Tensor):
        self.q = q
        self.n_runs, self.n_learners = q.shape[0], q.shape[1]

    def propose(self, state, theta=None, explore_u=None, random_action=None):
        """Each learner's greedy action ``[R, l]`` and its value (ties to the lowest action, as ``max``)."""
        runs = torch.arange(self.n_runs, device=self.q.device).unsqueeze(-1)
        lanes = torch.arange(self.n_learners, device=self.q.device).unsqueeze(0)
        greedy_q, greedy = self.q[runs, lanes, state.index.to(self.q.device).unsqueeze(-1)].max(-1)
        return greedy, greedy_q

    def nonfinite_runs(self) -> Tensor:
        return ~torch.isfinite(self.q).flatten(1).all(1)


class FrozenDQN:
    """``l`` greedy DQN learners of ``R`` runs: per member a list of layers ``(weight [R, out, in], bias [R, out]
    or None)``, ReLU between them, and the input normalisation of :meth:`agents.dqn.learners.DQNLearners.features`.

    Args:
        members: the online network of each learner.
        input: ``"features"`` (normalised demand, SoC and ``extra_inputs``) or ``"one_hot"`` (the state code).
        n_states: size of the tabular state code (the one-hot input).
        demand_scale_kw: demand that maps to 1.
        soc_range: SoC that maps to 0 and to 1.
        extra_inputs: after (demand, SoC): ``"deviation"`` ``(SoC - SoC_target) / deviation_range`` and
            ``"progress"``, the cycle's fraction.
        reward_scale: the networks learn ``Q * reward_scale``; :meth:`q_values` are unscaled.
    """

    kind = LearnerKind.DQN

    def __init__(self, members: list[list[tuple[Tensor, Tensor | None]]], *, input: str, n_states: int,
                 demand_scale_kw: float, soc_range: tuple[float, float], extra_inputs: tuple[str, ...],
                 deviation_range: float, reward_scale: float):
        self.members = members
        self.n_learners = len(members)
        self.n_runs = members[0][0][0].shape[0]
        self.input, self.n_states = input, n_states
        self.demand_scale_kw, self.soc_range = demand_scale_kw, soc_range
        self.extra_inputs, self.deviation_range = tuple(extra_inputs), deviation_range
        self.reward_scale = reward_scale
        self.n_actions = members[0][-1][0].shape[1]

    def features(self, state) -> Tensor:
        """Network input ``[R, in]`` of an :class:`~agents.ensemble.AgentState` (:func:`network_input`)."""
        return network_input(state, self.input, self.n_states, self.soc_range, self.demand_scale_kw,
                             self.extra_inputs, self.deviation_range)

    @torch.no_grad()
    def q_values(self, x: Tensor, member: int) -> Tensor:
        """``[R, A]`` unscaled Q-values of member ``member`` at inputs ``x [R, in]``."""
        layers = self.members[member]
        h = x.unsqueeze(1)
        for i, (w, b) in enumerate(layers):
            h = torch.bmm(h, w.transpose(1, 2))  # StackedLinear.forward
            if b is not None:
                h = h + b.unsqueeze(1)
            if i < len(layers) - 1:
                h = torch.relu(h)
        return h.squeeze(1) / self.reward_scale

    def propose(self, state, theta=None, explore_u=None, random_action=None):
        x = self.features(state)
        props, values = [], []
        for member in range(self.n_learners):
            greedy_q, greedy = self.q_values(x, member).max(-1)
            props.append(greedy)
            values.append(greedy_q)
        return torch.stack(props, -1), torch.stack(values, -1)

    def nonfinite_runs(self) -> Tensor:
        bad = torch.zeros(self.n_runs, dtype=torch.bool, device=self.members[0][0][0].device)
        for layers in self.members:
            for w, b in layers:
                bad |= ~torch.isfinite(w).flatten(1).all(1)
                if b is not None:
                    bad |= ~torch.isfinite(b).all(1)
        return bad
