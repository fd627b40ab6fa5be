"""The batched building blocks of the DQN learners: stacked linear layers and a per-run replay sampler.

:class:`StackedLinear` holds ``R`` independent layers as one ``[R, out, in]`` weight (a ``layer_class`` for
TorchRL's :class:`~torchrl.modules.MLP`); :class:`RunSampler` draws each run's minibatch from its own column
of a ``[time, run]`` replay storage with the run's own counter-based random numbers (:mod:`agents.rng`).
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn
from torchrl.data.replay_buffers.samplers import Sampler

from agents import rng


class StackedLinear(nn.Module):
    """``R`` independent linear layers: ``x [R, B, in] -> [R, B, out]`` in one batched matrix product.

    A drop-in ``layer_class`` for :class:`torchrl.modules.MLP`.
    """

    def __init__(self, in_features: int, out_features: int, bias: bool = True, device=None, dtype=None, *,
                 n_runs: int):
        super().__init__()
        self.in_features, self.out_features, self.n_runs = in_features, out_features, n_runs
        kw = dict(device=device, dtype=dtype)
        self.weight = nn.Parameter(torch.zeros(n_runs, out_features, in_features, **kw))
        self.bias = nn.Parameter(torch.zeros(n_runs, out_features, **kw)) if bias else None

    def reset_run(self, run: int, generator: torch.Generator) -> None:
        """``nn.Linear``'s initialization for one run, from that run's generator."""
        bound = 1.0 / math.sqrt(self.in_features) if self.in_features > 0 else 0.0
        with torch.no_grad():
            w = torch.empty(self.out_features, self.in_features, dtype=torch.float64)
            w.uniform_(-bound, bound, generator=generator)
            self.weight[run].copy_(w)
            if self.bias is not None:
                b = torch.empty(self.out_features, dtype=torch.float64).uniform_(-bound, bound, generator=generator)
                self.bias[run].copy_(b)

    def forward(self, x: Tensor) -> Tensor:
        y = torch.bmm(x, self.weight.transpose(1, 2))
        return y if self.bias is None else y + self.bias.unsqueeze(1)

    def extra_repr(self) -> str:
        return f"runs={self.n_runs}, in={self.in_features}, out={self.out_features}, bias={self.bias is not None}"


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
