"""Tabular Q-learning base learners, batched over runs and learners in one stacked table.

The table is ``q[run, learner, state, action]``. Reading it at a state is the linear Q-function of the
one-hot state code, ``one_hot(s) @ Q``, executed as a gather. The update (SPEC 2 [decision]) is
Q-learning at the *executed* action ``a_final``::

    Q(s, a_final) <- Q(s, a_final) + lr * (r + gamma * max_a' Q(s', a') - Q(s, a_final))

The paper's literal Step 3 is offered as ``update="literal"``: it writes at the learner's own proposal
``a_i`` with the error measured at ``a_final``, ``Q(s, a_i) <- Q(s, a_i) + lr * (r + gamma * max Q(s') -
Q(s, a_final))`` (the paper has ``lr = gamma = 1``).
"""

from __future__ import annotations

import torch
from torch import Tensor

from agents.schedules import BatchedSchedule

UPDATES = ("executed", "literal")


class TabularLearners:
    """``L`` epsilon-greedy tabular Q-learners for each of ``R`` runs.

    Args:
        schedule: E2E schedule of shape ``[R, L]``.
        n_states, n_actions: table size.
        lane_offset: index of the first of these learners in the ensemble (keeps random streams apart).
    """

    kind = "tabular"

    def __init__(self, schedule: BatchedSchedule, n_states: int, n_actions: int, *, lane_offset: int = 0,
                 update: str = "executed", device=None, dtype=torch.float32):
        if update not in UPDATES:
            raise ValueError(f"update must be one of {UPDATES}, got {update!r}")
        self.schedule = schedule
        self.n_runs, self.n_learners = schedule.shape
        self.n_states, self.n_actions = n_states, n_actions
        self.lane_offset = lane_offset
        self.update_rule = update
        self.device = torch.device(device) if device is not None else torch.device("cpu")
        self.q = torch.zeros(self.n_runs, self.n_learners, n_states, n_actions, device=self.device, dtype=dtype)
        self._runs = torch.arange(self.n_runs, device=self.device).unsqueeze(-1)  # [R, 1]
        self._learners = torch.arange(self.n_learners, device=self.device).unsqueeze(0)  # [1, L]
        self._lanes = self._learners + lane_offset
        # row of (run, learner, state 0) in the table seen as [R * L * S, A]: flat indexing is much cheaper
        # than four-way advanced indexing on large batches
        self._row0 = (self._runs * self.n_learners + self._learners) * n_states  # [R, L]
        self._next_rows: tuple[Tensor, Tensor] | None = None  # (next_state, its rows) from the last learn

    def values(self, state: Tensor) -> Tensor:
        """``Q[r, l, s_r, :]`` for every run and learner: ``[R, L, A]``."""
        rows = (self._row0 + state.unsqueeze(-1)).reshape(-1)
        return self.q.view(-1, self.n_actions).index_select(0, rows).view(self.n_runs, self.n_learners, -1)

    @staticmethod
    def _index(state) -> Tensor:
        """The tabular state code of an :class:`~agents.ensemble.AgentState` (or a plain index tensor)."""
        return state if isinstance(state, Tensor) else state.index

    def _values_at(self, state: Tensor) -> Tensor:
        """:meth:`values`, reusing the rows :meth:`learn` already read when ``state`` is its ``next_state``."""
        cached = self._next_rows
        if cached is not None and cached[0] is state:
            return cached[1]
        return self.values(state)

    def _cells(self, state: Tensor, action: Tensor) -> Tensor:
        """Flat offsets of ``Q[r, l, s_r, action[r, l]]``: ``[R, L]``."""
        return (self._row0 + state.unsqueeze(-1)) * self.n_actions + action

    def theta(self, episode: int) -> Tensor:
        return self.schedule(episode)

    def propose(self, state: Tensor, theta: Tensor | None = None, explore_u: Tensor | None = None,
                random_action: Tensor | None = None):
        """Epsilon-greedy proposals and each learner's value of its own proposal, both ``[R, L]``.

        A learner explores (takes ``random_action``) when ``explore_u < theta``; with ``theta=None`` it is greedy.
        Ties between greedy actions go to the lowest index.
        """
        state = self._index(state)
        greedy_q, greedy = self._values_at(state).max(-1)
        if theta is None:
            return greedy, greedy_q
        proposals = torch.where(explore_u < theta, random_action, greedy)
        own = self.q.view(-1).index_select(0, self._cells(state, proposals).view(-1)).view_as(greedy_q)
        return proposals, own

    @torch.no_grad()
    def learn(self, state: Tensor, executed: Tensor, reward: Tensor, next_state: Tensor, lr: Tensor, gamma: Tensor,
              proposals: Tensor, **_) -> None:
        """One Q-learning update per run and learner (all ``[R]`` tensors except ``proposals`` ``[R, L]``).

        The rows at ``next_state`` are read once: for the target here, and (with the cell just written
        patched in where the row is the same) for the next step's proposals.
        """
        state, next_state = self._index(state), self._index(next_state)
        flat = self.q.view(-1)
        dtype = self.q.dtype
        next_rows = self.values(next_state)
        target = reward.to(dtype).unsqueeze(-1) + gamma.to(dtype).unsqueeze(-1) * next_rows.amax(-1)
        executed = executed.unsqueeze(-1).expand(-1, self.n_learners)
        at_exec = self._cells(state, executed)
        current = flat.index_select(0, at_exec.view(-1)).view_as(target)
        step = lr.to(dtype).unsqueeze(-1) * (target - current)
        column = executed if self.update_rule == "executed" else proposals  # [R, L] action of the written cell
        at = at_exec if self.update_rule == "executed" else self._cells(state, proposals)
        written = (current if self.update_rule == "executed"
                   else flat.index_select(0, at.view(-1)).view_as(target)) + step
        flat.index_copy_(0, at.view(-1), written.view(-1))
        # literal updates of two learners never collide (each learner has its own table)
        same_row = (next_state == state).unsqueeze(-1)  # [R, 1]
        column = column.unsqueeze(-1)
        old = next_rows.gather(-1, column).squeeze(-1)
        next_rows.scatter_(-1, column, torch.where(same_row, written, old).unsqueeze(-1))
        self._next_rows = (next_state, next_rows)

    def state_dict(self) -> dict:
        return {"q": self.q.clone()}

    def load_state_dict(self, state: dict) -> None:
        q = state["q"]
        if q.shape != self.q.shape:
            raise ValueError(f"Q-table shape {tuple(q.shape)} does not match {tuple(self.q.shape)}")
        self.q.copy_(q)
        self._next_rows = None
