"""Training over a distribution of cycles (issue 25): ``--cycle A --cycle B ...`` (each training episode of each
run draws one) and ``--cycle generated[:RECIPE]`` (a fresh cycle from :mod:`ems.cycles.generate` every episode).

A run's cycle in episode ``e`` is a pure function of (run seed, episode) on the counter RNG's stream ``CYCLE``
(:mod:`agents.rng`): lane 0 picks the entry, uniformly; lane 1 is the 32-bit key of a generated cycle, whose recipe
then has the seed ``2**32 + key``, above every shipped cycle's (:data:`ems.cycles.generate.TRAINING_SEED_BASE`).
With ``cycle_draw_by = "episode"`` it is a function of the episode alone, the draw seed 0 would make: a batch's runs
then drive one cycle in each episode, which DQN learners need when the drawn cycles differ in length.
So a run drives the same cycles alone or in any batch, on every engine, and after a resume. Every engine reads an
episode's cycles as one :class:`envs.core.EpisodeCycles`: the cycles end to end and each run's index into them.
"""

from __future__ import annotations

import torch
from torch import Tensor

import ems.cycles
from agents import rng
from ems.params import TractorParams
from envs.core import CycleStack, EpisodeCycles, cycle_tensors
from experiments.training.fields import CYCLE_DRAW_BY, generated_recipe


def drawn_entries(seeds: Tensor, episode: int, n_entries: int) -> Tensor:
    """``[R]`` int64: the entry each run drives in training episode ``episode`` (1-based), uniform over
    ``n_entries``."""
    return rng.integers(seeds, episode, 0, rng.Purpose.CYCLE, n_entries, lane=0)


def generated_keys(seeds: Tensor, episode: int) -> Tensor:
    """``[R]`` int64 in [0, 2**32): the key of the cycle each run generates in episode ``episode``
    (:func:`ems.cycles.generate.training_recipe`)."""
    return rng.as_uint32(rng.hash_keys(seeds, episode, 0, rng.Purpose.CYCLE, 1))


class CycleDraws:
    """The cycles a batch's training episodes draw from (its runs share ``cycle_draw``): the named ones loaded once,
    through the runs' vehicle ``params``; a generated one made for each (seed, episode) that draws it, runs of one
    seed sharing it."""

    def __init__(self, entries: tuple[str, ...], params: TractorParams, device=None, dtype=torch.float32,
                 by: str = "run"):
        from ems.cycles.generate import TRAINING_RECIPES

        if by not in CYCLE_DRAW_BY:
            raise ValueError(f"cycle_draw_by must be one of {CYCLE_DRAW_BY}, got {by!r}")
        self.entries, self.params, self.device, self.dtype, self.by = tuple(entries), params, device, dtype, by
        self.recipes = [generated_recipe(e) for e in self.entries]
        named = list(dict.fromkeys(e for e, r in zip(self.entries, self.recipes) if r is None))
        cycles = [ems.cycles.load(e, vehicle=params) for e in named]
        self._named = [cycle_tensors(c, params, device=device, dtype=dtype) for c in cycles]
        self._row = [named.index(e) if r is None else -1 for e, r in zip(self.entries, self.recipes)]
        self.steps = {e: len(c) for e, c in zip(named, cycles)}  # each entry's steps per episode
        self.steps.update({e: TRAINING_RECIPES[r].duration_s for e, r in zip(self.entries, self.recipes) if r})
        self._named_stack = CycleStack.of(self._named) if named else None

    def episodes(self, seeds: Tensor, episode0: int, n_episodes: int = 1) -> EpisodeCycles:
        """The cycles of training episodes ``episode0`` .. ``episode0 + n_episodes - 1`` (1-based) of runs ``seeds``:
        the named cycles, then each generated one drawn (so memory grows with the runs and episodes asked for)."""
        from ems.cycles.generate import training_cycle

        seeds = seeds.cpu() if self.by == "run" else torch.zeros_like(seeds, device="cpu")  # whose draw
        of = torch.empty(n_episodes, seeds.numel(), dtype=torch.int64)
        pairs, made = list(self._named), {}
        for e in range(n_episodes):
            entry = drawn_entries(seeds, episode0 + e, len(self.entries)).tolist()
            keys = generated_keys(seeds, episode0 + e).tolist() if any(self.recipes) else None
            for r, i in enumerate(entry):
                recipe = self.recipes[i]
                if recipe is None:
                    of[e, r] = self._row[i]
                    continue
                if (recipe, keys[r]) not in made:
                    made[recipe, keys[r]] = len(pairs)
                    cycle = training_cycle(recipe, keys[r], self.params)
                    pairs.append(cycle_tensors(cycle, self.params, device=self.device, dtype=self.dtype))
                of[e, r] = made[recipe, keys[r]]
        stack = self._named_stack if not made else CycleStack.of(pairs)
        return EpisodeCycles(stack, of.to(stack.demand_kw.device))


class Course:
    """What the general engine reads of one episode's cycles at each step: every run's demand and progress, and
    which runs still drive (runs whose cycle is shorter stop at its end, their tables, sums and SoC kept)."""

    def __init__(self, stepper, cycles: EpisodeCycles | None, n_runs: int):
        self.n_runs = n_runs
        of = None if cycles is None else cycles.of.reshape(-1)
        if of is None or bool((of == of[0]).all()):  # one cycle for every run: a shared step index
            if of is None:
                self.demand, self.progress = stepper.demand_kw, stepper.progress
            else:
                lo, hi = (int(x) for x in cycles.stack.start[int(of[0]):int(of[0]) + 2])
                self.demand, self.progress = cycles.stack.demand_kw[lo:hi], cycles.stack.progress[lo:hi]
            self.steps, self.lengths = int(self.demand.shape[0]), None
            return
        st = cycles.stack
        self.demand, self.progress = st.demand_kw, st.progress
        self.first, self.lengths = st.start[of], st.steps[of]  # [R]
        self.steps = int(self.lengths.max())
        self._all_active = int(self.lengths.min())

    def at(self, t: int) -> tuple[Tensor, Tensor]:
        """Every run's demand ``[R]`` and progress (a scalar, or ``[R]``) at step ``t`` of its cycle, wrapping at
        its end (the state after the last step is the cycle's first, as in the fused kernel)."""
        if self.lengths is None:
            i = t % self.steps
            return self.demand[i].expand(self.n_runs), self.progress[i]
        idx = self.first + torch.remainder(torch.full_like(self.lengths, t), self.lengths)
        return self.demand[idx], self.progress[idx]

    def active(self, t: int) -> Tensor | None:
        """``[R]`` bool: the runs that drive step ``t``; ``None`` when every run does."""
        if self.lengths is None or t < self._all_active:
            return None
        return self.lengths > t
