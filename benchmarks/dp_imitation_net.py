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
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch

import ems.cycles as cycles
from dp_imitation import SOC0, TAU_S, TRAIN_STARTS, budget_ratio, samples, training_cycles
from ems import dp
from ems.ecms_budget import BudgetECMSController
from ems.params import TractorParams
from ems.physics import Powertrain
from ems.simulate import simulate
from experiments.analysis.stats import against_reference, summarize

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
    ``i`` acts by member ``i // starts`` (the least predicted regret). ``fallback``: where the budget ECMS's share
    reaches its table's top (it expects the pack to cover the rest of the shift, states rare in the rollouts), the
    vehicle takes the rule's level instead."""

    def __init__(self, net: NetEnsemble, duration_s: float, params: TractorParams, members: int | None = None,
                 n_levels: int = 11, fallback: bool = False):
        self.net, self.duration_s, self.params = net, float(duration_s), params
        self.members = members or net.weights[0].shape[0]
        self.prior_kw = params.reward.expected_demand_kw
        self.levels_kw = torch.linspace(0.0, params.egu.max_power_kw, n_levels, dtype=torch.float64)
        self.rule = BudgetECMSController(duration_s, params=params, n_levels=n_levels) if fallback else None
        self.name = "dp-imitation network" + (", the rule where the pack covers the rest" if fallback else "")

    def reset(self, batch_size: int, device=None, dtype=torch.float32) -> None:
        if batch_size % self.members:
            raise ValueError(f"{batch_size} vehicles for {self.members} members")
        self._pt = Powertrain(self.params, device=device, dtype=dtype)
        self._demand_kJ = torch.zeros(batch_size, device=device, dtype=dtype)
        if self.rule is not None:
            self.rule.reset(batch_size, device, dtype)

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
        action = self.levels_kw[pick].to(obs.soc)
        if self.rule is None:
            return action
        covered = self.rule.pack_share(obs) >= self.rule.top_share  # read before the rule's call moves its sums
        return torch.where(covered, self.rule(obs), action)


def run(args, params: TractorParams, train: list, t0: float) -> None:
    """DAgger with the network ensemble, then every member frozen on the judged cells."""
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
           "rounds": args.rounds, "seeds": args.seeds, "steps": args.steps, "soc0": SOC0, "rule": {}}
    for name in args.eval or cycles.BUILTIN_CYCLES + cycles.HELDOUT_CYCLES:
        c = cycles.load(name)
        best = (cache["charged_MJ"][name] if cache else
                [float(x) for x in dp.solve(c, soc_step=args.dp_step).replay(list(SOC0))["charged_oec_MJ"]])
        rule = simulate(c, BudgetECMSController(c.duration_s, params=params), soc[:3], params=params,
                        dtype=torch.float64, record_traces=False).metrics.charged_oec_MJ
        for i, s0 in enumerate(SOC0):
            out["rule"][f"{name}@{s0:g}"] = 100.0 * float(rule[i]) / best[i]
        for key, fallback in (("cells", False), ("cells_fallback", True)):
            got = simulate(c, NetController(net, c.duration_s, params, fallback=fallback), soc, params=params,
                           dtype=torch.float64, record_traces=False).metrics.charged_oec_MJ.reshape(args.seeds, -1)
            for i, s0 in enumerate(SOC0):
                cell = f"{name}@{s0:g}"
                pct = (100.0 * got[:, i] / best[i]).numpy()
                out.setdefault(key, {})[cell] = {"pct_of_dp": summarize(pct).to_dict(), "pct_per_seed": pct.tolist(),
                                                 "vs_rule": against_reference(pct, out["rule"][cell]).to_dict()}
        print(f"judged {name}: {time.perf_counter() - t0:.0f} s", flush=True)
    for key, label in (("cells", "the network"), ("cells_fallback", "the network, the rule where the pack covers "
                                                                      "the rest")):
        print(f"\n{label}:")
        print_net_summary(out[key], out["rule"])
    print(f"\nwall {time.perf_counter() - t0:.0f} s")
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(out, indent=1))
        torch.save(net.state_dict(), args.out.with_suffix(".pt"))


def print_net_summary(cells: dict, rule: dict) -> None:
    """Per group and start: the members' mean and worst cell against the rule's; the held-out cycles as a set
    against the rule (each member's mean over held0..held9, a one-sample test); cells over 101 % at 30/50 %."""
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
    parser.add_argument("--dp-step", type=float, default=1e-4, help="DP's SoC step for the regrets (and judging, "
                                                                    "without --dp-cache)")
    parser.add_argument("--generated", type=int, default=15, help="generated training cycles beside tow1")
    parser.add_argument("--rounds", type=int, default=2, help="DAgger rounds after the budget ECMS's")
    parser.add_argument("--seeds", type=int, default=25, help="members, one seed each")
    parser.add_argument("--steps", type=int, default=3000, help="Adam steps of the first fit (half per round)")
    parser.add_argument("--dp-cache", type=Path, help="the judged cells' DP from benchmarks/e7_every_start.py's JSON")
    parser.add_argument("--eval", nargs="*", default=None, help="cycles to judge on (default tow1..tow4 and held0..9)")
    parser.add_argument("--out", type=Path)
    args = parser.parse_args(argv)
    if args.seeds < 2:
        parser.error("--seeds must be at least 2 (a CI and a test need two seeds)")
    torch.manual_seed(0)
    t0 = time.perf_counter()
    run(args, TractorParams(), training_cycles(args.generated), t0)


if __name__ == "__main__":
    main()
