"""E7 over every start and unseen cycles (issue 25): priced learners trained over starts and cycles, then frozen.

E7 (:mod:`experiments.paper.e7`) trains its priced learners on tow1 from SoC0 50 % only. This study trains E7's
priced tabular configuration (EXD, gamma 0, the SoC's deviation from the reference, 80 demand bins) and its priced
DQN, each as one batch of ``--seeds`` seeds, under

* ``e7``: E7's default, tow1 from SoC0 50 % every episode;
* ``every``: each episode draws its SoC0 uniformly in [0.3, 0.7] and its cycle from tow1 and fresh generated
  shifts (``generated:RECIPE``, recipes tow1..tow3 for the table; the DQN's replay needs one cycle length, so it
  draws the 3600 s recipes tow1 and tow3 only);
* ``every_gN`` (tabular, ``--gamma``): ``every`` with the discount N instead of 0;
* ``every_budget``: ``every`` with the reward priced around the budget SoC reference (``--budget-share``,
  ``--budget-k``) instead of the time-linear one;

freezes them, and judges the greedy policies on tow1..tow4 and on the held-out held0..held9 (never drawn in
training: their seeds lie below 2**32, every generated training cycle's above) from SoC0 30/50/70 % by the charged
OEC (``charged_oec_MJ``) in % of DP minimising that same objective at ``--dp-step``, beside the causal rules
``ecms-budget`` and ``ecms-adaptive``. Per cell: the mean % of DP over seeds with its Student-t 95 % CI, and each
learner's seeds against ``ecms-budget`` on that cell (a deterministic figure, so a one-sample test of the
differences, :func:`experiments.analysis.stats.against_reference`). DP's convergence is checked on ``--dp-check``
cycles at twice and half the step.

    python benchmarks/e7_every_start.py --gamma 0.99 --dp-cache runs/e7es_dp.json --json docs/e7_every_start.json
    python benchmarks/e7_every_start.py --rejudge docs/e7_every_start.json   # the verdicts again, no training
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import numpy as np
import torch

import ems.cycles as cycles
from ems import dp, ecms
from ems.ecms_budget import BudgetECMSController
from ems.params import TractorParams
from ems.simulate import simulate
from experiments.analysis.stats import against_reference, summarize
from experiments.analysis.tables import md_table
from experiments.paper import e7
from experiments.training import RunBatch, TrainConfig, Trainer, frozen_greedy

SOCS = (0.3, 0.5, 0.7)
GROUPS = (("tow1..tow4", cycles.BUILTIN_CYCLES), ("held0..held9", cycles.HELDOUT_CYCLES))
JUDGED = cycles.BUILTIN_CYCLES + cycles.HELDOUT_CYCLES
START_DRAW = "0.3:0.7"
# generated:tow4 is left out, as in the committed runs: for some keys (run seed 4, episode 6: key 680850571)
# ems.cycles.generate raised before cbbd482, which holds such a climb at the fastest steady speed under the cap
TABLE_DRAW = ("tow1", "generated:tow1", "generated:tow2", "generated:tow3")
DQN_DRAW = ("tow1", "generated:tow1", "generated:tow3")  # one length, 3600 s
RULE, OTHER_RULE = "ecms-budget", "ecms-adaptive"
GOAL_PCT, P_GOAL = 101.0, 0.01  # issue 25: within 1 % of DP; below the causal rule at paired p < 0.01
HELD_STARTS = (0.5, 0.7)  # the must-show's starts for the test against the rule on the held-out cycles


def cell(name: str, soc: float) -> str:
    return f"{name}@{soc:g}"


def drawn(config: TrainConfig, draw: tuple[str, ...], **fields) -> TrainConfig:
    """``config`` trained over :data:`START_DRAW` and the cycles ``draw`` (each episode of each run draws one)."""
    return TrainConfig.from_dict({**config.to_dict(), "soc0": START_DRAW, "cycle": list(draw), **fields})


def variants(args) -> list[dict]:
    """The configurations of the study: key, label, config and episodes of each."""
    e7_configs = {e.key: e for e in e7.entries(args.episodes, args.seeds, args.dqn_episodes, args.seeds)}
    table, net = e7_configs["priced_exd"].config, e7_configs["priced_dqn"].config
    out = [{"key": "table_e7", "label": "EXD priced, E7 default (tow1, SoC0 50 %)", "config": table},
           {"key": "table_every", "label": "EXD priced, over starts and cycles", "config": drawn(table, TABLE_DRAW)}]
    for g in args.gamma:
        out.append({"key": f"table_every_g{g:g}", "label": f"EXD priced, over starts and cycles, gamma {g:g}",
                    "config": drawn(table, TABLE_DRAW, gamma=g)})
    budget = {"soc_reference": "budget", "budget_share": args.budget_share, "equivalence_k": args.budget_k}
    out.append({"key": "table_every_budget", "label": "EXD priced on the budget reference, over starts and cycles",
                "config": drawn(table, TABLE_DRAW, **budget)})
    if args.dqn:
        out += [{"key": "dqn_e7", "label": "DQN priced, E7 default (tow1, SoC0 50 %)", "config": net},
                {"key": "dqn_every", "label": "DQN priced, over starts and cycles", "config": drawn(net, DQN_DRAW)},
                {"key": "dqn_every_budget", "label": "DQN priced on the budget reference, over starts and cycles",
                 "config": drawn(net, DQN_DRAW, **budget)}]
    keep = set(args.only or [v["key"] for v in out])
    unknown = keep - {v["key"] for v in out}
    if unknown:
        raise SystemExit(f"unknown --only {sorted(unknown)}; expected some of {[v['key'] for v in out]}")
    return [{**v, "episodes": v["config"].episodes} for v in out if v["key"] in keep]


def train(config: TrainConfig, seeds: int, label: str) -> tuple[Trainer, float]:
    """One batch of ``seeds`` runs of ``config``, trained for its episodes; returns it and its wall time (s)."""
    t0 = time.perf_counter()
    tr = Trainer(RunBatch.build([config] * seeds, list(range(seeds))))
    step = max(1, config.episodes // 5)
    for episode in range(1, config.episodes + 1):
        tr.train_episode()
        if episode % step == 0 or episode == config.episodes:
            print(f"  {label}: episode {episode}/{config.episodes}, {time.perf_counter() - t0:.0f} s", flush=True)
    return tr, time.perf_counter() - t0


def frozen_charged(tr: Trainer, config: TrainConfig, name: str) -> np.ndarray:
    """``[socs, seeds]``: the trained runs' greedy charged OEC (MJ) on cycle ``name`` from each of :data:`SOCS`,
    frozen (:func:`experiments.training.frozen_greedy`: training's draws dropped; tests/test_e7_every_start.py)."""
    return e7.charged_oec(frozen_greedy(tr, config, name, SOCS)).reshape(len(SOCS), tr.batch.seeds.numel())


def dp_charged(name: str, step: float) -> tuple[list[float], list[float]]:
    """DP's charged OEC (MJ) on ``name`` from each of :data:`SOCS` at SoC step ``step`` (its replay's), and the
    starts from which the grid finds no feasible path (:meth:`ems.dp.DPResult.require_feasible`): there the replay
    ends below the grid or leaves demand unmet, and is not a proven optimum."""
    sol = dp.solve(cycles.load(name), soc_step=step)
    infeasible = [s for s in SOCS if math.isinf(sol.optimal_oec_MJ(s))]
    return [float(x) for x in sol.replay(list(SOCS))["charged_oec_MJ"]], infeasible


def yardstick(step: float, check: list[str], cache: Path | None) -> dict:
    """DP on every judged cycle at ``step``; where the grid calls a start infeasible, at half the step
    (``step_used``); a start still infeasible there is kept, listed in ``infeasible``, its figure DP's replay.
    The ``check`` cycles also at twice and half their step. Kept in ``cache`` after every cycle, and read back."""
    out = {"step": step, "charged_MJ": {}, "step_used": {}, "infeasible": {}, "check": {}}
    if cache and cache.exists():
        saved = json.loads(cache.read_text())
        if saved["step"] == step:
            out = saved
            print(f"DP: {len(out['charged_MJ'])} cycles read from {cache}", flush=True)
    t0 = time.perf_counter()

    def keep() -> None:
        if cache:
            write(cache, json.dumps(out, indent=1))

    for name in JUDGED:
        if name in out["charged_MJ"]:
            continue
        s = step
        found, infeasible = dp_charged(name, s)
        if infeasible:
            s /= 2
            print(f"DP {name}: no feasible path from {infeasible} at {step:g}, refining to {s:g}", flush=True)
            found, infeasible = dp_charged(name, s)
        out["charged_MJ"][name], out["step_used"][name] = found, s
        if infeasible:
            out["infeasible"][name] = infeasible
        keep()
        print(f"DP {name} at {s:g}: {time.perf_counter() - t0:.0f} s", flush=True)
    for name in check:
        if name in out["check"]:
            continue
        used = out["step_used"][name]
        out["check"][name] = {f"{s:g}": (out["charged_MJ"][name] if s == used else dp_charged(name, s)[0])
                              for s in (2 * used, used, used / 2)}
        keep()
        print(f"DP check {name}: {time.perf_counter() - t0:.0f} s", flush=True)
    return out


def rules(dp_MJ: dict) -> dict:
    """``{rule: {cell: % of DP}}`` of the two causal rules (deterministic: one figure per cell)."""
    params = TractorParams()
    soc = torch.tensor(SOCS, dtype=torch.float64)
    out: dict = {RULE: {}, OTHER_RULE: {}}
    for name in JUDGED:
        c = cycles.load(name)
        for rule, ctl in ((RULE, BudgetECMSController(c.duration_s, params=params)),
                          (OTHER_RULE, ecms.AdaptiveECMSController(params=params))):
            m = simulate(c, ctl, soc, params=params, dtype=torch.float64, record_traces=False).metrics
            for i, s in enumerate(SOCS):
                out[rule][cell(name, s)] = 100.0 * float(m.charged_oec_MJ[i]) / dp_MJ[name][i]
    return out


def p_of(test: dict) -> float:
    """The t-test's p, or the exact sign test's where every seed gave the same figure (no t statistic)."""
    return test["p_value"] if math.isfinite(test["p_value"]) else test["p_wilcoxon"]


def below_rule(c: dict) -> bool:
    t = c["vs_rule"]
    return t["mean_diff"] < 0 and p_of(t) < P_GOAL


def judge(charged: np.ndarray, name: str, dp_MJ: dict, rule_pct: dict) -> dict:
    """Per start: the % of DP over seeds and the test against the rule on that cell."""
    out = {}
    for i, s in enumerate(SOCS):
        pct = 100.0 * charged[i] / dp_MJ[name][i]
        out[cell(name, s)] = {"pct_of_dp": summarize(pct).to_dict(), "pct_per_seed": pct.tolist(),
                              "vs_rule": against_reference(pct, rule_pct[cell(name, s)]).to_dict()}
    return out


def summary(cells: dict) -> dict:
    """Per group and start: mean and worst of the cells' means, cells within the goal, cells below the rule."""
    out = {}
    for group, members in GROUPS:
        for s in SOCS:
            here = {n: cells[cell(n, s)] for n in members}
            means = {n: c["pct_of_dp"]["mean"] for n, c in here.items()}
            worst = max(means, key=means.get)
            out[f"{group}@{s:g}"] = {"mean": float(np.mean(list(means.values()))), "worst": means[worst],
                                     "worst_cell": cell(worst, s), "cells": len(members),
                                     "within_goal": sum(m <= GOAL_PCT for m in means.values()),
                                     "below_rule": sum(below_rule(c) for c in here.values())}
    return out


def held_set(cells: dict, rule_pct: dict, soc0: float) -> dict:
    """The learner against the rule on the held-out cycles as a set from ``soc0``: each seed's unweighted mean % of
    DP over held0..held9 against the rule's, a one-sample test over the seeds. It speaks for these ten cycles."""
    names = [cell(n, soc0) for n in cycles.HELDOUT_CYCLES]
    per_seed = np.mean([cells[c]["pct_per_seed"] for c in names], axis=0)
    rule = float(np.mean([rule_pct[c] for c in names]))
    return {"learner_mean_pct": float(per_seed.mean()), "rule_mean_pct": rule,
            "vs_rule": against_reference(per_seed, rule).to_dict()}


def goals(cells: dict, rule_pct: dict | None = None) -> dict:
    """Issue 25's must-show and its moonshot (every cell within the goal), with the cells that miss each.

    The must-show is read on the held-out cycles as a set (``held_set``, needs ``rule_pct``): below the rule at
    p < 0.01 from 50 % and from 70 %, and every cell at 30/50 % within the goal. Cell by cell (the reading of the
    earlier runs, ``must_show_met_per_cell``) it cannot be met: where the rule is at DP (``rule_at_dp``: it runs
    the shift on the pack alone) no controller is below it but by rounding, as none is below DP."""
    held = [cell(n, s) for n in cycles.HELDOUT_CYCLES for s in HELD_STARTS]
    low = [cell(n, s) for n in JUDGED for s in (0.3, 0.5)]
    every = [cell(n, s) for n in JUDGED for s in SOCS]
    over = [c for c in every if cells[c]["pct_of_dp"]["mean"] > GOAL_PCT]
    out = {"held_50_70_not_below_rule": [c for c in held if not below_rule(cells[c])],
           "over_goal_at_30_50": [c for c in low if c in over], "over_goal": over}
    out["must_show_met_per_cell"] = not out["held_50_70_not_below_rule"] and not out["over_goal_at_30_50"]
    if rule_pct is not None:
        out["rule_at_dp"] = [c for c in held if rule_pct[c] <= 100.0 + 1e-6]
        out["held_set"] = {f"{s:g}": held_set(cells, rule_pct, s) for s in HELD_STARTS}
        out["held_set_below_rule"] = all(
            v["vs_rule"]["mean_diff"] < 0 and p_of(v["vs_rule"]) < P_GOAL for v in out["held_set"].values())
        out["must_show_met"] = out["held_set_below_rule"] and not out["over_goal_at_30_50"]
    out["moonshot_met"] = not over
    return out


def run(args) -> dict:
    t0 = time.perf_counter()
    ys = yardstick(args.dp_step, args.dp_check, args.dp_cache)
    dp_MJ = ys["charged_MJ"]
    if "rules" not in ys:  # deterministic, so kept beside DP's figures
        ys["rules"] = rules(dp_MJ)
        if args.dp_cache:
            write(args.dp_cache, json.dumps(ys, indent=1))
    rule_pct = ys["rules"]
    rule_summary = {r: {f"{g}@{s:g}": {"mean": float(np.mean([v[cell(n, s)] for n in m])),
                                        "worst": max(v[cell(n, s)] for n in m)} for g, m in GROUPS for s in SOCS}
                    for r, v in rule_pct.items()}
    out = {"command": "python benchmarks/e7_every_start.py " + " ".join(args.argv), "soc0": SOCS,
           "seeds": args.seeds, "dp": ys, "rules": rule_pct, "rule_summary": rule_summary, "configs": {}}
    print(f"DP and rules: {time.perf_counter() - t0:.0f} s", flush=True)
    for v in variants(args):
        print(f"{v['key']}: {v['label']}, {args.seeds} seeds x {v['episodes']} episodes", flush=True)
        tr, train_s = train(v["config"], args.seeds, v["key"])
        t1 = time.perf_counter()
        cells = {}
        for name in JUDGED:
            cells.update(judge(frozen_charged(tr, v["config"], name), name, dp_MJ, rule_pct[RULE]))
        out["configs"][v["key"]] = {"label": v["label"], "config": v["config"].to_dict(), "engine": tr.engine,
                                    "episodes": v["episodes"], "train_s": train_s,
                                    "eval_s": time.perf_counter() - t1, "cells": cells,
                                    "summary": summary(cells), "goals": goals(cells, rule_pct[RULE])}
        print(f"  frozen on {len(JUDGED)} cycles x {len(SOCS)} starts: {time.perf_counter() - t1:.0f} s", flush=True)
        if args.json:  # written after every configuration, so that a long run keeps what it finished
            write(args.json, json.dumps(out, indent=1))
    out["wall_s"] = time.perf_counter() - t0
    return out


def fmt_cell(c: dict) -> str:
    s, t = c["pct_of_dp"], c["vs_rule"]
    ci = f" ({s['ci_low']:.2f}..{s['ci_high']:.2f})" if math.isfinite(s["ci_low"]) else ""
    return f"{s['mean']:.2f}{ci}, {t['mean_diff']:+.2f} p {p_of(t):.1g}"


def summary_lines(out: dict) -> list[str]:
    """The summary table: per configuration and rule, the mean and worst cell of each group and start."""
    head = ["method", "cells"] + [f"SoC0 {s:g}: mean / worst" for s in SOCS] + ["below rule (p<0.01), per start"]
    rows = []
    for v in out["configs"].values():
        for g, _ in GROUPS:
            d = [v["summary"][f"{g}@{s:g}"] for s in SOCS]
            rows.append([v["label"], g] + [f"{x['mean']:.2f} / {x['worst']:.2f} ({x['worst_cell']})" for x in d]
                        + ["/".join(f"{x['below_rule']}" for x in d) + f" of {d[0]['cells']}"])
    for r, d in out["rule_summary"].items():
        for g, _ in GROUPS:
            rows.append([r, g] + [f"{d[f'{g}@{s:g}']['mean']:.2f} / {d[f'{g}@{s:g}']['worst']:.2f}" for s in SOCS]
                        + ["-"])
    lines = [md_table(head, rows), ""]
    for v in out["configs"].values():
        g = v["goals"]
        sets = "; ".join(f"held-out set from {s}: {h['learner_mean_pct']:.2f} against the rule's "
                         f"{h['rule_mean_pct']:.2f}, p {p_of(h['vs_rule']):.2g}" for s, h in g["held_set"].items())
        lines.append(f"* {v['label']}: must-show {'met' if g['must_show_met'] else 'not met'} ({sets}; over "
                     f"{GOAL_PCT:g} % at 30/50 %: {len(g['over_goal_at_30_50'])} of 28; cell by cell, held 50/70 % "
                     f"not below the rule: {len(g['held_50_70_not_below_rule'])} of 20, {len(g['rule_at_dp'])} of "
                     f"them with the rule at DP); moonshot {'met' if g['moonshot_met'] else 'not met'} "
                     f"({len(g['over_goal'])} of 42 cells over {GOAL_PCT:g} %)")
    return lines


def rejudge(out: dict) -> dict:
    """``out`` (a run's JSON) with every configuration's summary and goals made again by this code from its
    per-seed figures, without training: for verdicts added after the run."""
    for v in out["configs"].values():
        v["summary"], v["goals"] = summary(v["cells"]), goals(v["cells"], out["rules"][RULE])
    out["rejudged"] = {"by": "benchmarks/e7_every_start.py --rejudge", "must_show_reading": "held-out set"}
    return out


def full_page(out: dict) -> str:
    """The Markdown page: every cell of every configuration and rule."""
    refined = ", ".join(f"{n} at {s:g}" for n, s in out["dp"]["step_used"].items() if s != out["dp"]["step"])
    infeasible = ", ".join(cell(n, s) for n, starts in out["dp"]["infeasible"].items() for s in starts)
    lines = ["# E7 over every start and unseen cycles: every cell", "",
             "Written by `benchmarks/e7_every_start.py` (module docstring: what is trained and how it is judged). "
             f"Command: `{out['command']}`. Cells: charged OEC in % of DP at SoC step {out['dp']['step']:g} "
             f"(finer where a start was infeasible on that grid: {refined or 'none'}), mean over {out['seeds']} "
             f"seeds (95 % CI), then the mean difference from `{RULE}` on the same cell in points of % of DP and the "
             "two-sided p of the one-sample t-test of the differences (the exact sign test's where every seed gave "
             "the same figure). The summary and what it says: docs/results.md.", "",
             "DP finds no feasible path (every path leaves demand unmet or leaves the grid; the figure is its "
             f"replay's, not a proven optimum) from: {infeasible or 'no cell'}.", ""]
    for v in out["configs"].values():
        lines += [f"## {v['label']} ({out['seeds']} seeds x {v['episodes']} episodes, `{v['engine']}` engine, "
                  f"trained in {v['train_s']:.0f} s)", "",
                  md_table(["cycle"] + [f"SoC0 {s:g}" for s in SOCS],
                           [[n] + [fmt_cell(v["cells"][cell(n, s)]) for s in SOCS] for n in JUDGED]), ""]
    lines += ["## The causal rules (% of DP)", "",
              md_table(["cycle"] + [f"{r} SoC0 {s:g}" for r in out["rules"] for s in SOCS],
                       [[n] + [f"{out['rules'][r][cell(n, s)]:.2f}" for r in out["rules"] for s in SOCS]
                        for n in JUDGED]), "",
              "## DP's convergence (charged OEC, MJ, SoC0 30/50/70 %)", "",
              md_table(["cycle", "SoC step", "charged OEC (MJ)"],
                       [[n, step, "infeasible start" if v is None else " / ".join(f"{x:.3f}" for x in v)]
                        for n, by in out["dp"]["check"].items() for step, v in by.items()]), ""]
    return "\n".join(lines)


def write(path: Path, text: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(text)
    tmp.replace(path)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=25, help="seeds per configuration, one batch")
    parser.add_argument("--episodes", type=int, default=125, help="training episodes of the tabular learners")
    parser.add_argument("--dqn-episodes", type=int, default=30, help="training episodes of the DQN learners")
    parser.add_argument("--no-dqn", dest="dqn", action="store_false", help="leave the DQN configurations out")
    parser.add_argument("--gamma", type=float, action="append", default=[],
                        help="also the tabular learner over starts and cycles with this discount (repeatable)")
    parser.add_argument("--only", action="append", help="only this configuration key (repeatable)")
    parser.add_argument("--budget-share", type=float, default=0.4,
                        help="the *_budget configurations' budget_share (the tractor's: the lowest mean %% of DP "
                             "of the adaptive ECMS on tow1..tow4, benchmarks/budget_reference.py)")
    parser.add_argument("--budget-k", type=float, default=10.0, help="their equivalence_k")
    parser.add_argument("--dp-step", type=float, default=5e-5, help="DP's SoC step for the yardstick")
    parser.add_argument("--dp-check", nargs="*", default=["held7", "held4", "tow4"],
                        help="cycles also solved at twice and half the step")
    parser.add_argument("--dp-cache", type=Path, help="DP's figures read from (or written to) this JSON")
    parser.add_argument("--json", type=Path, help="every figure, written after each configuration")
    parser.add_argument("--md", type=Path, help="the per-cell tables as a Markdown page")
    parser.add_argument("--rejudge", type=Path,
                        help="train nothing: read this run's JSON, judge it again, write it back (or to --json)")
    args = parser.parse_args(argv)
    args.argv = list(sys.argv[1:] if argv is None else argv)
    if args.seeds < 2:
        parser.error("--seeds must be at least 2 (a CI and a test need two seeds)")
    if any(not 0.0 <= g <= 1.0 for g in args.gamma):
        parser.error("--gamma must lie in [0, 1]")
    if args.rejudge:
        out = rejudge(json.loads(args.rejudge.read_text()))
        print("\n".join(summary_lines(out)))
        write(args.json or args.rejudge, json.dumps(out, indent=1))
        return
    torch.set_num_threads(1)
    out = run(args)
    print("\n" + "\n".join(summary_lines(out)))
    print(f"\nwall {out['wall_s']:.0f} s")
    if args.json:
        write(args.json, json.dumps(out, indent=1))
    if args.md:
        write(args.md, full_page(out) + "\n")


if __name__ == "__main__":
    main()
