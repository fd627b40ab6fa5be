"""Compile the Numba kernels ahead of the first run: ``python -m experiments.warmup`` (``make install`` runs it).

The fused training kernels (tabular and DQN), the fused DP kernels and the scalar simulator are compiled once per
install and cached by Numba beside their sources (``__pycache__``); without this step the first ``ems train``,
``ems simulate`` or DP solve on a fresh install spends a minute or two compiling (with a notice on stderr). Small
inputs compile the same machine code as real ones (Numba specializes on types, not sizes).
"""

from __future__ import annotations

import sys
import time

import torch

import ems.cycles
from ems import dp, scalar_kernel
from ems.controllers import ThermostatController
from ems.jit import is_compiled
from ems.simulate import simulate


def main() -> int:
    from agents import fused
    from experiments.training import RunBatch, TrainConfig
    from experiments.training import Trainer

    t0 = time.perf_counter()
    cycle = ems.cycles.load("tow1")
    from agents import dqn_kernel

    was = (is_compiled(fused._episodes), is_compiled(dp._tabulate, dp._backward_kernel),
           is_compiled(dqn_kernel.episodes), is_compiled(scalar_kernel.run_cycles))
    # one run of one episode, and a DP on a 1 % SoC grid: well under a second each once compiled
    Trainer(RunBatch.build([TrainConfig(learners=("sbd", "exd"), episodes=1, cycle="tow1")], [0]),
            engine="fused").train_episode()
    dp.solve(cycle, soc_step=1e-2, engine="fused").replay([0.5])  # the recursion, then the replay's kernel
    # ems simulate's compiled loop (ten vehicles: past the work a run does interpreted)
    simulate(cycle, ThermostatController(), torch.full((10,), 0.5, dtype=torch.float64), record_traces=False,
             engine="scalar")
    # the DQN kernel, on a mixed ensemble (the same machine code serves every DQN set-up)
    Trainer(RunBatch.build([TrainConfig(learners=("sbd", "dqn"), episodes=1, cycle="tow1", dqn_hidden=(8,))], [0]),
            engine="fused").train_episode()
    print(f"ems: Numba kernels ready in {time.perf_counter() - t0:.1f} s "
          f"(training kernel {'cached' if was[0] else 'compiled'}, DP kernels {'cached' if was[1] else 'compiled'}, "
          f"DQN kernel {'cached' if was[2] else 'compiled'}, scalar simulator {'cached' if was[3] else 'compiled'})",
          file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
