"""The DQN's replay memory: one ``[time, run]`` storage for all of a batch's DQN members, sampled per run.

The members of a :class:`~agents.dqn.learners.DQNLearners` store the same transitions, so they share one
:class:`~torchrl.data.LazyTensorStorage` (:func:`shared_storage`): the first member's buffer writes it, every
member's buffer samples it with its own :class:`RunSampler`. The fused DQN kernel reads and writes the same tensors
in place (:func:`kernel_views`, :func:`adopt_kernel_writes`), so no call copies the replay memory in or out.
This module is the one place that touches TorchRL's storage internals (``_storage``, ``_len``, the writer's
``_cursor``).

:class:`RunSampler` draws with the run's own counter-based random numbers (:mod:`agents.rng`, purpose ``REPLAY``),
so a run's minibatches do not depend on the batch around it.
"""

from __future__ import annotations

import torch
from tensordict import TensorDict
from torch import Tensor
from torchrl.data import LazyTensorStorage, ReplayBuffer
from torchrl.data.replay_buffers.samplers import Sampler

from agents import rng


def shared_storage(capacity: int, device) -> LazyTensorStorage:
    """The members' shared storage of ``capacity`` time slots (allocated at its first write)."""
    return LazyTensorStorage(capacity, device=device)


def transition(obs: Tensor, action: Tensor, reward: Tensor, next_obs: Tensor) -> TensorDict:
    """One time slot ``[1, R]`` of transitions as the storage holds them (never done: the shift is cut, not ended)."""
    R = obs.shape[0]
    no = torch.zeros(R, 1, dtype=torch.bool, device=obs.device)
    td = TensorDict({"observation": obs, "action": action.long(),
                     "next": {"observation": next_obs, "reward": reward.view(R, 1), "done": no, "terminated": no}},
                    batch_size=[R], device=obs.device)
    return td.unsqueeze(0)


def allocate(writer: ReplayBuffer, n_runs: int, n_features: int, device=None) -> None:
    """Allocate the storage's whole capacity, zeroed, if it is not yet (one zero transition written and emptied:
    TorchRL's own allocation, which leaves the slots not written uninitialized, then zeroed here, so that the
    ``done`` flags the kernel never writes read False)."""
    storage = writer.storage
    if storage.initialized:
        return
    z = torch.zeros(n_runs, n_features, device=device)
    writer.extend(transition(z, torch.zeros(n_runs, dtype=torch.long, device=device), z[:, 0], z))
    writer.empty()
    storage._storage.zero_()


def kernel_views(writer: ReplayBuffer, n_runs: int, n_features: int):
    """``(obs [N, R, F], next_obs [N, R, F], action [N, R], reward [N, R])``: NumPy views of the storage's whole
    capacity, for the fused kernel to read and write in place (allocated first if need be)."""
    allocate(writer, n_runs, n_features)
    data = writer.storage._storage
    views = (data["observation"], data["next", "observation"], data["action"], data["next", "reward"])
    if any(v.device.type != "cpu" or not v.is_contiguous() for v in views):
        raise ValueError("the fused DQN kernel needs the replay memory in contiguous CPU tensors")
    obs, nxt, act, rew = (v.numpy() for v in views)
    return obs, nxt, act, rew.reshape(rew.shape[0], n_runs)


def adopt_kernel_writes(writer: ReplayBuffer, filled: int, cursor: int) -> None:
    """Record what the kernel wrote through :func:`kernel_views`: ``filled`` slots held, the next write at
    ``cursor``."""
    writer.storage._len = int(filled)
    writer._writer._cursor = int(cursor)


def cursor(writer: ReplayBuffer) -> int:
    """The slot of the writer's next write."""
    return int(writer._writer._cursor)


def set_cursor(writer: ReplayBuffer, value: int) -> None:
    writer._writer._cursor = int(value)


def held(writer: ReplayBuffer) -> TensorDict:
    """The filled slots ``[filled, R]`` (views, not copies)."""
    return writer.storage._storage[: len(writer)]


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
