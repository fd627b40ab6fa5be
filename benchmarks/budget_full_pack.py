"""``ecms-budget`` with its two ``full_pack`` settings (``ems.ecms_budget.FULL_PACK``), side by side on the tractor's
42 cells (tow1..tow4 and held0..held9 from SoC0 30/50/70 %, DP at 5e-5) and the car's E8 cells (its training
cycles and the held-out ones from SoC0 80/50 %, DP at E8's step): charged OEC in % of DP, the worst and mean cell
of each group. DP's charged replays are cached in ``--dp-cache``. ``--planned`` adds, for each setting, the planned
rule told both of the cycle's totals (its demand energy and the part above the EGU's full power: hindsight, not
causal; ``docs/causal_rule.md``).

    python benchmarks/budget_full_pack.py      # about 3 minutes on 2 cores the first time (the DP solves)
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import torch

import ems.cycles as cycles
import ems.vehicles
from ems import dp
from ems.ecms_budget import FULL_PACK, BudgetECMSController, cycle_plan
from ems.simulate import simulate
from experiments.paper import e8

TRACTOR_SOCS, TRACTOR_STEP = (0.3, 0.5, 0.7), 5e-5
CAR_TRAIN = ("udds", "hwfet", "day_city", "day_highway")


def dp_charged(cache: Path, key: str, cycle, params, step: float, socs) -> list[float]:
    """DP's charged OEC from each SoC0, solved once and kept in ``cache``."""
    known = json.loads(cache.read_text()) if cache.exists() else {}
    if key not in known:
        sol = dp.solve(cycle, params=params, soc_step=step)
        known[key] = [float(x) for x in sol.replay(list(socs))["charged_oec_MJ"]]
        cache.parent.mkdir(parents=True, exist_ok=True)
        cache.write_text(json.dumps(known))
    return known[key]


def percent(vehicle: str, names, socs, step: float, cache: Path, planned: bool = False) -> dict:
    """``{setting: {cycle: [% of DP per SoC0]}}``, a setting a ``full_pack`` (``+ planned``: told both totals)."""
    params, _ = ems.vehicles.load(vehicle)
    settings = [(full, False) for full in FULL_PACK] + ([(full, True) for full in FULL_PACK] if planned else [])
    settings = [(f"{full}{' + planned' if told else ''}", full, told) for full, told in settings]
    out = {key: {} for key, _, _ in settings}
    for name in names:
        cycle = cycles.load(name, vehicle=params)
        best = dp_charged(cache, f"{vehicle}/{name}/{step:g}", cycle, params, step, socs)
        plan = cycle_plan(cycle, params)
        for key, full, told in settings:
            ctl = BudgetECMSController(len(cycle) * params.vehicle.dt_s, params=params, full_pack=full,
                                       **(plan if told else {}))
            m = simulate(cycle, ctl, torch.tensor(socs, dtype=torch.float64), params=params, dtype=torch.float64,
                         record_traces=False).metrics
            out[key][name] = [100.0 * float(m.charged_oec_MJ[i]) / best[i] for i in range(len(socs))]
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--dp-cache", type=Path, default=Path("runs/budget_full_pack_dp.json"))
    parser.add_argument("--planned", action="store_true", help="also the planned rule told both of each cycle's "
                                                                   "totals (not causal)")
    parser.add_argument("--out", type=Path)
    args = parser.parse_args()
    groups = (("tractor", "tow1..tow4", cycles.BUILTIN_CYCLES, TRACTOR_SOCS, TRACTOR_STEP),
              ("tractor", "held0..held9", cycles.HELDOUT_CYCLES, TRACTOR_SOCS, TRACTOR_STEP),
              ("car", "E8 training", CAR_TRAIN, e8.SOCS, e8.DP_STEP),
              ("car", "E8 held-out", e8.HELD_OUT_CYCLES, e8.SOCS, e8.DP_STEP))
    results = {}
    print("| vehicle | cells | full_pack | worst per SoC0 | mean per SoC0 |\n|---|---|---|---|---|")
    for vehicle, label, names, socs, step in groups:
        pct = percent(vehicle, names, socs, step, args.dp_cache, args.planned)
        results[f"{vehicle} {label}"] = pct
        for full, by_cycle in pct.items():
            worst = [max(v[i] for v in by_cycle.values()) for i in range(len(socs))]
            mean = [sum(v[i] for v in by_cycle.values()) / len(by_cycle) for i in range(len(socs))]
            print(f"| {vehicle} | {label} (SoC0 {'/'.join(f'{100 * s:.0f}' for s in socs)} %) | {full} | "
                  + " / ".join(f"{w:.2f}" for w in worst) + " | " + " / ".join(f"{m:.2f}" for m in mean) + " |")
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(results, indent=1))


if __name__ == "__main__":
    main()
