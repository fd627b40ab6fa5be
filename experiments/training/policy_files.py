"""Policy files (``policy.pt``, :mod:`agents.policy_data`): written from a trained batch as data (tables or
network weights, grid, normalisation, LAM parameters, the vehicle), read back as a greedy controller of any
kind without a trainer."""

from __future__ import annotations

import re
from pathlib import Path

import torch

from agents.dqn.settings import dqn_extra_inputs
from agents.learner_kinds import LearnerKind, stretches
from agents.policy_data import policy_state
from experiments.training.batch import RunBatch
from experiments.training.config import DTYPES
from experiments.training.io import atomic_write_torch
from experiments.training.trainer import learner_weights, state_grid, tractor_params
from envs.spaces import egu_levels_kw

# the online network's layers in a DQN learner's state (TorchRL's DQNLoss around the MLP): m{member}/.../{layer}
_ONLINE_LAYER = re.compile(r"^m(\d+)/loss/value_network_params\.module\.0\.module\.(\d+)\.(weight|bias)$")


def save_policy(trainer, path: Path) -> None:
    """``policy.pt`` of a trained batch: its tables (tabular ensembles) or its learners' weights."""
    if trainer.learners is not None:
        save_tabular_policy(trainer.batch, trainer.learners.q, path)
    else:
        save_ensemble_policy(trainer.batch, learner_weights(trainer), path)


def _dqn_group(state: dict, batch: RunBatch, n_learners: int) -> dict:
    """A DQN group's entry of a policy file from its learner state: each member's online network."""
    cfg = batch.base
    grid = state_grid(cfg)
    layers: dict[int, dict[int, dict]] = {}
    for key, value in state.items():
        found = _ONLINE_LAYER.match(key)
        if found:
            member, layer, what = int(found.group(1)), int(found.group(2)), found.group(3)
            layers.setdefault(member, {}).setdefault(layer, {"weight": None, "bias": None})[what] = value
    if sorted(layers) != list(range(n_learners)):
        raise ValueError(f"expected the networks of {n_learners} DQN learners, found {sorted(layers)}")
    s = cfg.dqn_settings()
    return {"kind": "dqn", "input": s.input, "extra_inputs": list(dqn_extra_inputs(grid)),
            "demand_scale_kw": float(grid.power_max_kw), "soc_range": [0.0, 1.0],
            "deviation_range": float(grid.deviation_range), "reward_scale": float(s.reward_scale),
            "members": [[layers[m][j] for j in sorted(layers[m])] for m in range(n_learners)]}


def policy_file_state(batch: RunBatch, weights: dict) -> dict:
    """The ``policy.pt`` of ``batch`` with learner states ``weights`` (:func:`learner_weights`, or a study shard's
    merged ones): what acting needs, as data."""
    cfg = batch.base
    dtype = DTYPES[cfg.dtype]
    params = tractor_params(cfg)
    groups = []
    for i, (kind, start, stop) in enumerate(stretches(cfg.learner_kinds)):
        state = weights[f"group{i}"]
        groups.append({"kind": "tabular", "q": state["q"]} if kind is LearnerKind.TABULAR
                      else _dqn_group(state, batch, stop - start))
    levels = egu_levels_kw(cfg.n_levels, params.egu.max_power_kw, dtype=dtype)
    return policy_state(levels, state_grid(cfg), batch.lam_method, batch.weights.to(dtype), batch.threshold,
                        batch.seeds, groups, cfg.learners, [c.to_dict() for c in batch.configs], params,
                        vehicle_name=_vehicle_name(cfg.vehicle))


def _vehicle_name(vehicle: str | None) -> str:
    """The name of the training vehicle (``--vehicle``), for the policy file's record."""
    import ems.vehicles

    return ems.vehicles.resolve(vehicle)[1].name


def save_ensemble_policy(batch: RunBatch, weights: dict, path: Path) -> None:
    """``policy.pt`` of learner weights merged from study shards (DQN and mixed ensembles): no trainer."""
    atomic_write_torch(path, policy_file_state(batch, weights))


def save_tabular_policy(batch: RunBatch, q: torch.Tensor, path: Path) -> None:
    """``policy.pt`` of trained tables ``q`` ``[R, L, S, A]`` of ``batch`` (a trained batch or a merged study
    shard's): no trainer needed."""
    atomic_write_torch(path, policy_file_state(batch, {"group0": {"q": q}}))


def load_policy_file(spec: str, device=None):
    """``PATH[@RUN]`` (a ``policy.pt`` or a training folder holding one) as a greedy controller, tabular or
    neural (:func:`agents.policy.load_policy`): no trainer is built and no path inside the file is read."""
    from agents.policy import load_policy

    return load_policy(spec, device=device)
