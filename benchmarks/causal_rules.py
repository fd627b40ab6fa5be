"""Causal rules against DP on every start and on cycles never used for tuning (issue 25's yardstick study).

For each of tow1..tow4 and the held-out held0..held9, DP on the charged objective (``--dp-step``, default 5e-5) and
the rules from SoC0 30/50/70 %: the adaptive ECMS (time-linear SoC target, the default ``ecms-adaptive``), the same
with the energy-clock target (k = 10), the energy-budget ECMS (``ecms-budget``, its defaults) and, for scale, the
ECMS tuned in hindsight per cell (``ecms``). Prints a Markdown table of charged OEC in % of DP and the worst cell
of each group, and writes every figure to ``--out`` (JSON).

``--planned`` adds the planned budget rule (``ecms-budget`` told the shift's whole demand energy in advance, as a
tow plan would give it: ``planned_demand_kJ``): with the exact total (the cycle's own, so not causal) at each
safety of ``PLANNED_SAFETY`` and, at the default safety, with the ``lowest`` top factor; and at the default safety
with the plan off by each factor of ``PLAN_ERRORS``. Then the rule told the plan's demand above the EGU's full power
too (``planned_peak_kJ``), with either top factor at each reserve of ``PEAK_RESERVES``, and with the plan off by each
pair of ``PEAK_PLAN_ERRORS``. Cells that every one of these misses are not mended by a
better estimate of how much demand is left, in so far as these variants span it. One diagnostic row more prices
unmet demand in the rule's decision as the metric prices it (``unmet_penalty``), which a tractor that must deliver
its traction cannot do: it shows what DP gains by leaving demand unmet.

    python benchmarks/causal_rules.py --out runs/causal_rules.json     # about 10 minutes on 2 cores
    python benchmarks/causal_rules.py --planned --dp-cache runs/e7es_dp.json --out runs/causal_planned.json
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import replace
from pathlib import Path

import torch

import ems.cycles as cycles
from ems import dp, ecms
from ems.cycles import Cycle
from ems.ecms_budget import FULL_PACK, PEAK_RESERVE, BudgetECMSController, cycle_plan
from ems.metrics import unmet_price_per_kJ
from ems.params import TractorParams
from ems.simulate import simulate
from experiments.analysis.tables import md_table

SOC0 = (0.3, 0.5, 0.7)
TARGETS = {0.3: 101.5, 0.5: 101.5, 0.7: 103.0}  # issue 25: within 1.5 % of DP at 30/50 %, 3 % at 70 %
PLANNED_SAFETY = (1.0, 1.1, 1.25, 1.5, 1.75, 2.0)
PLAN_ERRORS = (0.8, 0.9, 1.1, 1.2)  # the plan's total over the shift's real demand energy
PEAK_RESERVES = (0.125, 0.25, 0.375, 0.5, 0.625, 0.75)
# (total, peak) over the real ones: the plan off in its total, in its peak, or in both
PEAK_PLAN_ERRORS = ((0.9, 1.0), (1.1, 1.0), (1.0, 0.8), (1.0, 1.2), (0.9, 0.8), (1.1, 1.2))


def planned_rules(cycle: Cycle, params: TractorParams) -> dict:
    """The planned budget rule on ``cycle``: the exact plan at each safety (and at the default safety with the
    ``lowest`` top factor), then the default safety with the plan off by each of :data:`PLAN_ERRORS`."""
    exact = cycle_plan(cycle, params)  # both of the cycle's own totals

    def rule(f: float = 1.0, g: float | None = None, **kwargs) -> tuple:
        """The rule told the total times ``f`` and, unless ``g`` is None, the peak times ``g``."""
        plan = {"planned_demand_kJ": f * exact["planned_demand_kJ"],
                "plan_source": "cycle" if f == 1.0 and g in (None, 1.0) else "given",
                "planned_peak_kJ": None if g is None else g * exact["planned_peak_kJ"]}
        return BudgetECMSController(cycle.duration_s, params=params, **plan, **kwargs), params

    default = BudgetECMSController(cycle.duration_s, params=params).safety
    out = {f"ecms-budget planned (exact plan), safety {k:g}": rule(safety=k) for k in PLANNED_SAFETY}
    out[f"ecms-budget planned (exact plan), safety {default:g}, lowest"] = rule(full_pack="lowest")
    out.update({f"ecms-budget planned (plan x {f:g}), safety {default:g}": rule(f) for f in PLAN_ERRORS})
    for full in FULL_PACK:
        for r in PEAK_RESERVES:
            out[f"ecms-budget planned with peak (exact plan), {full}, reserve {r:g}"] = rule(
                g=1.0, full_pack=full, peak_reserve=r)
    for f, g in PEAK_PLAN_ERRORS:
        out[f"ecms-budget planned with peak (plan x {f:g}, peak x {g:g}), lowest, reserve {PEAK_RESERVE:g}"] = rule(
            f, g, full_pack="lowest")
    out["ecms-budget, unmet demand priced as the metric prices it (diagnostic)"] = (
        BudgetECMSController(cycle.duration_s, params=params, unmet_penalty=unmet_price_per_kJ(params)), params)
    return out


def rules(cycle, params: TractorParams):
    energy = replace(params, reward=replace(params.reward, soc_reference="energy"))
    return {
        "ecms-adaptive (time-linear target, k=5)": (ecms.AdaptiveECMSController(params=params), params),
        "ecms-adaptive (energy target, k=10)": (ecms.AdaptiveECMSController(k=10.0, params=energy), energy),
        "ecms-budget (defaults)": (BudgetECMSController(cycle.duration_s, params=params), params),
    }


def misses(by_cycle: dict[str, list[float]]) -> list[str]:
    """The cells of one rule over its target, ``name@soc0``."""
    return [f"{n}@{s:g}" for n, v in by_cycle.items() for s, x in zip(SOC0, v) if x > TARGETS[s]]


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--dp-step", type=float, default=5e-5)
    parser.add_argument("--planned", action="store_true",
                        help="also the planned budget rule (told the shift's demand energy): module docstring")
    parser.add_argument("--dp-cache", type=Path,
                        help="DP's charged OEC read from benchmarks/e7_every_start.py's yardstick JSON, at its steps "
                             "(then --dp-step is not used)")
    parser.add_argument("--out", type=Path)
    args = parser.parse_args(argv)
    cached = json.loads(args.dp_cache.read_text()) if args.dp_cache else None
    if cached is not None:
        missing = [n for n in cycles.BUILTIN_CYCLES + cycles.HELDOUT_CYCLES if n not in cached["charged_MJ"]]
        if missing or any(len(v) != len(SOC0) for v in cached["charged_MJ"].values()):
            parser.error(f"{args.dp_cache}: expected DP's figures from SoC0 {SOC0} on every cycle; missing {missing}")
    params = TractorParams()
    soc = torch.tensor(SOC0, dtype=torch.float64)
    names = cycles.BUILTIN_CYCLES + cycles.HELDOUT_CYCLES
    pct: dict[str, dict[str, list[float]]] = {}
    t0 = time.perf_counter()
    for name in names:
        c = cycles.load(name)
        if cached is not None:
            best = [float(x) for x in cached["charged_MJ"][name]]
        else:
            best = [float(x) for x in dp.solve(c, soc_step=args.dp_step).replay(list(SOC0))["charged_oec_MJ"]]
        tuned, _ = ecms.tune(c, soc)
        controllers = {"ecms (tuned per cell in hindsight)": (ecms.ECMSController(tuned), params), **rules(c, params)}
        if args.planned:
            controllers.update(planned_rules(c, params))
        for label, (ctl, p) in controllers.items():
            m = simulate(c, ctl, soc, params=p, dtype=torch.float64, record_traces=False).metrics
            pct.setdefault(label, {})[name] = [100.0 * float(m.charged_oec_MJ[i]) / best[i] for i in range(3)]
        print(f"{name}: done at {time.perf_counter() - t0:.0f} s", flush=True)
    rows = []
    for label, by_cycle in pct.items():
        for group, members in (("tow1..tow4", cycles.BUILTIN_CYCLES), ("held0..held9", cycles.HELDOUT_CYCLES)):
            worst = [max(by_cycle[n][i] for n in members) for i in range(3)]
            marks = ["" if w <= TARGETS[s] else " (over)" for w, s in zip(worst, SOC0)]
            rows.append([label, group, *(f"{w:.2f}{m}" for w, m in zip(worst, marks))])
    print("\n" + md_table(["rule", "cells", *(f"worst from SoC0 {s:g}" for s in SOC0)], rows))
    print("\ncells over the target (of 42), then per group: cells over, mean % of DP over the group's cells:")
    for label, by_cycle in pct.items():
        over = misses(by_cycle)
        groups = "; ".join(f"{g} {sum(c.split('@')[0] in m for c in over)} over, mean "
                           f"{sum(sum(by_cycle[n]) for n in m) / (3 * len(m)):.3f}"
                           for g, m in (("tow1..tow4", cycles.BUILTIN_CYCLES), ("held0..held9", cycles.HELDOUT_CYCLES)))
        print(f"  {label}: {len(over)}" + (f" ({', '.join(over)})" if over else "") + f" [{groups}]")
    print("\nper cell (% of DP from SoC0 30/50/70 %):")
    for label, by_cycle in pct.items():
        print(f"  {label}: " + ", ".join(f"{n} " + "/".join(f"{x:.1f}" for x in v) for n, v in by_cycle.items()))
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        steps = cached["step_used"] if cached is not None else {n: args.dp_step for n in names}
        args.out.write_text(json.dumps({"dp_step": args.dp_step if cached is None else cached["step"],
                                        "dp_step_used": steps, "soc0": SOC0, "pct_of_dp": pct,
                                        "over_target": {k: misses(v) for k, v in pct.items()}}, indent=1))


if __name__ == "__main__":
    main()
