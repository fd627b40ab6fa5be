"""A table fitted to DP's action values on training cycles, frozen on cycles it never saw, from every start.

Issue 25 asks for learners that learn "from DP's solutions on training cycles". This is the study that says
whether that is worth building as a learner kind: a greedy table over causal features, fitted by DAgger to the
regret of each action under DP's own cost-to-go, then frozen and judged against DP and the energy-budget ECMS
(``ecms-budget``, the best causal rule) on tow2..tow4 and the held-out held0..held9 from SoC0 30/50/70 %.

The features are exactly what the budget ECMS sees (:mod:`ems.ecms_budget`), nothing about the demand ahead: the
step's DC-link demand (kW), the budget ratio ``r = E_usable / (d_hat * t_left)`` (the pack's usable energy over
the demand expected for the rest of the shift) and the shift's time fraction.

Fitting (DAgger): roll out a policy from starts spread over [0.28, 0.75] on every training cycle; at each visited
state take every action's value ``Q(a) = stage cost + J_{t+1}(SoC')`` from DP's kept cost-to-go (the replay's own
transition, :mod:`ems.dp_replay`); add each action's regret ``Q(a) - min Q`` into the state's table cell; the
table acts by the least summed regret. Round 0 rolls out the budget ECMS, later rounds the table itself, and the
data of every round is kept. Training cycles: tow1 and ``--generated`` cycles of the four recipes with seeds
``20000 + 13 j`` (never a held-out seed, 9000 + 17 i, nor a tow seed).

    python benchmarks/dp_imitation.py --out runs/dp_imitation.json      # about 10 minutes on 2 cores

``benchmarks/dp_imitation_net.py`` fits a network ensemble to the same regrets, with the SoC and the expected demand
rate as inputs too.
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

import ems.cycles as cycles
from ems import dp
from ems.cycles import generate as gen
from ems.dp_kernels import _read, _transition
from ems.dp_replay import _point_tables, lookahead_args
from ems.ecms_budget import PEAK_RESERVE, BudgetECMSController, cycle_plan, usable_energy_kJ
from ems.jit import numba as nb
from ems.params import TractorParams
from ems.physics import Powertrain
from ems.simulate import simulate

SOC0 = (0.3, 0.5, 0.7)
TRAIN_STARTS = tuple(np.linspace(0.28, 0.75, 8))
TARGETS = {0.3: 101.5, 0.5: 101.5, 0.7: 103.0}  # issue 25's bars for the causal rule
RATIO_EDGES = np.array([0.0, 0.05, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 1.0, 1.2, 1.5, 2.0, 3.0])
TIME_BINS = 4
DEMAND_BINS = 16
TAU_S = 1200.0  # the budget ECMS's prior weight (s)
REGRET_CAP_KJ = 1e5  # an infeasible action's regret, so that one such sample does not swamp a cell
PLAN_DRAWS = 2  # with dp_imitation_net.py --plan-noise, the plans drawn for each training cycle in each round


@nb.njit(cache=True)
def _q_values(soc, demand, step, history, levels, ocv_pts, res_pts, cell, c, q):
    """``q[b, a]``: the stage cost plus the next stage's cost-to-go of level ``a`` at SoC ``soc[b]`` and demand
    ``demand[b]`` at step ``step[b]``, read as :func:`ems.dp_replay.lookahead_choice` reads it."""
    infeasible = c[12]
    strict = c[14] >= 0.0
    tab = np.empty(6)
    last = history.shape[0] - 2
    for b in range(soc.shape[0]):
        _point_tables(soc[b], ocv_pts, res_pts, cell, c, tab)
        row = history[min(step[b], last) + 1]
        for a in range(levels.shape[0]):
            stage, inside, k, f, _, _ = _transition(0, levels[a], demand[b], tab[0:1], tab[1:2], tab[2:3], tab[3:4],
                                                    tab[4:5], tab[5:6], c)
            q[b, a] = stage + (_read(row, k, f, infeasible, strict, c) if inside else infeasible)


class Binning:
    """The table's cell of each state: demand bin x budget-ratio bin x time-fraction bin."""

    def __init__(self, demand_edges: np.ndarray):
        self.demand_edges = demand_edges
        self.shape = (len(demand_edges) + 1, len(RATIO_EDGES) + 1, TIME_BINS)

    def cells(self, demand_kw: np.ndarray, ratio: np.ndarray, time_fraction: np.ndarray) -> np.ndarray:
        d = np.searchsorted(self.demand_edges, demand_kw, side="right")
        r = np.searchsorted(RATIO_EDGES, ratio, side="right")
        t = np.minimum((time_fraction * TIME_BINS).astype(np.int64), TIME_BINS - 1)
        return (d * self.shape[1] + r) * self.shape[2] + t


def budget_ratio(soc: torch.Tensor, demand_so_far_kJ: torch.Tensor, t_s: torch.Tensor, duration_s: float,
                 prior_kw: float, pt: Powertrain) -> torch.Tensor:
    """``E_usable / (d_hat * t_left)`` as :class:`~ems.ecms_budget.BudgetECMSController` computes it (no safety)."""
    dt = pt.params.vehicle.dt_s
    rate_kw = (prior_kw * TAU_S + demand_so_far_kJ) / (TAU_S + t_s)
    return usable_energy_kJ(soc, pt) / (rate_kw * (duration_s - t_s).clamp(min=dt))


class TableController:
    """The fitted table as a controller: batch of states in, batch of EGU powers out."""

    def __init__(self, table: np.ndarray, binning: Binning, duration_s: float, params: TractorParams,
                 n_levels: int = 11):
        self.table, self.binning, self.duration_s, self.params = table, binning, float(duration_s), params
        self.prior_kw = params.reward.expected_demand_kw
        self.levels_kw = torch.linspace(0.0, params.egu.max_power_kw, n_levels, dtype=torch.float64)
        self.name = "dp-imitation table"

    def reset(self, batch_size: int, device=None, dtype=torch.float32) -> None:
        self._pt = Powertrain(self.params, device=device, dtype=dtype)
        self._demand_kJ = torch.zeros(batch_size, device=device, dtype=dtype)

    def __call__(self, obs) -> torch.Tensor:
        dt = self.params.vehicle.dt_s
        t_s = obs.step.to(obs.soc.dtype) * dt
        ratio = budget_ratio(obs.soc, self._demand_kJ, t_s, self.duration_s, self.prior_kw, self._pt)
        cell = self.binning.cells(obs.power_demand_kw.double().cpu().numpy(), ratio.double().cpu().numpy(),
                                  (t_s / self.duration_s).double().cpu().numpy())
        self._demand_kJ = self._demand_kJ + obs.power_demand_kw * dt
        return self.levels_kw[torch.from_numpy(self.table.reshape(-1)[cell])].to(obs.soc)


def training_cycles(n_generated: int) -> list[cycles.Cycle]:
    out = [cycles.load("tow1")]
    for j in range(n_generated):
        recipe = replace(gen.RECIPES[j % 4], name=f"train{j}", seed=20000 + 13 * j)
        out.append(cycles.parse_csv(gen.to_csv(gen.generate(recipe)), source=f"generated:{recipe.name}",
                                    name=recipe.name))
    return out


def samples(cycle, result, controller, params: TractorParams, starts=TRAIN_STARTS,
            plan: dict | None = None) -> tuple[np.ndarray, ...]:
    """Each visited state's features and every action's regret (kJ), from ``controller`` rolled out from
    ``starts`` on ``cycle``: ``(demand_kw, ratio, time_fraction, regret, rate_kw, soc, peak_left_kJ)``, one row a
    state. ``plan`` (:func:`ems.ecms_budget.cycle_plan`'s keywords): the ratio and the rate are the planned budget
    ECMS's (:func:`planned_features`), and ``peak_left_kJ`` the plan's demand above the EGU's power still to come
    (zero without a plan)."""
    starts = torch.tensor(starts, dtype=torch.float64)
    sim = simulate(cycle, controller, starts, params=params, dtype=torch.float64)
    soc = sim.traces["soc"]  # [T, B], the SoC at the start of each step
    n_steps, n_starts = soc.shape
    dt = params.vehicle.dt_s
    demand = torch.as_tensor(cycle.power_demand_kw, dtype=torch.float64)
    t_s = torch.arange(n_steps, dtype=torch.float64) * dt
    before = lambda x: torch.cat((x.new_zeros(1), torch.cumsum(x, 0)[:-1])) * dt  # noqa: E731 - kJ before each step
    so_far = before(demand)
    pt = Powertrain(params, dtype=torch.float64)
    if plan is None:
        ratio = budget_ratio(soc, so_far[:, None], t_s[:, None], cycle.duration_s, params.reward.expected_demand_kw,
                             pt)
        rate = ((params.reward.expected_demand_kw * TAU_S + so_far) / (TAU_S + t_s))[:, None].expand(n_steps, n_starts)
        peak_left = torch.zeros_like(soc)
    else:
        peak_so_far = before((demand - params.egu.max_power_kw).clamp(min=0.0))
        ratio, rate, peak_left = planned_features(soc, so_far[:, None], peak_so_far[:, None], t_s[:, None],
                                                  cycle.duration_s, plan, pt)
        rate, peak_left = rate.expand(n_steps, n_starts), peak_left.expand(n_steps, n_starts)
    flat_soc = soc.reshape(-1).numpy().copy()
    flat_demand = demand[:, None].expand(n_steps, n_starts).reshape(-1).numpy().copy()
    flat_step = torch.arange(n_steps)[:, None].expand(n_steps, n_starts).reshape(-1).numpy().astype(np.int64)
    args = lookahead_args(result)
    q = np.empty((flat_soc.shape[0], args[1].shape[0]))
    _q_values(flat_soc, flat_demand, flat_step, *args, q)
    regret = np.minimum(q - q.min(1, keepdims=True), REGRET_CAP_KJ)
    frac = (t_s / cycle.duration_s)[:, None].expand(n_steps, n_starts).reshape(-1).numpy()
    return (flat_demand, ratio.reshape(-1).numpy(), frac, regret, rate.reshape(-1).numpy(), flat_soc,
            peak_left.reshape(-1).numpy())


def planned_features(soc: torch.Tensor, demand_so_far_kJ: torch.Tensor, peak_so_far_kJ: torch.Tensor,
                     t_s: torch.Tensor, duration_s: float, plan: dict, pt: Powertrain) -> tuple[torch.Tensor, ...]:
    """What the planned budget ECMS told ``plan`` (its total and peak) sees, no safety: the budget ratio (usable
    energy less the peak reserve over the planned demand left), the planned demand rate over the time left (kW)
    and the planned peak energy still to come (kJ)."""
    dt = pt.params.vehicle.dt_s
    peak_left = (plan["planned_peak_kJ"] - peak_so_far_kJ).clamp(min=0.0)
    left = (plan["planned_demand_kJ"] - demand_so_far_kJ).clamp(min=pt.params.reward.expected_demand_kw * dt)
    usable = usable_energy_kJ(soc, pt) - PEAK_RESERVE * peak_left
    return usable / left, left / (duration_s - t_s).clamp(min=dt), peak_left


def planned_rule(duration_s: float, plan: dict, params: TractorParams, n_levels: int = 11) -> BudgetECMSController:
    """The planned budget ECMS that meets issue 25's bars with an exact plan: ``lowest`` top factor, peak reserve
    (``ecms-budget:24.4,1.5,lowest,planned``)."""
    return BudgetECMSController(duration_s, params=params, n_levels=n_levels, full_pack="lowest", **plan)


def noisy_plans(cycle: cycles.Cycle, params: TractorParams, plan_noise: tuple[float, float], round_: int,
                index: int) -> list[dict]:
    """The plans a training rollout is told: the cycle's own (``--plan-noise`` 0:0), else :data:`PLAN_DRAWS` plans
    whose total and peak are the cycle's times ``1 + u`` with ``u`` uniform within the half-widths, drawn from a
    generator seeded by the round and the cycle's index (the same draws in every run)."""
    exact = cycle_plan(cycle, params)
    width_total, width_peak = plan_noise
    if width_total == 0.0 and width_peak == 0.0:
        return [exact]
    g = torch.Generator().manual_seed(3000 + 1000 * round_ + index)
    u = (torch.rand(PLAN_DRAWS, 2, generator=g, dtype=torch.float64) * 2 - 1).tolist()
    return [{**exact, "plan_source": "given", "planned_demand_kJ": exact["planned_demand_kJ"] * (1 + a * width_total),
             "planned_peak_kJ": exact["planned_peak_kJ"] * (1 + b * width_peak)} for a, b in u]


def fit(data: list[tuple[np.ndarray, ...]], binning: Binning, monotone: bool = False) -> np.ndarray:
    """The least-summed-regret level of every cell; an empty cell takes its (demand, ratio) marginal's, then its
    ratio marginal's. ``monotone``: no cell runs the EGU above a cell of the same demand and time with a smaller
    budget ratio (more usable energy never asks for more fuel)."""
    n_cells = int(np.prod(binning.shape))
    n_actions = data[0][3].shape[1]
    total = np.zeros((n_cells, n_actions))
    for demand, ratio, frac, regret, *_ in data:
        np.add.at(total, binning.cells(demand, ratio, frac), regret)
    total = total.reshape(*binning.shape, n_actions)
    filled = total.sum(-1) > 0
    table = total.argmin(-1)
    by_dr = total.sum(2)
    by_r = total.sum((0, 2))
    for d, r, t in zip(*np.nonzero(~filled)):
        table[d, r, t] = by_dr[d, r].argmin() if by_dr[d, r].sum() > 0 else by_r[r].argmin()
    return np.minimum.accumulate(table, axis=1) if monotone else table


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--dp-step", type=float, default=1e-4, help="DP's SoC step for fitting and judging")
    parser.add_argument("--generated", type=int, default=12, help="generated training cycles beside tow1")
    parser.add_argument("--rounds", type=int, default=3, help="DAgger rounds after the budget ECMS's")
    parser.add_argument("--monotone", action="store_true", help="levels non-increasing in the budget ratio")
    parser.add_argument("--eval", nargs="*", default=None, help="cycles to judge on (default tow1..tow4 and held0..9)")
    parser.add_argument("--out", type=Path)
    args = parser.parse_args(argv)
    params = TractorParams()
    t0 = time.perf_counter()
    train = training_cycles(args.generated)
    solved = [(c, dp.solve(c, soc_step=args.dp_step)) for c in train]
    print(f"DP on {len(train)} training cycles: {time.perf_counter() - t0:.0f} s", flush=True)
    all_demand = np.concatenate([c.power_demand_kw for c in train])
    binning = Binning(np.quantile(all_demand, np.linspace(0, 1, DEMAND_BINS + 1)[1:-1]))
    data = [samples(c, r, BudgetECMSController(c.duration_s, params=params), params) for c, r in solved]
    table = fit(data, binning, args.monotone)
    for k in range(args.rounds):
        data += [samples(c, r, TableController(table, binning, c.duration_s, params), params) for c, r in solved]
        table = fit(data, binning, args.monotone)
        print(f"DAgger round {k + 1}: {sum(len(d[0]) for d in data)} samples, {time.perf_counter() - t0:.0f} s",
              flush=True)
    soc = torch.tensor(SOC0, dtype=torch.float64)
    pct: dict[str, dict[str, list[float]]] = {}
    end: dict[str, dict[str, list[float]]] = {}
    for name in args.eval or cycles.BUILTIN_CYCLES + cycles.HELDOUT_CYCLES:
        c = cycles.load(name)
        replayed = dp.solve(c, soc_step=args.dp_step).replay(list(SOC0))
        best = replayed["charged_oec_MJ"]
        end.setdefault("dp", {})[name] = [float(x) for x in replayed["end_soc"]]
        for label, ctl in (("ecms-budget (defaults)", BudgetECMSController(c.duration_s, params=params)),
                           ("dp-imitation table (frozen)", TableController(table, binning, c.duration_s, params))):
            m = simulate(c, ctl, soc, params=params, dtype=torch.float64, record_traces=False).metrics
            pct.setdefault(label, {})[name] = [100.0 * float(m.charged_oec_MJ[i]) / float(best[i]) for i in range(3)]
            end.setdefault(label, {})[name] = [float(x) for x in m.end_soc]
    print(f"\ncharged OEC in % of DP ({args.dp_step:g} SoC), worst cell of each group; tow1 is a training cycle\n")
    print("| controller | cells | " + " | ".join(f"SoC0 {s:g}" for s in SOC0) + " |\n|---|---|---|---|---|")
    for label, by_cycle in pct.items():
        for group, members in (("tow2..tow4", cycles.BUILTIN_CYCLES[1:]), ("held0..held9", cycles.HELDOUT_CYCLES)):
            members = [n for n in members if n in by_cycle]
            if not members:
                continue
            worst = [max(by_cycle[n][i] for n in members) for i in range(3)]
            print(f"| {label} | {group} | " + " | ".join(f"{w:.2f}" for w in worst) + " |")
    print("\nper cell (% of DP from SoC0 30/50/70 %):")
    for label, by_cycle in pct.items():
        print(f"  {label}: " + ", ".join(f"{n} " + "/".join(f"{x:.2f}" for x in v) for n, v in by_cycle.items()))
        print("    end SoC: " + ", ".join(f"{n} " + "/".join(f"{x:.3f}" for x in v) for n, v in end[label].items()))
    print("  dp end SoC: " + ", ".join(f"{n} " + "/".join(f"{x:.3f}" for x in v) for n, v in end["dp"].items()))
    print(f"\nwall {time.perf_counter() - t0:.0f} s")
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps({"dp_step": args.dp_step, "generated": args.generated, "rounds": args.rounds,
                                        "monotone": args.monotone, "soc0": SOC0, "pct_of_dp": pct, "end_soc": end,
                                        "table": table.tolist(), "demand_edges_kw": binning.demand_edges.tolist()}, indent=1))


if __name__ == "__main__":
    main()
