"""Counter-based random draws: every number is a pure function of (run seed, episode, step, purpose, lane).

No generator state exists, so a run draws the same numbers alone or at any position of any batch, on
CPU or GPU, and a resumed run continues exactly where it stopped. The hash is Chris Wellons'
``lowbias32`` applied in a chain, computed in int64 with every product kept below 2**63 (32-bit values
times 16-bit halves), so it is exact on every backend and easy to mirror in a compiled kernel.
"""

from __future__ import annotations

import enum

import torch
from torch import Tensor

MASK32 = 0xFFFFFFFF
_GOLDEN = 0x9E3779B9


class Purpose(enum.IntEnum):
    """Independent streams. Never renumber: the values are part of every run's identity."""

    EXPLORE = 1  # epsilon compared with theta
    RANDOM_ACTION = 2  # the uniformly random action when exploring
    LAM = 3  # the LAM's random comparing variable Y
    REPLAY = 4  # replay-buffer sampling (neural learners)
    INIT = 5  # parameter initialization (neural learners)


def _mul32(x: Tensor, c: int) -> Tensor:
    """``(x * c) mod 2**32`` for 0 <= x < 2**32 without int64 overflow."""
    lo, hi = c & 0xFFFF, c >> 16
    return (x * lo + (((x * hi) & 0xFFFF) << 16)) & MASK32


def mix32(x: Tensor) -> Tensor:
    """lowbias32 finalizer on int64 tensors holding 32-bit values."""
    x = x & MASK32
    x = x ^ (x >> 16)
    x = _mul32(x, 0x7FEB352D)
    x = x ^ (x >> 15)
    x = _mul32(x, 0x846CA68B)
    return x ^ (x >> 16)


def _absorb(h: Tensor, value) -> Tensor:
    return mix32((h ^ (torch.as_tensor(value, device=h.device) & MASK32)) + _GOLDEN)


def hash_keys(seed: Tensor, episode, step, purpose: int, lane=0) -> Tensor:
    """32-bit hash of the key; all arguments broadcast (``seed`` is an int64 tensor)."""
    h = mix32(seed.long() + _GOLDEN)
    for v in (episode, step, int(purpose), lane):
        h = _absorb(h, v)
    return h


def to_uniform(h: Tensor, dtype=torch.float32) -> Tensor:
    """Hash values to uniform draws in [0, 1) with 24 bits of resolution (exact in float32 and float64)."""
    return (h >> 8).to(dtype) * (1.0 / 16777216.0)


def uniform(seed: Tensor, episode, step, purpose: int, lane=0, dtype=torch.float32) -> Tensor:
    """Uniform draws in [0, 1) keyed by (seed, episode, step, purpose, lane)."""
    return to_uniform(hash_keys(seed, episode, step, purpose, lane), dtype)


def integers(seed: Tensor, episode, step, purpose: int, n: int, lane=0) -> Tensor:
    """Uniform integers in [0, n) (n << 2**32, so the modulo bias is negligible)."""
    return hash_keys(seed, episode, step, purpose, lane) % n


def step_block(seed: Tensor, episode: int, step_start: int, step_stop: int, purposes_lanes: Tensor) -> Tensor:
    """Hashes of a block of steps at once: ``[steps, R, K]`` for ``K`` (purpose, lane) pairs.

    Equal, element by element, to :func:`hash_keys` called step by step; computing a block in a few large
    tensor ops takes the draws off the per-step path.
    """
    dev = seed.device
    h = mix32(seed.long() + _GOLDEN)
    h = _absorb(h, episode)  # [R]
    steps = torch.arange(step_start, step_stop, device=dev)
    h = _absorb(h.unsqueeze(0), steps.unsqueeze(-1)).unsqueeze(-1)  # [T, R, 1]
    h = _absorb(h, purposes_lanes[:, 0].to(dev))
    return _absorb(h, purposes_lanes[:, 1].to(dev))


def _mix32_int(x: int) -> int:
    x &= MASK32
    x ^= x >> 16
    x = (x * 0x7FEB352D) & MASK32
    x ^= x >> 15
    x = (x * 0x846CA68B) & MASK32
    return x ^ (x >> 16)


def hash_int(seed: int, episode: int, step: int, purpose: int, lane: int = 0) -> int:
    """:func:`hash_keys` for one key in plain Python ints (for single-vehicle decisions)."""
    h = _mix32_int(seed + _GOLDEN)
    for v in (episode, step, int(purpose), lane):
        h = _mix32_int(((h ^ (v & MASK32)) + _GOLDEN))
    return h
