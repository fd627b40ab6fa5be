"""``ems/SeriesHEV-v0`` as a Gymnasium vector env: ``num_envs`` tractors stepped by one batched transition.

``gym.make_vec("ems/SeriesHEV-v0", num_envs=64, vectorization_mode="vector_entry_point")`` builds it. Each
sub-environment is the single env of :mod:`envs.gym_env` (same observation, reward, truncation at the cycle's
end and info keys) and gives the same numbers (tested against Gymnasium's ``SyncVectorEnv`` of it); the
physics runs once per step for all of them, in float64 like the single env.

Autoreset is Gymnasium 1.x's default, ``AutoresetMode.NEXT_STEP``: the step after a sub-environment's
episode ends resets it, ignores its action and returns its first observation with reward 0 and no
termination or truncation.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import torch
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from ems.cycles import Cycle
from ems.params import TractorParams
from envs import checks
from envs.core import CycleStepper, env_params


class SeriesHEVVectorEnv(VectorEnv):
    """``num_envs`` vehicles on one cycle. ``reset(options={"soc0": x, "cycle_offset": k})`` takes a number or
    one value per vehicle; ``options["reset_mask"]`` (bool ``[num_envs]``) resets only those vehicles. Inputs are
    checked by :mod:`envs.checks`, as in the single env."""

    metadata = {"render_modes": [], "autoreset_mode": AutoresetMode.NEXT_STEP}

    def __init__(self, num_envs: int = 1, cycle: Cycle | str = "tow1", soc0: float = 0.5, cycle_offset: int = 0,
                 n_levels: int = 11, params: TractorParams | None = None, max_episode_steps: int | None = None, *,
                 vehicle=None):
        params = env_params(params, vehicle)
        self.num_envs = n = checks.num_envs(num_envs)
        self.stepper = CycleStepper(cycle, params, n_levels=n_levels, dtype=torch.float64)
        self.cycle = self.stepper.cycle
        self.params = params
        self.episode_steps = len(self.cycle) if max_episode_steps is None else min(int(max_episode_steps),
                                                                                     len(self.cycle))
        high = np.array([params.supervisor.max_demand_kw, 1.0], dtype=np.float32)
        self.single_observation_space = gym.spaces.Box(low=np.zeros(2, dtype=np.float32), high=high,
                                                       dtype=np.float32)
        self.single_action_space = gym.spaces.Discrete(n_levels)
        self.observation_space = batch_space(self.single_observation_space, n)
        self.action_space = batch_space(self.single_action_space, n)
        self.default_soc0 = torch.from_numpy(checks.soc0_values(soc0, n))
        self.default_offset = torch.from_numpy(self.stepper.require_start(checks.offset_values(cycle_offset, n)))
        self._soc = self.default_soc0.clone()
        self._soc0 = self._soc.clone()
        self._offset = self.default_offset % len(self.cycle)
        self._k = torch.zeros(n, dtype=torch.long)
        self._autoreset = np.zeros(n, dtype=bool)
        self._demand = self.stepper.demand(self._k, self._offset)
        self._n = n_levels
        # the power-flow fields of a step (one probe step of one vehicle), split by dtype for the info
        probe = self.stepper.transition(self._soc[:1], self.stepper.demand_kw[:1], torch.zeros(1, dtype=torch.long),
                                        self._soc[:1] if self.stepper.priced else None)
        names = [k for k, v in probe.flow._asdict().items() if v is not None and not k.endswith("_mask")]
        self._bool_keys = tuple(k for k in names if getattr(probe.flow, k).dtype == torch.bool)
        self._float_keys = tuple(k for k in names if k not in self._bool_keys)

    def _obs(self) -> np.ndarray:
        self._demand = self.stepper.demand(self._k, self._offset)  # this step's demand, kept for step()
        return torch.stack((self._demand, self._soc), dim=-1).to(torch.float32).numpy()

    def _reset_where(self, mask: torch.Tensor, options: dict) -> None:
        n = self.num_envs
        soc0 = torch.from_numpy(checks.soc0_values(options["soc0"], n)) if "soc0" in options else self.default_soc0
        offset = (torch.from_numpy(self.stepper.require_start(checks.offset_values(options["cycle_offset"], n)))
                  if "cycle_offset" in options else self.default_offset) % len(self.cycle)
        self._soc = torch.where(mask, soc0, self._soc)
        self._soc0 = torch.where(mask, soc0, self._soc0)  # the start of the priced reward's SoC reference
        self._offset = torch.where(mask, offset, self._offset)
        self._k = torch.where(mask, torch.zeros_like(self._k), self._k)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        options = checks.reset_options(options, (*checks.RESET_OPTIONS, "reset_mask"))
        mask = options.pop("reset_mask", None)
        mask = (torch.ones(self.num_envs, dtype=torch.bool) if mask is None
                else torch.from_numpy(checks.mask_values(mask, self.num_envs)))
        self._reset_where(mask, options)
        self._autoreset[mask.numpy()] = False
        return self._obs(), {}

    def step(self, actions):
        action = torch.from_numpy(checks.action_indices(actions, self._n, self.num_envs))
        resetting = self._autoreset
        stepping = torch.from_numpy(~resetting)
        p_dem = self._demand
        ref = (self.stepper.soc_reference(self._soc0, self.stepper.progress_at(self._k, self._offset))
               if self.stepper.priced else None)
        flow, reward, executed = self.stepper.transition(self._soc, p_dem, action, ref)
        any_reset = bool(resetting.any())
        if any_reset:  # vehicles whose episode ended on the last step reset now, ignoring their action
            self._soc = torch.where(stepping, flow.soc_next, self._soc)
            self._k = self._k + stepping.long()
            self._reset_where(~stepping, {})
        else:
            self._soc = flow.soc_next
            self._k = self._k + 1
        truncated = ((self._k >= self.episode_steps) & stepping).numpy()
        # the single env's info keys as arrays, each with its Gymnasium mask of the vehicles that stepped
        floats = torch.stack([getattr(flow, k) for k in self._float_keys] + [reward, executed.double()]).numpy()
        bools = torch.stack([getattr(flow, k) for k in self._bool_keys]).numpy()
        if any_reset:
            floats = np.where(~resetting, floats, 0.0)
            bools = bools & ~resetting
        mask = ~resetting
        info: dict = {}
        for k, row in zip(self._float_keys, floats):
            info[k], info[f"_{k}"] = row, mask
        for k, row in zip(self._bool_keys, bools):
            info[k], info[f"_{k}"] = row, mask
        info["executed_action"], info["_executed_action"] = floats[-1].astype(np.int64), mask
        self._autoreset = truncated.copy()
        return self._obs(), floats[-2].copy(), np.zeros(self.num_envs, dtype=bool), truncated, info
