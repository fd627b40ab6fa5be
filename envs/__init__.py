"""Reinforcement-learning environments over the ``ems`` physics.

The Gymnasium id ``ems/SeriesHEV-v0`` is registered as soon as Gymnasium is imported, with no import of
this package (``envs.gym_registration``; the install's ``ems_gym.pth``), and again on import of this package;
the batched vector env is its ``vector_entry_point``
(``gym.make_vec(..., vectorization_mode="vector_entry_point")``). The TorchRL env
and transform load on first use (``envs.SeriesHEVEnv``), so that the trainers, which need only the state
grid and the stepper, do not pay TorchRL's import time (about 4 s here).
"""

from envs import gym_registration
from envs.gym_env import GYM_ID, SeriesHEVGymEnv
from envs.gym_vector import SeriesHEVVectorEnv
from envs.spaces import StateGrid, egu_levels_kw

gym_registration.register()

_LAZY = {"SeriesHEVEnv": "envs.torchrl_env", "TabularStateTransform": "envs.transforms"}


def __getattr__(name: str):
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'envs' has no attribute {name!r}")


__all__ = ["GYM_ID", "SeriesHEVEnv", "SeriesHEVGymEnv", "SeriesHEVVectorEnv", "StateGrid", "TabularStateTransform",
           "egu_levels_kw"]
