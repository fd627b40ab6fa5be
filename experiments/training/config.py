"""Typed training configuration: one :class:`TrainConfig` per configuration of the method (SPEC 2).

Every field is declared once, below: default, help, section, constraint, command-line flag and whether a
batch must share it (:func:`experiments.training.fields.setting`). The validator, ``ems train``'s flags (and
their ``--help``), ``BATCH_KEYS`` and the DQN's settings are all derived from these declarations. On disk
(``config.json``, checkpoints, study files) a configuration stays one flat table of these names.

The module loads no torch (the learners' modules are imported where they are used, ``DTYPES`` on first use):
the command line's parser reads these declarations, and ``ems train --help`` must not wait for torch.
"""

from __future__ import annotations

import functools
import math
from dataclasses import asdict, dataclass, fields, replace
from typing import TYPE_CHECKING

from agents.dqn.settings import DQNSettings
from agents.learner_kinds import Learner, LearnerKind, parse_learners
from ems.errors import InputError
from ems.params import SOC_REFERENCES
from experiments.training.fields import (CYCLE_DRAW, CYCLE_DRAW_BY, GENERATED, PROBABILITY, SOC0_DRAW, OneOf, Range,
                                         at_least, check_field, setting, split_cycles, split_soc0)

if TYPE_CHECKING:
    from agents.schedules import ScheduleSpec

# how a batch is trained: the fused Numba kernel, the general tensor pipeline (eager or under torch.compile),
# or auto (the kernel when it can run the configuration)
ENGINES = ("auto", "fused", "general", "compiled")

MAX_SEED = 2**32
DTYPE_NAMES = ("float32", "float64")  # DTYPES maps them to torch dtypes (module __getattr__)
DQN = DQNSettings()  # the DQN's defaults are declared once, there
# fields beyond the paper's set-up: left out of to_dict() at their defaults, so that the paper's configurations,
# their files, checkpoints and study folders stay as they were (and those of DQNs trained before the learning-rate
# schedule existed)
REWARD_FIELDS = ("reward", "equivalence_s0", "equivalence_k", "soc_reference", "budget_share", "soc_feature",
                 "deviation_range", "time_bins")
LATER_FIELDS = REWARD_FIELDS + ("dqn_lr_schedule", "dqn_lr_end", "soc0_draw", "vehicle", "cycle_draw", "cycle_draw_by")
LEARNER_HELP = ("repeatable, learner A first: tabular exd | sbd | rbd | constant:EPS, or neural dqn | dqn:SCHEDULE "
                "(a DQN exploring by that schedule; dqn explores by exd)")


def _unused_at_defaults(cls):
    """Puts ``cls``'s generated ``__init__`` behind one step: the settings a configuration does not use (every
    ``dqn_*`` one of a configuration without a DQN learner, ``dqn_lr_end`` under the constant DQN learning rate) are
    dropped from the arguments, so they are stored at their defaults and the frozen configuration is built once.
    Equality, batching and ``to_dict()`` then agree: a study grid over ``dqn_lr`` must not split or relabel its
    tabular baseline."""
    init = cls.__init__
    default = {f.name: f.default for f in fields(cls)}

    @functools.wraps(init)
    def __init__(self, **given):
        learners = given.get("learners", default["learners"])
        names = learners if isinstance(learners, tuple) else ()
        if not any(isinstance(n, str) and Learner.parse(n).kind is LearnerKind.DQN for n in names):
            given = {k: v for k, v in given.items() if not k.startswith("dqn_")}
        if given.get("dqn_lr_schedule", default["dqn_lr_schedule"]) == "constant":
            given.pop("dqn_lr_end", None)
        init(self, **given)

    cls.__init__ = __init__
    return cls


@_unused_at_defaults
@dataclass(frozen=True, kw_only=True)
class TrainConfig:
    """One configuration of the ensemble Q-learning method (SPEC 2). Defaults reproduce the paper's set-up."""

    # --- method: learners and LAM ---
    learners: tuple[str, ...] = setting(("exd",), LEARNER_HELP, section="method", flag="--learner",
                                        check=lambda v: _check_learners(v))
    lam: str = setting("weighted", "LAM method combining two or more learners: maximum, random or weighted",
                       section="method", check=OneOf("maximum", "random", "weighted"))
    mu: float = setting(0.5, "weighted LAM: proportion of learner A (learner B gets 1 - mu)", section="method",
                        check=PROBABILITY)
    weights: tuple[float, ...] | None = setting(None, "weighted LAM with more than two learners: one proportion "
                                                "per learner, summing to 1", section="method")
    lam_threshold: float = setting(0.5, "random LAM: deciding variable T (learner A when Y >= T)",
                                   section="method", check=PROBABILITY)
    # --- learning and exploration ---
    episodes: int = setting(125, "learning episodes, one pass through the cycle each [paper: 125]",
                            section="learning", check=at_least(1), batch=True)
    cycle: str = setting("tow1", "training cycle: a built-in name or a CSV path; repeated, each training episode of "
                         "each run draws one of them (uniformly, from the run's seed and the episode); generated or "
                         "generated:RECIPE (RECIPE tow1..tow4) is a fresh cycle of that recipe (ems.cycles.generate) "
                         "every episode. The greedy evaluation, the thermostat's comparison and the policy's "
                         "`cycle` are the first one's (generated:RECIPE: the shipped RECIPE); cycle_draw lists them "
                         "all", section="learning", batch=True)
    cycle_draw: tuple[str, ...] = setting((), "the training episodes' cycles, each a name, a path or "
                                          "generated:RECIPE (empty: cycle every episode); `--cycle` repeated or "
                                          "generated sets it", section="learning", check=CYCLE_DRAW, batch=True,
                                          cli=False, flag="--cycle")
    cycle_draw_by: str = setting("run", "whose draw picks a training episode's cycle: run (each run's own, from its "
                                 "seed) or episode (every run of the batch drives the same cycle, drawn from the "
                                 "episode alone; DQN learners need it where the drawn cycles differ in length)",
                                 section="learning", check=OneOf(*CYCLE_DRAW_BY), batch=True)
    vehicle: str = setting("tractor", "vehicle: a shipped name (tractor, car) or a vehicle file's path "
                           "(docs/vehicles.md); the cycle's demand comes from its chassis", section="learning",
                           batch=True)
    soc0: float = setting(0.5, "initial SoC of every episode [paper: 0.5]; A,B,C: each training episode of each run "
                          "draws one of them, A:B: uniform in [A, B] (soc0_draw; the greedy evaluation then starts "
                          "at the middle of the list or range)", section="learning", check=PROBABILITY)
    soc0_draw: str = setting("", "the training episodes' initial SoC distribution, A,B,C or A:B (empty: soc0 every "
                             "episode); `--soc0` with a list or range sets it", section="learning", check=SOC0_DRAW,
                             cli=False)
    lr: float = setting(0.5, "initial learning rate [paper: 0.5]", section="learning",
                        check=Range(0.0, 1.0, low_open=True, what="a learning rate"))
    lr_schedule: str = setting("constant", "schedule of the learning rate: constant, or an E2E family (exd, sbd, "
                               "rbd) started at lr", section="learning")
    gamma: float = setting(0.9, "discount factor (0 suits --reward equivalent-fuel) [decision]", section="learning",
                           check=PROBABILITY)
    update: str = setting("executed", "Q update at the executed action (sound Q-learning), or literal: the "
                          "paper's Step 3", section="learning", check=OneOf("executed", "literal"), batch=True)
    alpha1: float = setting(0.8, "initial exploration probability of exd/sbd/rbd [paper: 0.8]", section="learning",
                            check=PROBABILITY)
    sbd_factor: float = setting(0.8, "SBD drop factor F [decision]", section="learning", check=PROBABILITY)
    sbd_episodes: float = setting(10.0, "SBD drop period D in episodes [paper: 10]", section="learning",
                                  check=Range(0.0, low_open=True))
    rbd_decay: float = setting(1.0, "RBD decay rate R_decay [decision]", section="learning", check=Range(0.0))
    # --- tabular state and actions ---
    n_levels: int = setting(11, "EGU power levels from 0 to the EGU's full power (the actions)", section="state",
                            check=at_least(2), batch=True)
    power_bins: int = setting(20, "tabular bins over the vehicle's demand range (tractor: [0, 253] kW)", section="state",
                              check=at_least(1), batch=True)
    soc_bins: int = setting(12, "tabular bins over the SoC range [20 %, 80 %] (or over the deviation)",
                            section="state", check=at_least(1), batch=True)
    soc_feature: str = setting("soc", "tabular SoC axis: soc (the paper's) or deviation (SoC - SoC_target(t))",
                               section="state", check=OneOf("soc", "deviation"), batch=True)
    deviation_range: float = setting(0.1, "half-width of the deviation axis (SoC units)", section="state",
                                     check=Range(0.0, 1.0, low_open=True), batch=True)
    time_bins: int = setting(1, "tabular bins over the cycle's time fraction (1: none, the paper's state)",
                             section="state", check=at_least(1), batch=True)
    # --- reward ---
    r_ini_kw: float = setting(0.0, "merit function offset r_ini (kW)", section="reward", batch=True)
    mu_soc_kw: float = setting(1000.0, "merit function SoC penalty (kW per unit of SoC below SoC_ref)",
                               section="reward", batch=True)
    reward: str = setting("paper", "paper (losses, battery energy at par with fuel) or equivalent-fuel (fuel "
                          "plus s(t) x chemical battery power, s(t) = s0 + k (SoC_target(t) - SoC))",
                          section="reward", check=OneOf("paper", "equivalent-fuel"), batch=True)
    equivalence_s0: float | None = setting(None, "equivalent-fuel: base factor s0 (kJ of fuel per kJ of battery "
                                           "energy); none: the vehicle's energy_management.equivalence_s0 "
                                           "(tractor 2.85, car 3.4)",
                                    section="reward", check=Range(0.0), flag="--s0", batch=True)
    equivalence_k: float = setting(5.0, "equivalent-fuel: SoC feedback gain k (per unit of SoC)", section="reward",
                                   flag="--k", batch=True)
    soc_reference: str = setting("linear", "SoC_target(t): linear (SoC0 to SoC_ref with time), distance (with "
                                 "distance where the cycle has speed), energy (with the demand energy delivered "
                                 "over the shift's expected demand), constant (SoC_ref) or budget (SoC_ref plus "
                                 "the pack charge of a share of the demand expected over the shift's rest)",
                                 section="reward", check=OneOf(*SOC_REFERENCES), batch=True)
    budget_share: float | None = setting(None, "the budget SoC reference's share of the expected remaining demand "
                                         "held in the pack above SoC_ref; none: the vehicle's "
                                         "energy_management.budget_share (tractor 0.4, car 0.25)", section="reward",
                                         check=Range(0.0, None, low_open=True), batch=True)
    # --- numerics ---
    dtype: str = setting("float32", "float dtype of the physics and the Q-tables", section="numerics",
                         check=OneOf(*DTYPE_NAMES), batch=True)
    # --- DQN learners (the settings of agents.dqn.settings.DQNSettings, whose defaults these are) ---
    dqn_hidden: tuple[int, ...] = setting(DQN.hidden, "hidden layer widths of the Q-network (none: linear)",
                                          section="dqn", dqn="hidden", batch=True)
    dqn_input: str = setting(DQN.input, "features (normalized demand, SoC and the priced reward's inputs) or "
                             "one_hot (the tabular state code)", section="dqn", dqn="input",
                             check=OneOf("features", "one_hot"), batch=True)
    dqn_lr: float = setting(DQN.lr, "optimizer learning rate", section="dqn", dqn="lr", batch=True,
                            check=Range(0.0, low_open=True, what="a learning rate"))
    dqn_lr_schedule: str = setting(DQN.lr_schedule, "constant (dqn_lr throughout) or linear (from dqn_lr at the "
                                   "first episode to dqn_lr_end at the last; dqn_lr with one episode)", section="dqn",
                                   dqn="lr_schedule", check=OneOf("constant", "linear"), batch=True)
    dqn_lr_end: float = setting(DQN.lr_end, "learning rate at the last episode under the linear schedule",
                                section="dqn", dqn="lr_end", batch=True,
                                check=Range(0.0, low_open=True, what="a learning rate"))
    dqn_optimizer: str = setting(DQN.optimizer, "adam or sgd", section="dqn", dqn="optimizer",
                                 check=OneOf("adam", "sgd"), batch=True)
    dqn_batch: int = setting(DQN.batch_size, "minibatch size per run", section="dqn", dqn="batch_size",
                             check=at_least(1), batch=True)
    dqn_buffer: int = setting(DQN.buffer_size, "replay capacity per run (steps)", section="dqn", dqn="buffer_size",
                              check=at_least(1), batch=True)
    dqn_learning_starts: int = setting(DQN.learning_starts, "env steps before the first update", section="dqn",
                                       dqn="learning_starts", check=at_least(0), batch=True)
    dqn_train_every: int = setting(DQN.train_every, "env steps between gradient steps", section="dqn",
                                   dqn="train_every", check=at_least(1), batch=True)
    dqn_target: str = setting(DQN.target, "target network: soft (Polyak, rate dqn_tau), hard (copied every "
                              "dqn_target_every updates) or none", section="dqn", dqn="target",
                              check=OneOf("soft", "hard", "none"), batch=True)
    dqn_tau: float = setting(DQN.tau, "soft target update rate", section="dqn", dqn="tau", batch=True,
                             check=Range(0.0, 1.0, low_open=True, what="a rate"))
    dqn_target_every: int = setting(DQN.target_every, "hard target update period (gradient steps)", section="dqn",
                                    dqn="target_every", check=at_least(1), batch=True)
    dqn_double: bool = setting(DQN.double_dqn, "double DQN targets", section="dqn", dqn="double_dqn",
                               flag="--double-dqn", batch=True)
    dqn_reward_scale: float = setting(DQN.reward_scale, "the network learns Q times this (rewards are hundreds of "
                                      "kW); values are reported unscaled", section="dqn", dqn="reward_scale",
                                      check=Range(0.0, low_open=True), batch=True)
    dqn_bias: bool = setting(DQN.bias, "biases in the Q-network", section="dqn", dqn="bias", batch=True)
    dqn_init: str = setting(DQN.init, "default (nn.Linear's uniform init, per-run seeded) or zeros", section="dqn",
                            dqn="init", check=OneOf("default", "zeros"), batch=True)

    def __post_init__(self):
        self.validate()

    @property
    def learners_count(self) -> int:
        return len(self.learners)

    @functools.cached_property
    def learner_specs(self) -> tuple[Learner, ...]:
        """``learners`` parsed, once (the names stay the field's value, as they are written on disk)."""
        return parse_learners(self.learners)

    @property
    def learner_kinds(self) -> tuple[LearnerKind, ...]:
        return tuple(spec.kind for spec in self.learner_specs)

    @property
    def has_dqn(self) -> bool:
        return LearnerKind.DQN in self.learner_kinds

    def schedule_specs(self) -> list[ScheduleSpec]:
        from agents.schedules import ScheduleSpec

        extra = dict(alpha1=self.alpha1, step_factor=self.sbd_factor, step_episodes=self.sbd_episodes,
                     reciprocal_decay=self.rbd_decay)
        out = []
        for learner in self.learner_specs:
            spec = ScheduleSpec.parse(learner.schedule)
            out.append(spec if spec.kind == "constant" else replace(spec, **extra))
        return out

    def lr_spec(self) -> ScheduleSpec:
        from agents.schedules import ScheduleSpec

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

    def dqn_settings(self) -> DQNSettings:
        """The DQN's settings, from the fields declared with ``dqn=`` (one mapping, in the declarations)."""
        return DQNSettings(**{f.metadata["dqn"]: getattr(self, f.name) for f in fields(self) if f.metadata.get("dqn")})

    def validate(self) -> None:
        """Each field's declared kind and constraint, then the rules between fields."""
        from agents.lam import LamMethod
        from agents.schedules import ScheduleSpec

        def bad(name, message):
            raise InputError(message, field=name)

        for f in fields(self):
            message = check_field(f, getattr(self, f.name))
            if message is not None:
                bad(f.name, message)
        if self.lr_schedule != "constant":
            ScheduleSpec.parse(self.lr_schedule)
        if self.weights is not None:
            if len(self.weights) != len(self.learners):
                bad("weights", f"{len(self.weights)} weights for {len(self.learners)} learners")
            if any(w < 0 for w in self.weights) or not math.isclose(sum(self.weights), 1.0, abs_tol=1e-9):
                bad("weights", f"proportions must be >= 0 and sum to 1, got {list(self.weights)}")
        LamMethod.parse(self.lam)
        if self.has_dqn and self.dtype != "float32":
            bad("dtype", "DQN learners run in float32")
        if self.dqn_double and self.dqn_target == "none":
            bad("dqn_double", "double DQN needs a target network (dqn_target soft or hard)")
        if self.time_bins > 1 and self.soc_reference == "budget":
            bad("time_bins", "time bins read the cycle's time fraction, which the budget SoC reference's clock "
                "replaces (the SoC it holds); use one time bin")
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
        out = {k: v for k, v in d.items() if k not in LATER_FIELDS or v != defaults[k]}
        if "cycle_draw" in out:
            out["cycle_draw"] = list(out["cycle_draw"])
        return out

    @classmethod
    def from_dict(cls, data: dict, source: str = "config") -> "TrainConfig":
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - known - {"soc_ref"})
        if unknown:
            raise InputError(f"unknown key; expected one of {', '.join(sorted(known))}", source=source,
                             field=unknown[0])
        data = dict(data)
        if "soc_ref" in data:  # the name of soc_reference in files written before 2026-12-18 (one name per idea:
            data.setdefault("soc_reference", data.pop("soc_ref"))  # soc_ref is the SoC guard's threshold)
        if isinstance(data.get("soc0"), (str, list)):  # a study file's soc0 = "0.3,0.5,0.7", "0.3:0.7" or a list
            text = ",".join(map(str, data["soc0"])) if isinstance(data["soc0"], list) else data["soc0"]
            try:
                data["soc0"], data["soc0_draw"] = split_soc0(text)
            except ValueError as exc:
                raise InputError(str(exc), source=source, field="soc0") from None
        cycle = data.get("cycle")
        if isinstance(cycle, list) or cycle == GENERATED or (isinstance(cycle, str) and cycle.startswith(GENERATED + ":")):
            # a study file's cycle = ["tow1", "tow3"] (each episode draws one) or "generated[:RECIPE]"
            if "cycle_draw" in data:
                raise InputError("give a list or a generated cycle in cycle alone: it sets cycle_draw",
                                 source=source, field="cycle_draw")
            try:
                data["cycle"], data["cycle_draw"] = split_cycles(tuple(cycle) if isinstance(cycle, list) else cycle)
            except ValueError as exc:
                raise InputError(str(exc), source=source, field="cycle") from None
        for key in ("learners", "weights", "dqn_hidden", "cycle_draw"):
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


def _check_learners(names: tuple[str, ...]) -> str | None:
    from agents.schedules import ScheduleSpec

    if not names:
        return "at least one learner is needed"
    for name in names:
        try:
            ScheduleSpec.parse(Learner.parse(name).schedule)
        except InputError as exc:
            why = "unknown learner" if exc.message.startswith("unknown schedule") else exc.message
            return f"{name!r}: {why}; expected exd, sbd, rbd, constant:EPS, dqn or dqn:SCHEDULE"
    return None


DECLARED = fields(TrainConfig)
# keys that every run of one batch must share (they fix tensor shapes or the loop itself)
BATCH_KEYS = (*(f.name for f in DECLARED if f.metadata["batch"]), "learner_kinds")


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


def __getattr__(name: str):
    if name == "DTYPES":
        import torch

        globals()["DTYPES"] = {"float32": torch.float32, "float64": torch.float64}
        return globals()["DTYPES"]
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
