"""The adaptive ECMS on the budget SoC reference (``soc_reference = "budget"``) over a grid of shares and gains,
beside the time-linear adaptive ECMS and ``ecms-budget``: the tractor's 42 cells (tow1..tow4 and held0..held9 from
SoC0 30/50/70 %, DP at 5e-5) and the car's E8 cells (its training cycles and the held-out ones from SoC0 80/50 %,
DP at E8's step). Charged OEC in % of DP, the worst and mean cell of each group; the share and gain are chosen on
the car's training cycles alone and on the tractor's tow1..tow4 (the lowest mean over their cells). DP's charged replays are shared with
``benchmarks/budget_full_pack.py`` (``--dp-cache``).

    python benchmarks/budget_reference.py      # about 4 minutes on 2 cores once DP is cached
"""

from __future__ import annotations

import argparse
import itertools
import json
from dataclasses import replace
from pathlib import Path

import torch
from budget_full_pack import CAR_TRAIN, TRACTOR_SOCS, TRACTOR_STEP, dp_charged

import ems.cycles as cycles
import ems.vehicles
from ems.ecms import AdaptiveECMSController
from ems.ecms_budget import BudgetECMSController
from ems.simulate import simulate
from experiments.paper import e8

SHARES = (0.15, 0.2, 0.25, 0.3, 0.35, 0.4, 0.45, 0.5)
GAINS = (5.0, 10.0)


def rules(params, cycle) -> dict:
    """``{label: (controller, params to simulate with)}``: the budget reference at every share and gain, then the
    two rules it is judged beside."""
    out = {}
    for share, k in itertools.product(SHARES, GAINS):
        p = replace(params, reward=replace(params.reward, soc_reference="budget", budget_share=share))
        out[f"budget reference, share {share:g}, k {k:g}"] = (AdaptiveECMSController(p.reward.equivalence_s0, k,
                                                                                      params=p), p)
    out["ecms-adaptive (time-linear, k 5)"] = (AdaptiveECMSController(params.reward.equivalence_s0, 5.0,
                                                                      params=params), params)
    out["ecms-budget"] = (BudgetECMSController(len(cycle) * params.vehicle.dt_s, params=params), params)
    return out


def percent(vehicle: str, names, socs, step: float, cache: Path) -> dict:
    """``{rule: {cycle: [% of DP per SoC0]}}``."""
    params, _ = ems.vehicles.load(vehicle)
    out: dict = {}
    for name in names:
        cycle = cycles.load(name, vehicle=params)
        best = dp_charged(cache, f"{vehicle}/{name}/{step:g}", cycle, params, step, socs)
        for label, (ctl, p) in rules(params, cycle).items():
            m = simulate(cycle, ctl, torch.tensor(socs, dtype=torch.float64), params=p, dtype=torch.float64,
                         record_traces=False).metrics
            out.setdefault(label, {})[name] = [100.0 * float(m.charged_oec_MJ[i]) / best[i] for i in range(len(socs))]
    return out


def summary(by_cycle: dict, n_socs: int) -> tuple[list[float], list[float], float]:
    """Worst and mean cell per SoC0, and the mean over every cell."""
    worst = [max(v[i] for v in by_cycle.values()) for i in range(n_socs)]
    mean = [sum(v[i] for v in by_cycle.values()) / len(by_cycle) for i in range(n_socs)]
    return worst, mean, sum(mean) / n_socs


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--dp-cache", type=Path, default=Path("runs/budget_full_pack_dp.json"))
    parser.add_argument("--out", type=Path)
    args = parser.parse_args()
    groups = (("car", "E8 training", CAR_TRAIN, e8.SOCS, e8.DP_STEP),
              ("car", "E8 held-out", e8.HELD_OUT_CYCLES, e8.SOCS, e8.DP_STEP),
              ("tractor", "tow1..tow4", cycles.BUILTIN_CYCLES, TRACTOR_SOCS, TRACTOR_STEP),
              ("tractor", "held0..held9", cycles.HELDOUT_CYCLES, TRACTOR_SOCS, TRACTOR_STEP))
    results = {f"{v} {label}": percent(v, names, socs, step, args.dp_cache) for v, label, names, socs, step in groups}
    chosen = {group: min((r for r in results[group] if r.startswith("budget")),
                         key=lambda r: summary(results[group][r], n)[2])
              for group, n in (("car E8 training", len(e8.SOCS)), ("tractor tow1..tow4", len(TRACTOR_SOCS)))}
    print(f"chosen on the car's training cycles (lowest mean): {chosen['car E8 training']}; on the tractor's "
          f"tow1..tow4: {chosen['tractor tow1..tow4']}\n")
    print("| vehicle, cells | rule | worst per SoC0 | mean per SoC0 |\n|---|---|---|---|")
    for (vehicle, label, _, socs, _), pct in zip(groups, results.values()):
        for rule, by_cycle in pct.items():
            worst, mean, _ = summary(by_cycle, len(socs))
            mark = " (chosen)" if rule == chosen["car E8 training" if vehicle == "car" else "tractor tow1..tow4"] else ""
            print(f"| {vehicle}, {label} (SoC0 {'/'.join(f'{100 * s:.0f}' for s in socs)} %) | {rule}{mark} | "
                  + " / ".join(f"{w:.2f}" for w in worst) + " | " + " / ".join(f"{m:.2f}" for m in mean) + " |")
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps({"chosen": chosen, "pct_of_dp": results}, indent=1))


if __name__ == "__main__":
    main()
