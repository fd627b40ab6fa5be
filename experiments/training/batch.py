"""The batch of runs built from a list of (configuration, seed) pairs: per-run tensors, shared shapes."""

from __future__ import annotations

from dataclasses import dataclass

import torch

from agents.lam import LamMethod
from agents.schedules import BatchedSchedule
from ems.errors import InputError
from experiments.training.config import BATCH_KEYS, DTYPES, MAX_SEED, TrainConfig
from experiments.training.fields import soc0_values


@dataclass
class RunBatch:
    """Per-run tensors of one batch: ``R`` runs, each a configuration with its own seed."""

    configs: list[TrainConfig]
    seeds: torch.Tensor  # [R] int64
    schedule: BatchedSchedule  # [R, L]
    lr_schedule: BatchedSchedule  # [R]
    gamma: torch.Tensor  # [R]
    soc0: torch.Tensor  # [R]
    lam_method: torch.Tensor  # [R]
    weights: torch.Tensor  # [R, L]
    threshold: torch.Tensor  # [R]
    # [R] each run's soc0_draw parsed once (:func:`~experiments.training.fields.soc0_values`), None: no draw
    soc0_draws: tuple[tuple[str, tuple[float, ...]] | None, ...] = ()

    @property
    def n_runs(self) -> int:
        return len(self.configs)

    @property
    def base(self) -> TrainConfig:
        return self.configs[0]

    @classmethod
    def build(cls, configs: list[TrainConfig], seeds: list[int], device=None) -> "RunBatch":
        if not configs:
            raise InputError("the batch holds no runs", field="runs")
        if len(configs) != len(seeds):
            raise ValueError("one seed per configuration")
        bad = [s for s in seeds if not (isinstance(s, int) and 0 <= s < MAX_SEED)]
        if bad:
            raise InputError(f"seeds must be whole numbers in [0, 2**32), got {bad[0]!r} (the random streams are keyed "
                             "by 32 bits)", field="seed")
        first = configs[0]
        for c in configs[1:]:
            for key in BATCH_KEYS:
                if getattr(c, key) != getattr(first, key):
                    raise InputError(f"runs of one batch must share {key!r}: {getattr(first, key)!r} vs "
                                     f"{getattr(c, key)!r}", field=key)
        n_learners = len(first.learners)
        specs = [s for c in configs for s in c.schedule_specs()]
        dtype = DTYPES[first.dtype]
        return cls(
            configs=list(configs),
            seeds=torch.tensor(seeds, dtype=torch.long, device=device),
            schedule=BatchedSchedule(specs, shape=(len(configs), n_learners), device=device),
            lr_schedule=BatchedSchedule([c.lr_spec() for c in configs], device=device),
            gamma=torch.tensor([c.gamma for c in configs], dtype=dtype, device=device),
            soc0=torch.tensor([c.soc0 for c in configs], dtype=dtype, device=device),
            lam_method=torch.tensor([int(LamMethod.parse(c.lam)) for c in configs], device=device),
            weights=torch.tensor([c.lam_weights() for c in configs], dtype=dtype, device=device),
            threshold=torch.tensor([c.lam_threshold for c in configs], dtype=torch.float64, device=device),
            soc0_draws=tuple(soc0_values(c.soc0_draw) if c.soc0_draw else None for c in configs),
        )

    def start_soc(self, episode: int) -> torch.Tensor:
        """Each run's initial SoC of training episode ``episode`` (1-based): its ``soc0``, or a draw from its
        ``soc0_draw`` that is a pure function of (seed, episode) (:class:`agents.rng.Purpose` ``START``), so a
        run starts where it would alone or in any batch, and a resumed run where it would have."""
        if not any(self.soc0_draws):
            return self.soc0
        from agents import rng

        u = rng.uniform(self.seeds, episode, 0, rng.Purpose.START, dtype=torch.float64).to(self.soc0.device)
        out = self.soc0.clone()
        for r, draw in enumerate(self.soc0_draws):
            if draw is not None:
                kind, values = draw
                if kind == "range":
                    x = values[0] + float(u[r]) * (values[1] - values[0])
                else:
                    x = values[min(int(float(u[r]) * len(values)), len(values) - 1)]
                out[r] = x
        return out
