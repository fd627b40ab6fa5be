"""The car's adaptive ECMS over a grid of (s0, k): its worst charged OEC in % of DP on E8's training cycles and,
separately, on E8's held-out cycles, from SoC0 80 % and 50 % (docs/results.md, "E7's priced DQN on the car").

It says whether the held-out hole (trip4 from 50 %) could be found on the training cycles: pick by the first
column only. DP is E8's own (:func:`experiments.paper.e8.dp_cells`, at its step).

    python benchmarks/car_ecms_scan.py        # about a minute of DP, then seconds
"""

from __future__ import annotations

import argparse
import itertools

import torch

import ems.cycles
import ems.vehicles
from ems import ecms
from experiments.paper import e8
from ems.simulate import simulate

TRAIN = ("udds", "hwfet", "day_city", "day_highway")  # studies/e8_car.toml's mix


def main() -> None:
    argparse.ArgumentParser(description=__doc__.split("\n")[0]).parse_args()
    params, _ = ems.vehicles.load(e8.VEHICLE)
    names = TRAIN + e8.HELD_OUT_CYCLES
    dp_oec = {n: [cell["charged_oec_MJ"] for cell in by_soc.values()] for n, by_soc in e8.dp_cells(names).items()}
    cycles = {n: ems.cycles.load(n, vehicle=params) for n in names}
    print("s0 k | training worst | held-out worst (cell)")
    for s0, k in itertools.product((2.6, 3.0, 3.4, 3.8), (2.0, 5.0, 10.0, 20.0, 40.0)):
        pct = {}
        for name, cycle in cycles.items():
            for i, soc in enumerate(e8.SOCS):  # one vehicle a run: the scalar path
                row = simulate(cycle, ecms.AdaptiveECMSController(s0, k, params=params),
                               torch.tensor([soc], dtype=torch.float64), params=params, dtype=torch.float64,
                               record_traces=False).metrics.rows()[0]
                pct[name, soc] = 100 * row["charged_oec_MJ"] / dp_oec[name][i]
        train = max(v for (n, _), v in pct.items() if n in TRAIN)
        held, (cycle, soc) = max((v, c) for c, v in pct.items() if c[0] not in TRAIN)
        print(f"{s0:g} {k:g} | {train:.2f} | {held:.2f} ({cycle}@{soc:g})")


if __name__ == "__main__":
    main()
