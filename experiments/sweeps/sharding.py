"""A study split into shards, trained anywhere, and merged back into the results of one local run.

Every run's random numbers are a pure function of its own seed (``agents.rng``), and runs of a batch never
interact, so a run gives the same numbers alone or inside any batch. A *shard* is any subset of one batch
group's (configuration, seed) runs; it is trained as one batch, and the shards' per-run histories, Q-tables
and greedy rows put side by side equal what the whole batch gives bit for bit.

A finished shard is a file ``shards/<key>.pt`` (tensors and plain data only, read with
``torch.load(weights_only=True)``, written atomically). Runs are matched to files by their configuration
and seed, not by the file name, so a resume reuses every finished run whatever the shard size was.

This module knows nothing of where shards run: :mod:`experiments.sweeps.ray_backend` runs them on a Ray cluster.
"""

from __future__ import annotations

import hashlib
import json
import math
import shutil
import tempfile
import time
from dataclasses import dataclass, replace
from pathlib import Path

import torch

import ems.cycles
import ems.vehicles
from agents.policy import safe_load
from ems.errors import InputError, NumericalError
from experiments.sweeps.study import ConfigResult, Study, batch_groups
from experiments.training import (EPISODE_KEYS, RunBatch, TensorBoardLog, TrainConfig, Trainer, TrainResult,
                                  environment_info, learner_weights, save_ensemble_policy, save_tabular_policy)
from experiments.training.fields import generated_recipe
from experiments.training.io import atomic_write_json, atomic_write_torch

SHARD_FORMAT = "ems-study-shard-v1"
SHARD_DIR = "shards"


def run_key(config: TrainConfig, seed: int) -> str:
    """What identifies a run's numbers: its configuration and its seed."""
    return json.dumps([config.to_dict(), int(seed)], sort_keys=True)


@dataclass(frozen=True)
class Shard:
    """Runs of one batch group, trained together as one batch."""

    group: int
    """Index of the study's batch group (``batch_groups``), the ``k`` of ``batches/batch{k}``."""
    positions: tuple[int, ...]
    """Each run's position in the group's batch (configuration-major, seed-minor, as the local backend)."""
    configs: tuple[TrainConfig, ...]
    seeds: tuple[int, ...]

    @property
    def n_runs(self) -> int:
        return len(self.seeds)

    @property
    def episodes(self) -> int:
        return self.configs[0].episodes

    @property
    def key(self) -> str:
        digest = hashlib.sha1("\n".join(run_key(c, s) for c, s in zip(self.configs, self.seeds)).encode())
        return f"batch{self.group}_runs{self.positions[0]}-{self.positions[-1]}_{digest.hexdigest()[:10]}"

    def spec(self) -> dict:
        """Plain data a worker needs to train the shard anywhere: configurations, seeds, and the texts of its custom
        cycle files (the evaluation cycle's and every drawn one's) and of a custom vehicle file."""
        cycle_files = {}
        c = self.configs[0]
        for cycle in dict.fromkeys((c.cycle, *c.cycle_draw)):
            if cycle in ems.cycles.available() or generated_recipe(cycle) is not None:
                continue
            # a worker on another machine has no copy of a custom cycle file: ship its text
            try:
                cycle_files[cycle] = Path(cycle).read_text(encoding="utf-8")
            except (OSError, UnicodeDecodeError) as exc:
                raise InputError(f"cannot read the cycle file ({exc.__class__.__name__})", source=cycle) from None
        vehicle, vehicle_toml = self.configs[0].vehicle, None
        if vehicle not in ems.vehicles.available():  # nor of a custom vehicle file: ship its text as well
            try:
                vehicle_toml = Path(vehicle).read_bytes().decode("utf-8")
            except (OSError, UnicodeDecodeError) as exc:
                raise InputError(f"cannot read the vehicle file ({exc.__class__.__name__})", source=vehicle) from None
        return {"key": self.key, "configs": [c.to_dict() for c in self.configs], "seeds": list(self.seeds),
                "positions": list(self.positions), "cycle_files": cycle_files, "vehicle_toml": vehicle_toml}


def study_groups(study: Study) -> list[tuple[list[int], list[TrainConfig], list[int]]]:
    """Each batch group as (configuration indices, per-run configurations, per-run seeds), in local order."""
    out = []
    for idx in batch_groups(study.configs):
        out.append((idx, [study.configs[i] for i in idx for _ in study.seeds], [s for _ in idx for s in study.seeds]))
    return out


def plan_shards(study: Study, finished: set[str], shard_runs: int) -> list[Shard]:
    """Split every group's unfinished runs into balanced shards of at most ``shard_runs`` runs."""
    if shard_runs < 1:
        raise InputError(f"expected a whole number >= 1, got {shard_runs!r}", field="--shard-runs")
    shards = []
    for k, (_, configs, seeds) in enumerate(study_groups(study)):
        todo = [p for p, (c, s) in enumerate(zip(configs, seeds)) if run_key(c, s) not in finished]
        n = math.ceil(len(todo) / shard_runs)
        for j in range(n):
            part = todo[j * len(todo) // n:(j + 1) * len(todo) // n]
            shards.append(Shard(k, tuple(part), tuple(configs[p] for p in part), tuple(seeds[p] for p in part)))
    return shards


# --- one shard's training (runs wherever the shard is placed) -----------------------------------------------
def train_shard(spec: dict, engine: str = "auto", device: str = "cpu", on_episode=None) -> dict:
    """Train one shard as one batch and return its results as plain data (tensors on the CPU).

    The loop is the trainer's own (``Trainer.train_episode``, then ``evaluate_greedy``), without checkpoints
    or TensorBoard: a shard is short, and it is retried whole if its worker dies. ``on_episode(done)`` is
    called after every episode. A numerical failure comes back as ``{"error": ...}`` naming the run by its
    position in the batch, as the local backend would.
    """
    configs = [TrainConfig.from_dict(d, source="shard") for d in spec["configs"]]
    seeds = list(spec["seeds"])
    t_start = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="ems-shard-") as tmp:
        local = {}  # each shipped cycle file, written under its own name
        for i, (cycle, text) in enumerate((spec.get("cycle_files") or {}).items()):
            local[cycle] = Path(tmp) / "cycles" / str(i) / Path(cycle).name
            local[cycle].parent.mkdir(parents=True)
            local[cycle].write_text(text, encoding="utf-8")
        if local:
            configs = [replace(c, cycle=str(local.get(c.cycle, c.cycle)),
                               cycle_draw=tuple(str(local.get(p, p)) for p in c.cycle_draw)) for c in configs]
        if spec.get("vehicle_toml") is not None:  # the same bytes, so the same content hash
            local = Path(tmp) / "vehicle" / Path(configs[0].vehicle).name
            local.parent.mkdir()
            local.write_bytes(spec["vehicle_toml"].encode("utf-8"))
            configs = [replace(c, vehicle=str(local)) for c in configs]
        batch = RunBatch.build(configs, seeds, device=device)
        trainer = Trainer(batch, device=device, engine=engine)
        episode_wall = []
        try:
            for _ in range(batch.base.episodes):
                te = time.perf_counter()
                trainer.train_episode()
                episode_wall.append(time.perf_counter() - te)
                if on_episode is not None:
                    on_episode(trainer.episodes_done)
            greedy = trainer.evaluate_greedy()
        except NumericalError as exc:
            return {"error": "numerical", "run": spec["positions"][exc.run], "step": exc.step,
                    "quantity": exc.quantity, "episode": exc.episode, "seed": exc.seed}
        q = _q_tables(trainer)
        return {
            "format": SHARD_FORMAT,
            "key": spec["key"],
            "configs": spec["configs"],
            "seeds": seeds,
            "history": {k: v.cpu().contiguous() for k, v in trainer.history_tensors().items()},
            "theta": torch.stack(trainer.theta_history).cpu(),
            "q": q,
            # learners without tables (DQN, mixed ensembles): their weights, per-run tensors first along runs
            "weights": learner_weights(trainer) if q is None else None,
            "greedy": greedy,
            "episode_wall_s": torch.tensor(episode_wall, dtype=torch.float64),
            "cycle_steps": int(trainer.stepper.cycle_steps),
            "engine": trainer.engine,
            "device": str(trainer.device),
            "wall_s": time.perf_counter() - t_start,
        }


def _q_tables(trainer: Trainer) -> torch.Tensor | None:
    """The tabular learners' ``[R, L, S, A]`` Q-tables, or None for learners without tables."""
    learners = getattr(trainer, "learners", None)
    q = getattr(learners, "q", None)
    return None if q is None else q.detach().cpu().clone()


# --- finished shards on disk ------------------------------------------------------------------------------
def save_shard(folder: Path, payload: dict) -> Path:
    return atomic_write_torch(Path(folder) / f"{payload['key']}.pt", payload)


def load_shard(path: Path) -> dict:
    """A finished shard, checked for shape and kind (``torch.load(weights_only=True)``: nothing in it runs)."""
    state = safe_load(path)
    src = str(path)
    if state.get("format") != SHARD_FORMAT:
        raise InputError("not a finished study shard (remove it to recompute its runs)", source=src)
    try:
        configs = [TrainConfig.from_dict(d, source=src) for d in state["configs"]]
        seeds = [int(s) for s in state["seeds"]]
        r, e = len(seeds), configs[0].episodes
        ok = (len(configs) == r and len(state["greedy"]) == r and set(state["history"]) == set(EPISODE_KEYS)
              and all(tuple(v.shape) == (e, r) for v in state["history"].values())
              and tuple(state["theta"].shape[:2]) == (e, r) and (state["q"] is None or state["q"].shape[0] == r)
              and _weights_fit(state.get("weights"), r))
    except (KeyError, TypeError, AttributeError, IndexError, ValueError):
        ok = False
    if not ok:
        raise InputError("a finished shard with missing or inconsistent fields (remove it to recompute its runs)",
                         source=src)
    state["configs"] = configs
    state["seeds"] = seeds
    return state


def _weights_fit(weights, runs: int) -> bool:
    """A shard's learner weights: absent, or ``{group: {key: tensor}}`` with every per-run tensor ``[runs, ...]``."""
    if weights is None:
        return True
    return isinstance(weights, dict) and all(
        isinstance(g, dict) and all(isinstance(v, torch.Tensor) and (v.dim() == 0 or v.shape[0] == runs)
                                    for v in g.values()) for g in weights.values())


def _merge_weights(cols: list[tuple[dict, int]]) -> dict | None:
    """The learner weights of the group's runs in order, one row of each per-run tensor from its shard; the
    batch-wide counters (env steps, updates: equal in every shard, all runs step together) from the first."""
    if any(st.get("weights") is None for st, _ in cols):
        return None
    first = cols[0][0]["weights"]
    return {g: {k: (v if v.dim() == 0 else torch.stack([st["weights"][g][k][j] for st, j in cols], 0))
                for k, v in keys.items()} for g, keys in first.items()}


def shard_files(folder: Path) -> list[Path]:
    folder = Path(folder)
    return sorted(folder.glob("*.pt")) if folder.is_dir() else []


def finished_runs(folder: Path) -> dict[str, tuple[dict, int]]:
    """Every finished run in the shard folder: run key -> (shard payload, column in it)."""
    runs: dict[str, tuple[dict, int]] = {}
    for path in shard_files(folder):
        state = load_shard(path)
        for j, (c, s) in enumerate(zip(state["configs"], state["seeds"])):
            runs.setdefault(run_key(c, s), (state, j))
    return runs


# --- merging ----------------------------------------------------------------------------------------------
@dataclass
class MergedGroup:
    """One batch group put back together from its shards, in the local backend's run order."""

    configs: list[TrainConfig]
    seeds: list[int]
    history: dict[str, torch.Tensor]  # each [episodes, R]
    theta: torch.Tensor  # [episodes, R, L]
    q: torch.Tensor | None  # [R, L, S, A]; None for learners without tables
    weights: dict | None  # learners without tables: their weights ({group: {key: [R, ...]}}), else None
    greedy: list[dict]
    sps: torch.Tensor  # [episodes] env-steps per second summed over the group's shards
    cycle_steps: int  # env steps of one run's episode
    engines: list[str]
    wall_s: float
    env_steps: int


def merge_group(configs: list[TrainConfig], seeds: list[int], runs: dict[str, tuple[dict, int]]) -> MergedGroup:
    cols = []
    for c, s in zip(configs, seeds):
        found = runs.get(run_key(c, s))
        if found is None:
            raise InputError(f"run {c.label()} (seed {s}) has no finished shard", source=SHARD_DIR)
        cols.append(found)
    shards = {id(st): st for st, _ in cols}.values()
    history = {k: torch.stack([st["history"][k][:, j] for st, j in cols], 1) for k in EPISODE_KEYS}
    theta = torch.stack([st["theta"][:, j] for st, j in cols], 1)
    q = None if any(st["q"] is None for st, _ in cols) else torch.stack([st["q"][j] for st, j in cols], 0)
    greedy = [dict(st["greedy"][j]) for st, j in cols]
    # throughput of the group's shards as if they ran side by side (they usually do, on several workers)
    sps = sum(len(st["seeds"]) * st["cycle_steps"] / st["episode_wall_s"].clamp_min(1e-9) for st in shards)
    return MergedGroup(configs=list(configs), seeds=list(seeds), history=history, theta=theta, q=q,
                       weights=_merge_weights(cols) if q is None else None, greedy=greedy,
                       sps=sps, cycle_steps=int(cols[0][0]["cycle_steps"]),
                       engines=sorted({st["engine"] for st in shards}),
                       wall_s=float(sum(st["wall_s"] for st in shards)),
                       env_steps=sum(len(st["seeds"]) * st["cycle_steps"] * configs[0].episodes for st in shards))


def merge_study(study: Study, folder: Path) -> tuple[list[ConfigResult], list[MergedGroup]]:
    """The study's per-configuration results from its finished shards, exactly as the local backend builds them."""
    runs = finished_runs(folder)
    results: list[ConfigResult | None] = [None] * len(study.configs)
    groups = []
    n_seeds = len(study.seeds)
    for idx, configs, seeds in study_groups(study):
        g = merge_group(configs, seeds, runs)
        groups.append(g)
        for j, i in enumerate(idx):
            sel = slice(j * n_seeds, (j + 1) * n_seeds)
            results[i] = ConfigResult(
                config=study.configs[i], seeds=list(study.seeds),
                history={key: v[:, sel].numpy() for key, v in g.history.items()},
                theta=g.theta[:, sel].numpy(), greedy=g.greedy[sel], q=None if g.q is None else g.q[sel].clone())
    return results, groups


def write_group_outputs(group: MergedGroup, folder: Path, backend: str) -> None:
    """``batches/batch{k}``: the configuration, the greedy policy and the per-run results, as a local batch has."""
    folder = Path(folder)
    batch = RunBatch.build(group.configs, group.seeds)
    atomic_write_json(folder / "config.json", {"configs": [c.to_dict() for c in group.configs],
                                               "seeds": list(group.seeds), "environment": environment_info()})
    if group.q is not None:
        save_tabular_policy(batch, group.q, folder / "policy.pt")
    elif group.weights is not None:  # DQN and mixed ensembles: the same policy file a local batch writes
        save_ensemble_policy(batch, group.weights, folder / "policy.pt")
    result = TrainResult(batch=batch, history=group.history, theta=group.theta, greedy=group.greedy,
                         wall_s=group.wall_s, env_steps=group.env_steps, engine=f"{backend}:{'+'.join(group.engines)}")
    atomic_write_json(folder / "result.json", result.to_json())


def replay_tensorboard(group: MergedGroup, tb_dir: Path) -> None:
    """Write the group's TensorBoard runs (one per configuration) from its merged per-episode history.

    The same :class:`~experiments.training.TensorBoardLog` as the local backend, fed the same per-episode
    tensors, so every tag but ``charts/SPS`` holds the same values (the ``dqn/`` figures, which live in the
    shard's process only, are not replayed).
    """
    batch = RunBatch.build(group.configs, group.seeds)
    tb = TensorBoardLog(Path(tb_dir), batch, name_runs=True, cycle_steps=group.cycle_steps)
    names = [list(c.learners) for c in group.configs]
    try:
        for e in range(group.theta.shape[0]):
            tb.log_episode(e + 1, {k: v[e] for k, v in group.history.items()}, group.theta[e], float(group.sps[e]),
                           names)
        tb.add_final(group.greedy)
    finally:
        tb.close()


def write_merged_outputs(study: Study, out_dir: Path, backend: str = "ray") -> list[ConfigResult]:
    """Merge the finished shards of ``out_dir/shards`` into results, batch folders and TensorBoard logs."""
    out_dir = Path(out_dir)
    results, groups = merge_study(study, out_dir / SHARD_DIR)
    tb_dir = out_dir / "tb"
    if tb_dir.exists():
        shutil.rmtree(tb_dir)  # written whole from the merged history, never appended to
    for k, g in enumerate(groups):
        write_group_outputs(g, out_dir / "batches" / f"batch{k}", backend)
        replay_tensorboard(g, tb_dir)
    return results
