"""``ems/SeriesHEV-v0``: one tractor as a Gymnasium environment (``Discrete`` EGU levels)."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import torch

from ems.cycles import Cycle
from ems.params import TractorParams
from envs import checks
from envs.core import CycleStepper, env_params
from envs.gym_registration import GYM_ID


class SeriesHEVGymEnv(gym.Env):
    """One vehicle on one cycle. ``reset(options={"soc0": x, "cycle_offset": k})`` overrides the defaults.

    Observation ``[P_dem (kW), SoC]`` (float32); reward the SPEC merit function; ``truncated`` at the
    cycle's end; ``info`` carries the step's power flows (kW). Inputs are checked by :mod:`envs.checks`.
    """

    metadata = {"render_modes": []}

    def __init__(self, cycle: Cycle | str = "tow1", soc0: float = 0.5, cycle_offset: int = 0, n_levels: int = 11,
                 params: TractorParams | None = None, *, vehicle=None):
        params = env_params(params, vehicle)
        self.stepper = CycleStepper(cycle, params, n_levels=n_levels, dtype=torch.float64)
        self.cycle = self.stepper.cycle
        self.params = params
        self.demand_kw = self.stepper.demand_kw
        self.default_soc0 = float(checks.soc0_values(soc0)[0])
        self.default_offset = int(self.stepper.require_start(checks.offset_values(cycle_offset))[0])
        high = np.array([params.supervisor.max_demand_kw, 1.0], dtype=np.float32)
        self.observation_space = gym.spaces.Box(low=np.zeros(2, dtype=np.float32), high=high, dtype=np.float32)
        self.action_space = gym.spaces.Discrete(n_levels)
        self._soc = torch.tensor([self.default_soc0], dtype=torch.float64)
        self._soc0 = self._soc.clone()
        self._k = 0
        self._offset = self.default_offset

    def _index(self) -> int:
        return (self._offset + self._k) % len(self.cycle)

    def _obs(self) -> np.ndarray:
        return np.array([float(self.demand_kw[self._index()]), float(self._soc[0])], dtype=np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        options = checks.reset_options(options)
        soc0 = checks.soc0_values(options["soc0"])[0] if "soc0" in options else self.default_soc0
        offset = (self.stepper.require_start(checks.offset_values(options["cycle_offset"]))[0]
                  if "cycle_offset" in options else self.default_offset)
        self._soc = torch.tensor([float(soc0)], dtype=torch.float64)
        self._soc0 = self._soc.clone()  # the start of the priced reward's SoC reference
        self._offset = int(offset) % len(self.cycle)
        self._k = 0
        return self._obs(), {}

    def step(self, action):
        a = checks.action_index(action, int(self.action_space.n))
        soc = self._soc
        p_dem = self.demand_kw[self._index()].reshape(1)
        ref = (self.stepper.soc_reference(self._soc0, self.stepper.progress_at(self._k, self._offset))
               if self.stepper.priced else None)
        flow, reward, executed = self.stepper.transition(soc, p_dem, torch.tensor([a]), ref)
        reward = float(reward[0])
        self._soc = flow.soc_next
        self._k += 1
        truncated = self._k >= len(self.cycle)
        info = {k: float(v[0]) for k, v in flow._asdict().items()
                if v is not None and v.dtype != torch.bool and not k.endswith("_mask")}
        info["guard_active"] = bool(flow.guard_active[0])
        info["executed_action"] = int(executed[0])
        return self._obs(), reward, False, truncated, info
