"""``ems/SeriesHEV-v0``: one tractor as a Gymnasium environment (``Discrete`` EGU levels)."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import torch

import ems.cycles
from ems.cycles import Cycle
from ems.params import TractorParams
from ems.physics import Powertrain
from envs.spaces import egu_levels_kw

GYM_ID = "ems/SeriesHEV-v0"


class SeriesHEVGymEnv(gym.Env):
    """One vehicle on one cycle. ``reset(options={"soc0": x, "cycle_offset": k})`` overrides the defaults.

    Observation ``[P_dem (kW), SoC]`` (float32); reward the SPEC merit function; ``truncated`` at the
    cycle's end; ``info`` carries the step's power flows (kW).
    """

    metadata = {"render_modes": []}

    def __init__(self, cycle: Cycle | str = "tow1", soc0: float = 0.5, cycle_offset: int = 0, n_levels: int = 11,
                 params: TractorParams = TractorParams()):
        self.cycle = cycle if isinstance(cycle, Cycle) else ems.cycles.load(cycle)
        self.params = params
        self.powertrain = Powertrain(params, dtype=torch.float64)
        self.demand_kw = self.cycle.demand_tensor(dtype=torch.float64)
        self.levels_kw = egu_levels_kw(n_levels, params.egu.max_power_kw, dtype=torch.float64)
        self.default_soc0 = float(soc0)
        self.default_offset = int(cycle_offset)
        high = np.array([params.supervisor.max_demand_kw, 1.0], dtype=np.float32)
        self.observation_space = gym.spaces.Box(low=np.zeros(2, dtype=np.float32), high=high, dtype=np.float32)
        self.action_space = gym.spaces.Discrete(n_levels)
        self._soc = torch.tensor([self.default_soc0], dtype=torch.float64)
        self._k = 0
        self._offset = self.default_offset

    def _index(self) -> int:
        return (self._offset + self._k) % len(self.cycle)

    def _obs(self) -> np.ndarray:
        return np.array([float(self.demand_kw[self._index()]), float(self._soc[0])], dtype=np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        options = options or {}
        self._soc = torch.tensor([float(options.get("soc0", self.default_soc0))], dtype=torch.float64)
        self._offset = int(options.get("cycle_offset", self.default_offset)) % len(self.cycle)
        self._k = 0
        return self._obs(), {}

    def step(self, action):
        a = int(action)
        if not self.action_space.contains(a):
            raise ValueError(f"action {action!r} is not in {self.action_space}")
        soc = self._soc
        p_dem = self.demand_kw[self._index()].reshape(1)
        flow = self.powertrain.step(soc, p_dem, self.levels_kw[a].reshape(1))
        reward = float(self.powertrain.reward(soc, flow)[0])
        self._soc = flow.soc_next
        self._k += 1
        truncated = self._k >= len(self.cycle)
        info = {k: float(v[0]) for k, v in flow._asdict().items() if v.dtype != torch.bool}
        info["guard_active"] = bool(flow.guard_active[0])
        return self._obs(), reward, False, truncated, info
