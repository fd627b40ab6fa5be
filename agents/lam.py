"""The learning automata module (LAM): picks the executed action from the base learners' proposals.

Methods (SPEC 2), each on batched tensors, holding no gradients, for any number of learners ``L``:

* ``maximum``: the proposal with the highest merit by its own learner, ``argmax_i Q_i(s, a_i)``
  (ties go to the first learner);
* ``random``: with ``Y ~ U(0, 1)``, learner A if ``Y >= T`` else learner B [paper]; with more than two
  learners, learner ``floor(Y * L)``;
* ``weighted``: ``sum_i w_i * P(a_i)`` in power units, snapped to the nearest EGU level (ties to the lower
  level). For two learners ``w = (mu, 1 - mu)``; ``mu = 1`` is learner A exactly.

The method is itself a per-run tensor, so one batch can compare methods. :func:`combine_scalar` (with
:func:`snap_to_level_scalar`) is :func:`combine` for one run, plain Python that the fused kernel
(``agents.fused``) compiles with Numba.
"""

from __future__ import annotations

import enum

import numpy as np
import torch
from torch import Tensor

from ems.errors import InputError
from ems.physics import lookup


class LamMethod(enum.IntEnum):
    MAXIMUM = 0
    RANDOM = 1
    WEIGHTED = 2

    @classmethod
    def parse(cls, text: str) -> "LamMethod":
        try:
            return cls[text.upper()]
        except KeyError:
            raise InputError(f"unknown LAM method {text!r}; expected maximum, random or weighted",
                             field="--lam") from None


def snap_to_level(power_kw: Tensor, levels_kw: Tensor) -> Tensor:
    """Index of the nearest level (the lower one on an exact tie); ``levels_kw`` strictly increasing.

    Only the two levels around ``power_kw`` can be nearest, so two gaps are compared instead of all of
    them: the same index as ``argmin |power - level|`` (whose rounded gaps are unimodal in the level),
    at a fraction of the cost of a reduction over the levels. Twin: :func:`snap_to_level_scalar`.
    """
    hi = torch.searchsorted(levels_kw, power_kw.contiguous()).clamp(1, levels_kw.numel() - 1)
    lo = hi - 1
    gap_lo = (power_kw - lookup(levels_kw, lo)).abs()
    gap_hi = (power_kw - lookup(levels_kw, hi)).abs()
    return lo + (gap_hi < gap_lo).long()


def _weighted_power(proposals: Tensor, levels_kw: Tensor, weights: Tensor) -> Tensor:
    """``sum_i w_i * P(a_i)`` in kW, learner by learner (the one expression both weighted paths evaluate, and
    :func:`combine_scalar` too)."""
    power = lookup(levels_kw, proposals[..., 0]) * weights[..., 0]
    for i in range(1, proposals.shape[-1]):
        power = power + lookup(levels_kw, proposals[..., i]) * weights[..., i]
    return power


# the largest weighted table (runs x actions ** learners entries) worth building
MAX_TABLE_ENTRIES = 1 << 22


@torch.no_grad()
def weighted_table(levels_kw: Tensor, weights: Tensor) -> Tensor | None:
    """The weighted method's executed action for every combination of proposals: ``[R, A ** L]``.

    Weights are fixed for a run, so the snap of every combination can be computed once; a step then
    costs one lookup. The entries come from the same float operations as :func:`combine` computes per
    step, so they are equal bit for bit. ``None`` when the table would exceed :data:`MAX_TABLE_ENTRIES`.
    """
    n_runs, n_learners = weights.shape
    n_actions = levels_kw.numel()
    n_combos = n_actions ** n_learners
    if n_runs * n_combos > MAX_TABLE_ENTRIES:
        return None
    codes = torch.arange(n_combos, device=levels_kw.device)
    # proposal of learner i in combination c is digit i of c in base A, learner 0 the most significant
    digits = torch.stack([(codes // n_actions ** (n_learners - 1 - i)) % n_actions for i in range(n_learners)], -1)
    power = _weighted_power(digits.unsqueeze(0), levels_kw, weights.unsqueeze(1))  # [R, A ** L]
    snapped = snap_to_level(power, levels_kw)
    # one byte per entry where the actions fit, so that more of the table stays in cache
    return snapped.to(torch.uint8) if n_actions <= 256 else snapped


def table_lookup(table: Tensor, proposals: Tensor, n_actions: int) -> Tensor:
    """The entry of :func:`weighted_table` for each run's proposals ``[R, L]``, in the proposals' dtype.
    Twin: the table branch of :func:`combine_scalar`."""
    code = proposals[..., 0]
    for i in range(1, proposals.shape[-1]):
        code = code * n_actions + proposals[..., i]
    runs = torch.arange(0, table.numel(), table.shape[-1], device=table.device, dtype=torch.int32)
    return lookup(table.view(-1), code + runs).to(proposals.dtype)


@torch.no_grad()
def combine(method: Tensor, proposals: Tensor, proposal_q: Tensor, levels_kw: Tensor, weights: Tensor,
            threshold: Tensor, y: Tensor, methods: frozenset[int] | None = None,
            table: Tensor | None = None) -> Tensor:
    """Executed action per run.

    Args:
        method: ``[R]`` int, a :class:`LamMethod` per run.
        proposals: ``[R, L]`` action indices proposed by the learners.
        proposal_q: ``[R, L]`` each learner's own value of its proposal.
        levels_kw: ``[A]`` EGU power of each action.
        weights: ``[R, L]`` proportions of the weighted method (rows sum to 1).
        threshold: ``[R]`` deciding variable T of the random method.
        y: ``[R]`` the random comparing variable, uniform in [0, 1).
        methods: the methods that occur in ``method`` (a speed hint: the others are not computed).
        table: :func:`weighted_table` of these runs' weights, or ``None`` to compute the weighted snap.

    Twin: :func:`combine_scalar` (one run, in the fused kernel).
    """
    n_learners = proposals.shape[-1]
    if n_learners == 1:
        return proposals[..., 0]
    methods = frozenset(LamMethod) if methods is None else methods
    picks = {}
    if LamMethod.MAXIMUM in methods:
        best = proposal_q.argmax(-1, keepdim=True)
        picks[LamMethod.MAXIMUM] = proposals.gather(-1, best).squeeze(-1)
    if LamMethod.RANDOM in methods:
        if n_learners == 2:
            picks[LamMethod.RANDOM] = torch.where(y >= threshold, proposals[..., 0], proposals[..., 1])
        else:
            pick = (y * n_learners).long().clamp(max=n_learners - 1).unsqueeze(-1)
            picks[LamMethod.RANDOM] = proposals.gather(-1, pick).squeeze(-1)
    if LamMethod.WEIGHTED in methods:
        if table is not None:
            picks[LamMethod.WEIGHTED] = table_lookup(table, proposals, levels_kw.numel())
        else:
            picks[LamMethod.WEIGHTED] = snap_to_level(_weighted_power(proposals, levels_kw, weights), levels_kw)
    order = sorted(picks)
    out = picks[order[0]]
    for m in order[1:]:
        out = torch.where(method == m, picks[m], out)
    return out


_MAXIMUM, _RANDOM = int(LamMethod.MAXIMUM), int(LamMethod.RANDOM)  # plain ints: Numba reads them as constants


def snap_to_level_scalar(power_kw, levels_kw):
    """:func:`snap_to_level` of one power: the nearest level lies next to the first level >= ``power_kw`` (the
    levels increase), found by a scan instead of a search."""
    hi = 1
    while hi < levels_kw.shape[0] - 1 and levels_kw[hi] < power_kw:
        hi += 1
    return hi if abs(power_kw - levels_kw[hi]) < abs(power_kw - levels_kw[hi - 1]) else hi - 1


def combine_scalar(method, proposals, proposal_q, n_learners, levels_kw, weights, threshold, y, table, use_table):
    """:func:`combine` for one run: the executed action from the first ``n_learners`` entries of ``proposals`` and
    ``proposal_q``, with the run's ``weights`` ``[L]``, ``threshold`` and ``y`` (read by the random method only) and,
    where ``use_table``, its row ``table`` ``[A ** L]`` of :func:`weighted_table`."""
    if n_learners == 1:
        return proposals[0]
    if method == _MAXIMUM:  # ties go to the first learner, as argmax
        best = 0
        for i in range(1, n_learners):
            if proposal_q[i] > proposal_q[best]:
                best = i
        return proposals[best]
    if method == _RANDOM:
        if n_learners == 2:
            return proposals[0] if y >= threshold else proposals[1]
        return proposals[min(np.int64(y * n_learners), n_learners - 1)]
    if use_table:  # one load instead of a snap (table_lookup's code: learner 0 the most significant digit)
        code = proposals[0]
        for i in range(1, n_learners):
            code = code * levels_kw.shape[0] + proposals[i]
        return np.int64(table[code])
    power = levels_kw[proposals[0]] * weights[0]  # _weighted_power, learner by learner
    for i in range(1, n_learners):
        power = power + levels_kw[proposals[i]] * weights[i]
    return snap_to_level_scalar(power, levels_kw)
