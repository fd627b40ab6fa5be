"""The energy-budget ECMS: a causal rule whose equivalence factor follows the battery's share of the shift left.

At every step the rule compares the pack's usable chemical energy (down to SoC_ref, the guard's threshold) with
the demand it expects over the rest of the shift, ``r = E_usable / (d_hat * t_left)``, and takes the factor ``s``
at which an ECMS supplies that share of the demand from the pack on a calibration cycle (``s = g^-1(r)``, with
``g(s)`` the pack's chemical energy over the cycle's demand energy, measured once per vehicle at a SoC high enough
that the guard never acts). When the pack can cover what is left, ``s`` falls to the table's bottom and the EGU
stays off; near SoC_ref ``s`` rises to the charge-sustaining factor.

What it assumes known, and nothing else about the future: the shift's duration (``duration_s``) and a prior
demand rate (``prior_kw``, the vehicle's typical DC-link demand), blended with the mean demand seen so far,
``d_hat = (prior_kw * tau_s + sum of demand so far) / (tau_s + t)``. ``safety`` (> 1) scales ``r`` up: ending with
energy left in the pack wastes the fuel burnt to save it, while reaching SoC_ref early costs only the guard's round
trip through the pack, so the rule errs towards using the pack [decision; the values were chosen on tow1..tow4 and
ten generated cycles from SoC0 30/50/70 %, see docs/causal_rule.md].

With ``planned_demand_kJ`` (the *planned* budget rule) it is told one number more about the future: the shift's
whole DC-link demand energy, as a tow plan (the aircraft, their masses and routes) would give it. It then expects
that total less the demand asked for so far (unmet demand included) over the rest of the shift (at least one step
at the prior rate, where the plan fell short), in place of ``d_hat`` times the time left. It still knows nothing
of when that demand comes. ``plan_source`` says where the total came from (``"cycle"``: the cycle's own, known in
hindsight, so the rule is not causal).

With ``planned_peak_kJ`` as well (the plan's demand energy above the EGU's full power: what the pack must supply
whatever the factor) the rule holds ``peak_reserve`` of what of it is still to come out of the usable energy it
shares out, so that a shift whose heavy tows exceed the EGU keeps the pack for them [decision: the reserve 0.375
and the ``lowest`` top factor, which ``full_pack="lowest"`` selects, were chosen on tow1..tow4 alone,
docs/causal_rule.md].
"""

from __future__ import annotations

from functools import lru_cache

import torch
from torch import Tensor

from ems.controllers import ControlInput, ScalarTwin, plain
from ems.cycles import DEMAND_PRIOR_S, Cycle
from ems.ecms import UNMET_PENALTY, ECMSController
from ems.params import TractorParams
from ems.physics import Powertrain

CALIBRATION_FACTORS = 101  # factors on the calibration grid
CALIBRATION_CYCLES = ("tow1", "udds")  # [decision] the tractor's shift, else a car's standard urban cycle
CALIBRATION_SOC = 0.97  # the calibration runs start here: the guard never acts on a one-hour tow
CALIBRATION_SPAN = (-0.65, 0.35)  # the calibration grid's factors: s0 plus this range
# [decision] the factor at which the pack covers the whole calibration cycle (its share's top plateau): ``highest``
# (the default), the highest factor of the plateau, where the calibration cycle first runs on the pack alone; or
# ``lowest``, the grid's lowest factor. Every factor of the plateau covers the calibration cycle, but a cycle of
# higher power needs a lower one: on the car (calibrated on UDDS) ``highest`` is 3.40, at which US06 from SoC0 50 %
# still runs the EGU (139.8 % of DP), while any factor up to 3.0 drives it on the pack (100.0 %); see
# docs/causal_rule.md ("The pack's whole share")
FULL_PACK = ("highest", "lowest")
# where the planned rule's total came from: a plan given to it, or the cycle's own demand energy (hindsight: the
# rule is then not causal, and its name says so)
PLAN_SOURCES = ("given", "cycle")
PEAK_RESERVE = 0.375  # [decision] the share of the planned demand above the EGU's power held back (module docstring)


class BudgetECMSController(ECMSController):
    """ECMS whose factor each step is ``g^-1(safety * E_usable / expected remaining demand)`` (module docstring)."""

    def __init__(self, duration_s: float, *, prior_kw: float | None = None, tau_s: float = DEMAND_PRIOR_S,
                 safety: float = 1.5, calibration: Cycle | str | None = None, params: TractorParams = TractorParams(),
                 n_levels: int = 11, full_pack: str = "highest", planned_demand_kJ: float | None = None,
                 plan_source: str = "given", unmet_penalty: float = UNMET_PENALTY,
                 planned_peak_kJ: float | None = None, peak_reserve: float = PEAK_RESERVE):
        if not duration_s > 0:
            raise ValueError(f"the budget ECMS needs the shift's duration (s) > 0, got {duration_s!r}")
        if not (tau_s > 0 and safety > 0):
            raise ValueError(f"the budget ECMS needs tau_s > 0 and safety > 0, got {tau_s!r} and {safety!r}")
        prior = params.reward.expected_demand_kw if prior_kw is None else float(prior_kw)
        if not prior > 0:
            raise ValueError(f"the budget ECMS needs a prior demand rate > 0 kW, got {prior!r}")
        if full_pack not in FULL_PACK:
            raise ValueError(f"full_pack must be one of {FULL_PACK}, got {full_pack!r}")
        if planned_demand_kJ is not None and not 0.0 < planned_demand_kJ < float("inf"):
            raise ValueError(f"the planned budget ECMS needs the shift's demand energy (kJ) > 0, got "
                             f"{planned_demand_kJ!r}")
        if plan_source not in PLAN_SOURCES:
            raise ValueError(f"plan_source must be one of {PLAN_SOURCES}, got {plan_source!r}")
        if planned_peak_kJ is not None and (planned_demand_kJ is None or not 0.0 <= planned_peak_kJ < float("inf")
                                            or not 0.0 <= peak_reserve <= 10.0):
            raise ValueError(f"the peak reserve needs a planned demand energy, a planned peak energy >= 0 kJ and a "
                             f"reserve in [0, 10], got {planned_demand_kJ!r}, {planned_peak_kJ!r}, {peak_reserve!r}")
        plan = "" if planned_demand_kJ is None else (
            f",planned={'cycle:' if plan_source == 'cycle' else ''}{planned_demand_kJ / 3600.0:.4g}kWh"
            + ("" if planned_peak_kJ is None else f":{planned_peak_kJ / 3600.0:.4g}kWh,reserve={peak_reserve:g}"))
        super().__init__(params.reward.equivalence_s0, params=params, n_levels=n_levels,
                         unmet_penalty=unmet_penalty,
                         name=f"ecms-budget:prior={prior:g},safety={safety:g}"
                              + (f",full={full_pack}" if full_pack != "highest" else "")
                              + plan)
        self.duration_s, self.prior_kw, self.tau_s, self.safety = float(duration_s), prior, float(tau_s), float(safety)
        self.full_pack = full_pack
        self.planned_demand_kJ = None if planned_demand_kJ is None else float(planned_demand_kJ)
        self.plan_source = plan_source
        self.planned_peak_kJ = None if planned_peak_kJ is None else float(planned_peak_kJ)
        self.peak_reserve = float(peak_reserve)
        share, factor = calibration_table(default_calibration(params) if calibration is None else calibration,
                                          params, n_levels)
        if full_pack == "lowest":  # the pack's whole share at the calibration grid's lowest factor (FULL_PACK)
            factor = torch.cat((factor[:-1], factor.new_tensor([params.reward.equivalence_s0 + CALIBRATION_SPAN[0]])))
        self._share, self._factor = share, factor  # share ascending, factor descending
        self._demand_kJ: Tensor | None = None

    def reset(self, batch_size: int, device=None, dtype=torch.float32) -> None:
        super().reset(batch_size, device, dtype)
        self._demand_kJ = torch.zeros(batch_size, device=device, dtype=dtype)
        self._peak_kJ = torch.zeros(batch_size, device=device, dtype=dtype)

    def __call__(self, obs: ControlInput) -> Tensor:
        dt = self.params.vehicle.dt_s
        share = self.pack_share(obs)
        self.equivalence = _interp_desc(share, self._share.to(share), self._factor.to(share))
        self._demand_kJ = self._demand_kJ + obs.power_demand_kw * dt
        self._peak_kJ = self._peak_kJ + (obs.power_demand_kw - self.params.egu.max_power_kw).clamp(min=0.0) * dt
        return super().__call__(obs)

    def pack_share(self, obs: ControlInput) -> Tensor:
        """``[B]`` the share of the expected remaining demand the rule asks of the pack at this step, before this
        step's demand joins the sums: ``safety`` times the usable energy (less the peak reserve, with a planned
        peak) over :meth:`expected_left_kJ`. At the calibration table's top share the pack covers the rest."""
        usable = usable_energy_kJ(obs.soc, self._pt)
        if self.planned_peak_kJ is not None:
            usable = usable - self.peak_reserve * (self.planned_peak_kJ - self._peak_kJ).clamp(min=0.0)
        return self.safety * usable / self.expected_left_kJ(obs)

    @property
    def top_share(self) -> float:
        """The calibration table's top share: from it on the factor is the pack-only plateau's."""
        return float(self._share[-1])

    def expected_left_kJ(self, obs: ControlInput) -> Tensor:
        """``[B]`` the demand (kJ) the rule expects over the rest of the shift at this step, before this step's
        demand joins the sums: the prior rate blended with the mean seen so far, times the time left (at least one
        step); with a plan, the planned total less the demand so far, at least one step at the prior rate. A
        subclass that replaces it has no scalar twin (:meth:`scalar_twin`)."""
        dt = self.params.vehicle.dt_s
        if self.planned_demand_kJ is not None:
            return (self.planned_demand_kJ - self._demand_kJ).clamp(min=self.prior_kw * dt)
        t_s = obs.step.to(obs.soc.dtype) * dt
        rate_kw = (self.prior_kw * self.tau_s + self._demand_kJ) / (self.tau_s + t_s)
        return rate_kw * (self.duration_s - t_s).clamp(min=dt)

    def scalar_twin(self) -> ScalarTwin | None:
        """Its decision for :mod:`ems.simulate_scalar` (:func:`ems.scalar_loop._budget_factor`), the calibration
        table in ``source``."""
        # its own estimate, neither replaced by a subclass nor set on the instance (the twin would ignore either)
        own_estimate = getattr(self.expected_left_kJ, "__func__", None) is BudgetECMSController.expected_left_kJ
        if not (plain(self, BudgetECMSController) and own_estimate):
            return None
        p = self.params
        return ScalarTwin("ecms-budget", (self.duration_s, self.prior_kw, self.tau_s, self.safety, self.unmet_penalty,
                                          p.supervisor.soc_ref, float(p.battery.n_cells), p.battery.cell_capacity_Ah,
                                          self.planned_demand_kJ or 0.0,
                                          -1.0 if self.planned_peak_kJ is None else self.planned_peak_kJ,
                                          self.peak_reserve, p.egu.max_power_kw),
                          self.levels_kw, p, source=(self._share, self._factor))


def cycle_plan(cycle: Cycle, params: TractorParams) -> dict:
    """The planned rule's keyword arguments for a plan that is ``cycle``'s own (hindsight, so not causal): its
    demand energy and the part of it above the EGU's full power, in kJ, with ``plan_source="cycle"``."""
    return {"planned_demand_kJ": cycle.demand_energy_MJ * 1000.0, "plan_source": "cycle",
            "planned_peak_kJ": cycle.demand_energy_above_MJ(params.egu.max_power_kw) * 1000.0}


def usable_energy_kJ(soc: Tensor, powertrain: Powertrain) -> Tensor:
    """Chemical energy (kJ) of the pack between ``soc`` and SoC_ref (negative below it), at the OCV of the midpoint
    (read through the powertrain's own cell table, in its dtype)."""
    bat = powertrain.params.battery
    ref = powertrain.params.supervisor.soc_ref
    ocv, _ = powertrain.cell_tables((soc + ref) / 2)
    return (soc - ref) * bat.n_cells * bat.cell_capacity_Ah * 3.6 * ocv


def _interp_desc(x: Tensor, xs: Tensor, ys: Tensor) -> Tensor:
    """Piecewise-linear ``y(x)`` through ``(xs, ys)``, ``xs`` ascending, clamped at both ends."""
    x = x.clamp(float(xs[0]), float(xs[-1])).contiguous()
    i = torch.searchsorted(xs, x).clamp(1, xs.numel() - 1)
    x0, x1, y0, y1 = xs[i - 1], xs[i], ys[i - 1], ys[i]
    w = ((x - x0) / (x1 - x0).clamp(min=1e-12)).clamp(0.0, 1.0)
    return y0 + w * (y1 - y0)


def default_calibration(params: TractorParams) -> str:
    """The calibration cycle of a vehicle: the first of ``CALIBRATION_CYCLES`` whose demand it can meet (tow1 for
    the tractor, UDDS for a car, whose demand cap refuses a towed aircraft)."""
    from ems import cycles
    from ems.errors import InputError

    for name in CALIBRATION_CYCLES[:-1]:
        try:
            cycles.load(name, vehicle=params)
        except InputError:
            continue
        return name
    return CALIBRATION_CYCLES[-1]  # its own refusal, if any, is the error the user sees


def calibration_table(cycle: Cycle | str, params: TractorParams, n_levels: int = 11) -> tuple[Tensor, Tensor]:
    """``(share, factor)``: the pack's share of the demand energy an ECMS at each factor gives on ``cycle``, made
    non-increasing in the factor and returned with the share ascending (float64, ``CALIBRATION_FACTORS`` points
    over ``[s0 - 0.65, s0 + 0.35]`` around the vehicle's ``equivalence_s0``)."""
    if isinstance(cycle, str):
        return _table_named(cycle, params, n_levels)
    return _table(cycle, params, n_levels)


@lru_cache(maxsize=8)
def _table_named(name: str, params: TractorParams, n_levels: int) -> tuple[Tensor, Tensor]:
    from ems import cycles

    return _table(cycles.load(name, vehicle=params), params, n_levels)


def _table(cycle: Cycle, params: TractorParams, n_levels: int) -> tuple[Tensor, Tensor]:
    from ems.simulate import simulate

    s0 = params.reward.equivalence_s0
    factors = torch.linspace(s0 + CALIBRATION_SPAN[0], s0 + CALIBRATION_SPAN[1], CALIBRATION_FACTORS,
                             dtype=torch.float64)
    soc0 = torch.full((CALIBRATION_FACTORS,), CALIBRATION_SOC, dtype=torch.float64)
    m = simulate(cycle, ECMSController(factors, params=params, n_levels=n_levels), soc0, params=params,
                 dtype=torch.float64, record_traces=False).metrics
    demand_MJ = float(torch.as_tensor(cycle.power_demand_kw, dtype=torch.float64).sum()) * params.vehicle.dt_s / 1e3
    share = torch.cummin(m.batt_chem_MJ / demand_MJ, 0).values  # non-increasing in the factor
    share, factor = share.flip(0), factors.flip(0)
    keep = torch.cat((torch.tensor([True]), share[1:] > share[:-1]))  # strictly ascending for the inverse
    return share[keep].contiguous(), factor[keep].contiguous()
