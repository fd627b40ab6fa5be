"""Compile the Numba kernels ahead of the first run: ``python -m experiments.speed.warmup`` (``make install`` runs it).

The fused training kernels (tabular and DQN), the fused DP kernels and the scalar simulator are compiled once per
install and cached by Numba beside their sources (``__pycache__``); without this step the first ``ems train``,
``ems simulate`` or DP solve on a fresh install spends a minute or so compiling (with a notice on stderr). Small
inputs compile the same machine code as real ones (Numba specializes on types, not sizes). Compiling is
single-threaded, so on a machine with two cores or more the DP, scalar and DQN kernels compile in a second
process while this one compiles the tabular kernel; ``--part`` compiles one group alone.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time

PARTS = ("tabular", "dp", "scalar", "dqn")


def _compile(part: str) -> str:
    """Run the smallest job that compiles ``part``'s kernels; returns ``"cached"`` or ``"compiled"``."""
    import torch

    import ems.cycles
    from ems.jit import is_compiled
    from experiments.training import RunBatch, Trainer, TrainConfig

    cycle = ems.cycles.load("tow1")
    if part == "tabular":  # one run of one episode: well under a second once compiled
        from agents import fused

        was = is_compiled(fused._episodes)
        Trainer(RunBatch.build([TrainConfig(learners=("sbd", "exd"), episodes=1, cycle="tow1")], [0]),
                engine="fused").train_episode()
    elif part == "dp":  # a DP on a 1 % SoC grid: the recursion, then the replay's kernel
        from ems import dp

        was = is_compiled(dp._tabulate, dp._backward_kernel)
        dp.solve(cycle, soc_step=1e-2, engine="fused").replay([0.5])
    elif part == "scalar":  # ems simulate's compiled loop (ten vehicles: past the work a run does interpreted)
        from ems import scalar_kernel
        from ems.controllers import ThermostatController
        from ems.simulate import simulate

        was = is_compiled(scalar_kernel.run_cycles)
        simulate(cycle, ThermostatController(), torch.full((10,), 0.5, dtype=torch.float64), record_traces=False,
                 engine="scalar")
    elif part == "dqn":  # a mixed ensemble: the same machine code serves every DQN set-up
        from agents.dqn import kernel as dqn_kernel

        was = is_compiled(dqn_kernel.episodes)
        Trainer(RunBatch.build([TrainConfig(learners=("sbd", "dqn"), episodes=1, cycle="tow1", dqn_hidden=(8,))],
                               [0]), engine="fused").train_episode()
    else:
        raise ValueError(f"unknown part {part!r} (one of {', '.join(PARTS)})")
    return "cached" if was else "compiled"


def _compile_timed(parts) -> list[str]:
    done = []
    for part in parts:
        t0 = time.perf_counter()
        state = _compile(part)
        done.append(f"{part} {state} in {time.perf_counter() - t0:.0f} s")
    return done


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m experiments.speed.warmup", description=__doc__.splitlines()[0])
    parser.add_argument("--part", choices=PARTS, action="append", help="compile only these kernels, here")
    args = parser.parse_args(argv)
    t0 = time.perf_counter()
    if args.part:
        print(f"ems: {', '.join(_compile_timed(args.part))}", file=sys.stderr)
        return 0
    child = None
    here = list(PARTS)
    if (os.cpu_count() or 1) > 1:  # the tabular kernel here, the rest (about as long in all) beside it
        here = ["tabular"]
        beside = [a for p in PARTS if p != "tabular" for a in ("--part", p)]
        child = subprocess.Popen([sys.executable, "-m", "experiments.speed.warmup", *beside])
    done = _compile_timed(here)
    if child is not None and child.wait() != 0:
        print("ems: compiling the DP, scalar or DQN kernels failed (see above)", file=sys.stderr)
        return child.returncode
    print(f"ems: Numba kernels ready in {time.perf_counter() - t0:.0f} s ({', '.join(done)}"
          f"{'; the DP, scalar and DQN kernels beside it' if child is not None else ''})", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
