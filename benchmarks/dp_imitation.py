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

``--learner net`` fits a network instead (:class:`NetEnsemble`: ``--seeds`` MLPs side by side, 64-64, one seed
each, each on its own bootstrap of the rolled-out cycles) to every action's capped regret at each visited state,
with two inputs more than the table: the SoC and the budget ECMS's expected demand rate ``d_hat``, which tells a
heavy shift from a light one. DAgger rounds roll out the first ``ROLLOUT_MEMBERS`` members. Every member is then
frozen and judged as one seed, against DP (``--dp-cache``: the judged cells' figures of
``benchmarks/e7_every_start.py``) and against ``ecms-budget`` cell by cell and on the held-out cycles as a set.

    python benchmarks/dp_imitation.py --learner net --generated 15 --rounds 2 --dp-cache runs/e7es_dp.json \
        --out runs/dp_imitation_net.json                                 # about 20 minutes on 2 cores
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
from ems.ecms_budget import BudgetECMSController, usable_energy_kJ
from ems.jit import numba as nb
from ems.params import TractorParams
from ems.physics import Powertrain
from ems.simulate import simulate
from experiments.analysis.stats import against_reference, summarize

SOC0 = (0.3, 0.5, 0.7)
TRAIN_STARTS = tuple(np.linspace(0.28, 0.75, 8))
TARGETS = {0.3: 101.5, 0.5: 101.5, 0.7: 103.0}  # issue 25's bars for the causal rule
RATIO_EDGES = np.array([0.0, 0.05, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 1.0, 1.2, 1.5, 2.0, 3.0])
TIME_BINS = 4
DEMAND_BINS = 16
TAU_S = 1200.0  # the budget ECMS's prior weight (s)
REGRET_CAP_KJ = 1e5  # an infeasible action's regret, so that one such sample does not swamp a cell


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


def samples(cycle, result, controller, params: TractorParams, starts=TRAIN_STARTS) -> tuple[np.ndarray, ...]:
    """Each visited state's features and every action's regret (kJ), from ``controller`` rolled out from
    ``starts`` on ``cycle``: ``(demand_kw, ratio, time_fraction, regret, rate_kw, soc)``, one row a state."""
    starts = torch.tensor(starts, dtype=torch.float64)
    sim = simulate(cycle, controller, starts, params=params, dtype=torch.float64)
    soc = sim.traces["soc"]  # [T, B], the SoC at the start of each step
    n_steps, n_starts = soc.shape
    dt = params.vehicle.dt_s
    demand = torch.as_tensor(cycle.power_demand_kw, dtype=torch.float64)
    t_s = torch.arange(n_steps, dtype=torch.float64) * dt
    so_far = torch.cat((torch.zeros(1, dtype=torch.float64), torch.cumsum(demand, 0)[:-1])) * dt
    pt = Powertrain(params, dtype=torch.float64)
    ratio = budget_ratio(soc, so_far[:, None], t_s[:, None], cycle.duration_s, params.reward.expected_demand_kw, pt)
    flat_soc = soc.reshape(-1).numpy().copy()
    flat_demand = demand[:, None].expand(n_steps, n_starts).reshape(-1).numpy().copy()
    flat_step = torch.arange(n_steps)[:, None].expand(n_steps, n_starts).reshape(-1).numpy().astype(np.int64)
    args = lookahead_args(result)
    q = np.empty((flat_soc.shape[0], args[1].shape[0]))
    _q_values(flat_soc, flat_demand, flat_step, *args, q)
    regret = np.minimum(q - q.min(1, keepdims=True), REGRET_CAP_KJ)
    frac = (t_s / cycle.duration_s)[:, None].expand(n_steps, n_starts).reshape(-1).numpy()
    rate = ((params.reward.expected_demand_kw * TAU_S + so_far) / (TAU_S + t_s))[:, None].expand(n_steps, n_starts)
    return flat_demand, ratio.reshape(-1).numpy(), frac, regret, rate.reshape(-1).numpy(), flat_soc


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


# --- the same fit by a network (``--learner net``) ---------------------------------------------------------------

NET_HIDDEN = (64, 64)
NET_REGRET_CAP_KJ = 2000.0  # [decision] regrets above this are one "bad action" class to the network's loss
NET_SCALE_KJ = 100.0  # the network learns regret / NET_SCALE_KJ
ROLLOUT_MEMBERS = 4  # DAgger rounds roll out this many members from every training start


def net_inputs(demand_kw, ratio, frac, rate_kw, soc) -> torch.Tensor:
    """``[N, 5]`` float32 inputs: the demand, the budget ratio (clipped to [-0.5, 4]), the time fraction, the expected
    demand rate of the budget ECMS and the SoC, each scaled to about unit range."""
    cols = (torch.as_tensor(demand_kw, dtype=torch.float64) / 100.0,
            torch.as_tensor(ratio, dtype=torch.float64).clamp(-0.5, 4.0) / 2.0,
            torch.as_tensor(frac, dtype=torch.float64),
            torch.as_tensor(rate_kw, dtype=torch.float64) / 50.0,
            (torch.as_tensor(soc, dtype=torch.float64) - 0.5) / 0.2)
    return torch.stack(cols, -1).float()


class NetEnsemble(torch.nn.Module):
    """``members`` MLPs side by side (weights ``[K, in, out]``), member ``k`` initialised from its own seed ``k``, so
    that a member is the same alone or in any ensemble. Maps inputs ``[K, N, 5]`` to predicted regrets ``[K, N, A]``."""

    def __init__(self, members: int, n_actions: int, seeds=None):
        super().__init__()
        seeds = list(range(members)) if seeds is None else list(seeds)
        dims = (5, *NET_HIDDEN, n_actions)
        self.weights, self.biases = torch.nn.ParameterList(), torch.nn.ParameterList()
        gens = [torch.Generator().manual_seed(1000 + int(sd)) for sd in seeds]
        for fan_in, fan_out in zip(dims[:-1], dims[1:]):
            bound = fan_in ** -0.5
            w = torch.stack([(torch.rand(fan_in, fan_out, generator=g) * 2 - 1) * bound for g in gens])
            b = torch.stack([(torch.rand(1, fan_out, generator=g) * 2 - 1) * bound for g in gens])
            self.weights.append(torch.nn.Parameter(w))
            self.biases.append(torch.nn.Parameter(b))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        for i, (w, b) in enumerate(zip(self.weights, self.biases)):
            x = torch.baddbmm(b, x, w)
            if i < len(self.weights) - 1:
                x = torch.relu(x)
        return x


def fit_net(data: list[tuple[np.ndarray, ...]], members: int, steps: int, net: NetEnsemble | None = None,
            batch: int = 2048) -> NetEnsemble:
    """Each member fitted to the capped regrets of a bootstrap of the training cycles' samples (its own draw of
    ``data``'s entries, from its own seed), by Adam on the Huber loss; ``net``: continue from it."""
    x = torch.cat([net_inputs(d[0], d[1], d[2], d[4], d[5]) for d in data])
    y = torch.cat([torch.as_tensor(np.minimum(d[3], NET_REGRET_CAP_KJ) / NET_SCALE_KJ, dtype=torch.float32)
                   for d in data])
    bounds = np.cumsum([0] + [len(d[0]) for d in data])
    net = net or NetEnsemble(members, y.shape[1])
    gens = [torch.Generator().manual_seed(2000 + k) for k in range(members)]
    pools = []
    for g in gens:  # a bootstrap over the data's entries (each a cycle rolled out by one policy)
        drawn = torch.randint(len(data), (len(data),), generator=g).tolist()
        pools.append(torch.cat([torch.arange(bounds[i], bounds[i + 1]) for i in drawn]))
    opt = torch.optim.Adam(net.parameters(), lr=1e-3)
    for step in range(steps):
        idx = torch.stack([pool[torch.randint(len(pool), (batch,), generator=g)] for pool, g in zip(pools, gens)])
        loss = torch.nn.functional.huber_loss(net(x[idx]), y[idx])
        opt.zero_grad()
        loss.backward()
        opt.step()
        for group in opt.param_groups:  # falling from 1e-3 to 1e-4 over the steps
            group["lr"] = 1e-3 * 0.1 ** ((step + 1) / steps)
    return net


class NetController:
    """The fitted members as one controller over a batch of ``members x starts`` vehicles, member-major: vehicle
    ``i`` acts by member ``i // starts`` (the least predicted regret)."""

    def __init__(self, net: NetEnsemble, duration_s: float, params: TractorParams, members: int | None = None,
                 n_levels: int = 11):
        self.net, self.duration_s, self.params = net, float(duration_s), params
        self.members = members or net.weights[0].shape[0]
        self.prior_kw = params.reward.expected_demand_kw
        self.levels_kw = torch.linspace(0.0, params.egu.max_power_kw, n_levels, dtype=torch.float64)
        self.name = "dp-imitation network"

    def reset(self, batch_size: int, device=None, dtype=torch.float32) -> None:
        if batch_size % self.members:
            raise ValueError(f"{batch_size} vehicles for {self.members} members")
        self._pt = Powertrain(self.params, device=device, dtype=dtype)
        self._demand_kJ = torch.zeros(batch_size, device=device, dtype=dtype)

    @torch.no_grad()
    def __call__(self, obs) -> torch.Tensor:
        dt = self.params.vehicle.dt_s
        t_s = obs.step.to(obs.soc.dtype) * dt
        ratio = budget_ratio(obs.soc, self._demand_kJ, t_s, self.duration_s, self.prior_kw, self._pt)
        rate = (self.prior_kw * TAU_S + self._demand_kJ) / (TAU_S + t_s)
        x = net_inputs(obs.power_demand_kw, ratio, t_s / self.duration_s, rate, obs.soc)
        self._demand_kJ = self._demand_kJ + obs.power_demand_kw * dt
        full = self.net.weights[0].shape[0]
        x = x.reshape(self.members, -1, x.shape[-1])
        if self.members < full:  # the first members only
            x = torch.cat((x, x[:1].expand(full - self.members, -1, -1)))
        pick = self.net(x)[: self.members].argmin(-1).reshape(-1)
        return self.levels_kw[pick].to(obs.soc)


def main_net(args, params: TractorParams, train: list, t0: float) -> None:
    """``--learner net``: DAgger with the network ensemble, then every member frozen on the judged cells."""
    solve = lambda c: dp.solve(c, soc_step=args.dp_step)  # noqa: E731 - re-solved each round: 200 MB a cycle kept
    data = []
    for c in train:
        data.append(samples(c, solve(c), BudgetECMSController(c.duration_s, params=params), params))
    net = fit_net(data, args.seeds, args.steps)
    print(f"round 0: {sum(len(d[0]) for d in data)} samples, fitted, {time.perf_counter() - t0:.0f} s", flush=True)
    m = min(ROLLOUT_MEMBERS, args.seeds)
    for k in range(args.rounds):
        for c in train:
            data.append(samples(c, solve(c), NetController(net, c.duration_s, params, members=m), params,
                                starts=TRAIN_STARTS * m))
        net = fit_net(data, args.seeds, args.steps // 2, net=net)
        print(f"DAgger round {k + 1}: {sum(len(d[0]) for d in data)} samples, {time.perf_counter() - t0:.0f} s",
              flush=True)
    cache = json.loads(args.dp_cache.read_text()) if args.dp_cache else None
    soc = torch.tensor(SOC0, dtype=torch.float64).repeat(args.seeds)  # member-major
    out = {"dp_step": cache["step_used"] if cache else args.dp_step, "generated": args.generated,
           "rounds": args.rounds, "seeds": args.seeds, "steps": args.steps, "soc0": SOC0, "cells": {}, "rule": {}}
    for name in args.eval or cycles.BUILTIN_CYCLES + cycles.HELDOUT_CYCLES:
        c = cycles.load(name)
        best = (cache["charged_MJ"][name] if cache else
                [float(x) for x in dp.solve(c, soc_step=args.dp_step).replay(list(SOC0))["charged_oec_MJ"]])
        rule = simulate(c, BudgetECMSController(c.duration_s, params=params), soc[:3], params=params,
                        dtype=torch.float64, record_traces=False).metrics.charged_oec_MJ
        got = simulate(c, NetController(net, c.duration_s, params), soc, params=params, dtype=torch.float64,
                       record_traces=False).metrics.charged_oec_MJ.reshape(args.seeds, len(SOC0))
        for i, s0 in enumerate(SOC0):
            key = f"{name}@{s0:g}"
            out["rule"][key] = 100.0 * float(rule[i]) / best[i]
            pct = (100.0 * got[:, i] / best[i]).numpy()
            out["cells"][key] = {"pct_of_dp": summarize(pct).to_dict(), "pct_per_seed": pct.tolist(),
                                 "vs_rule": against_reference(pct, out["rule"][key]).to_dict()}
        print(f"judged {name}: {time.perf_counter() - t0:.0f} s", flush=True)
    print_net_summary(out)
    print(f"\nwall {time.perf_counter() - t0:.0f} s")
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(out, indent=1))


def print_net_summary(out: dict) -> None:
    """Per group and start: the members' mean and worst cell against the rule's; the held-out cycles as a set
    against the rule (each member's mean over held0..held9, a one-sample test); cells over 101 % at 30/50 %."""
    cells, rule = out["cells"], out["rule"]
    print("\n| cells | SoC0 | network: mean / worst cell | ecms-budget: mean / worst cell "
          "| network below the rule, p < 0.01 |")
    print("|---|---|---|---|---|")
    for group, members in (("tow1..tow4", cycles.BUILTIN_CYCLES), ("held0..held9", cycles.HELDOUT_CYCLES)):
        for s0 in SOC0:
            keys = [f"{n}@{s0:g}" for n in members if f"{n}@{s0:g}" in cells]
            if not keys:
                continue
            net = [cells[k]["pct_of_dp"]["mean"] for k in keys]
            ref = [rule[k] for k in keys]
            below = sum(cells[k]["vs_rule"]["mean_diff"] < 0 and cells[k]["vs_rule"]["p_value"] < 0.01 for k in keys)
            print(f"| {group} | {s0:g} | {np.mean(net):.2f} / {max(net):.2f} | {np.mean(ref):.2f} / {max(ref):.2f} "
                  f"| {below} of {len(keys)} |")
    for s0 in (0.5, 0.7):
        keys = [f"{n}@{s0:g}" for n in cycles.HELDOUT_CYCLES if f"{n}@{s0:g}" in cells]
        if keys:
            per_member = np.mean([cells[k]["pct_per_seed"] for k in keys], axis=0)
            ref = float(np.mean([rule[k] for k in keys]))
            t = against_reference(per_member, ref)
            print(f"held-out set from {s0:g}: network {per_member.mean():.2f} against the rule's {ref:.2f}, "
                  f"difference {t.mean_diff:+.3f}, p {t.p_value:.2g}")
    low = [k for k in cells if k.endswith(("@0.3", "@0.5"))]
    print(f"cells over 101 % at 30/50 %: {sum(cells[k]['pct_of_dp']['mean'] > 101.0 for k in low)} of {len(low)}")


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--dp-step", type=float, default=1e-4, help="DP's SoC step for fitting and judging")
    parser.add_argument("--generated", type=int, default=12, help="generated training cycles beside tow1")
    parser.add_argument("--rounds", type=int, default=3, help="DAgger rounds after the budget ECMS's")
    parser.add_argument("--monotone", action="store_true", help="levels non-increasing in the budget ratio")
    parser.add_argument("--eval", nargs="*", default=None, help="cycles to judge on (default tow1..tow4 and held0..9)")
    parser.add_argument("--learner", choices=("table", "net"), default="table",
                        help="the table over binned features, or a network ensemble over them plus the SoC and the "
                             "expected demand rate (one member a seed)")
    parser.add_argument("--seeds", type=int, default=25, help="net: members, one seed each")
    parser.add_argument("--steps", type=int, default=3000, help="net: Adam steps of the first fit (half per round)")
    parser.add_argument("--dp-cache", type=Path,
                        help="net: the judged cells' DP read from benchmarks/e7_every_start.py's yardstick JSON")
    parser.add_argument("--out", type=Path)
    args = parser.parse_args(argv)
    params = TractorParams()
    t0 = time.perf_counter()
    train = training_cycles(args.generated)
    if args.learner == "net":
        torch.manual_seed(0)
        return main_net(args, params, train, t0)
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
