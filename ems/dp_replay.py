"""Replaying a DP solution: the controller and the simulator-free replay of :mod:`ems.dp`'s charged mode.

Both look one step ahead on the kept cost-to-go at the vehicle's own SoC (:func:`_lookahead_kernel`): the
recursion's own transition (:func:`ems.dp_kernels._transition`) with the cell tables and pack limits evaluated at that
SoC (:func:`ems.physics_scalar64.point_tables64`) instead of a grid point's. A result without the cost-to-go (the
constrained modes) is replayed from its policy table at the nearest grid point.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

from ems.controllers import ControlInput, ScalarTwin, plain
from ems import dp_kernels, physics_scalar64
from ems.dp_kernels import INFEASIBLE, _read, _transition
from ems.jit import compile_notice, stamp_dependencies
from ems.jit import numba as nb
from ems.metrics import shortfall_charge_kJ
from ems.physics import Powertrain
from ems.physics_scalar64 import cell_limits64, constants64


def replay(result, soc0) -> dict[str, np.ndarray]:
    """The ``charged`` mode's replay from each ``soc0`` without the simulator: ``charged_oec_MJ``, ``oec_MJ``,
    ``unmet_demand_kWh`` and ``end_soc`` per start, from the lookahead kernel's own transitions (what
    ``simulate(cycle, result.controller(), soc0)`` reports, to summation rounding; tested)."""
    if result.cost_to_go_kJ is None:
        raise ValueError("replay needs the charged mode's cost-to-go")
    soc = np.array(soc0, dtype=np.float64).reshape(-1).copy()
    stage_sum, unmet_sum = np.zeros_like(soc), np.zeros_like(soc)
    with compile_notice("the DP replay kernel", _replay_kernel):
        _replay_kernel(soc, stage_sum, unmet_sum, result.demand_kw.numpy(), *lookahead_args(result))
    terminal = shortfall_charge_kJ(torch.from_numpy(soc), result.params).numpy()
    dt = result.params.vehicle.dt_s
    return {"charged_oec_MJ": (stage_sum + terminal) / 1000.0,
            "oec_MJ": (stage_sum - result.unmet_kJ_per_kW * unmet_sum) / 1000.0,
            "unmet_demand_kWh": unmet_sum * dt / 3600.0, "end_soc": soc}


class DPController:
    """Replays a DP solution: by one-step lookahead on the cost-to-go where the result keeps it (``charged``),
    else the policy table's action at the grid point nearest to the vehicle's SoC."""

    def __init__(self, result):
        self.result = result
        self.name = f"dp:{result.soc_step:g}"
        self._lookahead_args: tuple | None = None

    def reset(self, batch_size: int, device=None, dtype=torch.float32) -> None:
        pass

    def __call__(self, obs: ControlInput) -> Tensor:
        if self.result.cost_to_go_kJ is not None:
            return self._lookahead(obs)
        r = self.result
        n = r.soc_grid.numel()
        dev = r.policy.device
        soc = obs.soc.to(device=dev, dtype=r.soc_grid.dtype)
        idx = ((soc - r.soc_min) / r.soc_step).round().clamp(0, n - 1).long()
        t = obs.step.to(dev).clamp(max=r.policy.shape[0] - 1)
        action = r.policy[t, idx].long()
        return r.levels_kw[action].to(device=obs.soc.device, dtype=obs.soc.dtype)

    def scalar_twin(self) -> ScalarTwin | None:
        """The lookahead replay for :mod:`ems.simulate_scalar` (the policy-table replay has none)."""
        if not plain(self, DPController) or self.result.cost_to_go_kJ is None:
            return None
        return ScalarTwin("dp", (), self.result.levels_kw, self.result.params, self.result)

    def _lookahead(self, obs: ControlInput) -> Tensor:
        """The level minimizing the stage cost plus the interpolated cost-to-go of the next SoC, at the vehicle's own
        SoC (:func:`_lookahead_kernel`, the recursion's own transition)."""
        if self._lookahead_args is None:
            self._lookahead_args = lookahead_args(self.result)
        soc = obs.soc.detach().to(device="cpu", dtype=torch.float64).reshape(-1).numpy()
        demand = obs.power_demand_kw.detach().to(device="cpu", dtype=torch.float64).reshape(-1).numpy()
        t = obs.step.detach().to("cpu").reshape(-1).numpy().astype(np.int64)
        actions = np.empty(soc.shape[0], dtype=np.int64)
        with compile_notice("the DP replay kernel", _lookahead_kernel):
            _lookahead_kernel(soc, demand, t, *self._lookahead_args, actions)
        levels = self.result.levels_kw.to("cpu")[torch.from_numpy(actions)]
        return levels.to(device=obs.soc.device, dtype=obs.soc.dtype)


def lookahead_args(r) -> tuple:
    """The arrays :func:`_lookahead_kernel` reads after its per-step inputs: the cost-to-go, the levels, the cell
    tables, the cell's current limits, the constants of :func:`_transition`."""
    pt = Powertrain(r.params, dtype=torch.float64)
    ocv_pts, res_pts = pt.cell_table_points()
    consts = constants64(pt, r.soc_min, r.soc_step, r.unmet_kJ_per_kW, INFEASIBLE, r.soc_grid.numel(), r.guard_split,
                         r.extrap_kJ)
    return (r.cost_to_go_kJ.detach().to("cpu").numpy(), r.levels_kw.detach().to("cpu").double().numpy(),
            ocv_pts.numpy(), res_pts.numpy(), cell_limits64(r.params), consts)


_point_tables = nb.njit(inline="always")(physics_scalar64.point_tables64)


@nb.njit(inline="always")
def lookahead_choice(soc, d, row, levels, ocv_pts, res_pts, cell, c, tab):
    """The first level index minimizing :func:`_transition`'s stage cost plus the cost-to-go ``row`` of the next
    stage read as the recursion reads it, at SoC ``soc`` and demand ``d`` (kW), with that transition's stage cost
    (kJ), next SoC and unmet demand (kW); ``tab`` is a scratch array of 6."""
    infeasible = c[12]
    strict = c[14] >= 0.0
    _point_tables(soc, ocv_pts, res_pts, cell, c, tab)
    best = np.inf
    arg = 0
    best_stage = 0.0
    best_soc = soc
    best_unmet = 0.0
    for a in range(levels.shape[0]):
        stage, inside, k, f, soc_next, unmet = _transition(0, levels[a], d, tab[0:1], tab[1:2], tab[2:3], tab[3:4],
                                                           tab[4:5], tab[5:6], c)
        v = _read(row, k, f, infeasible, strict, c) if inside else infeasible
        if stage + v < best:
            best = stage + v
            arg = a
            best_stage = stage
            best_soc = soc_next
            best_unmet = unmet
    return arg, best_stage, best_soc, best_unmet


@nb.njit(cache=True, nogil=True)
def _lookahead_kernel(soc, demand, step, history, levels, ocv_pts, res_pts, cell, c, actions):
    """Per vehicle, :func:`lookahead_choice` on the cost-to-go of stage ``step + 1``; twin of the recursion's inner
    loop at an off-grid SoC."""
    last = history.shape[0] - 2
    tab = np.empty(6)
    for b in range(soc.shape[0]):
        actions[b] = lookahead_choice(soc[b], demand[b], history[min(step[b], last) + 1], levels, ocv_pts, res_pts,
                                      cell, c, tab)[0]


@nb.njit(cache=True, nogil=True)
def _replay_kernel(soc, stage_sum, unmet_sum, demand, history, levels, ocv_pts, res_pts, cell, c):
    """:func:`lookahead_choice` at every step of the cycle for each vehicle, stepping its SoC and adding the chosen
    transition's stage cost (kJ) into ``stage_sum`` and its unmet demand (kW) into ``unmet_sum``; ``soc`` ends as
    the end SoC."""
    tab = np.empty(6)
    for b in range(soc.shape[0]):
        for t in range(demand.shape[0]):
            _, stage, soc_next, unmet = lookahead_choice(soc[b], demand[t], history[t + 1], levels, ocv_pts, res_pts,
                                                         cell, c, tab)
            stage_sum[b] += stage
            unmet_sum[b] += unmet
            soc[b] = soc_next


stamp_dependencies((_lookahead_kernel, _replay_kernel), (dp_kernels, physics_scalar64))
