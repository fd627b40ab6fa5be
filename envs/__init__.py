"""Reinforcement-learning environments over the ``ems`` physics.

Importing this package registers the Gymnasium id ``ems/SeriesHEV-v0``, with the batched vector env as its
``vector_entry_point`` (``gym.make_vec(..., vectorization_mode="vector_entry_point")``).
"""

import gymnasium as gym

from envs.gym_env import GYM_ID, SeriesHEVGymEnv
from envs.gym_vector import SeriesHEVVectorEnv
from envs.spaces import StateGrid, egu_levels_kw
from envs.torchrl_env import SeriesHEVEnv
from envs.transforms import TabularStateTransform

if GYM_ID not in gym.registry:
    gym.register(id=GYM_ID, entry_point="envs.gym_env:SeriesHEVGymEnv",
                 vector_entry_point="envs.gym_vector:SeriesHEVVectorEnv")

__all__ = ["GYM_ID", "SeriesHEVEnv", "SeriesHEVGymEnv", "SeriesHEVVectorEnv", "StateGrid", "TabularStateTransform",
           "egu_levels_kw"]
