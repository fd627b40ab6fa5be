"""Whole-cycle metrics (SPEC 4), accumulated step by step on batched tensors.

* OEC (MJ): fuel energy plus the net chemical energy drawn from the pack (``V_oc * I`` summed).
* energy efficiency: DC-link traction energy delivered / OEC.
* SoC-corrected OEC [decision]: the raw OEC plus the cost of bringing the pack from its end SoC back to a
  reference SoC with the EGU at its best efficiency, ``(E_ref - E_end) * (1 / eta_best - 1)``, where
  ``E_ref - E_end`` is the chemical energy between the two SoCs. A run ending above the reference is
  credited the same way (FASTSim's SoC correction, with our EGU as the charger).
* charged OEC (the yardstick every "% of DP" compares, and DP's own objective): the OEC of the shift followed
  by a standstill recharge to SoC_ref, ``OEC + shortfall_charge(SoC_end)`` (:func:`shortfall_charge_kJ`: the
  fuel the guard's charge would burn to bring the pack back to 28 %, less the chemical energy it puts back;
  zero at or above 28 %, no credit above), plus unmet demand priced as the fuel that would have delivered it
  at the EGU's best efficiency. :func:`ems.dp.solve` minimizes exactly this (its terminal cost is the same
  charge), so no controller over the same EGU levels can score below it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from functools import lru_cache

import numpy as np
import torch
from torch import Tensor

from ems.params import TractorParams
from ems.physics import PowerFlow, Powertrain


@dataclass
class CycleMetrics:
    """Metrics of a batch of whole cycles, one entry per vehicle."""

    oec_MJ: Tensor
    oec_soc_corrected_MJ: Tensor  # the SoC gap to SoC_ref (28 %, DP's terminal constraint) priced at the EGU's best
    oec_soc0_corrected_MJ: Tensor  # the same correction to the run's own SoC0 (charge sustaining): never < 0 fuel
    charged_oec_MJ: Tensor  # OEC + standstill recharge to SoC_ref + unmet demand as fuel (module docstring)
    fuel_L: Tensor
    fuel_MJ: Tensor
    batt_chem_MJ: Tensor
    traction_MJ: Tensor
    energy_efficiency: Tensor
    end_soc: Tensor
    unmet_demand_kWh: Tensor
    egu_surplus_kWh: Tensor
    time_below_soc_ref_s: Tensor
    engine_loss_MJ: Tensor
    batt_loss_MJ: Tensor
    flagged_steps: Tensor

    def row(self, i: int = 0) -> dict[str, float]:
        """Plain floats of vehicle ``i``, for JSON and tables."""
        return {f.name: float(getattr(self, f.name).reshape(-1)[i]) for f in fields(self)}

    def select(self, index: Tensor) -> "CycleMetrics":
        """The metrics of vehicles ``index`` (an integer tensor), in that order."""
        return CycleMetrics(**{f.name: getattr(self, f.name).reshape(-1)[index] for f in fields(self)})

    def rows(self) -> list[dict[str, float]]:
        return [self.row(i) for i in range(self.oec_MJ.numel())]


METRIC_SUMS = ("fuel_kJ", "chem_kJ", "delivered_kJ", "unmet_kJ", "surplus_kJ", "engine_loss_kJ", "batt_loss_kJ",
               "steps_below_ref", "flagged_steps")
"""The running sums behind :class:`CycleMetrics`, in the order of :attr:`MetricAccumulator.sums` (and of the fused
kernel's sums, which :func:`step_sums_scalar` books)."""
N_SUMS = len(METRIC_SUMS)


def step_sums_scalar(fuel_kw, chem_kw, demand_met_kw, unmet_kw, surplus_kw, engine_loss_kw, batt_loss_kw, guard, flagged,
                     dt_s):
    """One vehicle's step terms of :data:`METRIC_SUMS` in float64, from its float32 powers (kW), flags and ``dt_s``:
    the twin of :meth:`MetricAccumulator.add`, plain Python that the fused kernel (``agents.fused``) compiles."""
    return (np.float64(fuel_kw * dt_s), np.float64(chem_kw * dt_s), np.float64(demand_met_kw * dt_s),
            np.float64(unmet_kw * dt_s), np.float64(surplus_kw * dt_s), np.float64(engine_loss_kw * dt_s),
            np.float64(batt_loss_kw * dt_s), 1.0 if guard else 0.0, 1.0 if flagged else 0.0)


class MetricAccumulator:
    """Running sums of one batch of episodes; ``add`` once per step, ``result`` at the end.

    The sums (:data:`METRIC_SUMS`) live in one ``[9, B]`` float64 tensor, so booking a step costs three tensor ops.
    """

    def __init__(self, powertrain: Powertrain, batch_shape, device=None, dtype=torch.float64,
                 soc_reference: float | None = None, soc0: Tensor | float | None = None):
        self.powertrain = powertrain
        # the run's initial SoC, for the charge-sustaining correction (NaN, i.e. null in JSON, when not given)
        self.soc0 = torch.as_tensor(math.nan if soc0 is None else soc0, dtype=dtype, device=device).expand(
            torch.Size(batch_shape)).clone()
        self.dt_s = powertrain.params.vehicle.dt_s
        self.soc_ref = powertrain.params.supervisor.soc_ref
        self.soc_reference = self.soc_ref if soc_reference is None else soc_reference
        self.sums = torch.zeros((N_SUMS, *torch.Size(batch_shape)), device=device, dtype=dtype)
        self.soc_end = torch.zeros(batch_shape, device=device, dtype=dtype)

    def __getattr__(self, name):
        if name in METRIC_SUMS:
            return self.sums[METRIC_SUMS.index(name)]
        raise AttributeError(name)

    def add(self, soc: Tensor, flow: PowerFlow, active: Tensor | None = None) -> None:
        """Book one step that started at ``soc`` (of the ``active`` vehicles only, ``[B]`` bool, when given).
        Twin: :func:`step_sums_scalar` (one vehicle, in the fused kernel)."""
        dt = self.dt_s
        # the guard runs exactly when soc < soc_ref, so its mask counts the steps below the reference
        below = (soc < self.soc_ref).to(soc.dtype) if flow.guard_mask is None else flow.guard_mask
        flagged = flow.flagged.to(soc.dtype) if flow.flagged_mask is None else flow.flagged_mask
        step = torch.stack((
            flow.fuel_power_kw * dt, flow.batt_chem_power_kw * dt, flow.demand_met_kw * dt,
            flow.unmet_demand_kw * dt, flow.egu_surplus_kw * dt, flow.engine_loss_kw * dt, flow.batt_loss_kw * dt,
            below, flagged,
        ))
        if active is not None:
            step = torch.where(active, step, 0.0)
            self.soc_end.copy_(torch.where(active, flow.soc_next.to(self.soc_end.dtype), self.soc_end))
        else:
            self.soc_end.copy_(flow.soc_next)
        self.sums += step  # promoted to the sums' dtype element by element

    def _correction_MJ(self, ref: Tensor) -> Tensor:
        """The SoC gap from the end SoC up to ``ref`` priced at the EGU's best efficiency (SPEC 4): the fuel
        that refilling it would burn, less the energy itself already counted in the OEC."""
        pt = self.powertrain
        ocv_mid, _ = pt.cell_tables(0.5 * (ref + self.soc_end).to(pt.dtype))
        bat = pt.params.battery
        gap_MJ = (ref - self.soc_end) * bat.cell_capacity_Ah * 3600.0 * ocv_mid.to(ref.dtype) * bat.n_cells / 1e6
        return gap_MJ * (1.0 / pt.params.egu.best_efficiency - 1.0)

    def result(self) -> CycleMetrics:
        pt = self.powertrain
        egu = pt.params.egu
        fuel_MJ = self.fuel_kJ / 1000.0
        chem_MJ = self.chem_kJ / 1000.0
        oec = fuel_MJ + chem_MJ
        traction = self.delivered_kJ / 1000.0
        corrected = oec + self._correction_MJ(torch.full_like(self.soc_end, self.soc_reference))
        corrected_soc0 = oec + self._correction_MJ(self.soc0.to(self.soc_end.dtype))
        safe_oec = torch.where(oec > 0, oec, torch.full_like(oec, float("nan")))
        charged = (oec + self.unmet_kJ * unmet_price_per_kJ(pt.params) / 1000.0
                   + shortfall_charge_kJ(self.soc_end, pt.params) / 1000.0)
        return CycleMetrics(
            oec_MJ=oec,
            oec_soc_corrected_MJ=corrected,
            oec_soc0_corrected_MJ=corrected_soc0,
            charged_oec_MJ=charged,
            fuel_L=self.fuel_kJ / 3600.0 / egu.kw_per_L_per_h,
            fuel_MJ=fuel_MJ,
            batt_chem_MJ=chem_MJ,
            traction_MJ=traction,
            energy_efficiency=traction / safe_oec,
            end_soc=self.soc_end.clone(),
            unmet_demand_kWh=self.unmet_kJ / 3600.0,
            egu_surplus_kWh=self.surplus_kJ / 3600.0,
            time_below_soc_ref_s=self.steps_below_ref * self.dt_s,
            engine_loss_MJ=self.engine_loss_kJ / 1000.0,
            batt_loss_MJ=self.batt_loss_kJ / 1000.0,
            flagged_steps=self.flagged_steps.clone(),
        )


def shortfall_charged_oec(oec_MJ, oec_soc_corrected_MJ):
    """OEC charged for any end SoC short of the SoC correction's reference at the correction's price (the EGU's
    best efficiency, no charge losses) and given no credit above it: the charge before :func:`shortfall_charge_kJ`,
    kept for a target other than SoC_ref (``ems.ecms.tune(target_soc=...)``). Tensors or arrays."""
    return oec_MJ + (oec_soc_corrected_MJ - oec_MJ).clip(min=0.0)


def unmet_price_per_kJ(params: TractorParams) -> float:
    """kJ of fuel charged per kJ of unmet demand: what the EGU at its best efficiency would have burnt for it."""
    return 1.0 / params.egu.best_efficiency


SHORTFALL_TABLE_POINTS = 20001  # the recharge integral's SoC grid on [0, SoC_ref]


@lru_cache(maxsize=8)
def _shortfall_table(params: TractorParams) -> tuple[Tensor, float]:
    """Cumulative standstill-recharge cost ``C(s)`` (kJ) on a uniform grid of ``[0, SoC_ref]``, float64.

    At zero demand below SoC_ref the guard runs the EGU at its guard power, curtailed to what the pack accepts
    (:meth:`~ems.physics.Powertrain.step`'s own limits). The SoC rises at ``-I / C_cell`` and the step's net cost
    rate is fuel power less the chemical power stored, so ``dC/ds = (P_fuel - P_chem_in) C_cell / (-I)``,
    integrated by the trapezoid rule (its error is below 1e-9 of the charge on this grid)."""
    pt = Powertrain(params, dtype=torch.float64)
    target = params.supervisor.soc_ref
    soc = torch.linspace(0.0, target, SHORTFALL_TABLE_POINTS, dtype=torch.float64)
    flow = pt.step(soc, torch.zeros_like(soc), torch.full_like(soc, params.supervisor.guard_power_kw))
    rate = (-flow.batt_cell_current_a).clamp(min=1e-12) / pt.cell_capacity_As  # SoC per second
    cost_per_soc = (flow.fuel_power_kw + flow.batt_chem_power_kw) / rate  # kJ per unit SoC (chem < 0: stored)
    step = target / (SHORTFALL_TABLE_POINTS - 1)
    cum = torch.cat((torch.zeros(1, dtype=torch.float64), torch.cumsum(0.5 * (cost_per_soc[1:] + cost_per_soc[:-1])
                                                                        * step, 0)))
    return cum, step


def shortfall_charge_kJ(soc_end: Tensor, params: TractorParams = TractorParams()) -> Tensor:
    """Net energy (kJ) of recharging the pack at standstill from ``soc_end`` up to SoC_ref with the guard's charge
    (fuel burnt less chemical energy stored); 0 at or above SoC_ref. Any shape; float64 out."""
    cum, step = _shortfall_table(params)
    cum = cum.to(soc_end.device)
    s = soc_end.to(torch.float64).clamp(0.0, params.supervisor.soc_ref)
    x = s / step
    i = x.floor().clamp(max=cum.numel() - 2).long()
    f = x - i
    at = cum[i] + f * (cum[i + 1] - cum[i])
    return cum[-1] - at


def savings(baseline_MJ: Tensor | float, method_MJ: Tensor | float):
    """Relative energy saving ``(E_base - E_method) / E_base`` [paper]."""
    return (baseline_MJ - method_MJ) / baseline_MJ
