"""Counter-based random draws: every number is a pure function of (run seed, episode, step, purpose, lane).

No generator state exists, so a run draws the same numbers alone or at any position of any batch, on
CPU or GPU, and a resumed run continues exactly where it stopped. The hash is Chris Wellons'
``lowbias32`` applied in a chain. Tensors carry the 32-bit values as ``int32`` bit patterns: int32
products and sums wrap modulo 2**32 on every backend (two's complement), and logical right shifts are an
arithmetic shift plus a mask. That is about six times cheaper than emulating the arithmetic in int64.
:func:`as_uint32` turns patterns into the plain values (int64). The ``*_scalar`` functions are the same
hash on one value held in a NumPy ``uint64``, in plain Python that Numba compiles: the fused kernel's twin
(``agents.fused`` compiles them; ``tests/test_twins.py`` checks them against the tensor versions).
:func:`hash_int` is the chain in plain Python ints, several times faster than the ``uint64`` twins for
one key (the single-vehicle policy's per-step draw). It, the exported C header's hash and the C reference's
(``benchmarks/c_reference/tabular_step.c``) are copies, each named in its original's docstring and
checked against it in ``tests/test_copies.py``.
"""

from __future__ import annotations

import enum

import numpy as np
import torch
from torch import Tensor

MASK32 = 0xFFFFFFFF
_GOLDEN = 0x9E3779B9
_C1 = 0x7FEB352D
_C2 = 0x846CA68B


class Purpose(enum.IntEnum):
    """Independent streams. Never renumber: the values are part of every run's identity."""

    EXPLORE = 1  # epsilon compared with theta
    RANDOM_ACTION = 2  # the uniformly random action when exploring
    LAM = 3  # the LAM's random comparing variable Y
    REPLAY = 4  # replay-buffer sampling (neural learners)
    INIT = 5  # parameter initialization (neural learners)
    START = 6  # the episode's initial SoC, when training draws it (``--soc0 A,B,C`` or ``A:B``)
    CYCLE = 7  # the episode's cycle, when training draws it: lane 0 the entry, lane 1 a generated cycle's seed


def _signed(c: int) -> int:
    """The int32 bit pattern of the 32-bit value ``c``, as a Python int."""
    c &= MASK32
    return c - (1 << 32) if c >= (1 << 31) else c


_GOLDEN_S, _C1_S, _C2_S = _signed(_GOLDEN), _signed(_C1), _signed(_C2)
# the same constants as uint64 for the scalar twins (Numba reads module globals as compile-time constants)
_MASK_U, _GOLDEN_U, _C1_U, _C2_U = np.uint64(MASK32), np.uint64(_GOLDEN), np.uint64(_C1), np.uint64(_C2)


def as_pattern(x: Tensor | int, device=None) -> Tensor:
    """int32 bit patterns of 32-bit values (any integer tensor or int; only the low 32 bits count)."""
    x = torch.as_tensor(x, device=device)
    if x.dtype == torch.int32:
        return x
    x = x.long() & MASK32
    return torch.where(x >= (1 << 31), x - (1 << 32), x).to(torch.int32)


def as_uint32(h: Tensor) -> Tensor:
    """Plain 32-bit values (int64) of int32 bit patterns."""
    return h.long() & MASK32


def mix32(x: Tensor) -> Tensor:
    """lowbias32 finalizer on int32 bit patterns, in place on ``x`` (which it returns). Twin: :func:`mix32_scalar`.
    Copies: :func:`_mix32_int`, ``ems_mix32`` of the exported C header, ``mix32`` of ``tabular_step.c``."""
    for shift, mult in ((16, _C1_S), (15, _C2_S), (16, None)):
        t = x >> shift
        x.bitwise_xor_(t.bitwise_and_((1 << (32 - shift)) - 1))  # a logical shift: arithmetic, then a mask
        if mult is not None:
            x.mul_(mult)
    return x


def _absorb(h: Tensor, value) -> Tensor:
    """The next link of the chain: ``mix32((h ^ value) + golden)``. Twin: :func:`absorb_scalar`. Copy: ``absorb``
    of ``tabular_step.c``."""
    if isinstance(value, int):
        return mix32((h ^ _signed(value)).add_(_GOLDEN_S))
    return mix32((h ^ as_pattern(value, h.device)).add_(_GOLDEN_S))


def seed_hash(seed: Tensor) -> Tensor:
    """First link of the chain, from the run seeds (any integer tensor). Twin: :func:`seed_hash_scalar`. Copy:
    ``seed_hash`` of ``tabular_step.c``."""
    return mix32(as_pattern(seed).add(_GOLDEN_S))


def hash_keys(seed: Tensor, episode, step, purpose: int, lane=0) -> Tensor:
    """32-bit hash (int32 pattern) of the key; all arguments broadcast (``seed`` is an integer tensor).
    Copy: :func:`hash_int` (plain Python ints)."""
    h = seed_hash(seed)
    for v in (episode, step, int(purpose), lane):
        h = _absorb(h, v)
    return h


def to_uniform(h: Tensor, dtype=torch.float32) -> Tensor:
    """Hashes to uniform draws in [0, 1) with 24 bits of resolution (exact in float32 and float64).
    Twin: :func:`uniform_scalar`. Copy: ``uniform`` of ``tabular_step.c``."""
    return ((h >> 8) & 0xFFFFFF).to(dtype) * (1.0 / 16777216.0)


def to_index(h: Tensor, n: int, dtype=torch.int64) -> Tensor:
    """Hashes to integers in [0, n): the plain 32-bit value modulo ``n`` (n << 2**32, so the modulo bias is
    negligible).

    Computed in float64, which holds every 32-bit value exactly: ``v - floor(v / n) * n``. A correctly
    rounded quotient is far closer to the true one (error < 2**-20 for v < 2**32) than the 1/n that
    separates it from the next integer, so the floor is exact; int64 division has no vector kernel on the
    CPU and is several times slower. CUDA (and inductor off the CPU) divides by a scalar as a multiply by
    its reciprocal, which can put an exact multiple of ``n`` just below the integer; the remainder is then
    ``n`` and one subtraction corrects it, so every device gives the same integers. Twin: :func:`index_scalar`.
    Copy: ``draw_index`` of ``tabular_step.c`` (``h % n`` in uint32_t).
    """
    if n > 1 << 20:
        return (as_uint32(h) % n).to(dtype)
    v = h.to(torch.float64)
    v.add_(torch.lt(v, 0.0, out=torch.empty_like(v)).mul_(4294967296.0))  # the pattern's unsigned value
    r = v.sub_(torch.div(v, n).floor_().mul_(n))
    r.sub_(torch.ge(r, n, out=torch.empty_like(r)).mul_(n))
    return r.to(dtype)


def uniform(seed: Tensor, episode, step, purpose: int, lane=0, dtype=torch.float32) -> Tensor:
    """Uniform draws in [0, 1) keyed by (seed, episode, step, purpose, lane). Copy: ``ems_lam_y`` of the exported
    C header (the random LAM's ``Y``, episode ``GREEDY_EPISODE``, lane 0)."""
    return to_uniform(hash_keys(seed, episode, step, purpose, lane), dtype)


def integers(seed: Tensor, episode, step, purpose: int, n: int, lane=0) -> Tensor:
    """Uniform integers in [0, n)."""
    return to_index(hash_keys(seed, episode, step, purpose, lane), n)


def step_block(seed: Tensor, episode: int, step_start: int, step_stop: int, purposes_lanes: Tensor,
               episode_hash: Tensor | None = None) -> Tensor:
    """Hashes of a block of steps at once: ``[steps, R, K]`` int32 patterns for ``K`` (purpose, lane) pairs.

    Equal, element by element, to :func:`hash_keys` called step by step; computing a block in a few large
    tensor ops takes the draws off the per-step path. ``episode_hash`` (``[R]``, from
    :func:`episode_hash`) saves recomputing the first two links. Each purpose and lane is absorbed as a
    scalar into a contiguous ``[steps, R]`` tensor: broadcasting against a short last axis is many times
    slower on the CPU.
    """
    pairs = [tuple(p) for p in torch.as_tensor(purposes_lanes).tolist()]
    return torch.stack(block_hashes(seed, episode, step_start, step_stop, pairs, episode_hash), -1)


def block_hashes(seed: Tensor, episode: int, step_start: int, step_stop: int, pairs: list[tuple[int, int]],
                 episode_hash: Tensor | None = None) -> list[Tensor]:
    """:func:`step_block` as one contiguous ``[steps, R]`` tensor per (purpose, lane) pair."""
    h = episode_hash if episode_hash is not None else _absorb(seed_hash(seed), episode)  # [R]
    steps = torch.arange(step_start, step_stop, device=seed.device, dtype=torch.int32)
    return hashes_of_steps(h, steps, tuple(pairs))


def hashes_of_steps(episode_hash: Tensor, steps: Tensor, pairs: tuple[tuple[int, int], ...]) -> list[Tensor]:
    """The chain from ``[R]`` episode hashes through ``[T]`` int32 steps to each (purpose, lane): ``[T, R]`` each.

    Pure tensor code with constant ``pairs``, so ``torch.compile`` can fuse it into one loop.
    """
    h = _absorb(episode_hash.unsqueeze(0).expand(steps.shape[0], -1), steps.unsqueeze(-1))  # [T, R]
    by_purpose = {p: _absorb(h, p) for p in dict.fromkeys(p for p, _ in pairs)}
    return [_absorb(by_purpose[p], lane) for p, lane in pairs]


def episode_hash(seed: Tensor, episode: int) -> Tensor:
    """The chain after the seed and the episode: ``[R]`` int32 patterns."""
    return _absorb(seed_hash(seed), episode)


def mix32_scalar(x):
    """:func:`mix32` of one 32-bit value held in a ``np.uint64`` (the plain value, not the int32 pattern)."""
    x = x & _MASK_U
    x = x ^ (x >> np.uint64(16))
    x = (x * _C1_U) & _MASK_U
    x = x ^ (x >> np.uint64(15))
    x = (x * _C2_U) & _MASK_U
    return x ^ (x >> np.uint64(16))


def absorb_scalar(h, v):
    """:func:`_absorb` of one ``np.uint64`` hash and one non-negative integer ``v`` (its low 32 bits count)."""
    return mix32_scalar((h ^ (np.uint64(v) & _MASK_U)) + _GOLDEN_U)


def seed_hash_scalar(seed):
    """:func:`seed_hash` of one non-negative integer seed, as a ``np.uint64``."""
    return mix32_scalar(np.uint64(seed) + _GOLDEN_U)


def uniform_scalar(h):
    """:func:`to_uniform` of one ``np.uint64`` hash, in float64."""
    return np.float64(h >> np.uint64(8)) * (1.0 / 16777216.0)


def index_scalar(h, n_f):
    """:func:`to_index` of one ``np.uint64`` hash with ``n_f = float(n)``, ``n <= 2**20``: the same float64
    remainder, whose quotient is correctly rounded on the CPU (so no correction step), with no integer division."""
    v = np.float64(h)
    return np.int64(v - np.floor(v / n_f) * n_f)


def _mix32_int(x: int) -> int:
    """:func:`mix32` of the low 32 bits of a Python int, as the plain value."""
    x &= MASK32
    x ^= x >> 16
    x = (x * _C1) & MASK32
    x ^= x >> 15
    x = (x * _C2) & MASK32
    return x ^ (x >> 16)


def hash_int(seed: int, episode: int, step: int, purpose: int, lane: int = 0) -> int:
    """:func:`hash_keys` for one key in plain Python ints (the plain value, not the pattern): a copy of the chain,
    kept for the single-vehicle policy's latency (``tests/test_copies.py`` checks it)."""
    h = _mix32_int(seed + _GOLDEN)
    for v in (episode, step, int(purpose), lane):
        h = _mix32_int(((h ^ (v & MASK32)) + _GOLDEN))
    return h
