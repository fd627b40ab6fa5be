"""Reinforcement-learning environments over the ``ems`` physics.

Importing this package registers the Gymnasium id ``ems/SeriesHEV-v0``.
"""

import gymnasium as gym

from envs.gym_env import GYM_ID, SeriesHEVGymEnv
from envs.spaces import StateGrid, egu_levels_kw
from envs.torchrl_env import SeriesHEVEnv
from envs.transforms import TabularStateTransform

if GYM_ID not in gym.registry:
    gym.register(id=GYM_ID, entry_point="envs.gym_env:SeriesHEVGymEnv")

__all__ = ["GYM_ID", "SeriesHEVEnv", "SeriesHEVGymEnv", "StateGrid", "TabularStateTransform", "egu_levels_kw"]
