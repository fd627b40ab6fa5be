"""Tabular Q-learning base learners, batched over runs and learners in one stacked table.

The table is ``q[run, learner, state, action]``. Reading it at a state is the linear Q-function of the
one-hot state code, ``one_hot(s) @ Q``, executed as a gather. The update (SPEC 2 [decision]) is
Q-learning at the *executed* action ``a_final``::

    Q(s, a_final) <- Q(s, a_final) + lr * (r + gamma * max_a' Q(s', a') - Q(s, a_final))

The paper's literal Step 3 is offered as ``update="literal"``: it writes at the learner's own proposal
``a_i`` with the error measured at ``a_final``, ``Q(s, a_i) <- Q(s, a_i) + lr * (r + gamma * max Q(s') -
Q(s, a_final))`` (the paper has ``lr = gamma = 1``).

:func:`first_argmax_scalar` and :func:`q_update_scalar` are the greedy choice and the update for one learner
of one run, plain Python that the fused kernel (``agents.fused``) compiles with Numba.
"""

from __future__ import annotations

import torch
from torch import Tensor

from agents.learner_kinds import LearnerKind
from agents.schedules import BatchedSchedule

UPDATES = ("executed", "literal")
LAYOUTS = ("run", "state")


def _select(mask: Tensor, a: Tensor, b: Tensor) -> Tensor:
    """``a`` where the 0/1 float ``mask`` is 1, else ``b``: exact for finite values, and several times cheaper
    on the CPU than ``torch.where`` with a boolean mask."""
    return (a * mask).add_(b * (1.0 - mask))


class TabularLearners:
    """``L`` epsilon-greedy tabular Q-learners for each of ``R`` runs.

    Args:
        schedule: E2E schedule of shape ``[R, L]``.
        n_states, n_actions: table size.
        lane_offset: index of the first of these learners in the ensemble (keeps random streams apart).
        layout: memory order of the table. ``"run"`` keeps each run's table together (the fused kernel
            walks one run for a whole episode); ``"state"`` stores ``[state, run, learner, action]``, so the
            step-major pipeline, whose runs all share the cycle's demand and mostly a few SoC bins at any step,
            reads and writes nearly contiguous memory instead of one cold cache line per run. ``q`` is the
            ``[R, L, S, A]`` view in either layout.
    """

    kind = LearnerKind.TABULAR

    def __init__(self, schedule: BatchedSchedule, n_states: int, n_actions: int, *, lane_offset: int = 0,
                 update: str = "executed", layout: str = "run", device=None, dtype=torch.float32):
        if update not in UPDATES:
            raise ValueError(f"update must be one of {UPDATES}, got {update!r}")
        if layout not in LAYOUTS:
            raise ValueError(f"layout must be one of {LAYOUTS}, got {layout!r}")
        self.schedule = schedule
        self.n_runs, self.n_learners = schedule.shape
        self.n_states, self.n_actions = n_states, n_actions
        self.lane_offset = lane_offset
        self.update_rule = update
        self.layout = layout
        self.device = torch.device(device) if device is not None else torch.device("cpu")
        kw = dict(device=self.device, dtype=dtype)
        runs = torch.arange(self.n_runs, device=self.device).unsqueeze(-1)  # [R, 1]
        learners = torch.arange(self.n_learners, device=self.device).unsqueeze(0)  # [1, L]
        pairs = runs * self.n_learners + learners  # [R, L]
        if layout == "run":
            self._table = torch.zeros(self.n_runs, self.n_learners, n_states, n_actions, **kw)
            self.q = self._table
            # the table seen as rows [R * L * S, A]: row of (r, l, s) = row0[r, l] + s * row_stride
            self._row0, self._row_stride = pairs * n_states, 1
        else:
            self._table = torch.zeros(n_states, self.n_runs, self.n_learners, n_actions, **kw)
            self.q = self._table.permute(1, 2, 0, 3)
            self._row0, self._row_stride = pairs, self.n_runs * self.n_learners
        self._rows_flat = self._table.view(-1, n_actions)
        # index arithmetic in int32 where the table allows it: int64 arithmetic is several times slower on
        # the CPU (take and put_ still get int64 offsets)
        self._idx = torch.int32 if self._table.numel() < 2**31 else torch.int64
        # everything per step is a flat [R * L] tensor of (run, learner) pairs: broadcasting [R, 1] against
        # [R, L] runs a loop of L elements per run on the CPU, many times slower than one flat loop
        self._row0 = self._row0.reshape(-1).to(self._idx)
        self._pair_run = runs.expand(-1, self.n_learners).reshape(-1).to(self._idx)  # run of each pair
        self._block0 = (pairs * n_actions).reshape(-1).to(self._idx)  # start of each pair's row in an [R, L, A] block
        # (state, its table rows, the rows [R, L, A], the table version they match): the rows learn read at
        # next_state, with the cell it wrote patched in, which the next step's proposals and update reuse
        self._cache: tuple[Tensor, Tensor, Tensor, int] | None = None
        self._pair_cache: dict[int, tuple[Tensor, Tensor]] = {}

    def _version(self) -> int:
        """The table's version counter (bumped by every torch in-place write; a table made under
        ``torch.inference_mode`` has none, and then no rows are reused). Writes that bypass torch, through
        ``q.numpy()``, must call :meth:`forget_rows`."""
        return -1 if self._table.is_inference() else self._table._version

    def forget_rows(self) -> None:
        """Drop the rows kept for the next step (after writing the table behind torch's back)."""
        self._cache = None

    def _per_pair(self, x: Tensor) -> Tensor:
        """A per-run ``[R]`` tensor repeated for each learner: ``[R * L]``."""
        return x.index_select(0, self._pair_run)

    def _per_pair_fixed(self, x: Tensor) -> Tensor:
        """:meth:`_per_pair` of a tensor that stays the same for many steps (the learning rate, gamma)."""
        hit = self._pair_cache.get(id(x))
        if hit is None or hit[0] is not x:
            if len(self._pair_cache) > 8:
                self._pair_cache.clear()
            hit = self._pair_cache[id(x)] = (x, self._per_pair(x.to(self._table.dtype)))
        return hit[1]

    def _row_index(self, state: Tensor) -> Tensor:
        """Rows of ``Q[r, l, state_r]`` in the table seen as ``[rows, A]``: ``[R * L]``."""
        return self._row0 + self._per_pair(state.to(self._idx)) * self._row_stride

    def values(self, state: Tensor) -> Tensor:
        """``Q[r, l, s_r, :]`` for every run and learner: ``[R, L, A]``."""
        state = self._index(state)
        return self._rows_flat.index_select(0, self._row_index(state)).view(self.n_runs, self.n_learners, -1)

    @staticmethod
    def _index(state) -> Tensor:
        """The tabular state code of an :class:`~agents.ensemble.AgentState` (or a plain index tensor)."""
        return state if isinstance(state, Tensor) else state.index

    def _rows_at(self, state: Tensor) -> tuple[Tensor, Tensor]:
        """(table rows, values ``[R, L, A]``) at ``state``, reused from the last update when still current."""
        cached, version = self._cache, self._version()
        if cached is not None and cached[0] is state and version >= 0 and cached[3] == version:
            return cached[1], cached[2]
        rows = self._row_index(state)
        return rows, self._rows_flat.index_select(0, rows).view(self.n_runs, self.n_learners, -1)

    def _pick(self, block: Tensor, action: Tensor) -> Tensor:
        """``block[r, l, action]`` of a contiguous ``[R, L, A]`` block, ``action`` flat ``[R * L]``."""
        return block.view(-1).index_select(0, self._block0 + action)

    def theta(self, episode: int) -> Tensor:
        return self.schedule(episode)

    def propose(self, state: Tensor, theta: Tensor | None = None, explore_u: Tensor | None = None,
                random_action: Tensor | None = None):
        """Epsilon-greedy proposals and each learner's value of its own proposal, both ``[R, L]``.

        A learner explores (takes ``random_action``) when ``explore_u < theta``; with ``theta=None`` it is greedy.
        Ties between greedy actions go to the lowest index. Twin of the greedy choice: :func:`first_argmax_scalar`.
        """
        _, block = self._rows_at(self._index(state))
        greedy_q, greedy = block.max(-1)
        if theta is None:
            return greedy, greedy_q
        # greedy + explore * (random - greedy): integer arithmetic, exact, and much cheaper than torch.where
        greedy = greedy.to(self._idx)
        explore = torch.lt(explore_u, theta, out=torch.empty(greedy.shape, dtype=self._idx, device=greedy.device))
        proposals = (random_action.to(self._idx) - greedy).mul_(explore).add_(greedy)
        return proposals, self._pick(block, proposals.view(-1)).view_as(greedy_q)

    @torch.no_grad()
    def learn(self, state: Tensor, executed: Tensor, reward: Tensor, next_state: Tensor, lr: Tensor, gamma: Tensor,
              proposals: Tensor, *, active: Tensor | None = None, **_) -> None:
        """One Q-learning update per run and learner (all ``[R]`` tensors except ``proposals`` ``[R, L]``); runs
        not ``active`` (``[R]`` bool, when given) write their cells' old values back.

        The rows at ``state`` come from the last update when it read them as its ``next_state``; the rows at
        ``next_state`` are read once, for the target here and, with the cell just written patched in where
        the row is the same, for the next step. Twin: :func:`q_update_scalar` (one learner of one run).
        """
        state, next_state = self._index(state), self._index(next_state)
        dtype = self._table.dtype
        rows, block = self._rows_at(state)
        next_rows = self._row_index(next_state)
        next_block = self._rows_flat.index_select(0, next_rows).view(self.n_runs, self.n_learners, -1)
        # a multiply, then an add (addcmul may fuse them, rounding once, unlike the fused kernel)
        target = self._per_pair(reward.to(dtype)).add_(self._per_pair_fixed(gamma) * next_block.amax(-1).view(-1))
        executed = self._per_pair(executed.to(self._idx))
        current = self._pick(block, executed)
        step = (target - current).mul_(self._per_pair_fixed(lr))
        if self.update_rule == "executed":
            column, written = executed, current + step
        else:  # literal updates of two learners never collide (each learner has its own table)
            column = proposals.reshape(-1).to(self._idx)
            written = self._pick(block, column) + step
        if active is not None:  # an exact select: the values are finite
            written = _select(self._per_pair(active.to(dtype)), written, self._pick(block, column))
        # put_ (flat) is about twice as fast as index_copy_ on the CPU; no two pairs write the same cell
        self._table.put_((rows * self.n_actions + column).long(), written)
        # the written cell is also in next_block where the next state is the same: put the written value
        # there, and the cell's old value back elsewhere (a select, not old + same * (new - old), which rounds)
        at = (self._block0 + column).long()
        flat_next = next_block.view(-1)
        same = torch.eq(next_state, state, out=torch.empty(state.shape, dtype=dtype, device=state.device))
        same = self._per_pair(same)
        old = flat_next.take(at)
        flat_next.put_(at, _select(same, written, old))
        self._cache = (next_state, next_rows, next_block, self._version())

    def state_dict(self) -> dict:
        return {"q": self.q.clone(memory_format=torch.contiguous_format)}

    def nonfinite_runs(self) -> Tensor:
        """``[R]`` bool: runs whose tables hold a NaN or an infinity."""
        return ~torch.isfinite(self.q).flatten(1).all(1)

    def load_state_dict(self, state: dict) -> None:
        q = state["q"]
        if q.shape != self.q.shape:
            raise ValueError(f"Q-table shape {tuple(q.shape)} does not match {tuple(self.q.shape)}")
        self.q.copy_(q)
        self.forget_rows()


def first_argmax_scalar(row, n_actions):
    """Index of the first maximum of ``row[:n_actions]`` (``max(-1)``'s index in :meth:`TabularLearners.propose`).

    Four interleaved scans (four short dependency chains instead of one long one), each keeping its own first
    maximum, then combined with ties going to the lower index. Q-values are finite here (the fused kernel stops a
    run before a non-finite value reaches its tables), so NaN ordering does not arise."""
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


def q_update_scalar(tables, learner, state, next_state, executed, proposal, reward, gamma, lr, literal):
    """:meth:`TabularLearners.learn` for one learner of one run, in place on the run's float32 tables ``[L, S, A]``:
    the update at ``executed`` (or, ``literal``, at the learner's own ``proposal`` with the error measured at
    ``executed``). Returns the first argmax of the learner's row at ``next_state`` after the write (its next
    greedy action), kept exact without a second scan unless the written cell was that row's maximum."""
    n_actions = tables.shape[2]
    nrow = tables[learner, next_state]
    nbest = first_argmax_scalar(nrow, n_actions)
    next_max = nrow[nbest]
    target = reward + gamma * next_max  # a multiply, then an add, as the original (no fused multiply-add)
    current = tables[learner, state, executed]
    cell = proposal if literal else executed
    value = (tables[learner, state, cell] if literal else current) + lr * (target - current)
    tables[learner, state, cell] = value
    if next_state == state:  # the written cell is in the next row: keep its first argmax exact
        if cell == nbest:
            if value < next_max:
                nbest = first_argmax_scalar(nrow, n_actions)
        elif value > next_max or (value == next_max and cell < nbest):
            nbest = cell
    return nbest
