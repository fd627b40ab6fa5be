"""Exploration-to-exploitation (E2E) schedules, evaluated on per-run tensors (SPEC 2).

``theta(K)`` is the exploration probability at episode ``K = 1, 2, ...``:

========  =====================================  ======================================
name      theta(K)                               defaults
========  =====================================  ======================================
exd       ``alpha1 ** K``                        alpha1 = 0.8 [paper]
sbd       ``alpha1 * F ** round((1 + K) / D)``   alpha1 = 0.8, D = 10 [paper], F = 0.8
rbd       ``alpha1 / (1 + R_decay * K)``         alpha1 = 0.8 [paper], R_decay = 1.0
constant  ``c``                                  c = 0.1
========  =====================================  ======================================

``round`` is half away from zero (``floor(x + 0.5)``, the textbook rounding; Python's banker's rounding
would differ only at exact halves). ``R_decay = 1.0`` [decision] makes RBD drop faster than SBD early
on, as the paper describes. Every parameter is a per-run tensor, so one batch mixes schedules; the same
objects can drive a learning rate.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, fields

import torch
from torch import Tensor

from ems.errors import InputError


class ScheduleKind(enum.IntEnum):
    EXD = 0
    SBD = 1
    RBD = 2
    CONSTANT = 3


@dataclass(frozen=True)
class ScheduleSpec:
    """One E2E schedule and its parameters."""

    kind: str = "exd"
    alpha1: float = 0.8  # initial value (exd, sbd, rbd)
    step_factor: float = 0.8  # F of sbd
    step_episodes: float = 10.0  # D of sbd
    reciprocal_decay: float = 1.0  # R_decay of rbd
    value: float = 0.1  # c of constant

    def __post_init__(self):
        if self.kind not in ("exd", "sbd", "rbd", "constant"):
            raise InputError(f"unknown schedule {self.kind!r}; expected exd, sbd, rbd or constant:C", field="schedule")
        for name in ("alpha1", "step_factor", "value"):
            v = getattr(self, name)
            if not 0.0 <= v <= 1.0:
                raise InputError(f"{name} must lie in [0, 1], got {v:g}", field="schedule")
        if self.step_episodes <= 0:
            raise InputError(f"step_episodes (D) must be > 0, got {self.step_episodes:g}", field="schedule")
        if self.reciprocal_decay < 0:
            raise InputError(f"reciprocal_decay must be >= 0, got {self.reciprocal_decay:g}", field="schedule")

    @classmethod
    def parse(cls, text: str, **overrides) -> "ScheduleSpec":
        """``exd``, ``sbd``, ``rbd`` or ``constant:C``."""
        name, _, arg = text.partition(":")
        if name == "constant":
            try:
                return cls(kind="constant", value=float(arg), **overrides)
            except ValueError:
                raise InputError(f"cannot read {text!r}; expected constant:C with C in [0, 1]",
                                 field="schedule") from None
        if arg:
            raise InputError(f"schedule {name!r} takes no argument, got {text!r}", field="schedule")
        return cls(kind=name, **overrides)

    @property
    def label(self) -> str:
        return f"constant:{self.value:g}" if self.kind == "constant" else self.kind

    def value_at(self, episode: int) -> float:
        """theta at one episode (plain float), for tests and tables."""
        return float(BatchedSchedule([self])(torch.tensor([episode]))[0])


class BatchedSchedule:
    """Many schedules at once: parameters are tensors of the batch's shape (flattened list in, any shape out)."""

    def __init__(self, specs: list[ScheduleSpec], shape=None, device=None):
        shape = torch.Size(shape) if shape is not None else torch.Size([len(specs)])
        if len(specs) != shape.numel():
            raise ValueError(f"{len(specs)} specs for a batch of shape {tuple(shape)}")
        kw = dict(dtype=torch.float64, device=device)

        def col(name):
            return torch.tensor([getattr(s, name) for s in specs], **kw).reshape(shape)

        self.kind = torch.tensor([int(ScheduleKind[s.kind.upper()]) for s in specs], device=device).reshape(shape)
        self.alpha1 = col("alpha1")
        self.step_factor = col("step_factor")
        self.step_episodes = col("step_episodes")
        self.reciprocal_decay = col("reciprocal_decay")
        self.value = col("value")
        self.shape = shape

    def __call__(self, episode: Tensor | int) -> Tensor:
        """theta (float64) at 1-based ``episode`` (broadcast against the batch)."""
        k = torch.as_tensor(episode, dtype=torch.float64, device=self.alpha1.device)
        exd = torch.pow(self.alpha1, k)
        sbd = self.alpha1 * torch.pow(self.step_factor, torch.floor((1.0 + k) / self.step_episodes + 0.5))
        rbd = self.alpha1 / (1.0 + self.reciprocal_decay * k)
        theta = torch.where(self.kind == ScheduleKind.EXD, exd, self.value)
        theta = torch.where(self.kind == ScheduleKind.SBD, sbd, theta)
        return torch.where(self.kind == ScheduleKind.RBD, rbd, theta)

    def select(self, start: int, stop: int) -> "BatchedSchedule":
        """The schedules ``[..., start:stop]`` of the last axis (one learner group of an ensemble)."""
        out = object.__new__(BatchedSchedule)
        for f in ("kind", "alpha1", "step_factor", "step_episodes", "reciprocal_decay", "value"):
            setattr(out, f, getattr(self, f)[..., start:stop])
        out.shape = torch.Size((*self.shape[:-1], stop - start))
        return out

    def to(self, device) -> "BatchedSchedule":
        out = object.__new__(BatchedSchedule)
        for f in ("kind", "alpha1", "step_factor", "step_episodes", "reciprocal_decay", "value"):
            setattr(out, f, getattr(self, f).to(device))
        out.shape = self.shape
        return out


SCHEDULE_FIELDS = tuple(f.name for f in fields(ScheduleSpec))
