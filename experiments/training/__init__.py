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

The names below are imported on first use, so that reading :mod:`~experiments.training.config` (the command
line's parser does, for ``ems train``'s flags) loads neither torch nor the learners.
"""

_LAZY = {
    "RunBatch": "batch",
    **dict.fromkeys(("CHECKPOINT_FORMAT", "RNG_SCHEME", "save_checkpoint"), "checkpoint"),
    **dict.fromkeys(("BATCH_KEYS", "DTYPES", "ENGINES", "MAX_SEED", "TrainConfig", "config_labels"),
                    "config"),
    "train": "loop",
    **dict.fromkeys(("load_policy_file", "save_ensemble_policy", "save_policy", "save_tabular_policy"),
                    "policy_files"),
    **dict.fromkeys(("EPISODE_KEYS", "TrainResult", "dump_json", "environment_info", "summary_lines"), "results"),
    **dict.fromkeys(("RUN_MARKER", "RunLock"), "run_folder"),
    "TensorBoardLog": "tensorboard_log",
    **dict.fromkeys(("Trainer", "frozen_greedy", "frozen_trainer", "learner_weights", "state_grid",
                     "tabular_policy", "tractor_params"), "trainer"),
}

__all__ = ["BATCH_KEYS", "CHECKPOINT_FORMAT", "DTYPES", "ENGINES", "EPISODE_KEYS", "MAX_SEED", "RNG_SCHEME",
           "RUN_MARKER", "RunBatch", "RunLock", "TensorBoardLog", "TrainConfig", "TrainResult", "Trainer",
           "config_labels", "dump_json", "environment_info", "frozen_greedy", "frozen_trainer", "learner_weights",
           "load_policy_file", "save_ensemble_policy",
           "save_checkpoint", "save_policy", "save_tabular_policy", "state_grid", "summary_lines", "tabular_policy",
           "tractor_params", "train"]


def __getattr__(name: str):
    if name in _LAZY:
        import importlib

        value = getattr(importlib.import_module(f"{__name__}.{_LAZY[name]}"), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__():
    return sorted(set(globals()) | set(__all__))
