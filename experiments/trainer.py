"""The old home of the training engine, kept so that scripts importing ``experiments.trainer`` keep working.

Everything here now lives in :mod:`experiments.training` (one module per job); import from there.
"""

from experiments.training import *  # noqa: F401,F403
from experiments.training import __all__  # noqa: F401
