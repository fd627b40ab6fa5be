"""The training layer: between the learners (``agents``) and the entry points (the ``ems`` command, studies,
reproduction, benchmarks). It imports from ``ems``, ``envs`` and ``agents`` and from itself, never from the
rest of ``experiments`` (tested).

One module per job:

* :mod:`~experiments.training.config`: :class:`TrainConfig`, one configuration of the method;
* :mod:`~experiments.training.batch`: :class:`RunBatch`, the per-run tensors of (configuration, seed) pairs;
* :mod:`~experiments.training.trainer`: :class:`Trainer`, the batch engine (fused, general or compiled);
* :mod:`~experiments.training.loop`: :func:`train`, the loop with its run folder, checkpoints and logs;
* :mod:`~experiments.training.checkpoint`, :mod:`~experiments.training.policy_files`: what goes to disk;
* :mod:`~experiments.training.run_folder`: :class:`RunLock`, one job per folder;
* :mod:`~experiments.training.tensorboard_log`, :mod:`~experiments.training.results`: what is reported;
* :mod:`~experiments.training.interrupt`: Ctrl-C at an episode boundary;
* :mod:`~experiments.training.preflight`: the memory estimate checked before any work;
* :mod:`~experiments.training.io`: atomic writes and strict JSON.
"""

from experiments.training.batch import RunBatch
from experiments.training.checkpoint import CHECKPOINT_FORMAT, RNG_SCHEME, save_checkpoint
from experiments.training.config import BATCH_KEYS, DTYPES, ENGINES, MAX_SEED, TrainConfig, config_labels, learner_kind
from experiments.training.loop import train
from experiments.training.policy_files import (learner_weights, load_policy_file, save_ensemble_policy, save_policy,
                                               save_tabular_policy)
from experiments.training.results import EPISODE_KEYS, TrainResult, dump_json, environment_info, summary_lines
from experiments.training.run_folder import RUN_MARKER, RunLock
from experiments.training.tensorboard_log import TensorBoardLog
from experiments.training.trainer import Trainer, frozen_trainer, state_grid, tabular_policy, tractor_params

__all__ = ["BATCH_KEYS", "CHECKPOINT_FORMAT", "DTYPES", "ENGINES", "EPISODE_KEYS", "MAX_SEED", "RNG_SCHEME",
           "RUN_MARKER", "RunBatch", "RunLock", "TensorBoardLog", "TrainConfig", "TrainResult", "Trainer",
           "config_labels", "dump_json", "environment_info", "frozen_trainer", "learner_kind", "learner_weights",
           "load_policy_file", "save_ensemble_policy",
           "save_checkpoint", "save_policy", "save_tabular_policy", "state_grid", "summary_lines", "tabular_policy",
           "tractor_params", "train"]
