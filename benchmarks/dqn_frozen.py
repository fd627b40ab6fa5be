"""The priced-reward DQN trained on tow1 and frozen on tow1..tow4: greedy OEC as % of DP, charged for any SoC
shortfall as E7 charges it (``experiments.paper.e7``), mean and 95 % CI over seeds.

Run: ``.venv/bin/python benchmarks/dqn_frozen.py [--episodes 30] [--seeds 25] [--soc0 0.5] [--hidden 64 64]
[--constant-lr] [--soc-reference linear] [--s0 2.85] [--k 5] [--json]`` (about 2 minutes on 2 cores: training in the
fused DQN kernel, the frozen passes through ``ems.simulate``). The configuration is E7's priced DQN: E7's best
tabular set-up (``PRICED_TABULAR``: the priced reward, gamma 0, the SoC seen as its deviation from the target, a
continuous input for the DQN) with a DQN learner whose learning rate falls from 1e-3 to 1e-4 (``DQN_LEARNING``;
``--constant-lr`` keeps 1e-3, notebook 03's DQN).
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
from ems import dp
from ems.params import SOC_REFERENCES
from ems.simulate import simulate
from experiments.analysis.stats import summarize
from experiments.paper.e7 import DQN_LEARNING, LEARN_CYCLE, PRICED_TABULAR, UNSEEN_CYCLES, charged_oec
from experiments.training import RunBatch, TrainConfig, Trainer


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--episodes", type=int, default=30)
    parser.add_argument("--seeds", type=int, default=25)
    parser.add_argument("--soc0", type=float, default=0.5)
    parser.add_argument("--dp-step", type=float, default=1e-4, help="DP's SoC grid step")
    parser.add_argument("--hidden", type=int, nargs="*", default=None, help="hidden widths (default: 64 64)")
    parser.add_argument("--soc-reference", choices=SOC_REFERENCES, default=None,
                        help="the reward's SoC reference (default: PRICED_TABULAR's)")
    parser.add_argument("--s0", type=float, default=None,
                        help="the reward's base factor, kJ of fuel per kJ of battery energy (default: PRICED_TABULAR's)")
    parser.add_argument("--k", type=float, default=None,
                        help="the reward's SoC feedback gain, per unit of SoC (default: PRICED_TABULAR's)")
    parser.add_argument("--constant-lr", action="store_true",
                        help="the DQN's learning rate constant (E7 lets it fall linearly, DQN_LEARNING)")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    warnings.filterwarnings("ignore", message="To copy construct from a tensor")
    logging.getLogger("torchrl").setLevel(logging.WARNING)
    config = replace(TrainConfig(episodes=args.episodes, cycle=LEARN_CYCLE, soc0=args.soc0), **PRICED_TABULAR,
                     learners=("dqn",), **({} if args.constant_lr else DQN_LEARNING))
    if args.soc_reference is not None:
        config = replace(config, soc_reference=args.soc_reference)
    if args.s0 is not None:
        config = replace(config, equivalence_s0=args.s0)
    if args.k is not None:
        config = replace(config, equivalence_k=args.k)
    if args.hidden is not None:
        config = replace(config, dqn_hidden=tuple(args.hidden))
    seeds = list(range(args.seeds))
    t0 = time.perf_counter()
    trainer = Trainer(RunBatch.build([config] * len(seeds), seeds))
    for _ in range(args.episodes):
        trainer.train_episode()
    out = {"config": config.to_dict(), "seeds": len(seeds), "engine": trainer.engine,
           "train_s": time.perf_counter() - t0, "cycles": {}}
    for name in (LEARN_CYCLE,) + UNSEEN_CYCLES:
        cycle = ems.cycles.load(name)
        optimum = simulate(cycle, dp.solve(cycle, soc_step=args.dp_step).controller(), args.soc0,
                           record_traces=False).metrics.row(0)["oec_MJ"]
        rows = simulate(cycle, trainer.policy(), torch.full((len(seeds),), args.soc0), params=trainer.params,
                        dtype=trainer.dtype, record_traces=False).metrics.rows()
        raw, charged = np.array([r["oec_MJ"] for r in rows]), charged_oec(rows)
        out["cycles"][name] = {"dp_oec_MJ": optimum, "pct_of_dp": summarize(100 * raw / optimum).to_dict(),
                               "charged_pct_of_dp": summarize(100 * charged / optimum).to_dict(),
                               "end_soc": float(np.mean([r["end_soc"] for r in rows]))}
    out["wall_s"] = time.perf_counter() - t0
    if args.json:
        print(json.dumps(out))
        return
    print(f"DQN {'-'.join(map(str, config.dqn_hidden))}, priced reward, {len(seeds)} seeds x {args.episodes} "
          f"episodes on {LEARN_CYCLE} from SoC0 {100 * args.soc0:.0f} % ({out['engine']} engine, trained in {out['train_s']:.0f} s, "
          f"{out['wall_s']:.0f} s in all); charged greedy OEC, % of DP (mean +- 95 % CI half-width):")
    for name, cell in out["cycles"].items():
        c = cell["charged_pct_of_dp"]
        print(f"  {name}: {c['mean']:.3f} +- {(c['ci_high'] - c['ci_low']) / 2:.3f}  "
              f"(raw {cell['pct_of_dp']['mean']:.2f}, end SoC {100 * cell['end_soc']:.1f} %)")


if __name__ == "__main__":
    main()
