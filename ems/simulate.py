"""Run any controller over a drive cycle, batched over vehicles, through the one step function.

Two engines give the same numbers: ``torch`` (batched tensor ops on any device and dtype, every controller) and
``scalar`` (:mod:`ems.simulate_scalar`: a float64 loop per vehicle for the controllers with a scalar twin, on the
CPU; compiled, thousands of times faster a step, or for a short run plain Python, still some 50 times faster
than a batch-1 torch step). ``auto`` takes the scalar engine where it applies.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch
from torch import Tensor

from ems import simulate_scalar
from ems.controllers import ControlInput, Controller
from ems.cycles import Cycle
from ems.errors import NumericalError
from ems.metrics import CycleMetrics, MetricAccumulator
from ems.params import TractorParams
from ems.physics import FiniteWatch, PowerFlow, Powertrain

SIMULATE_ENGINES = ("auto", "scalar", "torch")
TRACE_FIELDS = ("soc", "power_demand_kw", "egu_command_kw", "egu_power_kw", "batt_power_kw", "engine_loss_kw",
                "batt_loss_kw", "fuel_power_kw", "unmet_demand_kw", "guard_active", "batt_chem_power_kw",
                "batt_cell_current_a", "egu_surplus_kw", "flagged")


@dataclass
class SimulationResult:
    metrics: CycleMetrics
    traces: dict[str, Tensor] = field(default_factory=dict)  # each [T, B]; soc is the SoC at the start of each step
    time_s: Tensor | None = None


def reference_of(reward) -> tuple:
    """What fixes a SoC reference of :class:`~ems.params.RewardParams`: its kind and the settings that kind reads."""
    kind = reward.soc_reference
    return (kind, reward.expected_demand_kw if kind in ("energy", "budget") else None,
            reward.budget_share if kind == "budget" else None)


def simulate(cycle: Cycle, controller: Controller, soc0: float | Tensor, *,
             params: TractorParams = TractorParams(), device=None, dtype=torch.float64,
             record_traces: bool = True, soc_reference: float | None = None, engine: str = "auto") -> SimulationResult:
    """Drive ``cycle`` once with ``controller`` from ``soc0`` (a float or a ``[B]`` tensor of initial SoCs), with
    the ``engine`` of :data:`SIMULATE_ENGINES` (module docstring; ``scalar`` raises where it does not apply)."""
    if engine not in SIMULATE_ENGINES:
        raise ValueError(f"simulate engine must be one of {', '.join(SIMULATE_ENGINES)}, got {engine!r}")
    own = getattr(controller, "reference_reward", None)  # a rule that follows a SoC reference (ems-adaptive)
    if own is not None and reference_of(own) != reference_of(params.reward):
        raise ValueError(f"{controller.name} follows the SoC reference {reference_of(own)}, but simulate was given "
                         f"{reference_of(params.reward)}: pass the controller's params (its .params)")
    powertrain = Powertrain(params, device=device, dtype=dtype)
    soc = torch.as_tensor(soc0, dtype=dtype, device=powertrain.device).reshape(-1).clone()
    batch = soc.numel()
    demand = cycle.demand_tensor(device=powertrain.device, dtype=dtype)
    controller.reset(batch, device=powertrain.device, dtype=dtype)
    if engine != "torch":
        fast = _simulate_scalar(cycle, controller, soc, demand, powertrain, record_traces, soc_reference)
        if fast is not None:
            return fast
        if engine == "scalar":
            raise ValueError(f"the scalar engine cannot run {getattr(controller, 'name', controller)!r} here (it "
                             "runs rules, ECMS and DP lookahead replays on the CPU in float64)")
    acc = MetricAccumulator(powertrain, (batch,), device=powertrain.device, soc_reference=soc_reference,
                            soc0=soc.double())
    traces: dict[str, list[Tensor]] = {k: [] for k in TRACE_FIELDS} if record_traces else {}
    watch = FiniteWatch(("the controller's EGU command", "soc", "fuel power"), batch, powertrain.device)
    soc0_t = soc.clone()
    progress = torch.as_tensor(cycle.reference_progress(params.reward, params), dtype=dtype, device=powertrain.device)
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


def _simulate_scalar(cycle: Cycle, controller: Controller, soc: Tensor, demand: Tensor, powertrain: Powertrain,
                     record_traces: bool, soc_reference: float | None) -> SimulationResult | None:
    """The scalar engine's run, or None where it does not apply (another device or dtype, no twin, a non-finite
    input: those stay on the torch path, which reports them as it always has)."""
    if powertrain.device.type != "cpu" or powertrain.dtype != torch.float64:
        return None
    if not (bool(torch.isfinite(soc).all()) and bool(torch.isfinite(demand).all())):
        return None
    twin = simulate_scalar.twin_for(controller, powertrain.params, soc.numel())
    if twin is None:
        return None
    params = powertrain.params
    progress = torch.as_tensor(cycle.reference_progress(params.reward, params), dtype=torch.float64).numpy()
    out = simulate_scalar.run(twin, powertrain, demand.numpy(), progress, soc.numpy(), record_traces)
    bad = np.nonzero(out.bad[:, 0] >= 0)[0]
    if bad.size:
        i = int(bad[0])
        raise NumericalError(i, int(out.bad[i, 0]), simulate_scalar.WATCHED[int(out.bad[i, 1])], None, seed=None)
    acc = MetricAccumulator(powertrain, (soc.numel(),), soc_reference=soc_reference, soc0=soc.double())
    acc.sums.copy_(torch.from_numpy(out.sums))
    acc.soc_end.copy_(torch.from_numpy(out.soc_end))
    traces: dict[str, Tensor] = {}
    if record_traces:
        for k, name in enumerate(simulate_scalar.TRACE_COLUMNS):
            col = torch.from_numpy(np.ascontiguousarray(out.traces[:, :, k]))
            traces[name] = col.bool() if name in ("guard_active", "flagged") else col
    return SimulationResult(metrics=acc.result(), traces=traces,
                            time_s=torch.as_tensor(cycle.time_s) if record_traces else None)


def _record(traces: dict[str, list[Tensor]], soc: Tensor, p_dem: Tensor, command: Tensor, flow: PowerFlow) -> None:
    values = dict(soc=soc, power_demand_kw=p_dem, egu_command_kw=command)
    for k in TRACE_FIELDS:
        traces[k].append(values[k] if k in values else getattr(flow, k))
