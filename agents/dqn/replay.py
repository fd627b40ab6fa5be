"""The DQN's replay sampling: each run's minibatch from its own column of a ``[time, run]`` storage.

:class:`RunSampler` draws with the run's own counter-based random numbers (:mod:`agents.rng`, purpose ``REPLAY``),
so a run's minibatches do not depend on the batch around it.
"""

from __future__ import annotations

import torch
from torchrl.data.replay_buffers.samplers import Sampler

from agents import rng


class RunSampler(Sampler):
    """Minibatch indices for a ``[time, run]`` storage: each run samples its own column with its own seed.

    Before each ``sample`` the learner sets :attr:`key` to ``(episode, step)``; the draw for run ``r`` and
    slot ``k`` is ``hash(seed_r, episode, step, REPLAY, lane_base + k) mod filled``.
    """

    def __init__(self, seeds: Tensor, per_run: int, lane_base: int = 0):
        super().__init__()
        self.seeds = seeds
        self.per_run = per_run
        self.lane_base = lane_base
        self.key = (0, 0)

    def sample(self, storage, batch_size: int):
        n_runs = self.seeds.numel()
        if batch_size != n_runs * self.per_run:
            raise ValueError(f"batch of {batch_size} for {n_runs} runs x {self.per_run}")
        filled = len(storage)  # time slots written (each holds every run)
        if filled <= 0:
            raise RuntimeError("the replay buffer is empty")
        episode, step = self.key
        lanes = torch.arange(self.lane_base, self.lane_base + self.per_run, device=self.seeds.device)
        h = rng.hash_keys(self.seeds.unsqueeze(-1), episode, step, rng.Purpose.REPLAY, lanes)  # [R, K]
        time_idx = rng.to_index(h, filled).reshape(-1)
        run_idx = torch.arange(n_runs, device=self.seeds.device).repeat_interleave(self.per_run)
        return (time_idx, run_idx), {}

    def _empty(self):
        pass

    def dumps(self, path):
        pass

    def loads(self, path):
        pass

    def state_dict(self) -> dict:
        return {}

    def load_state_dict(self, state_dict) -> None:
        pass
