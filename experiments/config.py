"""The old home of the training configuration, kept so that scripts importing ``experiments.config`` keep
working. :class:`TrainConfig` lives in :mod:`experiments.training.config`, :class:`RunBatch` in
:mod:`experiments.training.batch`."""

from experiments.training.batch import RunBatch  # noqa: F401
from experiments.training.config import *  # noqa: F401,F403
from experiments.training.config import BATCH_KEYS, DTYPES, ENGINES, MAX_SEED, REWARD_FIELDS  # noqa: F401
