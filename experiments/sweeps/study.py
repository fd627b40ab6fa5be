"""Studies: a grid of configurations times common seeds, run as a few large batches.

A study file (TOML or YAML) has three tables::

    [study]
    name = "weights"
    seeds = 25        # how many seeds (seed0, seed0 + 1, ...), or an explicit list
    seed0 = 0

    [base]            # any TrainConfig field
    learners = ["sbd", "exd"]
    lam = "weighted"

    [grid]            # every combination of these values
    mu = [0.1, 0.5, 0.9]

Instead of a grid, a study may name its configurations, each a table over ``[base]`` that may first merge
shared ``[sets]`` of fields (E7's file, ``experiments/paper/studies/e7_priced.toml``)::

    [sets.priced]
    reward = "equivalent-fuel"
    gamma = 0.0

    [configs.priced_exd]
    label = "EXD, priced reward"   # how reports name it (default: the configuration's own label)
    sets = ["priced"]               # merged in order, after [base] and before the table's own fields
    learners = ["exd"]

Runs that can share a batch (same cycle, episodes, number of learners, ...) are trained as one tensor
batch; every configuration sees the same seeds, so methods are compared pairwise on common seeds.
"""

from __future__ import annotations

import itertools
import math
import re
import tomllib
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import torch
import yaml

from ems.errors import MiB, InputError, check_input_file
from experiments.analysis.stats import summarize
from experiments.analysis.tables import md_table
from experiments.training import BATCH_KEYS, MAX_SEED, TrainConfig, config_labels, environment_info, train
from experiments.training.io import atomic_write_json, atomic_write_text

MAX_STUDY_FILE_BYTES = 1 * MiB  # [decision] bounds on a study file: its size, its nesting, its grid
MAX_STUDY_DEPTH = 5  # file -> configs -> a configuration -> list of values -> value (a schedule's pieces at most)
MAX_GRID_POINTS = 10_000  # configurations; the paper's largest study has 9
MAX_SEEDS = 100_000  # seeds per configuration; the paper uses 25
STUDY_TABLES = ("study", "base", "grid", "sets", "configs")


@dataclass
class Study:
    name: str
    configs: list[TrainConfig]
    seeds: list[int]
    source: str = ""
    names: list[str] = field(default_factory=list)  # of each configuration, in a file of [configs] (else empty)
    labels: list[str] = field(default_factory=list)  # how reports name each of them, beside ``names``
    sets: dict[str, dict] = field(default_factory=dict)  # the file's shared [sets] of fields

    def with_budget(self, episodes: int | None = None, n_seeds: int | None = None) -> "Study":
        configs = [replace(c, episodes=episodes) for c in self.configs] if episodes else self.configs
        seeds = self.seeds[:n_seeds] if n_seeds else self.seeds
        return replace(self, configs=configs, seeds=seeds)


def read_document(path: str | Path, what: str = "study file") -> dict:
    """The table of a TOML or YAML file, bounded in size and nesting; every mistake names the file."""
    path = Path(path)
    src = str(path)
    check_input_file(path, max_bytes=MAX_STUDY_FILE_BYTES, what=what)
    text = path.read_text(encoding="utf-8", errors="replace")
    try:
        if path.suffix.lower() == ".toml":
            data = tomllib.loads(text)
        elif path.suffix.lower() in (".yaml", ".yml"):
            data = yaml.load(text, Loader=_UniqueKeyLoader)
        else:
            raise InputError(f"expected a .toml, .yaml or .yml {what}", source=src)
    except RecursionError:
        raise InputError(f"nested too deeply to parse (a {what} needs {MAX_STUDY_DEPTH} levels at most)",
                         source=src) from None
    except tomllib.TOMLDecodeError as exc:
        raise InputError(f"not valid TOML ({exc})", source=src) from None
    except _DuplicateKey as exc:
        raise InputError("duplicate key: a table sets each key once", source=src, line=exc.line,
                         field=exc.key) from None
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        raise InputError(f"not valid YAML ({getattr(exc, 'problem', None) or exc.__class__.__name__})", source=src,
                         line=mark.line + 1 if mark is not None else None) from None
    depth = _nesting_depth(data)
    if depth > MAX_STUDY_DEPTH:
        raise InputError(f"nested {depth} levels deep; a {what} needs {MAX_STUDY_DEPTH} at most", source=src)
    return data


class _DuplicateKey(Exception):
    def __init__(self, key, line: int):
        self.key, self.line = str(key), line


class _UniqueKeyLoader(yaml.SafeLoader):
    """PyYAML's safe loader, refusing a key given twice in one mapping (``safe_load`` keeps the last silently)."""

    def construct_mapping(self, node, deep=False):
        if isinstance(node, yaml.MappingNode):
            seen = set()
            for key_node, _ in node.value:
                if key_node.tag == "tag:yaml.org,2002:merge":  # `<<: *base` merges, and may be overridden
                    continue
                key = self.construct_object(key_node, deep=True)
                try:
                    repeated = key in seen
                except TypeError:  # an unhashable key: the base class names it
                    break
                if repeated:
                    raise _DuplicateKey(key, key_node.start_mark.line + 1)
                seen.add(key)
        return super().construct_mapping(node, deep=deep)


def load_study(path: str | Path) -> Study:
    """Read and validate a study file; every mistake names the file and field."""
    return study_from_dict(read_document(path), str(path))


def load_train_config(path: str | Path) -> dict:
    """The fields of ``ems train --config FILE``: a flat table of configuration fields, or a study file whose
    ``[base]`` table holds them (without a grid or named configurations: those are for ``ems sweep``)."""
    data = read_document(path, "config file")
    if not isinstance(data, dict):
        raise InputError("expected a table of configuration fields", source=str(path))
    if set(STUDY_TABLES) & set(data):
        for key in data:
            if key not in STUDY_TABLES:  # it would be ignored, or lose to base's value
                raise InputError(f"a field beside the study tables ({', '.join(STUDY_TABLES)}); put it in base",
                                 source=str(path), field=str(key))
        for key, what in (("grid", "a grid"), ("configs", "named configurations")):
            if data.get(key):
                raise InputError(f"{what} train many configurations: use ems sweep --config; ems train takes one",
                                 source=str(path), field=key)
        data = data.get("base") or {}
        if not isinstance(data, dict):
            raise InputError("expected a table", source=str(path), field="base")
    return dict(data)


def _nesting_depth(value, limit: int = MAX_STUDY_DEPTH + 1) -> int:
    """Levels of tables and lists in ``value`` (a scalar is 0), counted no further than ``limit``."""
    if limit <= 0 or not isinstance(value, (dict, list)):
        return 0
    items = value.values() if isinstance(value, dict) else value
    return 1 + max((_nesting_depth(v, limit - 1) for v in items), default=0)


def study_from_dict(data, src: str = "study") -> Study:
    if not isinstance(data, dict):
        raise InputError("expected tables [study], [base] and [grid] (or [configs])", source=src)
    unknown = sorted(set(data) - set(STUDY_TABLES))
    if unknown:
        raise InputError(f"unknown table; expected {', '.join(STUDY_TABLES)}", source=src, field=unknown[0])
    head, base, grid, sets, named = (data.get(name, {}) or {} for name in STUDY_TABLES)
    for name, table in zip(STUDY_TABLES, (head, base, grid, sets, named)):
        if not isinstance(table, dict):
            raise InputError("expected a table", source=src, field=name)
    if grid and named:
        raise InputError("a study has a grid or named configurations, not both", source=src, field="configs")
    if sets and not named:
        raise InputError("sets are merged into named configurations; add [configs] tables", source=src, field="sets")
    bad = sorted(set(head) - {"name", "seeds", "seed0"})
    if bad:
        raise InputError("unknown key; expected name, seeds, seed0", source=src, field=f"study.{bad[0]}")
    seeds_spec = head.get("seeds", 25)
    seed0 = head.get("seed0", 0)
    if not isinstance(seed0, int) or isinstance(seed0, bool) or not 0 <= seed0 < MAX_SEED:
        raise InputError(f"expected a whole number >= 0, got {seed0!r}", source=src, field="study.seed0")
    if isinstance(seeds_spec, bool):
        seeds_spec = None
    count = seeds_spec if isinstance(seeds_spec, int) else len(seeds_spec) if isinstance(seeds_spec, list) else 0
    if count > MAX_SEEDS:
        raise InputError(f"{count} seeds; at most {MAX_SEEDS} per study file", source=src, field="study.seeds")
    if isinstance(seeds_spec, int) and 1 <= seeds_spec and seed0 + seeds_spec <= MAX_SEED:
        seeds = [seed0 + i for i in range(seeds_spec)]
    elif isinstance(seeds_spec, list) and seeds_spec and all(isinstance(s, int) and not isinstance(s, bool)
                                                             and 0 <= s < MAX_SEED for s in seeds_spec):
        seeds = list(seeds_spec)
        if len(set(seeds)) != len(seeds):
            raise InputError("seeds repeat", source=src, field="study.seeds")
    else:
        raise InputError(f"expected a count >= 1 or a non-empty list of whole numbers, got {seeds_spec!r}",
                         source=src, field="study.seeds")
    names, labels = [], []
    if named:
        configs, names, labels = _named_configs(base, sets, named, src)
    else:
        configs = _grid_configs(base, grid, src)
    # without a name, the file's own, made safe
    name = head.get("name", re.sub(r"[^A-Za-z0-9_.-]", "_", Path(src).stem).lstrip("._-").replace("..", "_")
                    or "study")
    # the name becomes a folder under runs/: one plain path component
    if not isinstance(name, str) or not re.fullmatch(r"[A-Za-z0-9][A-Za-z0-9_.-]{0,99}", name) or ".." in name:
        raise InputError(f"expected a plain name (letters, digits, _ . -, no '..', at most 100), got {name!r}",
                         source=src, field="study.name")
    return Study(name=name, configs=configs, seeds=seeds, source=src, names=names, labels=labels,
                 sets={str(k): dict(v) for k, v in sets.items()})


def _grid_configs(base: dict, grid: dict, src: str) -> list[TrainConfig]:
    """Every combination of the grid's values over ``base``, each configuration once."""
    keys = list(grid)
    for k in keys:
        if not isinstance(grid[k], list) or not grid[k]:
            raise InputError("a grid entry needs a non-empty list of values", source=src, field=f"grid.{k}")
    points = math.prod(len(grid[k]) for k in keys)
    if points > MAX_GRID_POINTS:
        sizes = " x ".join(f"{len(grid[k])} ({k})" for k in keys)
        raise InputError(f"the grid has {sizes} = {points} points; at most {MAX_GRID_POINTS} per study file",
                         source=src, field="grid")
    configs = []
    for combo in itertools.product(*(grid[k] for k in keys)):
        fields_ = dict(base)
        fields_.update(dict(zip(keys, combo)))
        try:
            configs.append(TrainConfig.from_dict(fields_, source=src))
        except InputError as exc:
            where = f"grid.{exc.field}" if exc.field in keys else f"base.{exc.field}" if exc.field else None
            raise InputError(exc.message, source=src, field=where) from None
        except TypeError as exc:
            raise InputError(f"bad value ({exc})", source=src) from None
    if not configs:
        raise InputError("the grid is empty", source=src, field="grid")
    # a grid over DQN settings repeats its tabular configurations (their DQN settings are unused): train each once
    return list(dict.fromkeys(configs))


def _named_configs(base: dict, sets: dict, named: dict, src: str) -> tuple[list[TrainConfig], list[str], list[str]]:
    """The ``[configs.NAME]`` tables: ``[base]``, then each set the table names (``sets = [...]``, in order), then
    its own fields. Returns the configurations, their names and their labels; a mistake names the table it is in."""
    for key, table in sets.items():
        if not isinstance(table, dict):
            raise InputError("expected a table of configuration fields", source=src, field=f"sets.{key}")
    configs, names, labels = [], [], []
    for key, table in named.items():
        where = f"configs.{key}"
        if not isinstance(table, dict):
            raise InputError("expected a table of configuration fields", source=src, field=where)
        own = dict(table)
        label, used = own.pop("label", None), own.pop("sets", [])
        used = [used] if isinstance(used, str) else used
        if not isinstance(used, list) or not all(isinstance(s, str) for s in used):
            raise InputError("expected a list of set names", source=src, field=f"{where}.sets")
        missing = [s for s in used if s not in sets]
        if missing:
            raise InputError(f"no set {missing[0]!r} in [sets] ({', '.join(map(str, sets)) or 'none'})", source=src,
                             field=f"{where}.sets")
        if label is not None and not isinstance(label, str):
            raise InputError(f"expected a text, got {label!r}", source=src, field=f"{where}.label")
        fields_, origin = dict(base), dict.fromkeys(base, "base")
        for part, values in [*((f"sets.{s}", sets[s]) for s in used), (where, own)]:
            fields_.update(values)
            origin.update(dict.fromkeys(values, part))
        try:
            config = TrainConfig.from_dict(fields_, source=src)
        except InputError as exc:
            field_ = f"{origin[exc.field]}.{exc.field}" if exc.field in origin else where
            raise InputError(exc.message, source=src, field=field_) from None
        except TypeError as exc:
            raise InputError(f"bad value ({exc})", source=src, field=where) from None
        configs.append(config)
        names.append(str(key))
        labels.append(config.label() if label is None else label)
    return configs, names, labels


@dataclass
class ConfigResult:
    """Everything one configuration produced over the study's seeds."""

    config: TrainConfig
    seeds: list[int]
    history: dict[str, np.ndarray]  # each [episodes, seeds]
    theta: np.ndarray  # [episodes, seeds, learners]
    greedy: list[dict] = field(default_factory=list)
    q: torch.Tensor | None = None  # [seeds, learners, states, actions]

    def final(self, key: str = "energy_efficiency", last: int = 10) -> np.ndarray:
        """Per-seed mean of the last ``last`` episodes."""
        h = self.history[key]
        return h[-min(last, h.shape[0]):].mean(0)

    def first(self, key: str = "energy_efficiency", first: int = 10) -> np.ndarray:
        h = self.history[key]
        return h[: min(first, h.shape[0])].mean(0)

    def greedy_values(self, key: str) -> np.ndarray:
        return np.array([g[key] for g in self.greedy])


def batch_groups(configs: list[TrainConfig]) -> list[list[int]]:
    """Indices of configurations that can train in one batch."""
    groups: dict[tuple, list[int]] = {}
    for i, c in enumerate(configs):
        groups.setdefault(tuple(getattr(c, k) for k in BATCH_KEYS), []).append(i)
    return list(groups.values())


def run_study(study: Study, out_dir: Path, *, engine: str = "auto", progress: bool = True, device=None,
              resume: bool = False) -> list[ConfigResult]:
    """Train every configuration of the study on every seed, batch by batch, into ``out_dir``."""
    out_dir = Path(out_dir)
    results: list[ConfigResult | None] = [None] * len(study.configs)
    n_seeds = len(study.seeds)
    for k, idx in enumerate(batch_groups(study.configs)):
        configs = [study.configs[i] for i in idx for _ in study.seeds]
        seeds = [s for _ in idx for s in study.seeds]
        res = train(configs, seeds, out_dir / "batches" / f"batch{k}", resume=resume, device=device,
                    progress=progress, engine=engine, tb_dir=out_dir / "tb", compare_thermostat=False,
                    input_files=[("study file", study.source)] if study.source else ())
        q = tabular_tables(out_dir / "batches" / f"batch{k}" / "policy.pt")
        for j, i in enumerate(idx):
            sel = slice(j * n_seeds, (j + 1) * n_seeds)
            results[i] = ConfigResult(
                config=study.configs[i], seeds=list(study.seeds),
                history={key: v[:, sel].numpy() for key, v in res.history.items()},
                theta=res.theta[:, sel].numpy(), greedy=res.greedy[sel], q=None if q is None else q[sel].clone())
    return results


def tabular_tables(path: Path):
    """The Q-tables ``[R, L, S, A]`` of a tabular ensemble's policy file, or ``None`` (neural learners)."""
    from agents.policy_data import read_policy_file

    groups = read_policy_file(path).groups
    return groups[0].q if len(groups) == 1 and groups[0].kind == "tabular" else None


def summary_rows(results: list[ConfigResult]) -> list[dict]:
    rows = []
    labels = config_labels([r.config for r in results])
    for r, label in zip(results, labels):
        eff = summarize(r.final("energy_efficiency"))
        row = {"config": label, "seeds": len(r.seeds),
               "final_efficiency_mean": eff.mean, "final_efficiency_std": eff.std,
               "final_efficiency_ci_low": eff.ci_low, "final_efficiency_ci_high": eff.ci_high}
        if r.greedy:
            g = summarize(r.greedy_values("oec_MJ"))
            row.update(greedy_oec_MJ_mean=g.mean, greedy_oec_MJ_ci_low=g.ci_low, greedy_oec_MJ_ci_high=g.ci_high,
                       greedy_end_soc_mean=float(r.greedy_values("end_soc").mean()))
        rows.append(row)
    return rows


def write_sweep_outputs(study: Study, results: list[ConfigResult], out_dir: Path) -> None:
    rows = summary_rows(results)
    head = ["configuration", "seeds", "final efficiency (%)", "95 % CI (%)", "greedy OEC (MJ)", "95 % CI (MJ)"]
    table = md_table(head, [[r["config"], r["seeds"], f"{100 * r['final_efficiency_mean']:.3f}",
                             f"{100 * r['final_efficiency_ci_low']:.3f} .. {100 * r['final_efficiency_ci_high']:.3f}",
                             f"{r.get('greedy_oec_MJ_mean', math.nan):.2f}",
                             f"{r.get('greedy_oec_MJ_ci_low', math.nan):.2f} .. "
                             f"{r.get('greedy_oec_MJ_ci_high', math.nan):.2f}"] for r in rows])
    lines = [f"# Study {study.name}", "", f"{len(study.configs)} configurations x {len(study.seeds)} seeds "
             f"(seeds {study.seeds[0]}..{study.seeds[-1]}); final efficiency is the mean of the last 10 episodes; "
             "95 % CIs over seeds.", "", table]
    atomic_write_text(out_dir / "summary.md", "\n".join(lines) + "\n")
    atomic_write_json(out_dir / "results.json", {
        "study": study.name, "source": study.source, "seeds": study.seeds,
        "configs": [c.to_dict() for c in study.configs], "summary": rows,
        "curves": {label: {k: v.tolist() for k, v in r.history.items() if k == "energy_efficiency"}
                   for r, label in zip(results, config_labels([r.config for r in results]))},
        "environment": environment_info(),
    })
