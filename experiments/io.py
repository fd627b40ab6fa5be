"""The old home of atomic writes and strict JSON, kept for old imports: see :mod:`experiments.training.io`."""

from experiments.training.io import *  # noqa: F401,F403
from experiments.training.io import dumps  # noqa: F401
