"""The one controller interface, and the rule-based controllers.

A controller maps a batch of vehicle states to a batch of EGU power commands (kW). Rules, the DP policy,
tabular and neural learners all implement it, so every comparison runs through the same step function.
The SoC guard is not the controller's business: the powertrain applies it to whatever is commanded.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, NamedTuple, Protocol, runtime_checkable

import torch
from torch import Tensor

from ems.errors import InputError
from ems.params import EGUParams


@dataclass(frozen=True)
class ControlInput:
    """What a controller sees at one step, one entry per vehicle."""

    power_demand_kw: Tensor  # [B]
    soc: Tensor  # [B]
    step: Tensor  # [B] int64, index of the step within the cycle
    progress: Tensor | None = None  # [] or [B]: fraction of the cycle done (time, or distance: see Cycle.progress)
    soc_reference: Tensor | None = None  # [B]: the SoC reference trajectory at this step (Powertrain.soc_reference)


@runtime_checkable
class Controller(Protocol):
    """Batch of states in, batch of EGU powers out."""

    name: str

    def reset(self, batch_size: int, device=None, dtype=torch.float32) -> None:
        """Forget any internal state before a new batch of episodes."""

    def __call__(self, obs: ControlInput) -> Tensor:
        """EGU power command (kW) per vehicle, shape ``[B]``."""


class ScalarTwin(NamedTuple):
    """A controller's decision as the scalar simulator (:mod:`ems.simulate_scalar`) compiles it: its ``kind``, its
    parameters (one row for every vehicle, or a ``[B, P]`` tensor, one row each), the EGU levels (kW) it picks
    from (ECMS, DP), the tractor parameters its own evaluations assume (ECMS, DP: the twin runs only when they
    are the simulation's) and the object a replay reads (the DP result)."""

    kind: str
    params: tuple[float, ...] | Tensor = ()
    levels_kw: Tensor | None = None
    tractor: Any = None
    source: Any = None


def plain(controller, cls) -> bool:
    """Whether ``controller`` decides as ``cls`` does (a subclass that overrides ``__call__`` has no twin)."""
    return type(controller).__call__ is cls.__call__


class ConstantController:
    """The EGU held at a fixed power (kW); 0 means engine off."""

    def __init__(self, egu_power_kw: float):
        self.egu_power_kw = float(egu_power_kw)
        self.name = f"constant:{self.egu_power_kw:g}"

    def reset(self, batch_size: int, device=None, dtype=torch.float32) -> None:
        pass

    def __call__(self, obs: ControlInput) -> Tensor:
        return torch.full_like(obs.soc, self.egu_power_kw)

    def scalar_twin(self) -> ScalarTwin | None:
        return ScalarTwin("constant", (self.egu_power_kw,)) if plain(self, ConstantController) else None


class ThermostatController:
    """Engine on at ``on_power_kw`` below ``soc_low``, off above ``soc_high``, unchanged in between."""

    def __init__(self, soc_low: float = 0.30, soc_high: float = 0.34, on_power_kw: float = EGUParams().max_power_kw):
        if not 0.0 <= soc_low < soc_high <= 1.0:
            raise InputError(f"thermostat needs 0 <= low < high <= 1, got low={soc_low:g}, high={soc_high:g}",
                             field="thermostat")
        self.soc_low, self.soc_high, self.on_power_kw = soc_low, soc_high, on_power_kw
        self.name = f"thermostat:{soc_low:g},{soc_high:g}"
        self._engine_on: Tensor | None = None

    def reset(self, batch_size: int, device=None, dtype=torch.float32) -> None:
        self._engine_on = None

    def __call__(self, obs: ControlInput) -> Tensor:
        on = self._engine_on if self._engine_on is not None else torch.zeros_like(obs.soc, dtype=torch.bool)
        on = torch.where(obs.soc < self.soc_low, torch.ones_like(on), on)
        on = torch.where(obs.soc > self.soc_high, torch.zeros_like(on), on)
        self._engine_on = on
        return torch.where(on, torch.full_like(obs.soc, self.on_power_kw), torch.zeros_like(obs.soc))

    def scalar_twin(self) -> ScalarTwin | None:
        if not plain(self, ThermostatController):
            return None
        return ScalarTwin("thermostat", (self.soc_low, self.soc_high, self.on_power_kw))


class PowerFollowerController:
    """The EGU follows the demand while it is on: ``clamp(P_dem + charge_kw, min_kw, max_kw)``.

    It switches on below ``soc_low`` or when the demand exceeds ``demand_on_kw``, and off above ``soc_high``
    (when the demand is below ``demand_on_kw``). The classic rule of series-hybrid buses and tractors.
    """

    def __init__(self, soc_low: float = 0.30, soc_high: float = 0.40, min_kw: float = 17.24, charge_kw: float = 15.0,
                 demand_on_kw: float = 150.0, max_kw: float = EGUParams().max_power_kw):
        if not 0.0 <= soc_low < soc_high <= 1.0:
            raise InputError(f"power follower needs 0 <= low < high <= 1, got low={soc_low:g}, high={soc_high:g}",
                             field="follower")
        self.soc_low, self.soc_high = soc_low, soc_high
        self.min_kw, self.charge_kw, self.demand_on_kw, self.max_kw = min_kw, charge_kw, demand_on_kw, max_kw
        self.name = f"follower:{soc_low:g},{soc_high:g}"
        self._engine_on: Tensor | None = None

    def reset(self, batch_size: int, device=None, dtype=torch.float32) -> None:
        self._engine_on = None

    def __call__(self, obs: ControlInput) -> Tensor:
        on = self._engine_on if self._engine_on is not None else torch.zeros_like(obs.soc, dtype=torch.bool)
        peak = obs.power_demand_kw > self.demand_on_kw
        on = torch.where((obs.soc < self.soc_low) | peak, torch.ones_like(on), on)
        on = torch.where((obs.soc > self.soc_high) & ~peak, torch.zeros_like(on), on)
        self._engine_on = on
        follow = (obs.power_demand_kw + self.charge_kw).clamp(self.min_kw, self.max_kw)
        return torch.where(on, follow, torch.zeros_like(follow))

    def scalar_twin(self) -> ScalarTwin | None:
        if not plain(self, PowerFollowerController):
            return None
        return ScalarTwin("follower", (self.soc_low, self.soc_high, self.min_kw, self.charge_kw, self.demand_on_kw,
                                       self.max_kw))


def parse_rule_controller(spec: str, egu: EGUParams = EGUParams()) -> Controller:
    """``thermostat``, ``thermostat:LOW,HIGH[,KW]``, ``follower[:LOW,HIGH]`` or ``constant:KW``."""
    name, _, arg = spec.partition(":")
    try:
        if name == "follower":
            # the vehicle's EGU: full power at the top, 20 % of it at the bottom (the tractor's 17.24 kW)
            sized = dict(min_kw=round(0.2 * egu.max_power_kw, 6), max_kw=egu.max_power_kw)
            if not arg:
                return PowerFollowerController(**sized)
            parts = [float(x) for x in arg.split(",")]
            if len(parts) != 2:
                raise ValueError
            return PowerFollowerController(*parts, **sized)
        if name == "thermostat":
            if not arg:
                return ThermostatController(on_power_kw=egu.max_power_kw)
            parts = [float(x) for x in arg.split(",")]
            if len(parts) not in (2, 3):
                raise ValueError
            return ThermostatController(*parts) if len(parts) == 3 else \
                ThermostatController(*parts, on_power_kw=egu.max_power_kw)
        if name == "constant":
            kw = float(arg)
            if not 0.0 <= kw <= egu.max_power_kw:
                raise InputError(f"EGU power must lie in [0, {egu.max_power_kw:g}] kW, got {kw:g}",
                                 field="--controller")
            return ConstantController(kw)
    except ValueError as exc:
        if isinstance(exc, InputError):
            raise
        raise InputError(f"cannot read {spec!r}; expected thermostat[:LOW,HIGH[,KW]], follower[:LOW,HIGH] or "
                         f"constant:KW",
                         field="--controller") from None
    raise InputError(f"unknown controller {spec!r}", field="--controller")
