"""DP wall time on a one-hour cycle at 0.01 % SoC resolution (issue: under 60 s on 2 cores).

Run: ``.venv/bin/python benchmarks/dp_benchmark.py [--cycle tow1] [--step 1e-4] [--json]``
"""

from __future__ import annotations

import argparse
import json
import time

import torch

import ems.cycles
from ems import dp


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--cycle", default="tow1")
    parser.add_argument("--step", type=float, default=1e-4)
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    cycle = ems.cycles.load(args.cycle)
    t0 = time.perf_counter()
    result = dp.solve(cycle, soc_step=args.step)
    wall = time.perf_counter() - t0
    out = {"cycle": cycle.name, "duration_s": cycle.duration_s, "soc_step": args.step,
           "grid_points": int(result.soc_grid.numel()), "actions": int(result.levels_kw.numel()),
           "threads": torch.get_num_threads(), "dp_wall_s": round(wall, 2),
           "optimal_oec_MJ_soc0_50": round(result.optimal_oec_MJ(0.5), 3)}
    print(json.dumps(out) if args.json else "\n".join(f"{k}: {v}" for k, v in out.items()))


if __name__ == "__main__":
    main()
