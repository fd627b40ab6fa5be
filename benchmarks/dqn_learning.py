"""Does DQN learn on tow1? Mean energy efficiency of the first and last 10 episodes over 10 seeds.

Run: ``.venv/bin/python benchmarks/dqn_learning.py [--episodes 20] [--seeds 10] [--learner dqn] [--json]``
(about 10 minutes on 2 quiet cores: the 10 runs train as one batch).
"""

from __future__ import annotations

import argparse
import json
import time

from experiments.training import TrainConfig
from experiments.training import train


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--episodes", type=int, default=20)
    parser.add_argument("--seeds", type=int, default=10)
    parser.add_argument("--learner", action="append", help="default: dqn")
    parser.add_argument("--cycle", default="tow1")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    cfg = TrainConfig(learners=tuple(args.learner or ["dqn"]), episodes=args.episodes, cycle=args.cycle, mu=0.9)
    t0 = time.perf_counter()
    res = train([cfg] * args.seeds, list(range(args.seeds)), None, progress=True, compare_thermostat=True)
    eff = res.history["energy_efficiency"].double()
    k = min(10, eff.shape[0])
    out = {"learners": list(cfg.learners), "cycle": cfg.cycle, "seeds": args.seeds, "episodes": args.episodes,
           "first_10_efficiency": float(eff[:k].mean()), "last_10_efficiency": float(eff[-k:].mean()),
           "per_episode_efficiency": [float(x) for x in eff.mean(1)],
           "greedy_oec_MJ": sum(g["oec_MJ"] for g in res.greedy) / args.seeds,
           "thermostat_oec_MJ": res.thermostat["oec_MJ"], "wall_s": time.perf_counter() - t0}
    if args.json:
        print(json.dumps(out))
    else:
        print(f"{'+'.join(cfg.learners)} on {cfg.cycle}, {args.seeds} seeds x {args.episodes} episodes "
              f"({out['wall_s']:.0f} s): mean efficiency first 10 episodes {100 * out['first_10_efficiency']:.2f} %, "
              f"last 10 {100 * out['last_10_efficiency']:.2f} %; greedy OEC {out['greedy_oec_MJ']:.1f} MJ "
              f"(thermostat {out['thermostat_oec_MJ']:.1f} MJ)")


if __name__ == "__main__":
    main()
