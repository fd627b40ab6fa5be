"""Typed training configuration, and the batch of runs built from a list of (configuration, seed) pairs."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields, replace

import torch

from agents.lam import LamMethod
from agents.schedules import BatchedSchedule, ScheduleSpec
from ems.errors import InputError

# how a batch is trained: the fused Numba kernel, the general tensor pipeline (eager or under torch.compile),
# or auto (the kernel when it can run the configuration)
ENGINES = ("auto", "fused", "general", "compiled")

MAX_SEED = 2**32
DTYPES = {"float32": torch.float32, "float64": torch.float64}
# fields beyond the paper's set-up: left out of to_dict() at their defaults, so that the paper's configurations,
# their files, checkpoints and study folders stay as they were
REWARD_FIELDS = ("reward", "equivalence_s0", "equivalence_k", "soc_ref", "soc_feature", "deviation_range", "time_bins")
# keys that every run of one batch must share (they fix tensor shapes or the loop itself)
BATCH_KEYS = ("cycle", "episodes", "n_levels", "power_bins", "soc_bins", "dtype", "update", "learner_kinds",
              "r_ini_kw", "mu_soc_kw", *REWARD_FIELDS, "dqn_hidden", "dqn_input", "dqn_lr", "dqn_optimizer",
              "dqn_batch", "dqn_buffer", "dqn_learning_starts", "dqn_train_every", "dqn_target", "dqn_tau",
              "dqn_target_every", "dqn_double", "dqn_reward_scale", "dqn_bias", "dqn_init")

_FIELD_KINDS = {"reward": "str", "soc_ref": "str", "soc_feature": "str", "time_bins": "int",
                "learners": "names", "weights": "numbers", "lam": "str", "cycle": "str", "lr_schedule": "str",
                "update": "str", "dtype": "str", "episodes": "int", "n_levels": "int", "power_bins": "int",
                "soc_bins": "int", "dqn_hidden": "ints", "dqn_input": "str", "dqn_optimizer": "str", "dqn_batch": "int",
                "dqn_buffer": "int", "dqn_learning_starts": "int", "dqn_train_every": "int", "dqn_target": "str",
                "dqn_target_every": "int", "dqn_double": "bool", "dqn_bias": "bool", "dqn_init": "str"}


def learner_kind(name: str) -> str:
    """``dqn`` for a DQN learner name (``dqn`` or ``dqn:SCHEDULE``), ``tabular`` otherwise."""
    return "dqn" if name == "dqn" or name.startswith("dqn:") else "tabular"


def learner_schedule(name: str) -> str:
    """The exploration schedule of a learner name: ``dqn`` explores with exd, ``dqn:sbd`` with sbd, ..."""
    if learner_kind(name) != "dqn":
        return name
    return name[len("dqn:"):] if name.startswith("dqn:") else "exd"


@dataclass(frozen=True)
class TrainConfig:
    """One configuration of the ensemble Q-learning method (SPEC 2). Defaults reproduce the paper's set-up."""

    learners: tuple[str, ...] = ("exd",)
    """Base learners in ensemble order (learner A first): ``exd``, ``sbd``, ``rbd`` or ``constant:EPS``."""
    lam: str = "weighted"
    """LAM method combining two or more learners: ``maximum``, ``random`` or ``weighted``."""
    mu: float = 0.5
    """Weighted LAM: proportion of learner A (learner B gets ``1 - mu``)."""
    weights: tuple[float, ...] | None = None
    """Weighted LAM with more than two learners: one proportion per learner, summing to 1."""
    lam_threshold: float = 0.5
    """Random LAM: deciding variable T (learner A when ``Y >= T``)."""
    episodes: int = 125
    """Learning episodes (one pass through the cycle each) [paper: 125]."""
    cycle: str = "tow1"
    """Training cycle: a built-in name or a CSV path."""
    soc0: float = 0.5
    """Initial SoC of every episode [paper: 50 %]."""
    lr: float = 0.5
    """Initial learning rate [paper: 0.5]."""
    lr_schedule: str = "constant"
    """Schedule of the learning rate: ``constant`` or an E2E family (``exd``, ``sbd``, ``rbd``) started at ``lr``."""
    gamma: float = 0.9
    """Discount factor [decision]."""
    update: str = "executed"
    """Q update: ``executed`` (at the executed action, sound Q-learning) or ``literal`` (the paper's Step 3)."""
    alpha1: float = 0.8
    """Initial exploration probability of exd/sbd/rbd [paper: 0.8]."""
    sbd_factor: float = 0.8
    """SBD drop factor F [decision]."""
    sbd_episodes: float = 10.0
    """SBD drop period D in episodes [paper: 10]."""
    rbd_decay: float = 1.0
    """RBD decay rate R_decay [decision]."""
    n_levels: int = 11
    """EGU power levels from 0 to 86.2 kW (the actions)."""
    power_bins: int = 20
    """Tabular bins over the demand range [0, 253] kW."""
    soc_bins: int = 12
    """Tabular bins over the SoC range [20 %, 80 %]."""
    r_ini_kw: float = 0.0
    """Merit function offset r_ini (kW)."""
    mu_soc_kw: float = 1000.0
    """Merit function SoC penalty (kW per unit of SoC below SoC_ref)."""
    reward: str = "paper"
    """Reward: ``paper`` (losses, battery energy priced at par with fuel) or ``equivalent-fuel`` (fuel plus
    ``s(t)`` times the chemical battery power, ``s(t) = equivalence_s0 + equivalence_k * (SoC_target(t) - SoC)``)."""
    equivalence_s0: float = 2.85
    """Equivalent-fuel reward: base equivalence factor (kJ of fuel per kJ of battery energy)."""
    equivalence_k: float = 5.0
    """Equivalent-fuel reward: SoC feedback gain of the equivalence factor (per unit of SoC)."""
    soc_ref: str = "linear"
    """SoC reference SoC_target(t): ``linear`` (SoC0 to SoC_ref with time), ``distance`` (with distance where the
    cycle has speed) or ``constant`` (SoC_ref)."""
    soc_feature: str = "soc"
    """Tabular SoC axis: ``soc`` (the paper's) or ``deviation`` (SoC - SoC_target(t), over +-deviation_range)."""
    deviation_range: float = 0.1
    """Half-width of the deviation axis (SoC units)."""
    time_bins: int = 1
    """Tabular bins over the cycle's time fraction (1: none, the paper's state)."""
    dtype: str = "float32"
    """Float dtype of the physics and the Q-tables: ``float32`` or ``float64``."""
    dqn_hidden: tuple[int, ...] = (64, 64)
    """DQN: hidden layer widths of the Q-network (empty: a linear Q-function)."""
    dqn_input: str = "features"
    """DQN: ``features`` (normalized demand and SoC) or ``one_hot`` (the tabular state code)."""
    dqn_lr: float = 1e-3
    """DQN: optimizer learning rate."""
    dqn_optimizer: str = "adam"
    """DQN: ``adam`` or ``sgd``."""
    dqn_batch: int = 32
    """DQN: minibatch size per run."""
    dqn_buffer: int = 20000
    """DQN: replay capacity per run (steps)."""
    dqn_learning_starts: int = 500
    """DQN: env steps before the first update."""
    dqn_train_every: int = 4
    """DQN: env steps between gradient steps."""
    dqn_target: str = "soft"
    """DQN: target network ``soft`` (Polyak, rate ``dqn_tau``), ``hard`` (copy every ``dqn_target_every`` updates)
    or ``none``."""
    dqn_tau: float = 0.01
    """DQN: soft target update rate."""
    dqn_target_every: int = 250
    """DQN: hard target update period in gradient steps."""
    dqn_double: bool = False
    """DQN: double DQN targets."""
    dqn_reward_scale: float = 0.01
    """DQN: the network learns Q times this (rewards are hundreds of kW); values are reported unscaled."""
    dqn_bias: bool = True
    """DQN: biases in the Q-network."""
    dqn_init: str = "default"
    """DQN: ``default`` (nn.Linear's uniform init, per-run seeded) or ``zeros``."""

    def __post_init__(self):
        names = self.learners if isinstance(self.learners, tuple) else ()
        if not any(isinstance(n, str) and learner_kind(n) == "dqn" for n in names):
            # unused DQN settings of a tabular configuration are reset, so that equality, batching and
            # to_dict() agree (a study grid over dqn_lr must not split or relabel its tabular baseline)
            for f in fields(self):
                if f.name.startswith("dqn_"):
                    object.__setattr__(self, f.name, f.default)
        self.validate()

    @property
    def learners_count(self) -> int:
        return len(self.learners)

    @property
    def learner_kinds(self) -> tuple[str, ...]:
        return tuple(learner_kind(n) for n in self.learners)

    @property
    def has_dqn(self) -> bool:
        return "dqn" in self.learner_kinds

    def dqn_settings(self):
        from agents.dqn import DQNSettings

        return DQNSettings(hidden=tuple(self.dqn_hidden), input=self.dqn_input, lr=self.dqn_lr,
                           optimizer=self.dqn_optimizer, batch_size=self.dqn_batch, buffer_size=self.dqn_buffer,
                           learning_starts=self.dqn_learning_starts, train_every=self.dqn_train_every,
                           target=self.dqn_target, tau=self.dqn_tau, target_every=self.dqn_target_every,
                           double_dqn=self.dqn_double, reward_scale=self.dqn_reward_scale, bias=self.dqn_bias,
                           init=self.dqn_init)

    def schedule_specs(self) -> list[ScheduleSpec]:
        extra = dict(alpha1=self.alpha1, step_factor=self.sbd_factor, step_episodes=self.sbd_episodes,
                     reciprocal_decay=self.rbd_decay)
        out = []
        for name in self.learners:
            spec = ScheduleSpec.parse(learner_schedule(name))
            out.append(spec if spec.kind == "constant" else replace(spec, **extra))
        return out

    def lr_spec(self) -> ScheduleSpec:
        if self.lr_schedule == "constant":
            return ScheduleSpec(kind="constant", value=self.lr)
        return replace(ScheduleSpec.parse(self.lr_schedule), alpha1=self.lr, step_factor=self.sbd_factor,
                       step_episodes=self.sbd_episodes, reciprocal_decay=self.rbd_decay)

    def lam_weights(self) -> tuple[float, ...]:
        n = len(self.learners)
        if self.weights is not None:
            return tuple(self.weights)
        if n == 1:
            return (1.0,)
        if n == 2:
            return (self.mu, 1.0 - self.mu)
        return tuple([1.0 / n] * n)

    def validate(self) -> None:
        def bad(name, message):
            raise InputError(message, field=name)

        for f in fields(self):
            v = getattr(self, f.name)
            kind = _FIELD_KINDS.get(f.name, "float")
            if kind == "str" and not isinstance(v, str):
                bad(f.name, f"expected text, got {v!r}")
            if kind == "int" and (not isinstance(v, int) or isinstance(v, bool)):
                bad(f.name, f"expected a whole number, got {v!r}")
            if kind == "float" and (not isinstance(v, (int, float)) or isinstance(v, bool) or not math.isfinite(v)):
                bad(f.name, f"expected a finite number, got {v!r}")
            if kind == "names" and (not isinstance(v, tuple) or not all(isinstance(x, str) for x in v)):
                bad(f.name, f"expected a list of names, got {v!r}")
            if kind == "ints" and (not isinstance(v, tuple) or not all(isinstance(x, int) and not isinstance(x, bool)
                                                                     and x >= 1 for x in v)):
                bad(f.name, f"expected a list of whole numbers >= 1, got {v!r}")
            if kind == "bool" and not isinstance(v, bool):
                bad(f.name, f"expected true or false, got {v!r}")
            if kind == "numbers" and v is not None and (
                    not isinstance(v, tuple) or not all(isinstance(x, (int, float)) and not isinstance(x, bool)
                                                        and math.isfinite(x) for x in v)):
                bad(f.name, f"expected a list of numbers, got {v!r}")
        if not self.learners:
            bad("learners", "at least one learner is needed")
        for name in self.learners:
            try:
                ScheduleSpec.parse(learner_schedule(name))
            except InputError as exc:
                why = "unknown learner" if exc.message.startswith("unknown schedule") else exc.message
                bad("learners", f"{name!r}: {why}; expected exd, sbd, rbd, constant:EPS, dqn or dqn:SCHEDULE")
        self._validate_dqn(bad)
        LamMethod.parse(self.lam)
        for name in ("mu", "lam_threshold", "soc0", "alpha1", "sbd_factor", "gamma"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and 0.0 <= v <= 1.0):
                bad(name, f"expected a number in [0, 1], got {v!r}")
        if not 0.0 < self.lr <= 1.0:
            bad("lr", f"expected a learning rate in (0, 1], got {self.lr!r}")
        if self.lr_schedule != "constant":
            ScheduleSpec.parse(self.lr_schedule)
        if not (isinstance(self.episodes, int) and self.episodes >= 1):
            bad("episodes", f"expected a whole number >= 1, got {self.episodes!r}")
        if self.weights is not None:
            if len(self.weights) != len(self.learners):
                bad("weights", f"{len(self.weights)} weights for {len(self.learners)} learners")
            if any(w < 0 for w in self.weights) or not math.isclose(sum(self.weights), 1.0, abs_tol=1e-9):
                bad("weights", f"proportions must be >= 0 and sum to 1, got {list(self.weights)}")
        if self.update not in ("executed", "literal"):
            bad("update", f"expected executed or literal, got {self.update!r}")
        if self.dtype not in DTYPES:
            bad("dtype", f"expected one of {', '.join(DTYPES)}, got {self.dtype!r}")
        for name in ("n_levels", "power_bins", "soc_bins"):
            v = getattr(self, name)
            if not (isinstance(v, int) and v >= (2 if name == "n_levels" else 1)):
                bad(name, f"expected a whole number >= {2 if name == 'n_levels' else 1}, got {v!r}")
        choices = {"reward": ("paper", "equivalent-fuel"), "soc_ref": ("linear", "distance", "constant"),
                   "soc_feature": ("soc", "deviation")}
        for name, allowed in choices.items():
            if getattr(self, name) not in allowed:
                bad(name, f"expected one of {', '.join(allowed)}, got {getattr(self, name)!r}")
        if not (isinstance(self.time_bins, int) and self.time_bins >= 1):
            bad("time_bins", f"expected a whole number >= 1, got {self.time_bins!r}")
        if not 0.0 < self.deviation_range <= 1.0:
            bad("deviation_range", f"expected a number in (0, 1], got {self.deviation_range!r}")
        if self.equivalence_s0 < 0:
            bad("equivalence_s0", f"expected a number >= 0, got {self.equivalence_s0!r}")
        if self.sbd_episodes <= 0:
            bad("sbd_episodes", f"expected a number > 0, got {self.sbd_episodes!r}")
        if self.rbd_decay < 0:
            bad("rbd_decay", f"expected a number >= 0, got {self.rbd_decay!r}")

    def _validate_dqn(self, bad) -> None:
        choices = {"dqn_input": ("features", "one_hot"), "dqn_optimizer": ("adam", "sgd"),
                   "dqn_target": ("soft", "hard", "none"), "dqn_init": ("default", "zeros")}
        for name, allowed in choices.items():
            if getattr(self, name) not in allowed:
                bad(name, f"expected one of {', '.join(allowed)}, got {getattr(self, name)!r}")
        for name in ("dqn_batch", "dqn_buffer", "dqn_train_every", "dqn_target_every"):
            if getattr(self, name) < 1:
                bad(name, f"expected a whole number >= 1, got {getattr(self, name)!r}")
        if self.dqn_learning_starts < 0:
            bad("dqn_learning_starts", f"expected a whole number >= 0, got {self.dqn_learning_starts!r}")
        if not self.dqn_lr > 0:
            bad("dqn_lr", f"expected a learning rate > 0, got {self.dqn_lr!r}")
        if not 0.0 < self.dqn_tau <= 1.0:
            bad("dqn_tau", f"expected a rate in (0, 1], got {self.dqn_tau!r}")
        if not self.dqn_reward_scale > 0:
            bad("dqn_reward_scale", f"expected a number > 0, got {self.dqn_reward_scale!r}")
        if self.has_dqn and self.dtype != "float32":
            bad("dtype", "DQN learners run in float32")
        if self.dqn_double and self.dqn_target == "none":
            bad("dqn_double", "double DQN needs a target network (dqn_target soft or hard)")
        if self.has_dqn and self.update != "executed":
            bad("update", "DQN learners learn at the executed action; the literal update is for tabular ensembles")

    def to_dict(self) -> dict:
        d = asdict(self)
        d["learners"] = list(self.learners)
        d["weights"] = list(self.weights) if self.weights is not None else None
        d["dqn_hidden"] = list(self.dqn_hidden)
        if not self.has_dqn:  # keep tabular configurations (and their files and tables) free of unused fields
            d = {k: v for k, v in d.items() if not k.startswith("dqn_")}
        defaults = {f.name: f.default for f in fields(self)}
        return {k: v for k, v in d.items() if k not in REWARD_FIELDS or v != defaults[k]}

    @classmethod
    def from_dict(cls, data: dict, source: str = "config") -> "TrainConfig":
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise InputError(f"unknown key; expected one of {', '.join(sorted(known))}", source=source,
                             field=unknown[0])
        data = dict(data)
        for key in ("learners", "weights", "dqn_hidden"):
            value = data.get(key)
            if isinstance(value, str) and key == "learners":
                value = [value]
            if isinstance(value, list):
                data[key] = tuple(value)
        try:
            return cls(**data)
        except InputError as exc:
            raise InputError(exc.message, source=source, field=exc.field) from None

    def label(self) -> str:
        """Short human name, e.g. ``sbd+exd weighted mu=0.9``."""
        names = "+".join(self.learners)
        if self.reward != "paper":
            names = f"{names} [{self.reward}]"
        if len(self.learners) == 1:
            return names
        if self.lam == "weighted":
            return f"{names} weighted mu={self.mu:g}" if self.weights is None else f"{names} weighted"
        return f"{names} {self.lam}"


def config_labels(configs: list[TrainConfig]) -> list[str]:
    """Short labels, made unique by naming the fields in which configurations with the same label differ."""
    base = [c.label() for c in configs]
    out = list(base)
    for label in set(base):
        same = [i for i, b in enumerate(base) if b == label]
        if len(same) < 2:
            continue
        dicts = [configs[i].to_dict() for i in same]
        differing = [k for k in dicts[0] if any(d.get(k) != dicts[0][k] for d in dicts[1:])]
        for i, d in zip(same, dicts):
            out[i] = label + " " + " ".join(f"{k}={d.get(k)}" for k in differing)
    return out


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
        )
