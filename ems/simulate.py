"""Run any controller over a drive cycle, batched over vehicles, through the one step function."""

from __future__ import annotations

from dataclasses import dataclass, field

import torch
from torch import Tensor

from ems.controllers import ControlInput, Controller
from ems.cycles import Cycle
from ems.metrics import CycleMetrics, MetricAccumulator
from ems.params import TractorParams
from ems.physics import FiniteWatch, PowerFlow, Powertrain

TRACE_FIELDS = ("soc", "power_demand_kw", "egu_command_kw", "egu_power_kw", "batt_power_kw", "engine_loss_kw",
                "batt_loss_kw", "fuel_power_kw", "unmet_demand_kw", "guard_active", "batt_chem_power_kw",
                "batt_cell_current_a", "egu_surplus_kw", "flagged")


@dataclass
class SimulationResult:
    metrics: CycleMetrics
    traces: dict[str, Tensor] = field(default_factory=dict)  # each [T, B]; soc is the SoC at the start of each step
    time_s: Tensor | None = None


def simulate(cycle: Cycle, controller: Controller, soc0: float | Tensor, *,
             params: TractorParams = TractorParams(), device=None, dtype=torch.float64,
             record_traces: bool = True, soc_reference: float | None = None) -> SimulationResult:
    """Drive ``cycle`` once with ``controller`` from ``soc0`` (a float or a ``[B]`` tensor of initial SoCs)."""
    powertrain = Powertrain(params, device=device, dtype=dtype)
    soc = torch.as_tensor(soc0, dtype=dtype, device=powertrain.device).reshape(-1).clone()
    batch = soc.numel()
    demand = cycle.demand_tensor(device=powertrain.device, dtype=dtype)
    controller.reset(batch, device=powertrain.device, dtype=dtype)
    acc = MetricAccumulator(powertrain, (batch,), device=powertrain.device, soc_reference=soc_reference,
                            soc0=soc.double())
    traces: dict[str, list[Tensor]] = {k: [] for k in TRACE_FIELDS} if record_traces else {}
    watch = FiniteWatch(("the controller's EGU command", "soc", "fuel power"), batch, powertrain.device)
    soc0_t = soc.clone()
    progress = torch.as_tensor(cycle.reference_progress(params.reward), dtype=dtype, device=powertrain.device)
    for t in range(len(cycle)):
        p_dem = demand[t].expand(batch)
        step = torch.full((batch,), t, dtype=torch.long, device=powertrain.device)
        ref = powertrain.soc_reference(soc0_t, progress[t])
        command = controller(ControlInput(power_demand_kw=p_dem, soc=soc, step=step, progress=progress[t],
                                          soc_reference=ref))
        flow = powertrain.step(soc, p_dem, command)
        watch.observe(t, command, flow.soc_next, flow.fuel_power_kw)
        acc.add(soc, flow)
        if record_traces:
            _record(traces, soc, p_dem, command, flow)
        soc = flow.soc_next
    watch.check()
    stacked = {k: torch.stack(v) for k, v in traces.items()}
    return SimulationResult(metrics=acc.result(), traces=stacked,
                            time_s=torch.as_tensor(cycle.time_s) if record_traces else None)


def _record(traces: dict[str, list[Tensor]], soc: Tensor, p_dem: Tensor, command: Tensor, flow: PowerFlow) -> None:
    values = dict(soc=soc, power_demand_kw=p_dem, egu_command_kw=command)
    for k in TRACE_FIELDS:
        traces[k].append(values[k] if k in values else getattr(flow, k))
