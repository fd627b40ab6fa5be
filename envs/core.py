"""The functional core shared by the TorchRL env, the Gymnasium env and the trainers.

``CycleStepper`` holds one cycle and the powertrain as tensors; ``transition`` is pure: state and action
tensors in, the step's power flow, reward and executed action out. The wrappers add only bookkeeping,
so every path through the project runs the same physics.
"""

from __future__ import annotations

from typing import NamedTuple

import torch
from torch import Tensor

import ems.cycles
from ems.cycles import Cycle
from ems.errors import InputError
from ems.params import TractorParams
from ems.physics import PowerFlow, Powertrain, lookup
from envs.spaces import egu_levels_kw


def env_params(params: TractorParams | None = None, vehicle=None) -> TractorParams:
    """An env's parameters: ``params``, or the vehicle ``vehicle`` (a shipped name or a vehicle file's path,
    :func:`ems.vehicles.load`), or the default tractor; giving both is refused."""
    if vehicle is None:
        return TractorParams() if params is None else params
    if params is not None:
        raise InputError("give params or vehicle, not both (a vehicle file holds every parameter)", field="vehicle")
    import ems.vehicles

    return ems.vehicles.load(vehicle)[0]


def cycle_tensors(cycle: Cycle, params: TractorParams, device=None, dtype=torch.float32) -> tuple[Tensor, Tensor]:
    """A cycle's demand (kW) and progress (the SoC reference's clock: the fraction done at the start of each step),
    both ``[T]``, as :class:`CycleStepper` holds them."""
    demand = cycle.demand_tensor(device=device, dtype=dtype)
    return demand, torch.as_tensor(cycle.reference_progress(params.reward, params), device=device, dtype=dtype)


class CycleStack(NamedTuple):
    """``K`` cycles end to end, as the engines read them when the runs of a batch drive different cycles: cycle
    ``k`` is ``demand_kw[start[k]:start[k + 1]]``, with its own progress beside it."""

    demand_kw: Tensor  # [C]
    progress: Tensor  # [C]
    start: Tensor  # [K + 1] int64, start[0] = 0 and start[K] = C

    @classmethod
    def of(cls, pairs: list[tuple[Tensor, Tensor]]) -> "CycleStack":
        """The stack of (demand, progress) pairs (:func:`cycle_tensors`), in order."""
        lengths = [int(d.numel()) for d, _ in pairs]
        start = torch.tensor([0, *lengths], dtype=torch.int64).cumsum(0)
        return cls(torch.cat([d for d, _ in pairs]), torch.cat([p for _, p in pairs]), start)

    @property
    def steps(self) -> Tensor:
        """``[K]`` each cycle's steps."""
        return self.start[1:] - self.start[:-1]


class EpisodeCycles(NamedTuple):
    """The cycles of some episodes of a batch: a :class:`CycleStack` and the cycle each run drives in each."""

    stack: CycleStack
    of: Tensor  # [E, R] int64: index into the stack


class Transition(NamedTuple):
    flow: PowerFlow
    reward: Tensor  # [B], dtype of the physics
    executed_action: Tensor  # [B] int64: the level the SoC guard really ran


class CycleStepper:
    """One drive cycle, the EGU levels and the powertrain on one device and dtype."""

    def __init__(self, cycle: Cycle | str = "tow1", params: TractorParams = TractorParams(), *, n_levels: int = 11,
                 egu_levels=None, device=None, dtype=torch.float32):
        # a named cycle's demand comes from this run's vehicle (its chassis, motor and demand cap)
        self.cycle = cycle if isinstance(cycle, Cycle) else ems.cycles.load(cycle, vehicle=params)
        self.params = params
        self.device = torch.device(device) if device is not None else torch.device("cpu")
        self.dtype = dtype
        self.powertrain = Powertrain(params, device=self.device, dtype=dtype)
        # the demand and the fraction of the cycle done at the start of each step (the SoC reference's clock), [T]
        self.demand_kw, self.progress = cycle_tensors(self.cycle, params, device=self.device, dtype=dtype)
        self.cycle_steps = len(self.cycle)
        if egu_levels is None:
            levels = egu_levels_kw(n_levels, params.egu.max_power_kw, device=self.device, dtype=dtype)
        else:
            levels = torch.as_tensor(egu_levels, device=self.device, dtype=dtype).reshape(-1)
        if levels.numel() < 2 or bool((levels < 0).any()) or bool((levels > params.egu.max_power_kw).any()):
            raise InputError(f"EGU levels must be >= 2 values in [0, {params.egu.max_power_kw:g}] kW",
                             field="egu_levels")
        if bool((levels[1:] <= levels[:-1]).any()):
            raise InputError("EGU levels must be strictly increasing", field="egu_levels")
        self.egu_levels_kw = levels
        self.guard_action = int((levels - params.supervisor.guard_power_kw).abs().argmin())

    @property
    def n_actions(self) -> int:
        return self.egu_levels_kw.numel()

    def demand(self, step_count: Tensor | int, cycle_offset: Tensor | int = 0) -> Tensor:
        """Demand (kW) of the step ``step_count`` of an episode that started at ``cycle_offset``."""
        idx = torch.as_tensor(cycle_offset, device=self.device) + step_count
        return self.demand_kw[torch.as_tensor(idx, device=self.device).remainder(self.cycle_steps)]

    @property
    def priced(self) -> bool:
        """Whether the reward needs a SoC reference (the equivalent-fuel mode)."""
        return self.params.reward.priced

    def progress_at(self, step_count: Tensor | int, cycle_offset: Tensor | int = 0) -> Tensor:
        """Fraction of the cycle done since the episode's start (at ``cycle_offset``), at its step
        ``step_count``; the cycle's own :attr:`progress` for an episode that starts at step 0."""
        off = torch.as_tensor(cycle_offset, device=self.device)
        idx = (off + step_count).remainder(self.cycle_steps) if isinstance(step_count, Tensor) else \
            (off + step_count) % self.cycle_steps
        now = self.progress[idx]
        if isinstance(cycle_offset, int) and cycle_offset == 0:
            return now
        if self.params.reward.progress_axis == "budget":  # no offset but 0 gets here (require_start)
            return now
        return (now - self.progress[off]).remainder(1.0)

    def require_start(self, cycle_offset):
        """``cycle_offset`` (an int, array or tensor of them), refused where the reward's SoC reference cannot start
        an episode there: the budget reference's clock is the demand expected from the cycle's start on."""
        if self.priced and self.params.reward.progress_axis == "budget" and bool(
                (torch.as_tensor(cycle_offset) % self.cycle_steps != 0).any()):
            raise InputError("the budget SoC reference needs episodes that start at the cycle's start (offset 0)",
                             field="cycle_offset")
        return cycle_offset

    def soc_reference(self, soc0: Tensor, progress: Tensor) -> Tensor | None:
        """The reward's SoC reference (:meth:`ems.physics.Powertrain.soc_reference`); ``None`` under the paper's
        reward, which needs none."""
        return self.powertrain.soc_reference(soc0, progress) if self.priced else None

    def compile(self) -> None:
        """Run :meth:`transition` through ``torch.compile``: its ~90 element-wise ops become a few fused loops.

        On the CPU inductor keeps the float operations as written (no fused multiply-adds, no reciprocal
        for a division), so the results are the same bit for bit (tested with the pinned torch). On CUDA,
        Triton fuses multiply-adds, so compiled results there agree to float tolerance only."""
        self.transition = torch.compile(self.transition, dynamic=False)

    def transition(self, soc: Tensor, power_demand_kw: Tensor, action: Tensor,
                   soc_reference: Tensor | None = None) -> Transition:
        """One step of every vehicle; ``soc_reference`` (:meth:`soc_reference`) is needed by the priced reward
        only, and carries the cycle's progress into it."""
        flow = self.powertrain.step(soc, power_demand_kw, lookup(self.egu_levels_kw, action))
        reward = self.powertrain.reward(soc, flow, soc_reference)
        # the guard's level where it ran, else the action: integer arithmetic, exact, cheaper than torch.where
        guard = flow.guard_mask.to(action.dtype)
        executed = (self.guard_action - action).mul_(guard).add_(action)
        return Transition(flow=flow, reward=reward, executed_action=executed)
