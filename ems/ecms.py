"""ECMS: the equivalent consumption minimization strategy, tuned in hindsight or adaptive.

At every step the controller evaluates each EGU level through the real step function and takes the one
that minimizes ``P_fuel + s * P_batt,chem`` (both kW; unmet demand is penalized as infeasible).

* :func:`tune` finds the constant factor ``s`` per vehicle that minimizes the cycle's charged OEC
  (:mod:`ems.metrics`, DP's own objective: any shortfall below SoC_ref charged as a standstill recharge, no credit
  above; at another target the SoC correction's price of the shortfall): a grid of candidates simulated in one
  batch, then a finer grid around the best. (An earlier version took the smallest ``s`` whose run ends at or
  above the target; the SoC guard makes every ``s`` pass that test, so it returned ``s = 0``, battery first.)
* :class:`AdaptiveECMSController` needs no hindsight: ``s(t) = s0 + k * (SoC_target(t) - SoC)``, with the
  reference ``SoC_target(t)`` of :meth:`ems.physics.Powertrain.soc_reference` (SoC0 down to SoC_ref over the
  cycle), the same factor as the equivalent-fuel reward.
"""

from __future__ import annotations

import logging

import torch
from torch import Tensor

from ems.controllers import ControlInput, ScalarTwin, plain
from ems.cycles import Cycle
from ems.metrics import CycleMetrics, shortfall_charged_oec
from ems.params import TractorParams
from ems.physics import Powertrain
from ems.simulate import simulate

UNMET_PENALTY = 1e6
log = logging.getLogger("ems.ecms")


class ECMSController:
    """Greedy minimum of fuel power plus ``s`` times chemical battery power over the EGU levels."""

    def __init__(self, equivalence: Tensor | float, *, params: TractorParams = TractorParams(),
                 levels_kw: Tensor | None = None, n_levels: int = 11, name: str | None = None,
                 unmet_penalty: float = UNMET_PENALTY):
        self.equivalence = torch.as_tensor(equivalence, dtype=torch.float64).reshape(-1)
        self.params = params
        if not unmet_penalty >= 0.0:
            raise ValueError(f"the unmet-demand penalty must be >= 0 (kW of fuel per kW unmet), got "
                             f"{unmet_penalty!r}")
        # kW of fuel the decision charges per kW of demand left unmet: UNMET_PENALTY, so that every rule delivers
        # what it can; the metric's own price (ems.metrics.unmet_price_per_kJ) is for diagnostics only
        self.unmet_penalty = float(unmet_penalty)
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
        cost = flow.fuel_power_kw + s * flow.batt_chem_power_kw + self.unmet_penalty * flow.unmet_demand_kw
        return levels[cost.argmin(-1)]

    def scalar_twin(self) -> ScalarTwin | None:
        """Its decision for :mod:`ems.simulate_scalar`: each vehicle's factor and the unmet penalty (``[B, 2]``)."""
        if not plain(self, ECMSController):
            return None
        s = self.equivalence.reshape(-1)
        return ScalarTwin("ecms", torch.stack((s, torch.full_like(s, self.unmet_penalty)), -1), self.levels_kw,
                          self.params)


class AdaptiveECMSController(ECMSController):
    """ECMS with the equivalence factor fed back from the SoC reference: ``s = s0 + k * (SoC_target(t) - SoC)``.

    The reference comes with the step (:class:`~ems.controllers.ControlInput` ``soc_reference``, filled by
    :func:`ems.simulate.simulate`), so the controller needs no knowledge of the cycle ahead."""

    def __init__(self, s0: float = 2.85, k: float = 5.0, *, params: TractorParams = TractorParams(),
                 levels_kw: Tensor | None = None, n_levels: int = 11):
        reward = params.reward
        budget = f",budget={reward.budget_share:g}" if reward.soc_reference == "budget" else ""
        super().__init__(s0, params=params, levels_kw=levels_kw, n_levels=n_levels,
                         name=f"ecms-adaptive:s0={s0:g},k={k:g}{budget}")
        self.s0, self.k = float(s0), float(k)

    def reset(self, batch_size: int, device=None, dtype=torch.float32) -> None:
        self._pt = Powertrain(self.params, device=device, dtype=dtype)

    @property
    def reference_reward(self):
        """The reward parameters whose SoC reference it follows: a simulation of it fills each step's reference
        from them (``ems simulate``, ``compare``)."""
        return self.params.reward

    def __call__(self, obs: ControlInput) -> Tensor:
        if obs.soc_reference is None:
            raise ValueError("the adaptive ECMS needs the step's SoC reference (run it through ems.simulate)")
        self.equivalence = (self.s0 + self.k * (obs.soc_reference - obs.soc)).reshape(-1)
        return super().__call__(obs)

    def scalar_twin(self) -> ScalarTwin | None:
        if not plain(self, AdaptiveECMSController):
            return None
        return ScalarTwin("ecms-adaptive", (self.s0, self.k, self.unmet_penalty), self.levels_kw, self.params)


def tune(cycle: Cycle, soc0: Tensor | float, **kwargs) -> tuple[Tensor, Tensor]:
    """Equivalence factor per initial SoC minimizing the OEC plus the SoC correction of any shortfall below
    ``target_soc`` (no credit for ending above it): ``(s, end_soc)``, each ``[B]``. Options as
    :func:`tune_metrics`."""
    s, metrics = tune_metrics(cycle, soc0, **kwargs)
    return s, metrics.end_soc


def tune_metrics(cycle: Cycle, soc0: Tensor | float, *, target_soc: float | None = None,
                 params: TractorParams = TractorParams(), s_low: float = 0.0, s_high: float = 6.0, rounds: int = 2,
                 candidates: int = 41, n_levels: int = 11, dtype=torch.float64) -> tuple[Tensor, CycleMetrics]:
    """:func:`tune`, returning the tuned runs' whole-cycle metrics (SoC correction to ``target_soc``) beside the
    factors, so that a caller need not simulate them again.

    Round one simulates ``candidates`` factors evenly over ``[s_low, s_high]`` per vehicle in one batch; each
    later round a grid as fine again around the best.
    """
    if rounds < 1 or candidates < 2:
        raise ValueError(f"ECMS tuning needs rounds >= 1 and candidates >= 2, got {rounds} and {candidates}")
    target = params.supervisor.soc_ref if target_soc is None else target_soc
    soc0 = torch.as_tensor(soc0, dtype=dtype).reshape(-1)
    b = soc0.numel()
    lo = torch.full((b,), s_low, dtype=dtype)
    hi = torch.full((b,), s_high, dtype=dtype)
    frac = torch.linspace(0.0, 1.0, candidates, dtype=dtype)
    for _ in range(rounds):
        s = lo.unsqueeze(-1) + (hi - lo).unsqueeze(-1) * frac  # [B, K]
        res = simulate(cycle, ECMSController(s.reshape(-1), params=params, n_levels=n_levels),
                       soc0.repeat_interleave(candidates), params=params, dtype=dtype, record_traces=False,
                       soc_reference=target)
        m = res.metrics
        # the charged OEC (DP's objective) at the default target; the SoC correction's shortfall price at another
        cost = (m.charged_oec_MJ if target == params.supervisor.soc_ref
                else shortfall_charged_oec(m.oec_MJ, m.oec_soc_corrected_MJ)).reshape(b, candidates)
        cost = cost + 1e3 * m.unmet_demand_kWh.reshape(b, candidates)  # never trade unmet demand
        k = cost.argmin(-1, keepdim=True)
        best_s = s.gather(-1, k)[:, 0]
        # the best candidate's run is the tuned run (a run gives the same numbers alone or in a batch)
        best = m.select(torch.arange(b) * candidates + k[:, 0])
        step = (hi - lo) / (candidates - 1)
        lo, hi = (best_s - step).clamp(min=s_low), (best_s + step).clamp(max=s_high)
    at_edge = (best_s >= s_high - 1e-9) | (best_s <= s_low + 1e-9)
    if bool(at_edge.any()):
        log.warning("ECMS: the best equivalence factor lies at the edge of [%g, %g] for %d of %d vehicles",
                    s_low, s_high, int(at_edge.sum()), b)
    return best_s, best
