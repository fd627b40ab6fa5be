"""The learning problem's discretizations: EGU power levels (actions) and the tabular state grid (SPEC 2).

:func:`state_index_scalar` is :meth:`StateGrid.index` for one vehicle in float32 scalars, plain Python that the
fused kernel (``agents.fused``) compiles with Numba.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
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


SOC_FEATURES = ("soc", "deviation")


@dataclass(frozen=True)
class StateGrid:
    """Uniform bins over ``[P_dem, SoC]`` (optionally ``SoC - SoC_target(t)`` and the cycle's time fraction).

    The tabular index is ``(power_bin * soc_bins + soc_bin) * time_bins + time_bin``; with one time bin (the
    default) it is the paper's ``power_bin * soc_bins + soc_bin``. Values outside a range fall into its first
    or last bin. Defaults: 20 demand bins over [0, 253] kW and 12 SoC bins over [20 %, 80 %] (SPEC 2
    [decision]). With ``soc_feature="deviation"`` the SoC axis bins the deviation from the reward's SoC
    reference over ``[-deviation_range, +deviation_range]`` instead (the priced reward's own signal).

    Twin of :meth:`index`: :func:`state_index_scalar` with :meth:`scalar_constants` (the fused kernel's index). Its
    copies are listed in its docstring and checked in ``tests/test_copies.py``.
    """

    power_bins: int = 20
    soc_bins: int = 12
    power_min_kw: float = 0.0
    power_max_kw: float = SupervisorParams().max_demand_kw
    soc_min: float = 0.20
    soc_max: float = 0.80
    soc_feature: str = "soc"
    deviation_range: float = 0.10
    time_bins: int = 1

    def __post_init__(self):
        if self.power_bins < 1 or self.soc_bins < 1 or self.time_bins < 1:
            raise InputError(f"bins must be >= 1, got {self.power_bins} x {self.soc_bins} x {self.time_bins}",
                             field="bins")
        if not self.power_max_kw > self.power_min_kw:
            raise InputError("the demand range of the state grid is empty", field="bins")
        if not self.soc_max > self.soc_min:
            raise InputError("the SoC range of the state grid is empty", field="bins")
        if self.soc_feature not in SOC_FEATURES:
            raise InputError(f"expected one of {', '.join(SOC_FEATURES)}, got {self.soc_feature!r}",
                             field="soc_feature")
        if not self.deviation_range > 0:
            raise InputError(f"expected a number > 0, got {self.deviation_range!r}", field="deviation_range")

    @property
    def n_states(self) -> int:
        return self.power_bins * self.soc_bins * self.time_bins

    @property
    def needs_reference(self) -> bool:
        """Whether :meth:`index` needs the SoC reference (deviation feature) or the progress (time bins)."""
        return self.soc_feature == "deviation" or self.time_bins > 1

    @property
    def soc_axis(self) -> tuple[float, float]:
        """Range of the SoC axis: the SoC, or its deviation from the reference."""
        if self.soc_feature == "deviation":
            return -self.deviation_range, self.deviation_range
        return self.soc_min, self.soc_max

    def index(self, power_demand_kw: Tensor, soc: Tensor, soc_reference: Tensor | None = None,
              progress: Tensor | None = None) -> Tensor:
        """Tabular state index (int64), same shape as the inputs; ``soc_reference`` is needed for the deviation
        feature and ``progress`` (the cycle's time fraction) for time bins. Twin: :func:`state_index_scalar`.
        Copies: ``agents.policy.SingleVehiclePolicy.action`` (the paper's grid, plain Python for real-time
        decisions), ``table_csv`` (the state of each row) and ``ems_policy_level`` (the C header) of
        ``experiments.export.policy``, ``state_index`` of ``benchmarks/c_reference/tabular_step.c``."""
        lo, hi = self.soc_axis
        x = soc if self.soc_feature == "soc" else soc - soc_reference
        pb = ((power_demand_kw - self.power_min_kw) * (self.power_bins / (self.power_max_kw - self.power_min_kw)))
        sb = ((x - lo) * (self.soc_bins / (hi - lo)))
        pb = torch.nan_to_num(pb.floor(), nan=0.0).clamp(0, self.power_bins - 1)
        sb = torch.nan_to_num(sb.floor(), nan=0.0).clamp(0, self.soc_bins - 1)
        if self.n_states > 1 << 24:  # past float32's exact integers
            code = pb.long() * self.soc_bins + sb.long()
            if self.time_bins > 1:
                code = code * self.time_bins + self._time_bin(progress, pb).long()
            return code
        # combined while still float (exact: small integers), then one conversion; int64 arithmetic is slow
        code = pb * self.soc_bins + sb
        if self.time_bins > 1:
            code = code * self.time_bins + self._time_bin(progress, pb)
        return code.long()

    def _time_bin(self, progress: Tensor, like: Tensor) -> Tensor:
        tb = (torch.as_tensor(progress, dtype=like.dtype, device=like.device) * self.time_bins).floor()
        return torch.nan_to_num(tb, nan=0.0).clamp(0, self.time_bins - 1).expand_as(like)  # NaN: bin 0, as the others

    def one_hot(self, index: Tensor, dtype=torch.float32) -> Tensor:
        return torch.nn.functional.one_hot(index, self.n_states).to(dtype)

    def scalar_constants(self) -> np.ndarray:
        """The float32 constants of :func:`state_index_scalar` (indices ``G_*``), each cast as torch casts the
        Python scalar in :meth:`index`."""
        lo, hi = self.soc_axis
        values = [0.0] * N_GRID_CONSTANTS
        values[G_P_MIN] = self.power_min_kw
        values[G_P_SCALE] = self.power_bins / (self.power_max_kw - self.power_min_kw)
        values[G_S_MIN] = lo
        values[G_S_SCALE] = self.soc_bins / (hi - lo)
        values[G_DEVIATION] = 1.0 if self.soc_feature == "deviation" else 0.0
        values[G_TIME_BINS] = self.time_bins
        return np.array(values, dtype=np.float32)


# indices into StateGrid.scalar_constants
G_P_MIN, G_P_SCALE, G_S_MIN, G_S_SCALE, G_DEVIATION, G_TIME_BINS = range(6)
N_GRID_CONSTANTS = 6


def state_index_scalar(power_demand_kw, soc, soc_reference, progress, g, power_bins, soc_bins):
    """:meth:`StateGrid.index` of one vehicle (float32 inputs, finite; ``g``: :meth:`StateGrid.scalar_constants`),
    as an int64: the same float32 operations, so the same bins at every edge. ``soc_reference`` counts only with
    the deviation feature and ``progress`` only with time bins."""
    x = soc - soc_reference if g[G_DEVIATION] == 1.0 else soc
    pb = np.floor((power_demand_kw - g[G_P_MIN]) * g[G_P_SCALE])
    sb = np.floor((x - g[G_S_MIN]) * g[G_S_SCALE])
    pb = min(max(pb, np.float32(0.0)), np.float32(power_bins - 1))
    sb = min(max(sb, np.float32(0.0)), np.float32(soc_bins - 1))
    code = np.int64(pb) * soc_bins + np.int64(sb)
    n_time = g[G_TIME_BINS]
    if n_time > 1.0:
        tb = min(max(np.floor(progress * n_time), np.float32(0.0)), n_time - np.float32(1.0))
        code = code * np.int64(n_time) + np.int64(tb)
    return code
