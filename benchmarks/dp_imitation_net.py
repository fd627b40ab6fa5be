"""A network ensemble fitted to DP's action values on training cycles, frozen on cycles it never saw, from every start.

The table of :mod:`dp_imitation` (its module docstring: the samples, the regrets, DAgger) did not beat the budget
ECMS. This fits :class:`NetEnsemble` instead: ``--seeds`` MLPs side by side (64-64), one seed each, each on its own
bootstrap of the rolled-out cycles, to every action's capped regret at each visited state, with two inputs more than
the table: the SoC and the budget ECMS's expected demand rate ``d_hat``, which tells a heavy shift from a light one.
Round 0 rolls out the budget ECMS; each DAgger round the first ``ROLLOUT_MEMBERS`` members. Every member is then
frozen and judged as one seed against DP (``--dp-cache``: the judged cells' figures of
``benchmarks/e7_every_start.py``) and against ``ecms-budget``, cell by cell and on the held-out cycles as a set;
then again with the rule's level wherever the rule expects the pack to cover the rest of the shift
(:class:`NetController` ``fallback``), from the same fit.

    python benchmarks/dp_imitation_net.py --generated 15 --rounds 2 --dp-cache runs/e7es_dp.json \
        --out runs/dp_imitation_net.json                                 # about 20 minutes on 2 cores

``--planned`` tells the network and the rule each cycle's own demand energy and its demand above the EGU's power
(hindsight, as ``ecms-budget:...,planned`` is): the inputs are the planned rule's
(:func:`dp_imitation.planned_features`, a sixth input the planned peak still to come), round 0 rolls out
:func:`planned_rule`, and the network is judged against it and against the causal ``ecms-budget``; also with the
planned rule on every shift whose planned peak is above every training cycle's (``cells_support``).
``--plan-noise TOTAL:PEAK`` trains it on plans off by up to those fractions, ``--plan-errors`` judges it told wrong
plans, ``--load`` judges a saved fit:

    python benchmarks/dp_imitation_net.py --planned --plan-noise 0.1:0.2 --generated 30 --rounds 2 \
        --plan-errors 0.9:1 1.1:1 1:0.8 1:1.2 --dp-cache runs/e7es_dp.json \
        --out runs/dp_imitation_net_planned_noise30.json                 # about 30 minutes on 2 cores
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch

import ems.cycles as cycles
from dp_imitation import (SOC0, TAU_S, TRAIN_STARTS, budget_ratio, noisy_plans, planned_features, planned_rule, samples,
                          training_cycles)
from ems import dp
from ems.ecms_budget import BudgetECMSController, cycle_plan
from ems.params import TractorParams
from ems.physics import Powertrain
from ems.simulate import simulate
from experiments.analysis.stats import against_reference, paired, summarize

NET_HIDDEN = (64, 64)
NET_REGRET_CAP_KJ = 2000.0  # [decision] regrets above this are one "bad action" class to the network's loss
NET_SCALE_KJ = 100.0  # the network learns regret / NET_SCALE_KJ
ROLLOUT_MEMBERS = 4  # DAgger rounds roll out this many members from every training start


def net_inputs(demand_kw, ratio, frac, rate_kw, soc, peak_left_kJ=None) -> torch.Tensor:
    """``[N, 5]`` float32 inputs: the demand, the budget ratio (clipped to [-0.5, 4]), the time fraction, the expected
    demand rate of the budget ECMS and the SoC, each scaled to about unit range; ``[N, 6]`` with the planned peak
    energy still to come (``--planned``)."""
    cols = (torch.as_tensor(demand_kw, dtype=torch.float64) / 100.0,
            torch.as_tensor(ratio, dtype=torch.float64).clamp(-0.5, 4.0) / 2.0,
            torch.as_tensor(frac, dtype=torch.float64),
            torch.as_tensor(rate_kw, dtype=torch.float64) / 50.0,
            (torch.as_tensor(soc, dtype=torch.float64) - 0.5) / 0.2)
    if peak_left_kJ is not None:
        cols = (*cols, torch.as_tensor(peak_left_kJ, dtype=torch.float64) / 36000.0)  # per 10 kWh
    return torch.stack(cols, -1).float()


class NetEnsemble(torch.nn.Module):
    """``members`` MLPs side by side (weights ``[K, in, out]``), member ``k`` initialised from its own seed ``k``, so
    that a member is the same alone or in any ensemble. Maps inputs ``[K, N, n_inputs]`` (5, or 6 with ``--planned``)
    to predicted regrets ``[K, N, A]``."""

    def __init__(self, members: int, n_actions: int, seeds=None, n_inputs: int = 5):
        super().__init__()
        seeds = list(range(members)) if seeds is None else list(seeds)
        dims = (n_inputs, *NET_HIDDEN, n_actions)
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
            batch: int = 2048, planned: bool = False) -> NetEnsemble:
    """Each member fitted to the capped regrets of a bootstrap of the training rollouts' samples (its own draw of
    ``data``'s entries, each one cycle rolled out by one policy told one plan, from its own seed), by Adam on the
    Huber loss; ``net``: continue from it. ``planned``: the sixth input, the planned peak energy still to come."""
    x = torch.cat([net_inputs(d[0], d[1], d[2], d[4], d[5], d[6] if planned else None) for d in data])
    y = torch.cat([torch.as_tensor(np.minimum(d[3], NET_REGRET_CAP_KJ) / NET_SCALE_KJ, dtype=torch.float32)
                   for d in data])
    bounds = np.cumsum([0] + [len(d[0]) for d in data])
    net = net or NetEnsemble(members, y.shape[1], n_inputs=x.shape[1])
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
    ``i`` acts by member ``i // starts`` (the least predicted regret). ``fallback``: where the budget ECMS's share
    reaches its table's top (it expects the pack to cover the rest of the shift, states rare in the rollouts), the
    vehicle takes the rule's level instead. ``plan`` (:func:`ems.ecms_budget.cycle_plan`'s keywords): the inputs
    are the planned rule's (:func:`dp_imitation.planned_features`), and the fallback rule is :func:`planned_rule`."""

    def __init__(self, net: NetEnsemble, duration_s: float, params: TractorParams, members: int | None = None,
                 n_levels: int = 11, fallback: bool = False, plan: dict | None = None):
        self.net, self.duration_s, self.params, self.plan = net, float(duration_s), params, plan
        self.members = members or net.weights[0].shape[0]
        self.prior_kw = params.reward.expected_demand_kw
        self.levels_kw = torch.linspace(0.0, params.egu.max_power_kw, n_levels, dtype=torch.float64)
        self.rule = None if not fallback else (
            BudgetECMSController(duration_s, params=params, n_levels=n_levels) if plan is None
            else planned_rule(duration_s, plan, params, n_levels))
        self.name = ("dp-imitation network" + (", told the plan" if plan else "")
                     + (", the rule where the pack covers the rest" if fallback else ""))

    def reset(self, batch_size: int, device=None, dtype=torch.float32) -> None:
        if batch_size % self.members:
            raise ValueError(f"{batch_size} vehicles for {self.members} members")
        self._pt = Powertrain(self.params, device=device, dtype=dtype)
        self._demand_kJ = torch.zeros(batch_size, device=device, dtype=dtype)
        self._peak_kJ = torch.zeros(batch_size, device=device, dtype=dtype)
        if self.rule is not None:
            self.rule.reset(batch_size, device, dtype)

    @torch.no_grad()
    def __call__(self, obs) -> torch.Tensor:
        dt = self.params.vehicle.dt_s
        t_s = obs.step.to(obs.soc.dtype) * dt
        if self.plan is None:
            ratio = budget_ratio(obs.soc, self._demand_kJ, t_s, self.duration_s, self.prior_kw, self._pt)
            rate = (self.prior_kw * TAU_S + self._demand_kJ) / (TAU_S + t_s)
            x = net_inputs(obs.power_demand_kw, ratio, t_s / self.duration_s, rate, obs.soc)
        else:
            ratio, rate, peak_left = planned_features(obs.soc, self._demand_kJ, self._peak_kJ, t_s, self.duration_s,
                                                      self.plan, self._pt)
            x = net_inputs(obs.power_demand_kw, ratio, t_s / self.duration_s, rate, obs.soc, peak_left)
        self._demand_kJ = self._demand_kJ + obs.power_demand_kw * dt
        self._peak_kJ = self._peak_kJ + (obs.power_demand_kw - self.params.egu.max_power_kw).clamp(min=0.0) * dt
        full = self.net.weights[0].shape[0]
        x = x.reshape(self.members, -1, x.shape[-1])
        if self.members < full:  # the first members only
            x = torch.cat((x, x[:1].expand(full - self.members, -1, -1)))
        pick = self.net(x)[: self.members].argmin(-1).reshape(-1)
        action = self.levels_kw[pick].to(obs.soc)
        if self.rule is None:
            return action
        covered = self.rule.pack_share(obs) >= self.rule.top_share  # read before the rule's call moves its sums
        return torch.where(covered, self.rule(obs), action)


def train_net(args, params: TractorParams, train: list, t0: float) -> NetEnsemble:
    """DAgger with the network ensemble on ``train`` (round 0 rolls out the rule, later rounds the members). With
    ``--plan-noise`` each rollout is told :data:`dp_imitation.PLAN_DRAWS` plans of its own, off by factors
    drawn from :func:`dp_imitation.noisy_plans`."""
    solve = lambda c: dp.solve(c, soc_step=args.dp_step)  # noqa: E731 - re-solved each round: 200 MB a cycle kept
    data = []
    m = min(ROLLOUT_MEMBERS, args.seeds)
    for k in range(args.rounds + 1):
        for j, c in enumerate(train):
            result = solve(c)
            for plan in noisy_plans(c, params, args.plan_noise, k, j) if args.planned else [None]:
                if k == 0:
                    rollout = BudgetECMSController(c.duration_s, params=params) if plan is None else planned_rule(
                        c.duration_s, plan, params)
                else:
                    rollout = NetController(net, c.duration_s, params, members=m, plan=plan)
                data.append(samples(c, result, rollout, params, starts=TRAIN_STARTS * (1 if k == 0 else m),
                                    plan=plan))
        net = fit_net(data, args.seeds, args.steps if k == 0 else args.steps // 2, net=None if k == 0 else net,
                      planned=args.planned)
        print(f"{'round 0' if k == 0 else f'DAgger round {k}'}: {sum(len(d[0]) for d in data)} samples, fitted, "
              f"{time.perf_counter() - t0:.0f} s", flush=True)
    return net


def load_net(path: Path) -> NetEnsemble:
    """A fitted ensemble saved by an earlier run (``--out``'s ``.pt``), its shape read from the weights."""
    state = torch.load(path, map_location="cpu", weights_only=True)
    members, n_inputs, _ = state["weights.0"].shape
    net = NetEnsemble(members, state[f"weights.{len(NET_HIDDEN)}"].shape[-1], n_inputs=n_inputs)
    net.load_state_dict(state)
    return net


def judge(args, params: TractorParams, net: NetEnsemble, t0: float) -> dict:
    """Every member frozen on the judged cells, with and without the fallback, against DP and the rules; with
    ``--plan-errors``, the network and the planned rule again told each erroneous plan."""
    plan_of = (lambda c: cycle_plan(c, params)) if args.planned else (lambda c: None)  # noqa: E731
    cache = json.loads(args.dp_cache.read_text()) if args.dp_cache else None
    soc = torch.tensor(SOC0, dtype=torch.float64).repeat(args.seeds)  # member-major
    out = {"dp_step": cache["step_used"] if cache else args.dp_step, "loaded": str(args.load) if args.load else None,
           "generated": args.generated,
           "plan_noise": list(args.plan_noise), "rounds": args.rounds, "seeds": args.seeds, "steps": args.steps,
           "soc0": SOC0, "planned": args.planned,
           "rule_name": None, "rule": {}, "causal_rule": {}, "plan_errors": {},
           "support_peak_kWh": max(cycle_plan(c, params)["planned_peak_kJ"] for c in training_cycles(args.generated))
           / 3600.0 if args.planned else None}
    for name in args.eval or cycles.BUILTIN_CYCLES + cycles.HELDOUT_CYCLES:
        c = cycles.load(name)
        best = (cache["charged_MJ"][name] if cache else
                [float(x) for x in dp.solve(c, soc_step=args.dp_step).replay(list(SOC0))["charged_oec_MJ"]])
        plan = plan_of(c)
        causal = BudgetECMSController(c.duration_s, params=params)
        reference = causal if plan is None else planned_rule(c.duration_s, plan, params)
        out["rule_name"] = reference.name.split(",planned=")[0] + (",planned" if plan else "")

        def pct(controller, n: int) -> np.ndarray:
            """``[n, 3]`` charged OEC in % of DP, member-major."""
            got = simulate(c, controller, soc[: 3 * n], params=params, dtype=torch.float64,
                           record_traces=False).metrics.charged_oec_MJ.reshape(n, -1)
            return (100.0 * got / torch.tensor(best, dtype=torch.float64)).numpy()

        def rules_of(rule_pct: np.ndarray) -> dict:
            return {f"{name}@{s0:g}": float(rule_pct[i]) for i, s0 in enumerate(SOC0)}

        def cells_of(net_pct: np.ndarray, rule_pct: np.ndarray, **extra) -> dict:
            """Each start's cell: the members' figures against the rule's."""
            return {f"{name}@{s0:g}": {"pct_of_dp": summarize(net_pct[:, i]).to_dict(),
                                       "pct_per_seed": net_pct[:, i].tolist(), **extra,
                                       "vs_rule": against_reference(net_pct[:, i], float(rule_pct[i])).to_dict()}
                    for i, s0 in enumerate(SOC0)}

        rule_pct = pct(reference, 1)[0]
        out["rule"].update(rules_of(rule_pct))
        out["causal_rule"].update(rules_of(pct(causal, 1)[0]))
        alone = pct(NetController(net, c.duration_s, params, plan=plan), args.seeds)
        out.setdefault("cells", {}).update(cells_of(alone, rule_pct))
        out.setdefault("cells_fallback", {}).update(cells_of(
            pct(NetController(net, c.duration_s, params, fallback=True, plan=plan), args.seeds), rule_pct))
        if plan is not None:  # the plan's peak beyond every training cycle's: the planned rule drives the shift
            inside = plan["planned_peak_kJ"] <= out["support_peak_kWh"] * 3600.0
            kept = alone if inside else np.repeat(rule_pct[None], args.seeds, axis=0)
            out.setdefault("cells_support", {}).update(cells_of(kept, rule_pct, network=bool(inside)))
        for f, g in args.plan_errors:
            wrong = {**plan, "planned_demand_kJ": f * plan["planned_demand_kJ"],
                     "planned_peak_kJ": g * plan["planned_peak_kJ"], "plan_source": "given"}
            wrong_pct = pct(planned_rule(c.duration_s, wrong, params), 1)[0]
            got = out["plan_errors"].setdefault(f"{f:g}:{g:g}", {"rule": {}, "cells": {}})
            got["rule"].update(rules_of(wrong_pct))
            got["cells"].update(cells_of(pct(NetController(net, c.duration_s, params, plan=wrong), args.seeds),
                                         wrong_pct))
        print(f"judged {name}: {time.perf_counter() - t0:.0f} s", flush=True)
    labels = [("cells", "the network"), ("cells_fallback", "the network, the rule where the pack covers the rest")]
    if args.planned:
        labels.append(("cells_support", f"the network, the planned rule on a shift whose planned peak is above every "
                                        f"training cycle's ({out['support_peak_kWh']:.2f} kWh)"))
    for key, label in labels:
        print(f"\n{label}, against {out['rule_name']}:")
        print_net_summary(out[key], out["rule"], "the planned rule" if args.planned else "ecms-budget")
        if args.planned:
            print(f"\n{label}, against the causal ecms-budget:")
            print_net_summary(out[key], out["causal_rule"])
    for err, got in out["plan_errors"].items():
        print(f"\nthe network told a plan off by {err} (total:peak), against the planned rule told the same plan:")
        print_net_summary(got["cells"], got["rule"], "the planned rule")
        print("and against the causal ecms-budget (held-out set only):")
        print_net_summary(got["cells"], out["causal_rule"], sets_only=True)
    return out


def print_net_summary(cells: dict, rule: dict, rule_label: str = "ecms-budget", sets_only: bool = False) -> None:
    """Per group and start: the members' mean and worst cell against the rule's; the held-out cycles as a set
    against the rule (each member's mean over held0..held9, a one-sample test); cells over 101 % at 30/50 %.
    ``sets_only``: the held-out set's lines alone."""
    if sets_only:
        for s0 in (0.5, 0.7):
            set_line(cells, rule, s0)
        return
    print(f"\n| cells | SoC0 | network: mean / worst cell | {rule_label}: mean / worst cell "
          "| network below the rule, p < 0.01 |")
    print("|---|---|---|---|---|")
    for group, members in (("tow1..tow4", cycles.BUILTIN_CYCLES), ("held0..held9", cycles.HELDOUT_CYCLES)):
        for s0 in SOC0:
            keys = [f"{n}@{s0:g}" for n in members if f"{n}@{s0:g}" in cells]
            if not keys:
                continue
            net = [cells[k]["pct_of_dp"]["mean"] for k in keys]
            ref = [rule[k] for k in keys]
            tests = [against_reference(np.asarray(cells[k]["pct_per_seed"]), rule[k]) for k in keys]
            below = sum(t.mean_diff < 0 and t.p_value < 0.01 for t in tests)
            print(f"| {group} | {s0:g} | {np.mean(net):.2f} / {max(net):.2f} | {np.mean(ref):.2f} / {max(ref):.2f} "
                  f"| {below} of {len(keys)} |")
    for s0 in (0.5, 0.7):
        set_line(cells, rule, s0)
    low = [k for k in cells if k.endswith(("@0.3", "@0.5"))]
    over = [k for k in low if cells[k]["pct_of_dp"]["mean"] > 101.0]
    print(f"cells over 101 % at 30/50 %: {len(over)} of {len(low)}" + (f" ({', '.join(over)})" if over else ""))


def set_line(cells: dict, rule: dict, s0: float) -> None:
    """The held-out cycles as a set from ``s0``: each member's mean over held0..held9 against the rule's mean (a test
    over the seeds, for these ten cycles), and the members' mean against the rule cycle by cycle (a paired test
    across the cycles, for cycles like them)."""
    keys = [f"{n}@{s0:g}" for n in cycles.HELDOUT_CYCLES if f"{n}@{s0:g}" in cells]
    if keys:
        per_member = np.mean([cells[k]["pct_per_seed"] for k in keys], axis=0)
        ref = float(np.mean([rule[k] for k in keys]))
        t = against_reference(per_member, ref)
        across = paired(np.array([cells[k]["pct_of_dp"]["mean"] for k in keys]), np.array([rule[k] for k in keys]))
        print(f"held-out set from {s0:g}: network {per_member.mean():.2f} against the rule's {ref:.2f}, "
              f"difference {t.mean_diff:+.3f}, p {t.p_value:.2g} over the seeds; across the {len(keys)} cycles "
              f"(members' mean, paired) p {across.p_value:.2g}, Wilcoxon {across.p_wilcoxon:.2g}")


def factor_pair(low: float, high: float, low_included: bool):
    """An argparse type: ``TOTAL:PEAK``, two numbers in ``(low, high)`` (``[low, high)`` with ``low_included``)."""
    def parse(text: str) -> tuple[float, float]:
        try:
            pair = tuple(float(v) for v in text.split(":", 1))
        except ValueError:
            pair = ()
        if len(pair) != 2 or not all((low <= v if low_included else low < v) and v < high for v in pair):
            raise argparse.ArgumentTypeError(f"takes TOTAL:PEAK, two numbers in {'[' if low_included else '('}"
                                             f"{low:g}, {high:g}), e.g. 0.9:1.2, got {text!r}")
        return pair
    return parse


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--dp-step", type=float, default=1e-4, help="DP's SoC step for the regrets (and judging, "
                                                                    "without --dp-cache)")
    parser.add_argument("--generated", type=int, default=15, help="generated training cycles beside tow1")
    parser.add_argument("--rounds", type=int, default=2, help="DAgger rounds after the budget ECMS's")
    parser.add_argument("--seeds", type=int, default=25, help="members, one seed each")
    parser.add_argument("--steps", type=int, default=3000, help="Adam steps of the first fit (half per round)")
    parser.add_argument("--dp-cache", type=Path, help="the judged cells' DP from benchmarks/e7_every_start.py's JSON")
    parser.add_argument("--planned", action="store_true",
                        help="tell the network and the rule each cycle's own demand energy and its demand above the "
                             "EGU's power (hindsight: ecms-budget:24.4,1.5,lowest,planned is the rule it is judged "
                             "against)")
    parser.add_argument("--plan-noise", default=(0.0, 0.0), type=factor_pair(0.0, 1.0, True), metavar="TOTAL:PEAK",
                        help="with --planned, tell each training rollout plans off by factors uniform in 1 +- these "
                             "half-widths (e.g. 0.1:0.2), so that the network does not trust the plan exactly")
    parser.add_argument("--plan-errors", nargs="*", default=[], type=factor_pair(0.0, 10.0, False),
                        metavar="TOTAL:PEAK",
                        help="with --planned, judge the network and the planned rule again told each plan whose total "
                             "and peak are the cycle's times these factors, e.g. 0.9:1 1:1.2")
    parser.add_argument("--load", type=Path, help="judge the ensemble saved by an earlier run (its --out's .pt) "
                                                  "instead of fitting one")
    parser.add_argument("--eval", nargs="*", default=None, help="cycles to judge on (default tow1..tow4 and held0..9)")
    parser.add_argument("--out", type=Path)
    args = parser.parse_args(argv)
    if args.seeds < 2:
        parser.error("--seeds must be at least 2 (a CI and a test need two seeds)")
    if args.plan_errors and not args.planned:
        parser.error("--plan-errors needs --planned")
    if any(args.plan_noise) and not args.planned:
        parser.error("--plan-noise needs --planned")
    torch.manual_seed(0)
    t0 = time.perf_counter()
    params = TractorParams()
    net = load_net(args.load) if args.load else train_net(args, params, training_cycles(args.generated), t0)
    if args.load and net.weights[0].shape[0] != args.seeds:
        parser.error(f"--load {args.load} holds {net.weights[0].shape[0]} members, not --seeds {args.seeds}")
    if args.load and net.weights[0].shape[1] != (6 if args.planned else 5):
        parser.error(f"--load {args.load} takes {net.weights[0].shape[1]} inputs: it was fitted "
                     f"{'with' if net.weights[0].shape[1] == 6 else 'without'} --planned")
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        if not args.load:  # the fit is kept before the judging starts
            torch.save(net.state_dict(), args.out.with_suffix(".pt"))
    out = judge(args, params, net, t0)
    print(f"\nwall {time.perf_counter() - t0:.0f} s")
    if args.out:
        args.out.write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
