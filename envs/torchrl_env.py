"""``SeriesHEVEnv``: the tractor as a natively batched TorchRL environment.

The env is stateless in the TorchRL sense: the per-vehicle state (``soc``, ``cycle_step``,
``cycle_offset``) travels in the tensordict, the cycle and the powertrain tables are fixed buffers. The step
index is ``cycle_step``, not ``step_count``: that key is TorchRL's ``StepCounter``'s, which composes with
this env.
One episode is one pass through the cycle, starting at each vehicle's ``cycle_offset`` and wrapping
around; its end is a *truncation*, never a termination. Partial resets follow the ``"_reset"`` mask.

Keys: ``observation`` = ``[P_dem (kW), SoC]`` of the step about to be taken; ``action`` = index of an EGU
level; ``flow`` = the record of every power flow of the last step (kW), including ``executed_action``,
the level the SoC guard actually ran (what a learner should update).
"""

from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from ems.cycles import Cycle
from ems.params import TractorParams
from envs import checks
from envs.core import CycleStepper, env_params

FLOW_KEYS = ("egu_power_kw", "fuel_power_kw", "engine_loss_kw", "batt_power_kw", "batt_chem_power_kw",
             "batt_loss_kw", "demand_met_kw", "unmet_demand_kw", "egu_surplus_kw")


class SeriesHEVEnv(EnvBase):
    """Batched series-hybrid tractor on one drive cycle.

    Args:
        num_envs: vehicles simulated at once (the batch size).
        cycle: a :class:`~ems.cycles.Cycle`, a built-in name (``tow1``..``tow4``) or a CSV path.
        soc0: initial SoC, a float or a ``[num_envs]`` tensor.
        cycle_offset: step at which each vehicle starts the cycle, an int or a ``[num_envs]`` tensor.
        n_levels: number of EGU levels from 0 to full power (ignored when ``egu_levels`` is given).
        egu_levels: explicit EGU powers (kW) of the actions.
        params: the vehicle's parameters (default: the tractor's).
        vehicle: instead of ``params``, a shipped vehicle's name or a vehicle file's path (:mod:`ems.vehicles`).
        device: torch device of every tensor.
        dtype: float dtype of the physics state (the observation is always float32).

    ``reset(options={"soc0": x, "cycle_offset": k})`` starts the vehicles being reset there instead, for that
    episode, as in the Gymnasium envs; inputs are checked by :mod:`envs.checks`, with their messages.
    """

    batch_locked = True

    def __init__(self, num_envs: int = 1, cycle: Cycle | str = "tow1", soc0=0.5, cycle_offset=0, *,
                 n_levels: int = 11, egu_levels=None, params: TractorParams | None = None, device=None,
                 dtype=torch.float32, vehicle=None):
        params = env_params(params, vehicle)
        num_envs = checks.num_envs(num_envs)
        super().__init__(device=device or "cpu", batch_size=torch.Size([num_envs]))
        self.stepper = CycleStepper(cycle, params, n_levels=n_levels, egu_levels=egu_levels, device=self.device,
                                    dtype=dtype)
        self.cycle = self.stepper.cycle
        self.params = params
        self.state_dtype = dtype
        self.powertrain = self.stepper.powertrain
        self.cycle_steps = self.stepper.cycle_steps
        self.egu_levels_kw = self.stepper.egu_levels_kw
        self.set_initial_conditions(soc0, cycle_offset)
        self.episode_soc0 = self.soc0.clone()  # each vehicle's SoC at its episode's start: the reward's reference
        self._make_spec()

    @property
    def num_envs(self) -> int:
        return self.batch_size[0]

    @property
    def n_actions(self) -> int:
        return self.egu_levels_kw.numel()

    def set_initial_conditions(self, soc0=None, cycle_offset=None) -> None:
        """Initial SoC and cycle offset used by the next resets (per env or broadcast)."""
        if soc0 is not None:
            self.soc0 = self._soc0_tensor(soc0)
        if cycle_offset is not None:
            self.cycle_offset = self._offset_tensor(cycle_offset)

    def _soc0_tensor(self, soc0) -> torch.Tensor:
        return torch.as_tensor(checks.soc0_values(soc0, self.num_envs), dtype=self.state_dtype, device=self.device)

    def _offset_tensor(self, cycle_offset) -> torch.Tensor:
        off = torch.as_tensor(self.stepper.require_start(checks.offset_values(cycle_offset, self.num_envs)),
                              device=self.device)
        return off % self.cycle_steps

    def _make_spec(self) -> None:
        b = self.batch_size
        max_kw = self.params.supervisor.max_demand_kw
        flow = Composite(
            {k: Unbounded(shape=(*b, 1), dtype=self.state_dtype, device=self.device) for k in FLOW_KEYS},
            executed_action=Categorical(self.n_actions, shape=b, dtype=torch.long, device=self.device),
            guard_active=Categorical(2, shape=(*b, 1), dtype=torch.bool, device=self.device),
            shape=b, device=self.device,
        )
        self.observation_spec = Composite(
            observation=Bounded(
                low=torch.tensor([0.0, 0.0], device=self.device).expand(*b, 2),
                high=torch.tensor([max_kw, 1.0], device=self.device).expand(*b, 2),
                shape=(*b, 2), dtype=torch.float32, device=self.device,
            ),
            soc=Bounded(0.0, 1.0, shape=(*b, 1), dtype=self.state_dtype, device=self.device),
            cycle_step=Bounded(0, self.cycle_steps, shape=(*b, 1), dtype=torch.long, device=self.device),
            cycle_offset=Bounded(0, self.cycle_steps - 1, shape=(*b, 1), dtype=torch.long, device=self.device),
            flow=flow,
            shape=b, device=self.device,
        )
        self.state_spec = Composite(
            soc=self.observation_spec["soc"].clone(),
            cycle_step=self.observation_spec["cycle_step"].clone(),
            cycle_offset=self.observation_spec["cycle_offset"].clone(),
            shape=b, device=self.device,
        )
        self.action_spec = Categorical(self.n_actions, shape=b, dtype=torch.long, device=self.device)
        self.reward_spec = Unbounded(shape=(*b, 1), dtype=torch.float32, device=self.device)
        flag = Categorical(2, shape=(*b, 1), dtype=torch.bool, device=self.device)
        self.done_spec = Composite(done=flag.clone(), terminated=flag.clone(), truncated=flag.clone(), shape=b,
                                   device=self.device)

    def _observation(self, soc, cycle_step, cycle_offset):
        p_dem = self.stepper.demand(cycle_step.squeeze(-1), cycle_offset.squeeze(-1))
        return torch.stack([p_dem.float(), soc.squeeze(-1).float()], dim=-1)

    def _reset(self, tensordict: TensorDictBase | None, options=None, **kwargs) -> TensorDictBase:
        b = self.batch_size
        options = checks.reset_options(options)
        start = self._soc0_tensor(options["soc0"]) if "soc0" in options else self.soc0
        soc = start.unsqueeze(-1)
        cycle_step = torch.zeros((*b, 1), dtype=torch.long, device=self.device)
        offset = (self._offset_tensor(options["cycle_offset"]) if "cycle_offset" in options
                  else self.cycle_offset).unsqueeze(-1)
        mask = tensordict.get("_reset", None) if tensordict is not None else None
        self.episode_soc0 = start.clone() if mask is None else torch.where(mask.reshape(b), start, self.episode_soc0)
        if mask is not None and "soc" in tensordict.keys():
            mask = mask.reshape(*b, 1)
            soc = torch.where(mask, soc, tensordict["soc"])
            cycle_step = torch.where(mask, cycle_step, tensordict["cycle_step"])
            offset = torch.where(mask, offset, tensordict["cycle_offset"])
        zeros = torch.zeros((*b, 1), dtype=self.state_dtype, device=self.device)
        flow = {k: zeros.clone() for k in FLOW_KEYS}
        flow["executed_action"] = torch.zeros(b, dtype=torch.long, device=self.device)
        flow["guard_active"] = torch.zeros((*b, 1), dtype=torch.bool, device=self.device)
        done = torch.zeros((*b, 1), dtype=torch.bool, device=self.device)
        return self._state_td(soc, cycle_step, offset, flow, done)

    def _state_td(self, soc, cycle_step, offset, flow: dict, truncated, reward=None) -> TensorDict:
        b = self.batch_size
        out = {
            "observation": self._observation(soc, cycle_step, offset),
            "soc": soc,
            "cycle_step": cycle_step,
            "cycle_offset": offset,
            "flow": TensorDict(flow, batch_size=b, device=self.device),
            "done": truncated,
            "terminated": torch.zeros_like(truncated),
            "truncated": truncated.clone(),
        }
        if reward is not None:
            out["reward"] = reward
        return TensorDict(out, batch_size=b, device=self.device)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        b = self.batch_size
        action = checks.action_tensor(tensordict["action"], self.n_actions).reshape(b)
        soc = tensordict["soc"].reshape(b)
        cycle_step = tensordict["cycle_step"]
        offset = tensordict["cycle_offset"]
        p_dem = self.stepper.demand(cycle_step.reshape(b), offset.reshape(b))
        ref = (self.stepper.soc_reference(self.episode_soc0, self.stepper.progress_at(cycle_step.reshape(b),
                                                                                     offset.reshape(b)))
               if self.stepper.priced else None)
        flow, reward, executed = self.stepper.transition(soc, p_dem, action, ref)
        next_count = cycle_step + 1
        soc_next = flow.soc_next.unsqueeze(-1)
        truncated = next_count >= self.cycle_steps
        record = {k: getattr(flow, k).unsqueeze(-1) for k in FLOW_KEYS}
        record["executed_action"] = executed
        record["guard_active"] = flow.guard_active.unsqueeze(-1)
        return self._state_td(soc_next, next_count, offset, record, truncated, reward.float().unsqueeze(-1))

    def _set_seed(self, seed: int | None) -> None:
        # The environment is deterministic: all randomness belongs to the learners (agents/).
        return None
