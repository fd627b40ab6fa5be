"""Dynamic programming: the globally optimal EGU schedule for a known cycle (the benchmark every learner is judged by).

Backward recursion over a uniform SoC grid on ``[soc_min, soc_max]`` (default 20-80 %, 0.01 % steps),
vectorized in torch over grid points x actions. Each stage evaluates the real
:meth:`ems.physics.Powertrain.step` (SoC guard, pack limits and all), costs the step's OEC contribution
(fuel plus chemical battery energy, kJ), and reads the cost-to-go of the next SoC by linear
interpolation. A next SoC outside the grid is infeasible, and so is a step that leaves demand unmet when
another action would not. The terminal constraint is ``SoC_T >= target`` (default SoC_ref) or
``|SoC_T - target| <= tolerance``.

The result carries the optimal cost, a policy table ``[T, N]`` (action per step and grid point) that
:class:`DPController` replays through the same step function, and the replayed trajectory.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor
from tqdm.auto import tqdm

from ems.controllers import ControlInput
from ems.cycles import Cycle
from ems.errors import InputError
from ems.params import TractorParams
from ems.physics import Powertrain

INFEASIBLE = 1e15  # cost-to-go of an infeasible state (finite, so interpolation never makes NaN)
UNMET_PENALTY_KJ_PER_KW = 1e6  # unmet demand is allowed only where every action leaves some unmet


@dataclass
class DPResult:
    """Optimal cost and policy of one cycle."""

    cost_to_go_start_kJ: Tensor  # [N] optimal OEC (kJ) from every grid SoC at t = 0
    policy: Tensor  # [T, N] int16 action index
    soc_grid: Tensor  # [N]
    levels_kw: Tensor  # [A]
    soc_step: float
    soc_min: float
    terminal_soc: float
    terminal_mode: str

    def optimal_oec_MJ(self, soc0: float) -> float:
        """Optimal OEC (MJ) from ``soc0``, by interpolation of the stage-0 cost-to-go."""
        j = _interp(self.cost_to_go_start_kJ, torch.tensor([soc0], dtype=self.soc_grid.dtype), self.soc_min,
                    self.soc_step)
        value = float(j[0])
        return math.inf if value >= INFEASIBLE / 10 else value / 1000.0

    def controller(self) -> "DPController":
        return DPController(self)


def _interp(values: Tensor, soc: Tensor, soc_min: float, step: float) -> Tensor:
    """Linear interpolation of grid ``values`` at ``soc``; outside the grid is infeasible."""
    n = values.shape[-1]
    x = (soc - soc_min) / step
    inside = (x >= -1e-9) & (x <= n - 1 + 1e-9)
    x = x.clamp(0.0, n - 1)
    i = x.floor().clamp(max=n - 2).long()
    f = x - i
    v = values[i] + f * (values[i + 1] - values[i])
    return torch.where(inside, v, torch.full_like(v, INFEASIBLE))


def solve(cycle: Cycle, *, params: TractorParams = TractorParams(), soc_step: float = 1e-4, soc_min: float = 0.20,
          soc_max: float = 0.80, terminal_soc: float | None = None, terminal_mode: str = "at_least",
          terminal_tolerance: float = 1e-3, levels_kw: Tensor | None = None, n_levels: int = 11, device=None,
          progress: bool = False) -> DPResult:
    """Backward DP over the SoC grid; see the module docstring."""
    if not 0 < soc_step <= 0.05:
        raise InputError(f"SoC grid step must lie in (0, 0.05], got {soc_step:g}", field="dp")
    if not 0.0 <= soc_min < soc_max <= 1.0:
        raise InputError("the DP SoC range is empty", field="dp")
    if terminal_mode not in ("at_least", "equal"):
        raise InputError(f"terminal mode must be at_least or equal, got {terminal_mode!r}", field="dp")
    dtype = torch.float64
    pt = Powertrain(params, device=device, dtype=dtype)
    dev = pt.device
    target = params.supervisor.soc_ref if terminal_soc is None else terminal_soc
    n = int(round((soc_max - soc_min) / soc_step)) + 1
    grid = soc_min + soc_step * torch.arange(n, device=dev, dtype=dtype)
    if levels_kw is None:
        levels_kw = torch.linspace(0.0, params.egu.max_power_kw, n_levels, device=dev, dtype=dtype)
    levels_kw = levels_kw.to(device=dev, dtype=dtype)
    n_act = levels_kw.numel()
    if terminal_mode == "at_least":
        feasible_end = grid >= target - 1e-12
    else:
        feasible_end = (grid - target).abs() <= terminal_tolerance + 1e-12
    if not bool(feasible_end.any()):
        raise InputError(f"no grid SoC satisfies the terminal constraint (target {target:g})", field="dp")
    j_next = torch.where(feasible_end, torch.zeros_like(grid), torch.full_like(grid, INFEASIBLE))
    demand = cycle.demand_tensor(device=dev, dtype=dtype)
    n_steps = len(cycle)
    policy = torch.empty((n_steps, n), dtype=torch.int16, device=dev)
    soc_mat = grid.unsqueeze(-1).expand(n, n_act)
    cmd_mat = levels_kw.unsqueeze(0).expand(n, n_act)
    dt = params.vehicle.dt_s
    for t in tqdm(range(n_steps - 1, -1, -1), desc="dp", disable=not progress, leave=False):
        flow = pt.step(soc_mat, demand[t].expand(n, n_act), cmd_mat)
        stage = (flow.fuel_power_kw + flow.batt_chem_power_kw) * dt + UNMET_PENALTY_KJ_PER_KW * flow.unmet_demand_kw
        total = stage + _interp(j_next, flow.soc_next, soc_min, soc_step)
        best, arg = total.min(dim=-1)
        policy[t] = arg.to(torch.int16)
        j_next = best.clamp(max=INFEASIBLE)
    return DPResult(cost_to_go_start_kJ=j_next, policy=policy, soc_grid=grid, levels_kw=levels_kw, soc_step=soc_step,
                    soc_min=soc_min, terminal_soc=target, terminal_mode=terminal_mode)


class DPController:
    """Replays a DP policy: the action of the grid point nearest to the vehicle's SoC at each step."""

    def __init__(self, result: DPResult):
        self.result = result
        self.name = f"dp:{result.soc_step:g}"

    def reset(self, batch_size: int, device=None, dtype=torch.float32) -> None:
        pass

    def __call__(self, obs: ControlInput) -> Tensor:
        r = self.result
        n = r.soc_grid.numel()
        dev = r.policy.device
        soc = obs.soc.to(device=dev, dtype=r.soc_grid.dtype)
        idx = ((soc - r.soc_min) / r.soc_step).round().clamp(0, n - 1).long()
        t = obs.step.to(dev).clamp(max=r.policy.shape[0] - 1)
        action = r.policy[t, idx].long()
        return r.levels_kw[action].to(device=obs.soc.device, dtype=obs.soc.dtype)
