"""Dynamic programming: the globally optimal EGU schedule for a known cycle (the benchmark every learner is judged by).

Backward recursion over a uniform SoC grid on ``[soc_min, soc_max]`` (default 20-80 %, 0.01 % steps),
vectorized in torch over grid points x actions. Each stage evaluates the real
:meth:`ems.physics.Powertrain.step` (SoC guard, pack limits and all), costs the step's OEC contribution
(fuel plus chemical battery energy, kJ), and reads the cost-to-go of the next SoC by linear
interpolation. A next SoC outside the grid is infeasible.

Terminal modes:

* ``charged`` (the default, the yardstick every "% of DP" uses): DP minimizes the charged OEC of
  :mod:`ems.metrics` itself. The terminal cost is the standstill recharge to SoC_ref
  (:func:`ems.metrics.shortfall_charge_kJ`, zero above it) and unmet demand costs the fuel that would have
  delivered it at the EGU's best efficiency, so DP and every controller are scored by the same function and no
  controller over the same EGU levels can end cheaper by falling short. The cost-to-go of every stage is kept
  (``[T + 1, N]``), and :class:`~ems.dp_replay.DPController` replays by one-step lookahead on it: at the vehicle's own SoC it
  takes the action minimizing the stage cost plus the interpolated cost-to-go of the next SoC, which removes the
  nearest-grid-point error of a policy-table replay.
* ``at_least`` / ``equal`` (the constrained DP of earlier releases): ``SoC_T >= target`` or
  ``|SoC_T - target| <= tolerance`` as a hard constraint, a step that leaves demand unmet infeasible when another
  action would not, and a replay of the policy table ``[T, N]`` at the grid point nearest to the SoC.

Two engines solve the same recursion: ``torch`` (the original, batched tensor ops over grid x actions on
any device) and ``fused`` (its twin, :func:`_backward_kernel`, a Numba loop over the grid in parallel that
evaluates the step operation for operation as :meth:`ems.physics.Powertrain.step` in float64, about 5-10x
faster on the CPU, and bit for bit equal to the torch engine on the CPU, tested). ``auto`` takes the
fused engine on the CPU.
"""

from __future__ import annotations

import math

import numpy as np
from dataclasses import dataclass

import torch
from torch import Tensor
from tqdm.auto import tqdm

from ems.cycles import Cycle
from ems.errors import InputError
from ems.resources import Need, require
from ems.dp_kernels import INFEASIBLE, UNMET_PENALTY_KJ_PER_KW, _backward_kernel, _tabulate
from ems.dp_replay import DPController, replay
from ems.jit import compile_notice
from ems.metrics import shortfall_charge_kJ, unmet_price_per_kJ
from ems.params import TractorParams
from ems.physics import Powertrain
from ems.physics_scalar64 import constants64

DP_ENGINES = ("auto", "fused", "torch")
TERMINAL_MODES = ("charged", "at_least", "equal")


# [decision] the most a charged replay may cost above DP's own value (:meth:`DPResult.require_consistent`): the
# interpolation's part is below 0.02 % on the tractor's yardstick grid (2.5e-5) and on the car's E8 cells at 1e-4; the
# runaway it catches costs 10 % (the car on trip5 at 2e-4)
VALUE_GAP_PCT = 0.5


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
    params: TractorParams = TractorParams()
    cost_to_go_kJ: Tensor | None = None  # [T + 1, N] float64, the ``charged`` mode's cost-to-go of every stage
    unmet_kJ_per_kW: float = UNMET_PENALTY_KJ_PER_KW  # the stage cost of 1 kW unmet for one step
    guard_split: int = -1  # grid points below the guard's threshold, read apart from the rest (``_interp``)
    demand_kw: Tensor | None = None  # [T] float64 on the CPU, the cycle's demand (for :func:`ems.dp_replay.replay`)
    extrap_kJ: float = 0.0  # the bound of the split grid's extrapolation per cell (:func:`_interp`)

    def optimal_oec_MJ(self, soc0: float) -> float:
        """Optimal objective (MJ) from ``soc0``, by interpolation of the stage-0 cost-to-go: the charged OEC in the
        ``charged`` mode, the OEC under the terminal constraint otherwise."""
        j = _interp(self.cost_to_go_start_kJ, torch.tensor([soc0], dtype=self.soc_grid.dtype), self.soc_min,
                    self.soc_step)
        value = float(j[0])
        return math.inf if value >= INFEASIBLE / 10 else value / 1000.0

    def require_feasible(self, soc0, cycle_name: str = "the cycle") -> None:
        """Raise :class:`~ems.errors.InputError` where a start in ``soc0`` (a float or a sequence) has no feasible
        path on this grid. A read beside an infeasible grid point counts as infeasible (:func:`_interp`), so where
        the SoC must fall for long stretches (demand near the EGU's full power) the feasible region's edge rises by
        up to one step per stage, and a coarse grid can call a feasible start infeasible: its replay then ends
        below the grid and its cost is not the optimum (held7 from 30 % at 1e-4: 871.8 MJ, 854.3 at 5e-5)."""
        starts = [float(s) for s in torch.as_tensor(soc0, dtype=torch.float64).reshape(-1)]
        bad = [s for s in starts if math.isinf(self.optimal_oec_MJ(s))]
        if bad:
            raise InputError(f"DP at SoC step {self.soc_step:g} finds no feasible path from SoC0 {bad[0]:g} on "
                             f"{cycle_name} (the grid's floor is {self.soc_min:g}, and its feasible edge rises by up to "
                             f"one step per stage where the SoC must fall); solve on a finer grid, e.g. "
                             f"dp:{self.soc_step / 4:g}", field="dp")

    def require_consistent(self, soc0, cycle_name: str = "the cycle") -> dict[str, np.ndarray]:
        """The ``charged`` mode's replay from each start in ``soc0`` (:meth:`replay`), after checking that none costs
        more than :data:`VALUE_GAP_PCT` % above the optimum the cost-to-go promises (:meth:`optimal_oec_MJ`); raise
        :class:`~ems.errors.InputError` where one does.

        The two are the same function (the charged OEC), so they differ by the grid's interpolation alone, unless
        the split grid's extrapolated read below SoC_ref feeds itself: where the guard's charge from the last grid
        point below SoC_ref ends short of SoC_ref, that point reads the cost-to-go of its own cell extrapolated with
        a factor above 1, the error grows stage after stage up to the extrapolation's bound, and the cost-to-go
        falls below any real cost. A small pack (the car's 21 kWh: its guard's charge at highway demand moves the
        SoC about 1e-4 a step) meets this at grid steps the tractor's 74 kWh pack does not (the car on trip5
        from SoC0 50 % at the step 2e-4: a value of 233.2 MJ, a replay of 257.6 MJ; at 1e-4: 254.53 and 254.55)."""
        self.require_feasible(soc0, cycle_name)
        out = self.replay(soc0)
        starts = [float(s) for s in torch.as_tensor(soc0, dtype=torch.float64).reshape(-1)]
        for start, charged in zip(starts, out["charged_oec_MJ"]):
            value = self.optimal_oec_MJ(start)
            gap_MJ = float(charged) - value
            if gap_MJ > VALUE_GAP_PCT / 100.0 * abs(value) + 1e-9:  # 1e-9 MJ of rounding where the value is 0
                gap = f"{100.0 * gap_MJ / abs(value):.2f} %" if value else f"{gap_MJ:.3g} MJ"
                raise InputError(f"DP at SoC step {self.soc_step:g} on {cycle_name}: its replay from SoC0 {start:g} "
                                 f"costs {float(charged):.3f} MJ, {gap} above the optimum its cost-to-go "
                                 f"promises ({value:.3f} MJ), so the cost-to-go is not a real cost on this grid (the "
                                 f"guard's charge moves the SoC less than one step); solve on a finer grid, e.g. "
                                 f"dp:{self.soc_step / 2:g}", field="dp")
        return out

    def controller(self) -> DPController:
        """A :class:`~ems.dp_replay.DPController` replaying this solution."""
        return DPController(self)

    def replay(self, soc0) -> dict[str, np.ndarray]:
        """The ``charged`` mode's replay from each ``soc0`` without the simulator (:func:`ems.dp_replay.replay`)."""
        return replay(self, soc0)


def _interp(values: Tensor, soc: Tensor, soc_min: float, step: float, split: int = -1,
            soc_ref: float = 0.0, extrap_kJ: float = 0.0) -> Tensor:
    """Linear interpolation of grid ``values`` at ``soc``; outside the grid is infeasible.

    With ``split >= 0`` (the ``charged`` mode) the grid's first ``split`` points lie below the SoC guard's
    threshold ``soc_ref`` and the rest at or above it, and a SoC on either side is read from the points of its
    own side only (extrapolating across the last cell before the threshold): the cost-to-go jumps at the guard,
    whose forced charge starts below it, and an interpolation across the jump would smear it over a grid cell.
    There a SoC next to an infeasible grid point is infeasible too, so that every finite cost-to-go is a real
    cost (a mixture with the infeasible cost could not be extrapolated). An extrapolation ``e`` cells beyond its cell
    is held within ``e * extrap_kJ`` of the cell's values (:func:`extrapolation_bound_kJ`, a slope no real
    cost-to-go reaches), so that each stage can add at most ``extrap_kJ`` to the sup norm: the recursion is bounded
    by construction, where the free extrapolation could amplify itself stage after stage."""
    n = values.shape[-1]
    x = (soc - soc_min) / step
    inside = (x >= -1e-9) & (x <= n - 1 + 1e-9)
    x = x.clamp(0.0, n - 1)
    i = x.floor().clamp(max=n - 2)
    if split >= 0:
        below = soc < soc_ref
        i = torch.where(below, i.clamp(max=split - 2), i.clamp(min=split, max=n - 2))
    i = i.long()
    f = x - i
    lo, hi = values[i], values[i + 1]
    v = lo + f * (hi - lo)
    if split >= 0:
        e = torch.maximum(f - 1.0, -f) * extrap_kJ
        held = torch.minimum(torch.maximum(v, torch.minimum(lo, hi) - e), torch.maximum(lo, hi) + e)
        v = torch.where((f < 0.0) | (f > 1.0), held, v)
    if split >= 0:  # strict: next to an infeasible point is infeasible (no mixture to extrapolate from)
        inside = inside & (torch.maximum(lo, hi) < INFEASIBLE)
    return torch.where(inside, v, torch.full_like(v, INFEASIBLE))


EXTRAP_SLOPE_FACTOR = 10.0  # [decision] the tractor's cost-to-go is at most 2.8x as steep as its terminal cost
# (1.51e6 kJ per unit SoC, tow1..4 at the step 1e-4), so the bound holds it free by a margin of 3.6


def extrapolation_bound_kJ(params: TractorParams, soc_min: float, soc_step: float) -> float:
    """The most an extrapolated read of :func:`_interp` may leave its cell's values per cell (kJ): the grid step times
    :data:`EXTRAP_SLOPE_FACTOR` times the steepest slope of the terminal cost (the standstill recharge at the grid's
    floor)."""
    g = torch.tensor([soc_min, soc_min + soc_step], dtype=torch.float64)
    s = shortfall_charge_kJ(g, params)
    return EXTRAP_SLOPE_FACTOR * abs(float(s[0] - s[1]))


def guard_split(grid: Tensor, soc_ref: float) -> int:
    """How many grid points lie below ``soc_ref`` when both sides hold at least two (else -1: no split)."""
    split = int((grid < soc_ref).sum())
    return split if 2 <= split <= grid.numel() - 2 else -1


CHARGED_SOC_MIN = 0.10  # the charged mode's grid floor: below SoC_ref's guard a heavy tow still drains the pack
# (a tuned ECMS dips to 18.9 % on tow4 at minute 37-57), and DP must reach every SoC a controller reaches


def solve(cycle: Cycle, *, params: TractorParams = TractorParams(), soc_step: float = 1e-4, soc_min: float | None = None,
          soc_max: float = 0.80, terminal_soc: float | None = None, terminal_mode: str = "charged",
          terminal_tolerance: float = 1e-3, levels_kw: Tensor | None = None, n_levels: int = 11, device=None,
          progress: bool = False, engine: str = "auto") -> DPResult:
    """Backward DP over the SoC grid; see the module docstring. ``soc_min`` defaults to 10 % in the charged mode
    (:data:`CHARGED_SOC_MIN`) and to 20 % in the constrained ones."""
    if engine not in DP_ENGINES:
        raise InputError(f"DP engine must be one of {', '.join(DP_ENGINES)}, got {engine!r}", field="dp")
    if soc_min is None:
        soc_min = CHARGED_SOC_MIN if terminal_mode == "charged" else 0.20
    if not 0 < soc_step <= 0.05:
        raise InputError(f"SoC grid step must lie in (0, 0.05], got {soc_step:g}", field="dp")
    if not 0.0 <= soc_min < soc_max <= 1.0:
        raise InputError("the DP SoC range is empty", field="dp")
    if terminal_mode not in TERMINAL_MODES:
        raise InputError(f"terminal mode must be one of {', '.join(TERMINAL_MODES)}, got {terminal_mode!r}",
                         field="dp")
    charged = terminal_mode == "charged"
    if charged and terminal_soc is not None and terminal_soc != params.supervisor.soc_ref:
        raise InputError("the charged terminal cost recharges to SoC_ref; use terminal_mode='at_least' for "
                         f"another target ({terminal_soc:g})", field="dp")
    dtype = torch.float64
    n = int(round((soc_max - soc_min) / soc_step)) + 1
    n_act_estimate = n_levels if levels_kw is None else int(levels_kw.numel())
    # the policy table (int16, steps x grid) and one step's float64 working arrays (grid x actions, a dozen)
    needs = [Need("the DP policy table", 2.0 * len(cycle) * n, f"dp:{soc_step:g} (the SoC grid step)"),
             Need("the DP step's working arrays", 8.0 * 12 * n * n_act_estimate, f"dp:{soc_step:g} (the SoC grid step)")]
    if charged:
        needs.append(Need("the DP cost-to-go of every stage", 8.0 * (len(cycle) + 1) * n,
                          f"dp:{soc_step:g} (the SoC grid step)"))
    require(needs, force_flag=None)
    pt = Powertrain(params, device=device, dtype=dtype)
    dev = pt.device
    target = params.supervisor.soc_ref if terminal_soc is None else terminal_soc
    grid = soc_min + soc_step * torch.arange(n, device=dev, dtype=dtype)
    if levels_kw is None:
        levels_kw = torch.linspace(0.0, params.egu.max_power_kw, n_levels, device=dev, dtype=dtype)
    levels_kw = levels_kw.to(device=dev, dtype=dtype)
    n_act = levels_kw.numel()
    split = guard_split(grid, params.supervisor.soc_ref) if charged else -1
    extrap_kJ = extrapolation_bound_kJ(params, soc_min, soc_step) if charged else 0.0
    if charged:
        j_next = shortfall_charge_kJ(grid, params).to(device=dev, dtype=dtype)
        unmet_cost = params.vehicle.dt_s * unmet_price_per_kJ(params)
    else:
        if terminal_mode == "at_least":
            feasible_end = grid >= target - 1e-12
        else:
            feasible_end = (grid - target).abs() <= terminal_tolerance + 1e-12
        if not bool(feasible_end.any()):
            raise InputError(f"no grid SoC satisfies the terminal constraint (target {target:g})", field="dp")
        j_next = torch.where(feasible_end, torch.zeros_like(grid), torch.full_like(grid, INFEASIBLE))
        unmet_cost = UNMET_PENALTY_KJ_PER_KW
    demand = cycle.demand_tensor(device=dev, dtype=dtype)
    n_steps = len(cycle)
    policy = torch.empty((n_steps, n), dtype=torch.int16, device=dev)
    history = torch.empty((n_steps + 1, n), dtype=dtype, device=dev) if charged else None
    if history is not None:
        history[n_steps] = j_next
    common = dict(soc_grid=grid, levels_kw=levels_kw, soc_step=soc_step, soc_min=soc_min, terminal_soc=target,
                  terminal_mode=terminal_mode, params=params, cost_to_go_kJ=history, unmet_kJ_per_kW=unmet_cost,
                  guard_split=split, extrap_kJ=extrap_kJ, demand_kw=demand.detach().to("cpu") if charged else None)
    soc_mat = grid.unsqueeze(-1).expand(n, n_act)
    cmd_mat = levels_kw.unsqueeze(0).expand(n, n_act)
    dt = params.vehicle.dt_s
    if engine == "fused" and dev.type != "cpu":
        raise InputError(f"the fused DP engine runs on the CPU, not on {dev}", field="dp")
    if engine != "torch" and dev.type == "cpu":
        j0, pol = _solve_fused(pt, grid, levels_kw, demand, j_next, soc_min, soc_step, progress, unmet_cost, history,
                               split, extrap_kJ)
        return DPResult(cost_to_go_start_kJ=_check_bounded(j0, soc_step), policy=pol, **common)
    for t in tqdm(range(n_steps - 1, -1, -1), desc="dp", disable=not progress, leave=False):
        flow = pt.step(soc_mat, demand[t].expand(n, n_act), cmd_mat)
        stage = (flow.fuel_power_kw + flow.batt_chem_power_kw) * dt + unmet_cost * flow.unmet_demand_kw
        total = stage + _interp(j_next, flow.soc_next, soc_min, soc_step, split, params.supervisor.soc_ref,
                                extrap_kJ)
        best, arg = total.min(dim=-1)
        policy[t] = arg.to(torch.int16)
        j_next = best.clamp(max=INFEASIBLE)
        if history is not None:
            history[t] = j_next
    return DPResult(cost_to_go_start_kJ=_check_bounded(j_next, soc_step), policy=policy, **common)


def _check_bounded(j0: Tensor, soc_step: float) -> Tensor:
    """Refuse a cost-to-go below any real cycle's (-1 PJ): the guard's one-sided extrapolation (:func:`_interp`) can
    amplify itself stage after stage on some vehicles and grids, and its policy would be silently poor."""
    if bool((j0 < -1e12).any()):
        raise InputError(f"the DP's cost-to-go diverged on this vehicle and cycle at the SoC grid step {soc_step:g} "
                         "(the guard's extrapolation across SoC_ref); try a coarser step, e.g. dp:0.0002", field="dp")
    return j0


def _solve_fused(pt: Powertrain, grid: Tensor, levels_kw: Tensor, demand: Tensor, j_end: Tensor, soc_min: float,
                 soc_step: float, progress: bool, unmet_cost: float, history: Tensor | None,
                 split: int, extrap_kJ: float) -> tuple[Tensor, Tensor]:
    """The fused engine: per-grid-point cell tables and pack limits once (they do not depend on the step, and
    are the torch step's own tensors), then the backward recursion in :func:`_backward_kernel`."""
    p = pt.params
    ocv, res = pt.cell_tables(grid)
    p_dis, p_chg = pt.pack_power_limits_kw(grid, ocv, res)
    guard = (grid < p.supervisor.soc_ref).to(grid.dtype)
    n_steps, n = demand.numel(), grid.numel()
    policy = np.empty((n_steps, n), dtype=np.int16)
    j = j_end.numpy().copy()
    consts = constants64(pt, soc_min, soc_step, unmet_cost, INFEASIBLE, n, split, extrap_kJ)
    args = (grid.numpy(), ocv.numpy(), res.numpy(), p_dis.numpy(), p_chg.numpy(), guard.numpy(), levels_kw.numpy())
    d_np = demand.numpy()
    values, counts = np.unique(d_np, return_counts=True)
    d_tab = float(values[counts.argmax()])  # the most frequent demand (zero on a towing cycle)
    n_act = levels_kw.numel()
    tabs = (np.empty((n, n_act)), np.empty((n, n_act), dtype=np.bool_), np.empty((n, n_act), dtype=np.int64),
            np.empty((n, n_act)))
    # the charged mode keeps every stage's cost-to-go (a view of ``history``); the others a dummy row
    hist = history.numpy() if history is not None else np.empty((1, n))
    record = history is not None
    with compile_notice("the fused DP kernels", _tabulate, _backward_kernel):
        _tabulate(d_tab, *args, consts, *tabs)
        if not _backward_kernel.signatures:  # compile it inside the notice: one tiny stage-free call
            _backward_kernel(j, policy, hist, record, d_np, n_steps, n_steps, *args, consts, d_tab, *tabs)
    chunk = 256  # stages per kernel call, so that the progress bar moves
    with tqdm(total=n_steps, desc="dp", disable=not progress, leave=False) as bar:
        stop = n_steps
        while stop > 0:
            start = max(0, stop - chunk)
            _backward_kernel(j, policy, hist, record, d_np, start, stop, *args, consts, d_tab, *tabs)
            bar.update(stop - start)
            stop = start
    return torch.from_numpy(j), torch.from_numpy(policy)
