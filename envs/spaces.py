"""The learning problem's discretizations: EGU power levels (actions) and the tabular state grid (SPEC 2)."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from ems.errors import InputError
from ems.params import EGUParams, SupervisorParams


def egu_levels_kw(n_levels: int = 11, max_power_kw: float = EGUParams().max_power_kw, *, device=None,
                  dtype=torch.float32) -> Tensor:
    """``n_levels`` evenly spaced EGU powers from 0 (engine off) to full power [decision: 11 levels]."""
    if n_levels < 2:
        raise InputError(f"need at least 2 EGU levels, got {n_levels}", field="egu_levels")
    return torch.linspace(0.0, max_power_kw, n_levels, device=device, dtype=dtype)


@dataclass(frozen=True)
class StateGrid:
    """Uniform bins over ``[P_dem, SoC]``; the tabular index is ``power_bin * soc_bins + soc_bin``.

    Values outside a range fall into its first or last bin. Defaults: 20 demand bins over [0, 253] kW and
    12 SoC bins over [20 %, 80 %] (SPEC 2 [decision]).
    """

    power_bins: int = 20
    soc_bins: int = 12
    power_min_kw: float = 0.0
    power_max_kw: float = SupervisorParams().max_demand_kw
    soc_min: float = 0.20
    soc_max: float = 0.80

    def __post_init__(self):
        if self.power_bins < 1 or self.soc_bins < 1:
            raise InputError(f"bins must be >= 1, got {self.power_bins} x {self.soc_bins}", field="bins")
        if not self.power_max_kw > self.power_min_kw:
            raise InputError("the demand range of the state grid is empty", field="bins")
        if not self.soc_max > self.soc_min:
            raise InputError("the SoC range of the state grid is empty", field="bins")

    @property
    def n_states(self) -> int:
        return self.power_bins * self.soc_bins

    def index(self, power_demand_kw: Tensor, soc: Tensor) -> Tensor:
        """Tabular state index (int64), same shape as the inputs."""
        pb = ((power_demand_kw - self.power_min_kw) * (self.power_bins / (self.power_max_kw - self.power_min_kw)))
        sb = ((soc - self.soc_min) * (self.soc_bins / (self.soc_max - self.soc_min)))
        pb = torch.nan_to_num(pb.floor(), nan=0.0).clamp(0, self.power_bins - 1)
        sb = torch.nan_to_num(sb.floor(), nan=0.0).clamp(0, self.soc_bins - 1)
        if self.n_states > 1 << 24:  # past float32's exact integers
            return pb.long() * self.soc_bins + sb.long()
        # combined while still float (exact: small integers), then one conversion; int64 arithmetic is slow
        return (pb * self.soc_bins + sb).long()

    def one_hot(self, index: Tensor, dtype=torch.float32) -> Tensor:
        return torch.nn.functional.one_hot(index, self.n_states).to(dtype)
