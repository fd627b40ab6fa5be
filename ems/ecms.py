"""ECMS: the equivalent consumption minimization strategy, with its equivalence factor found by bisection.

At every step the controller evaluates each EGU level through the real step function and takes the one
that minimizes ``P_fuel + s * P_batt,chem`` (both kW; unmet demand is penalized as infeasible). The
equivalence factor ``s`` is tuned per vehicle so that the run ends at or just above the target SoC
(default SoC_ref): the smallest ``s`` whose run ends at or above the target, found by a parallel
bisection that simulates several candidates per round in one batch.
"""

from __future__ import annotations

import logging

import torch
from torch import Tensor

from ems.controllers import ControlInput
from ems.cycles import Cycle
from ems.params import TractorParams
from ems.physics import Powertrain
from ems.simulate import simulate

UNMET_PENALTY = 1e6
log = logging.getLogger("ems.ecms")


class ECMSController:
    """Greedy minimum of fuel power plus ``s`` times chemical battery power over the EGU levels."""

    def __init__(self, equivalence: Tensor | float, *, params: TractorParams = TractorParams(),
                 levels_kw: Tensor | None = None, n_levels: int = 11, name: str | None = None):
        self.equivalence = torch.as_tensor(equivalence, dtype=torch.float64).reshape(-1)
        self.params = params
        self.levels_kw = levels_kw if levels_kw is not None else torch.linspace(0.0, params.egu.max_power_kw,
                                                                                  n_levels, dtype=torch.float64)
        self.name = name or ("ecms" if self.equivalence.numel() > 1 else f"ecms:s={float(self.equivalence[0]):.4f}")
        self._pt: Powertrain | None = None

    def reset(self, batch_size: int, device=None, dtype=torch.float32) -> None:
        if self.equivalence.numel() not in (1, batch_size):
            raise ValueError(f"{self.equivalence.numel()} equivalence factors for {batch_size} vehicles")
        self._pt = Powertrain(self.params, device=device, dtype=dtype)

    def __call__(self, obs: ControlInput) -> Tensor:
        pt = self._pt
        levels = self.levels_kw.to(device=obs.soc.device, dtype=obs.soc.dtype)
        n = levels.numel()
        b = obs.soc.numel()
        soc = obs.soc.unsqueeze(-1).expand(b, n)
        flow = pt.step(soc, obs.power_demand_kw.unsqueeze(-1).expand(b, n), levels.expand(b, n))
        s = self.equivalence.to(device=obs.soc.device, dtype=obs.soc.dtype).reshape(-1, 1)
        cost = flow.fuel_power_kw + s * flow.batt_chem_power_kw + UNMET_PENALTY * flow.unmet_demand_kw
        return levels[cost.argmin(-1)]


def tune(cycle: Cycle, soc0: Tensor | float, *, target_soc: float | None = None,
         params: TractorParams = TractorParams(), s_low: float = 0.0, s_high: float = 8.0, rounds: int = 6,
         candidates: int = 8, n_levels: int = 11, dtype=torch.float64) -> tuple[Tensor, Tensor]:
    """Equivalence factor per initial SoC: the smallest ``s`` ending at or above ``target_soc``.

    Returns ``(s, end_soc)``, each ``[B]``. Each round simulates ``candidates`` factors per vehicle in one batch
    and narrows the bracket ``candidates + 1`` times.
    """
    target = params.supervisor.soc_ref if target_soc is None else target_soc
    soc0 = torch.as_tensor(soc0, dtype=dtype).reshape(-1)
    b = soc0.numel()
    lo = torch.full((b,), s_low, dtype=dtype)
    hi = torch.full((b,), s_high, dtype=dtype)
    frac = torch.arange(1, candidates + 1, dtype=dtype) / (candidates + 1)
    for _ in range(rounds):
        s = lo.unsqueeze(-1) + (hi - lo).unsqueeze(-1) * frac  # [B, K]
        res = simulate(cycle, ECMSController(s.reshape(-1), params=params, n_levels=n_levels),
                       soc0.repeat_interleave(candidates), params=params, dtype=dtype, record_traces=False)
        ok = (res.metrics.end_soc.reshape(b, candidates) >= target)
        # first candidate that reaches the target; the one before it does not
        first = torch.where(ok.any(-1), ok.float().argmax(-1), torch.full((b,), candidates))
        new_hi = torch.where(first < candidates, s.gather(-1, first.clamp(max=candidates - 1).unsqueeze(-1))[:, 0], hi)
        new_lo = torch.where(first > 0, s.gather(-1, (first - 1).clamp(min=0).unsqueeze(-1))[:, 0], lo)
        lo, hi = new_lo, new_hi
    final = simulate(cycle, ECMSController(hi, params=params, n_levels=n_levels), soc0, params=params, dtype=dtype,
                     record_traces=False)
    short = final.metrics.end_soc < target - 1e-9
    if bool(short.any()):
        log.warning("ECMS: no equivalence factor up to %g reaches the target SoC %g for %d of %d vehicles "
                    "(they end at %s)", s_high, target, int(short.sum()), b,
                    ", ".join(f"{float(x):.4f}" for x in final.metrics.end_soc[short]))
    return hi, final.metrics.end_soc
