"""Policy files (``policy.pt``): written from a trained batch, read back as a greedy controller of any kind."""

from __future__ import annotations

import logging
from pathlib import Path

import torch

from ems.errors import InputError
from experiments.training.batch import RunBatch
from experiments.training.config import TrainConfig
from experiments.training.io import atomic_write_torch
from experiments.training.trainer import tabular_policy

log = logging.getLogger("ems.policy")


def save_policy(trainer, path: Path) -> None:
    """``policy.pt`` of a trained batch: its tables (tabular ensembles) or its learners' weights."""
    if trainer.learners is not None:
        save_tabular_policy(trainer.batch, trainer.learners.q, path)
    else:
        save_ensemble_policy(trainer.batch, learner_weights(trainer), path)


def learner_weights(trainer) -> dict:
    """The learners' weights of a batch (``{group: {key: tensor}}``, per-run tensors first along runs):
    replay memories and optimizer moments stay in the checkpoint."""
    return {k: {kk: vv.detach().cpu().clone() for kk, vv in v.items() if "/rb/" not in kk and "/opt/" not in kk}
            for k, v in trainer.agent.state_dict().items()}


def ensemble_policy_state(batch: RunBatch, weights: dict) -> dict:
    """A ``policy.pt`` of an ensemble with neural learners: configurations, seeds and learner weights."""
    from agents.policy import ENSEMBLE_POLICY_FORMAT

    return {"format": ENSEMBLE_POLICY_FORMAT, "configs": [c.to_dict() for c in batch.configs],
            "seeds": batch.seeds.cpu(), "agent": weights, "vehicle": vehicle_record(batch)}


def vehicle_record(batch: RunBatch) -> dict:
    """The training vehicle's name and file content hash, kept in a policy file (:mod:`ems.vehicles`)."""
    import ems.vehicles

    return ems.vehicles.load(batch.base.vehicle)[1].record()


def policy_vehicle(state: dict) -> dict:
    """The vehicle a policy file was trained on; the shipped tractor for files made before vehicles were files
    (it was the only vehicle)."""
    record = state.get("vehicle")
    if isinstance(record, dict) and isinstance(record.get("sha256"), str):
        return record
    import ems.vehicles

    return ems.vehicles.load(ems.vehicles.DEFAULT_VEHICLE)[1].record()


def save_ensemble_policy(batch: RunBatch, weights: dict, path: Path) -> None:
    """``policy.pt`` of learner weights merged from study shards (DQN and mixed ensembles): no trainer."""
    atomic_write_torch(path, ensemble_policy_state(batch, weights))


def load_policy_file(spec: str, device=None):
    """``PATH[@RUN]`` (a ``policy.pt`` or a training folder holding one) as a greedy controller, tabular or
    neural: a :class:`~agents.policy.TabularEnsemblePolicy`, or for ensembles with DQN learners an
    :class:`~agents.policy.EnsembleController` over the rebuilt learners with the saved weights."""
    from agents.policy import ENSEMBLE_POLICY_FORMAT, EnsembleController, load_policy, policy_path, safe_load

    path, run, explicit = policy_path(spec)
    state = safe_load(path)
    if state.get("format") != ENSEMBLE_POLICY_FORMAT:
        pol = load_policy(spec, device=device)
        pol.vehicle = policy_vehicle(state)
        return pol
    source = str(path)
    try:
        configs = [TrainConfig.from_dict(c, source=source) for c in state["configs"]]
        seeds = [int(x) for x in state["seeds"].tolist()]
        from experiments.training.trainer import Trainer

        trainer = Trainer(RunBatch.build(configs, seeds, device=device), device=device)
        trainer.agent.load_weights({k: {kk: vv.to(trainer.device) for kk, vv in v.items()}
                                    for k, v in state["agent"].items()})
    except InputError:
        raise
    except (KeyError, ValueError, RuntimeError, TypeError, AttributeError) as exc:
        raise InputError(f"not a loadable ems ensemble policy ({exc.__class__.__name__}: {exc})",
                         source=source) from None
    bad = trainer.agent.first_nonfinite_run()
    if bad is not None:
        raise InputError(f"the learners hold NaN or infinite values (run {bad})", source=source)
    if not 0 <= run < len(seeds):
        raise InputError(f"run {run} is not in this policy ({len(seeds)} runs)", source=source)
    if not explicit and len(seeds) > 1:
        log.warning("%s holds %d runs; using run 0 (pick another with policy:PATH@RUN)", path, len(seeds))
    ctl = EnsembleController(trainer.agent, trainer.grid, trainer.batch.seeds, run=run,
                             name=f"policy:{source}@{run}")
    ctl.config = configs[run].to_dict()
    ctl.vehicle = policy_vehicle(state)
    return ctl


def save_tabular_policy(batch: RunBatch, q: torch.Tensor, path: Path) -> None:
    """``policy.pt`` of trained tables ``q`` ``[R, L, S, A]`` of ``batch`` (a trained batch or a merged study
    shard's): no trainer needed."""
    state = tabular_policy(batch, q).to_state([c.to_dict() for c in batch.configs])
    atomic_write_torch(path, {**state, "vehicle": vehicle_record(batch)})
