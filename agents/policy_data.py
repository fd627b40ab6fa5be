"""Policy files as data (``policy.pt``, format ``ems-policy-v2``), checked on load like any other input.

A policy file holds everything a greedy policy needs to act, as tensors and plain data: the EGU levels, the
state grid, the LAM's per-run parameters and seeds, each learner group's Q-tables or network weights with
the input normalisation, and the vehicle (its full parameter bundle and a ``{name, sha256}`` record). Loading
builds nothing from a training configuration and opens no path named inside the file: the training
configurations stay in the file as provenance (``configs``), never parsed.

:func:`read_policy_file` maps the file (``torch.load(weights_only=True, mmap=True)``: no pickled code runs,
and no tensor is read into memory yet), checks every entry (layout, dtype, shape, bounds, finiteness) and the
memory the copy will take, then copies the tensors. Files of the first format (``ems-policy-v1``,
``ems-ensemble-policy-v1``) are refused, not converted: the neural one rebuilt a trainer from its
configuration, and neither records its vehicle.
"""

from __future__ import annotations

import hashlib
import json
import math
import re
from dataclasses import asdict, dataclass, fields, is_dataclass
from pathlib import Path

import torch
from torch import Tensor

from agents.frozen import DQN_EXTRA_INPUTS, DQN_INPUTS, FrozenDQN, FrozenTabular
from agents.lam import MAX_TABLE_ENTRIES, LamMethod
from ems.errors import MiB, InputError, check_input_file
from ems.params import TractorParams
from ems.resources import Need, require
from envs.spaces import StateGrid

POLICY_FORMAT = "ems-policy-v2"
OLD_FORMATS = ("ems-policy-v1", "ems-ensemble-policy-v1")
MAX_TENSOR_FILE_BYTES = 4096 * MiB  # [decision] a policy or checkpoint above 4 GiB is not one of ours
# [decision] bounds of a policy file, far above any study of ours, so that a hostile size is refused at once
MAX_RUNS = 1 << 20
MAX_LEARNERS = 64
MAX_LEVELS = 1 << 12
MAX_LAYERS = 32
MAX_WIDTH = 1 << 14
MAX_SEED = 2**32  # run seeds lie in [0, 2**32), as the training's (experiments.training.config.MAX_SEED)
MAX_GRID_VALUE = 1e9  # grid bounds and normalisations, in their units
KEYS = ("format", "levels_kw", "grid", "lam_method", "weights", "threshold", "seeds", "groups", "learners",
        "configs", "vehicle", "vehicle_params")
FLOATS = (torch.float32, torch.float64)


def canonical_json(data) -> str:
    """The one text of plain data that its hash is taken of: sorted keys, no spaces, exact floats."""
    return json.dumps(data, sort_keys=True, separators=(",", ":"), allow_nan=False)


def vehicle_plain(params: TractorParams) -> dict:
    """``dataclasses.asdict(params)`` as JSON-like plain data (tuples as lists)."""
    return json.loads(canonical_json(asdict(params)))


def vehicle_record(plain: dict, name: str = "tractor") -> dict:
    """``{name, sha256}`` of a vehicle's plain parameters (the sha256 of their :func:`canonical_json`)."""
    return {"name": name, "sha256": hashlib.sha256(canonical_json(plain).encode()).hexdigest()}


# parameters added after policy files were first written: a file without one was written before it existed and
# ran at its default (the hash of its vehicle record is of the parameters as written)
ADDED_PARAMS = frozenset({"RewardParams.budget_share"})


def params_from_plain(cls, data, where: str = "vehicle_params"):
    """A frozen parameter dataclass from plain data: every field present (but those of :data:`ADDED_PARAMS`), of
    its default's kind, finite."""
    if not isinstance(data, dict):
        raise ValueError(f"{where} must be a table")
    default = cls()
    names = [f.name for f in fields(cls)]
    extra = sorted(set(data) - set(names))
    missing = [n for n in names if n not in data and f"{cls.__name__}.{n}" not in ADDED_PARAMS]
    if cls.__name__ == "RewardParams" and data.get("soc_reference") == "budget" and "budget_share" not in data:
        missing = ["budget_share"]  # no file written before the share existed used the budget reference
    if extra or missing:
        raise ValueError(f"{where}: " + (f"unknown {extra[0]!r}" if extra else f"missing {missing[0]!r}"))
    out = {}
    for name in (n for n in names if n in data):
        d, v, at = getattr(default, name), data[name], f"{where}.{name}"
        if is_dataclass(d):
            out[name] = params_from_plain(type(d), v, at)
        elif isinstance(d, str):
            if not isinstance(v, str) or len(v) > 256:
                raise ValueError(f"{at} must be a short text")
            out[name] = v
        elif isinstance(d, tuple):
            if not isinstance(v, (list, tuple)) or len(v) > 4096 or not all(_finite_number(x) for x in v):
                raise ValueError(f"{at} must be a list of finite numbers")
            out[name] = tuple(float(x) for x in v)
        elif isinstance(d, int) and not isinstance(d, bool):
            if not isinstance(v, int) or isinstance(v, bool):
                raise ValueError(f"{at} must be a whole number")
            out[name] = v
        else:
            if not _finite_number(v):
                raise ValueError(f"{at} must be a finite number")
            out[name] = float(v)
    return cls(**out)


def _finite_number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


@dataclass
class PolicyData:
    """A policy file's contents, checked: tensors on one device, groups ready to act."""

    levels_kw: Tensor  # [A]
    grid: StateGrid
    lam_method: Tensor  # [R] int64
    weights: Tensor  # [R, L]
    threshold: Tensor  # [R] float64
    seeds: Tensor  # [R] int64
    groups: list  # FrozenTabular / FrozenDQN, in ensemble order
    learners: tuple[str, ...]
    configs: list[dict]  # provenance only: each run's training configuration, never read to act
    vehicle: dict  # {name, sha256}
    vehicle_params: TractorParams

    @property
    def n_runs(self) -> int:
        return self.seeds.numel()


def policy_state(levels_kw: Tensor, grid: StateGrid, lam_method: Tensor, weights: Tensor, threshold: Tensor,
                 seeds: Tensor, groups: list[dict], learners, configs: list[dict], params: TractorParams,
                 vehicle_name: str = "tractor") -> dict:
    """The ``policy.pt`` dictionary. ``groups``: ``{"kind": "tabular", "q": [R, l, S, A]}`` or ``{"kind": "dqn",
    "input", "extra_inputs", "demand_scale_kw", "soc_range", "deviation_range", "reward_scale", "members":
    [[{"weight": [R, out, in], "bias": [R, out] | None}, ...], ...]}``."""
    cpu = lambda t: t.detach().cpu().contiguous().clone()  # noqa: E731
    plain = vehicle_plain(params)
    out_groups = []
    for g in groups:
        g = dict(g)
        if g["kind"] == "tabular":
            g["q"] = cpu(g["q"])
        else:
            g["members"] = [[{"weight": cpu(x["weight"]), "bias": None if x["bias"] is None else cpu(x["bias"])}
                             for x in layers] for layers in g["members"]]
        out_groups.append(g)
    return {"format": POLICY_FORMAT, "levels_kw": cpu(levels_kw), "grid": grid_plain(grid),
            "lam_method": cpu(lam_method).long(), "weights": cpu(weights), "threshold": cpu(threshold).double(),
            "seeds": cpu(seeds).long(), "groups": out_groups, "learners": list(learners), "configs": list(configs),
            "vehicle": vehicle_record(plain, vehicle_name), "vehicle_params": plain}


def grid_plain(g: StateGrid) -> dict:
    return {f.name: getattr(g, f.name) for f in fields(g)}


def read_policy_file(path: Path, device=None) -> PolicyData:
    """The checked contents of a ``policy.pt``; any fault is one :class:`InputError` naming the file."""
    source = str(path)
    check_input_file(path, max_bytes=MAX_TENSOR_FILE_BYTES, what="policy file")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True, mmap=True)
    except Exception as exc:  # noqa: BLE001 - any unpickling failure is a refusal
        found = re.search(r"(?:unsupported|Unsupported global:) GLOBAL ([\w.]+)", str(exc))
        why = (f"it holds a pickled object ({found.group(1)}), not only tensors and plain data" if found
               else f"not a readable tensor file ({exc.__class__.__name__})")
        raise InputError(f"refused to load: {why}", source=source) from None
    try:
        return check_policy_state(state, device)
    except (ValueError, TypeError, KeyError, IndexError) as exc:
        if isinstance(exc, InputError):
            raise InputError(exc.message, source=source, field=exc.field) from None
        raise InputError(f"not a usable ems policy: {exc}", source=source) from None


def _tensor(state: dict, key: str, dtypes, dim: int) -> Tensor:
    t = state[key] if isinstance(state, dict) and key in state else None
    if type(t) is not Tensor:
        raise ValueError(f"{key} must be a tensor")
    if t.layout != torch.strided or t.is_quantized:
        raise ValueError(f"{key} must be a dense tensor, not {t.layout}")
    if t.dtype not in dtypes:
        raise ValueError(f"{key} must be {' or '.join(str(d) for d in dtypes)}, not {t.dtype}")
    if t.dim() != dim:
        raise ValueError(f"{key} must have {dim} dimensions, not {t.dim()} {tuple(t.shape)}")
    if not t.is_contiguous():
        raise ValueError(f"{key} must be a contiguous tensor")
    return t


def _finite(t: Tensor, what: str) -> None:
    if not bool(torch.isfinite(t).all()):
        bad = ~torch.isfinite(t).reshape(t.shape[0], -1).all(1) if t.dim() else torch.tensor([True])
        raise ValueError(f"{what} hold NaN or infinite values (run {int(torch.nonzero(bad).flatten()[0])})")


def check_policy_state(state, device=None) -> PolicyData:
    """Every entry of a loaded (memory-mapped) policy dictionary checked, then copied onto ``device``."""
    fmt = state.get("format") if isinstance(state, dict) else None
    if fmt in OLD_FORMATS:
        raise ValueError(f"written by an older version of ems ({fmt}), which rebuilt a trainer to load it; "
                         "train it again with this version")
    if fmt != POLICY_FORMAT:
        raise ValueError(f"not an ems policy file (format {fmt!r}, expected {POLICY_FORMAT!r})")
    extra, missing = sorted(set(state) - set(KEYS)), [k for k in KEYS if k not in state]
    if extra or missing:
        raise ValueError(f"unknown entry {extra[0]!r}" if extra else f"missing entry {missing[0]!r}")
    seeds = _tensor(state, "seeds", (torch.int64, torch.int32), 1)
    runs = seeds.numel()
    if not 1 <= runs <= MAX_RUNS:
        raise ValueError(f"{runs} runs; a policy holds 1 to {MAX_RUNS}")
    if bool(((seeds < 0) | (seeds >= MAX_SEED)).any()):
        raise ValueError(f"run seeds must lie in [0, 2**32), got {int(seeds[(seeds < 0) | (seeds >= MAX_SEED)][0])}")
    levels = _tensor(state, "levels_kw", FLOATS, 1)
    n_levels = levels.numel()
    if not 2 <= n_levels <= MAX_LEVELS:
        raise ValueError(f"{n_levels} EGU levels; expected 2 to {MAX_LEVELS}")
    params = params_from_plain(TractorParams, state["vehicle_params"])
    record = state["vehicle"]
    name = record.get("name") if isinstance(record, dict) else None
    if not isinstance(name, str) or not 0 < len(name) <= 256 or record != vehicle_record(state["vehicle_params"], name):
        raise ValueError("the vehicle record must be {name, sha256} with the sha256 of the vehicle's parameters")
    top = params.egu.max_power_kw
    if not bool(torch.isfinite(levels).all()) or bool((levels < 0).any()) or bool((levels > top + 1e-6).any()):
        raise ValueError(f"EGU levels must lie in [0, {top:g}] kW")
    if not bool((levels[1:] > levels[:-1]).all()):
        raise ValueError("EGU levels must increase")
    grid = _grid(state["grid"])
    lam = _tensor(state, "lam_method", (torch.int64, torch.int32), 1)
    codes = sorted(int(m) for m in LamMethod)
    if lam.numel() != runs or bool(((lam < codes[0]) | (lam > codes[-1])).any()):
        raise ValueError(f"LAM methods must be {runs} codes among {codes}")
    groups, learners = state["groups"], state["learners"]
    if not isinstance(groups, list) or not 1 <= len(groups) <= MAX_LEARNERS:
        raise ValueError(f"groups must be a list of 1 to {MAX_LEARNERS} learner groups")
    checked = [_group(g, i, runs, grid, n_levels, levels.dtype) for i, g in enumerate(groups)]
    n_learners = sum(n for _, n, _ in checked)
    if n_learners > MAX_LEARNERS:
        raise ValueError(f"{n_learners} learners; a policy holds at most {MAX_LEARNERS}")
    weights = _tensor(state, "weights", FLOATS, 2)
    if tuple(weights.shape) != (runs, n_learners):
        raise ValueError(f"LAM weights must be [{runs}, {n_learners}], got {tuple(weights.shape)}")
    _finite(weights, "LAM weights")
    if bool(((weights < 0) | (weights > 1)).any()) or bool(((weights.double().sum(1) - 1).abs() > 1e-5).any()):
        raise ValueError("LAM weights must lie in [0, 1] and sum to 1 in every run")
    threshold = _tensor(state, "threshold", FLOATS, 1)
    if threshold.numel() != runs or not bool(((threshold >= 0) & (threshold <= 1)).all()):
        raise ValueError(f"the random LAM's thresholds must be {runs} numbers in [0, 1] (NaN is not one)")
    if not isinstance(learners, list) or len(learners) != n_learners or not all(
            isinstance(n, str) and len(n) <= 64 for n in learners):
        raise ValueError(f"learners must name the {n_learners} learners")
    configs = state["configs"]
    if not isinstance(configs, list) or len(configs) != runs or not all(isinstance(c, dict) for c in configs):
        raise ValueError(f"configs must be {runs} tables, one per run")
    tensors = [seeds, levels, lam, weights, threshold] + [t for _, _, ts in checked for t in ts]
    table = runs * n_levels ** n_learners if n_learners > 1 else 0
    require([Need("the policy's tables and weights", sum(t.numel() * t.element_size() for t in tensors)
                  + (table if table <= MAX_TABLE_ENTRIES else 0), "the policy file")], force_flag=None)
    for t in tensors:
        _finite(t, "Q-tables" if t.dim() == 4 else "the network weights") if t.is_floating_point() else None
    dev = torch.device(device) if device is not None else torch.device("cpu")
    copy = lambda t: t.to(dev, copy=True)  # noqa: E731 - out of the mapped file, into memory
    return PolicyData(levels_kw=copy(levels), grid=grid, lam_method=copy(lam).long(), weights=copy(weights),
                      threshold=copy(threshold).double(), seeds=copy(seeds).long(),
                      groups=[build(copy) for build, _, _ in checked], learners=tuple(learners), configs=configs,
                      vehicle=dict(state["vehicle"]), vehicle_params=params)


def _grid(g) -> StateGrid:
    if not isinstance(g, dict):
        raise ValueError("grid must be a table")
    names = {f.name: f for f in fields(StateGrid)}
    extra = sorted(set(g) - set(names))
    if extra:
        raise ValueError(f"grid: unknown {extra[0]!r}")
    for k, v in g.items():
        if k.endswith("bins"):
            if not isinstance(v, int) or isinstance(v, bool) or not 1 <= v <= MAX_LEVELS:
                raise ValueError(f"grid.{k} must be a whole number in [1, {MAX_LEVELS}]")
        elif k == "soc_feature":
            if not isinstance(v, str):
                raise ValueError("grid.soc_feature must be a text")
        elif not _finite_number(v) or abs(v) > MAX_GRID_VALUE:
            raise ValueError(f"grid.{k} must be a finite number")
    grid = StateGrid(**g)
    if grid.n_states > 1 << 26:
        raise ValueError(f"the grid has {grid.n_states} states, more than {1 << 26}")
    return grid


def _group(g, i: int, runs: int, grid: StateGrid, n_levels: int, dtype):
    """One learner group checked: ``(builder of its frozen group, its learners, its tensors)``."""
    where = f"groups[{i}]"
    if not isinstance(g, dict) or g.get("kind") not in ("tabular", "dqn"):
        raise ValueError(f"{where} must be a tabular or dqn group")
    if g["kind"] == "tabular":
        if set(g) != {"kind", "q"}:
            raise ValueError(f"{where}: a tabular group holds kind and q")
        q = _tensor(g, "q", (dtype,), 4)
        shape = (runs, q.shape[1], grid.n_states, n_levels)
        if q.shape[0] != runs or q.shape[2] != grid.n_states or q.shape[3] != n_levels or not q.shape[1] >= 1:
            raise ValueError(f"Q-tables must be {list(shape[:1]) + ['learners'] + list(shape[2:])} (runs, learners, "
                             f"states of the grid {grid.power_bins} x {grid.soc_bins} x {grid.time_bins}, EGU "
                             f"levels), got {tuple(q.shape)}")
        return (lambda copy: FrozenTabular(copy(q))), q.shape[1], [q]
    keys = {"kind", "input", "extra_inputs", "demand_scale_kw", "soc_range", "deviation_range", "reward_scale",
            "members"}
    if set(g) != keys:
        raise ValueError(f"{where}: a dqn group holds {', '.join(sorted(keys))}")
    extra = g["extra_inputs"]
    if g["input"] not in DQN_INPUTS or not isinstance(extra, list) or not set(extra) <= set(DQN_EXTRA_INPUTS) \
            or len(set(extra)) != len(extra):
        raise ValueError(f"{where}: input must be one of {DQN_INPUTS}, extra_inputs among {DQN_EXTRA_INPUTS}")
    lo_hi = g["soc_range"]
    numbers = [g["demand_scale_kw"], g["deviation_range"], g["reward_scale"]]
    if not all(_finite_number(x) and 0 < x <= MAX_GRID_VALUE for x in numbers) or not (
            isinstance(lo_hi, list) and len(lo_hi) == 2 and all(_finite_number(x) for x in lo_hi)
            and lo_hi[0] < lo_hi[1]):
        raise ValueError(f"{where}: the normalisation must be finite numbers > 0 and a SoC range low < high")
    members = g["members"]
    if not isinstance(members, list) or not 1 <= len(members) <= MAX_LEARNERS:
        raise ValueError(f"{where}.members must list 1 to {MAX_LEARNERS} networks")
    width_in = grid.n_states if g["input"] == "one_hot" else 2 + len(extra)
    nets, tensors = [], []
    for m, layers in enumerate(members):
        if not isinstance(layers, list) or not 1 <= len(layers) <= MAX_LAYERS:
            raise ValueError(f"{where}.members[{m}] must list 1 to {MAX_LAYERS} layers")
        net, width = [], width_in
        for j, layer in enumerate(layers):
            at = f"{where}.members[{m}][{j}]"
            if not isinstance(layer, dict) or set(layer) != {"weight", "bias"}:
                raise ValueError(f"{at} must hold weight and bias")
            w = _tensor(layer, "weight", (torch.float32,), 3)
            out = n_levels if j == len(layers) - 1 else w.shape[1]
            if tuple(w.shape) != (runs, out, width) or not 1 <= out <= MAX_WIDTH:
                raise ValueError(f"{at}: weight must be [{runs}, {out}, {width}] (runs, out, in; at most {MAX_WIDTH} "
                                 f"wide), got {tuple(w.shape)}")
            b = None if layer["bias"] is None else _tensor(layer, "bias", (torch.float32,), 2)
            if b is not None and tuple(b.shape) != (runs, out):
                raise ValueError(f"{at}: bias must be [{runs}, {out}], got {tuple(b.shape)}")
            net.append((w, b))
            tensors += [w] + ([b] if b is not None else [])
            width = out
        nets.append(net)
    settings = dict(input=g["input"], n_states=grid.n_states, demand_scale_kw=float(g["demand_scale_kw"]),
                    soc_range=(float(lo_hi[0]), float(lo_hi[1])), extra_inputs=tuple(extra),
                    deviation_range=float(g["deviation_range"]), reward_scale=float(g["reward_scale"]))

    def build(copy):
        return FrozenDQN([[(copy(w), None if b is None else copy(b)) for w, b in net] for net in nets], **settings)

    return build, len(members), tensors
