"""E8, a second vehicle: the car's learners trained on a mix of standard cycles, judged frozen on cycles they never saw.

The car is ``ems/vehicles/car.toml`` (a BMW i3 REx-like plug-in series hybrid, docs/vehicles.md). Its learners train
on the study file ``studies/e8_car.toml``: UDDS, HWFET and the two day trips built from them alone, each episode of
each run drawing one of them and its SoC0 in {50 %, 80 %}, all seeds as one batch. Each trained greedy policy is then
run frozen on US06, WLTC class 3b and the five recorded trips from SoC0 80 % and 50 %, and scored by its charged OEC
as a percentage of DP's, DP minimizing that same charged OEC (as in E7), beside the adaptive ECMS (SoC feedback, no
hindsight) and the budget ECMS (it knows the trip's duration). Issue 26's target: the best learned configuration
within :data:`GOAL_PCT` % of DP in every cell.

Run alone: ``python -m experiments.paper.e8 [--quick] [--json]`` (the section ``ems reproduce`` writes).
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import replace

import numpy as np
import torch

import ems.cycles
import ems.vehicles
from ems import dp, ecms, ecms_budget
from ems.simulate import simulate
from experiments.analysis.stats import summarize
from experiments.analysis.tables import md_table
from experiments.paper.studies import builtin_study
from experiments.training import RunBatch, TrainConfig, Trainer, frozen_greedy

STUDY = "e8_car"
VEHICLE = "car"
HELD_OUT_CYCLES = ("us06", "wltc3b", "trip1", "trip2", "trip3", "trip4", "trip5")
SOCS = (0.8, 0.5)
# DP's SoC grid step on the car: the coarsest whose figures move by less than 0.05 % on halving. 2e-4 to 1e-4 moves
# trip5 by -1.18 % (SoC0 50 %) and trip4 by -0.053 %, 1e-4 to 5e-5 moves no cell by more than 0.029 % (trip4, 50 %);
# at 2e-4 the cost-to-go runs away below its own replay on trip5 (ems.dp.DPResult.require_consistent)
DP_STEP = 1e-4
GOAL_PCT = 102.0  # issue 26: the best learned configuration frozen within 2 % of DP in every cell
OPT_IN = ("priced_dqn",)  # configurations E8 trains only when asked (--dqn), not in ems reproduce
ECMS = ("ecms-adaptive", "ecms-adaptive-budget", "ecms-budget")  # the second: ecms-adaptive on the budget reference
BUDGET_SHARE, BUDGET_K = 0.25, 10.0  # its share and gain, as the budget configurations' (e8_car.toml [sets.budget])


def budget(quick: bool) -> dict:
    """:func:`run_e8`'s budget in ``ems reproduce``: the study file's episodes and seeds on every held-out cycle, or
    (``--quick``) 2 seeds x 3 episodes judged on US06 and trip1 alone, so that the quick report stays quick."""
    return {"episodes": 3, "seeds": 2, "cycles": ("us06", "trip1")} if quick else {}


def entries(episodes: int | None = None, seeds: int | None = None, dqn: bool = False
            ) -> list[tuple[str, str, TrainConfig, int]]:
    """The study's configurations, ``(key, label, config, seeds)``, at a budget (``None``: the file's). Its DQNs
    drive one drawn cycle per episode in all runs (``cycle_draw_by = "episode"``, since the mix's cycles run 766 to
    17130 steps); the one on the time-linear reference (:data:`OPT_IN`) only with ``dqn``: it would take
    ``ems reproduce`` past its 5-minute budget."""
    study = builtin_study(STUDY)
    n_seeds = len(study.seeds) if seeds is None else seeds
    return [(key, label, replace(c, episodes=c.episodes if episodes is None else episodes), n_seeds)
            for key, label, c in zip(study.names, study.labels, study.configs) if dqn or key not in OPT_IN]


def dp_cells(cycles: tuple[str, ...] = HELD_OUT_CYCLES, step: float = DP_STEP) -> dict:
    """DP's charged replay of every cell, ``{cycle: {soc0: {...}}}``, each checked against DP's own value."""
    params, _ = ems.vehicles.load(VEHICLE)
    out = {}
    for name in cycles:
        cycle = ems.cycles.load(name, vehicle=params)
        sol = dp.solve(cycle, params=params, soc_step=step)
        rep = sol.require_consistent(list(SOCS), name)
        out[name] = {f"{s:g}": {"charged_oec_MJ": float(rep["charged_oec_MJ"][i]), "oec_MJ": float(rep["oec_MJ"][i]),
                                "end_soc": float(rep["end_soc"][i]), "value_MJ": sol.optimal_oec_MJ(s)}
                     for i, s in enumerate(SOCS)}
        del sol
    return out


def _ecms_rows(name: str, cycle, params) -> list[dict]:
    """The metric rows of one ECMS on ``cycle`` from each SoC0, with the highest SoC it reached."""
    if name == "ecms-adaptive":
        ctl = ecms.AdaptiveECMSController(params.reward.equivalence_s0, params.reward.equivalence_k, params=params)
    elif name == "ecms-adaptive-budget":
        params = replace(params, reward=replace(params.reward, soc_reference="budget", budget_share=BUDGET_SHARE,
                                                equivalence_k=BUDGET_K))
        ctl = ecms.AdaptiveECMSController(params.reward.equivalence_s0, BUDGET_K, params=params)
    else:
        ctl = ecms_budget.BudgetECMSController(len(cycle) * params.vehicle.dt_s, params=params)
    res = simulate(cycle, ctl, torch.tensor(SOCS, dtype=torch.float64), params=params, dtype=torch.float64,
                   record_traces=True)
    highest = res.traces["soc"].double().max(0).values.tolist()
    return [{**row, "max_soc": m} for row, m in zip(res.metrics.rows(), highest)]


def run_e8(*, episodes: int | None = None, seeds: int | None = None, cycles: tuple[str, ...] = HELD_OUT_CYCLES,
           dp_step: float = DP_STEP, progress: bool = False, dqn: bool = False) -> dict:
    """Train every entry as one batch of seeds, judge it frozen in every cell, and set DP and both ECMS beside."""
    from tqdm.auto import tqdm

    params, info = ems.vehicles.load(VEHICLE)
    t0 = time.perf_counter()
    dp_results = dp_cells(cycles, dp_step)
    out: dict = {"vehicle": info.name, "dp_step": dp_step, "cycles": list(cycles), "socs": list(SOCS), "dp": dp_results,
                 "entries": {}, "ecms": {}, "timing_s": {"dp": time.perf_counter() - t0}}
    for key, label, config, n_seeds in tqdm(entries(episodes, seeds, dqn), desc="E8", disable=not progress,
                                            leave=False):
        tr = Trainer(RunBatch.build([config] * n_seeds, list(range(n_seeds))))
        for _ in range(config.episodes):
            tr.train_episode()
        cells = {}
        for cycle in cycles:
            rows = frozen_greedy(tr, config, cycle, SOCS)
            charged = np.array([r["charged_oec_MJ"] for r in rows]).reshape(len(SOCS), n_seeds)
            end = np.array([r["end_soc"] for r in rows]).reshape(len(SOCS), n_seeds)
            for i, s in enumerate(SOCS):
                dp_oec = dp_results[cycle][f"{s:g}"]["charged_oec_MJ"]
                cells[f"{cycle}@{s:g}"] = {"charged_pct_of_dp": summarize(100 * charged[i] / dp_oec).to_dict(),
                                           "charged_MJ": charged[i].tolist(), "end_soc": summarize(end[i]).to_dict()}
        out["entries"][key] = {"label": label, "config": config.to_dict(), "seeds": n_seeds,
                               "episodes": config.episodes, "engine": tr.engine, "cells": cells}
    out["timing_s"]["learners"] = time.perf_counter() - t0 - out["timing_s"]["dp"]
    for name in ECMS:
        for cycle in cycles:
            rows = _ecms_rows(name, ems.cycles.load(cycle, vehicle=params), params)
            for s, row in zip(SOCS, rows):
                dp_oec = dp_results[cycle][f"{s:g}"]["charged_oec_MJ"]
                out["ecms"].setdefault(name, {})[f"{cycle}@{s:g}"] = {
                    "charged_pct_of_dp": 100 * row["charged_oec_MJ"] / dp_oec, "charged_MJ": row["charged_oec_MJ"],
                    "end_soc": row["end_soc"], "max_soc": row["max_soc"]}
    return out


def cell_names(e8: dict) -> list[str]:
    return [f"{c}@{s:g}" for c in e8["cycles"] for s in e8["socs"]]


def worst_cell(cells: dict, names: list[str]) -> tuple[float, str]:
    """The highest mean % of DP over ``names`` and its cell."""
    return max((cells[n]["charged_pct_of_dp"]["mean"], n) for n in names)


def best_entry(e8: dict) -> str:
    """The learned configuration whose worst cell (by mean % of DP) is lowest."""
    names = cell_names(e8)
    return min(e8["entries"], key=lambda k: worst_cell(e8["entries"][k]["cells"], names))


def lowest(e8: dict) -> tuple[float, str, str]:
    """The lowest charged OEC % of DP of any single run or ECMS in any cell: ``(pct, label, cell)``."""
    found = []
    for e in e8["entries"].values():
        for name, d in e["cells"].items():
            cycle, soc = name.split("@")
            found.append((100 * min(d["charged_MJ"]) / e8["dp"][cycle][soc]["charged_oec_MJ"], e["label"], name))
    for label, by_cell in e8["ecms"].items():
        found += [(d["charged_pct_of_dp"], label, name) for name, d in by_cell.items()]
    return min(found)


def _fmt(d: dict) -> str:
    if d["n"] > 1 and np.isfinite(d["ci_low"]):
        return f"{d['mean']:.2f} ({d['ci_low']:.2f}..{d['ci_high']:.2f})"
    return f"{d['mean']:.2f}"


def _cells_in_words(e8: dict) -> str:
    standard = [c for c in e8["cycles"] if not c.startswith("trip")]
    trips = [c for c in e8["cycles"] if c.startswith("trip")]
    words = {"us06": "US06", "wltc3b": "WLTC class 3b"}
    parts = []
    if standard:
        parts.append(f"the standard cycle{'s' if len(standard) > 1 else ''} "
                     + " and ".join(words.get(c, c) for c in standard))
    if trips:
        parts.append(f"the recorded trip{'s' if len(trips) > 1 else ''} {', '.join(trips)}")
    socs = " and ".join(f"{100 * s:.0f} %" for s in e8["socs"])
    return f"{', and '.join(parts)}, each from SoC0 {socs}: {len(cell_names(e8))} cells"


def report_lines(e8: dict) -> list[str]:
    """The E8 section of report.md."""
    names = cell_names(e8)
    keys = list(e8["entries"])
    rows = []
    for name in names:
        cycle, soc = name.split("@")
        rows.append([cycle, f"{100 * float(soc):.0f} %", f"{e8['dp'][cycle][soc]['charged_oec_MJ']:.3f}",
                     *(_fmt(e8["entries"][k]["cells"][name]["charged_pct_of_dp"]) for k in keys),
                     *(f"{e8['ecms'][m][name]['charged_pct_of_dp']:.2f}" for m in ECMS)])
    best = best_entry(e8)
    e = e8["entries"][best]
    worst, where = worst_cell(e["cells"], names)
    met = worst <= GOAL_PCT
    ecms_worst = {m: max((d["charged_pct_of_dp"], n) for n, d in e8["ecms"][m].items()) for m in ECMS}
    pct, label, cell = lowest(e8)
    config = TrainConfig.from_dict(e["config"])
    draw = ", ".join(config.cycle_draw)
    socs0 = ", ".join(f"{100 * float(x):g} %" for x in config.soc0_draw.split(","))
    return [
        "## E8: a second vehicle",
        "",
        f"The {e8['vehicle']} (`ems/vehicles/car.toml`, a 1.4 t BMW i3 REx-like plug-in series hybrid: 21 kWh pack, "
        f"26 kW range extender; docs/vehicles.md). Learners trained on {draw} (each episode of each run draws one "
        f"cycle and its SoC0 in {{{socs0}}}; study file "
        "`experiments/paper/studies/e8_car.toml`, every seed in one batch), then judged frozen (greedy) on cycles none "
        f"of them trained on: {_cells_in_words(e8)}. Cells: the charged OEC as % of DP's (DP at SoC step "
        f"{100 * e8['dp_step']:g} %, minimizing that same charged OEC, as in E7), mean and 95 % CI over seeds; the "
        "adaptive ECMS (SoC feedback on a time-linear target, no hindsight), the same on the budget reference "
        "(`ecms-adaptive-budget`: SoC_ref plus the pack charge of a share of the demand expected over the trip's "
        f"rest, gain k = {BUDGET_K:g}) and the budget ECMS beside (the last two know the trip's duration). "
        "Made by `ems reproduce` (this section alone: `python -m experiments.paper.e8`). "
        + "The DQNs drive the episode's one drawn cycle in every run (`cycle_draw_by = \"episode\"`: DQN learners "
        "need one cycle length per episode). "
        + ("" if all(k in e8["entries"] for k in OPT_IN) else
           "The DQN on the time-linear reference is left out of `ems reproduce`, which is at its 5-minute budget "
           "without it: `python -m experiments.paper.e8 --dqn` adds it."),
        "",
        "### Table E8",
        "",
        md_table(["cycle", "SoC0", "DP charged OEC (MJ)",
                  *(f"{e8['entries'][k]['label']} ({e8['entries'][k]['seeds']} x {e8['entries'][k]['episodes']})"
                    for k in keys), *ECMS], rows),
        "",
        f"Target (issue 26), the best learned configuration frozen within {GOAL_PCT - 100:g} % of DP (mean) in "
        f"every cell: **{'met' if met else 'not met'}**; **{e['label']}**'s worst cell is {where}, "
        f"{worst:.2f} % of DP. The ECMS's worst: "
        + ", ".join(f"{m} {v:.2f} % ({n})" for m, (v, n) in ecms_worst.items()) + ".",
        "",
        f"Lowest charged OEC of any single run or ECMS in the table: {pct:.3f} % of DP ({label}, {cell}); "
        + ("no controller is below DP." if pct >= 100.0 else "**below DP: the yardstick is not converged here.**"),
        "",
    ]


def main(argv: list[str] | None = None) -> None:
    import logging
    import warnings

    parser = argparse.ArgumentParser(description="E8 alone: " + __doc__.split("\n")[0])
    parser.add_argument("--quick", action="store_true", help="the quick reproduction's E8 budget and cells")
    parser.add_argument("--json", action="store_true", help="print the results as JSON, not the report section")
    parser.add_argument("--dqn", action="store_true", help="also train and judge the study's priced DQN")
    args = parser.parse_args(argv)
    warnings.filterwarnings("ignore", message="To copy construct from a tensor")
    logging.getLogger("torchrl").setLevel(logging.WARNING)
    e8 = run_e8(**budget(args.quick), progress=True, dqn=args.dqn)
    print(json.dumps(e8) if args.json else "\n".join(report_lines(e8)))


if __name__ == "__main__":
    main()
