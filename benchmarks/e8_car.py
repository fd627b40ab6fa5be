"""E8, a first measurement (not yet in ``make reproduce``): learners trained for the car on a mixed day, frozen
on US06, WLTC class 3b and the five recorded trips; charged greedy OEC as % of DP's (DP minimises that same
charged OEC, as in E7), beside the adaptive and the budget ECMS, from SoC0 80 % and 50 %.

Run: ``.venv/bin/python benchmarks/e8_car.py [--episodes 20] [--seeds 5] [--dqn] [--dp-step 0.0002] [--json]``.
``ems train --cycle`` takes one cycle, so the learners train on ``day_mixed`` (the car's 119 km day of urban and
highway driving, docs/cycles.md), each episode from SoC0 drawn in {50 %, 80 %}. The configuration is E7's
priced tabular one (``PRICED_TABULAR``); ``--dqn`` adds E7's priced DQN (``DQN_LEARNING``), trained alike. The
frozen passes run through ``ems.simulate`` with the car's parameters.
"""

from __future__ import annotations

import argparse
import json
import logging
import time
import warnings
from dataclasses import replace

import numpy as np
import torch

import ems.cycles
import ems.vehicles
from ems import dp, ecms, ecms_budget
from ems.simulate import simulate
from experiments.analysis.stats import summarize
from experiments.analysis.tables import md_table
from experiments.paper.e7 import DQN_LEARNING, PRICED_TABULAR
from experiments.training import RunBatch, TrainConfig, Trainer

VEHICLE = "car"
LEARN_CYCLE = "day_mixed"
TEST_CYCLES = ("us06", "wltc3b", "trip1", "trip2", "trip3", "trip4", "trip5")
SOCS = (0.8, 0.5)


def train(config: TrainConfig, seeds: list[int]) -> tuple[Trainer, float]:
    t0 = time.perf_counter()
    trainer = Trainer(RunBatch.build([config] * len(seeds), seeds))
    for _ in range(config.episodes):
        trainer.train_episode()
    return trainer, time.perf_counter() - t0


def charged(cycle, controller, soc0: float, params, n: int = 1, dtype=torch.float64) -> np.ndarray:
    rows = simulate(cycle, controller, torch.full((n,), soc0, dtype=dtype), params=params, dtype=dtype,
                    record_traces=False).metrics.rows()
    return np.array([r["charged_oec_MJ"] for r in rows])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--episodes", type=int, default=20)
    parser.add_argument("--seeds", type=int, default=5)
    parser.add_argument("--dqn", action="store_true", help="train and evaluate E7's priced DQN as well")
    parser.add_argument("--dp-step", type=float, default=2e-4, help="DP's SoC grid step")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    warnings.filterwarnings("ignore", message="To copy construct from a tensor")
    logging.getLogger("torchrl").setLevel(logging.WARNING)
    t_start = time.perf_counter()
    params, info = ems.vehicles.load(VEHICLE)
    base = replace(TrainConfig.from_dict({"episodes": args.episodes, "cycle": LEARN_CYCLE, "vehicle": VEHICLE,
                                          "soc0": ",".join(map(str, SOCS))}), **PRICED_TABULAR)
    configs = {"tabular exd": base}
    if args.dqn:
        configs["dqn"] = replace(base, learners=("dqn",), **DQN_LEARNING)
    seeds = list(range(args.seeds))
    trained = {name: train(c, seeds) for name, c in configs.items()}
    out = {"vehicle": info.name, "learn_cycle": LEARN_CYCLE, "episodes": args.episodes, "seeds": len(seeds),
           "train_s": {k: t for k, (_, t) in trained.items()}, "cells": []}
    for name in TEST_CYCLES:
        cycle = ems.cycles.load(name, vehicle=params)
        duration_s = len(cycle) * params.vehicle.dt_s
        for soc0 in SOCS:
            optimum = float(charged(cycle, dp.solve(cycle, params=params, soc_step=args.dp_step).controller(),
                                    soc0, params)[0])
            cell = {"cycle": name, "soc0": soc0, "dp_charged_oec_MJ": optimum}
            for label, (trainer, _) in trained.items():
                pct = 100 * charged(cycle, trainer.policy(), soc0, trainer.params, len(seeds), trainer.dtype) / optimum
                cell[label] = summarize(pct).to_dict()
            adaptive = ecms.AdaptiveECMSController(params.reward.equivalence_s0, params.reward.equivalence_k,
                                                   params=params)
            cell["ecms-adaptive"] = float(100 * charged(cycle, adaptive, soc0, params)[0] / optimum)
            budget = ecms_budget.BudgetECMSController(duration_s, params=params)
            cell["ecms-budget"] = float(100 * charged(cycle, budget, soc0, params)[0] / optimum)
            out["cells"].append(cell)
    out["wall_s"] = time.perf_counter() - t_start
    if args.json:
        print(json.dumps(out))
        return
    learners = list(trained)
    print(f"E8 (first measurement): {info.name}, learners trained {args.episodes} episodes x {len(seeds)} seeds on "
          f"{LEARN_CYCLE} (SoC0 drawn in {SOCS}), frozen; charged OEC as % of DP (dp:{args.dp_step:g}); "
          f"learners: mean (95 % CI over seeds). Trained in "
          + ", ".join(f"{k} {t:.0f} s" for k, t in out["train_s"].items()) + f"; {out['wall_s']:.0f} s in all.\n")
    print(md_table(["cycle", "SoC0", "DP (MJ)", *learners, "ecms-adaptive", "ecms-budget"],
                   [[c["cycle"], f"{100 * c['soc0']:.0f} %", f"{c['dp_charged_oec_MJ']:.2f}",
                     *(f"{c[k]['mean']:.2f} ({c[k]['ci_low']:.2f}..{c[k]['ci_high']:.2f})" for k in learners),
                     f"{c['ecms-adaptive']:.2f}", f"{c['ecms-budget']:.2f}"] for c in out["cells"]]))


if __name__ == "__main__":
    main()
