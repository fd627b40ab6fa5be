"""What one fused DQN kernel call costs beside the kernel itself: packing its arrays and writing them back.

Trains 25 runs of E7's DQN settings on tow1 for two episodes (7,200 transitions held), then times
:func:`agents.dqn.engine.pack` followed by :func:`agents.dqn.engine.unpack` and prints the median beside the
second episode's time. Run it in two checkouts in turn to compare them.

    python benchmarks/dqn_pack.py
"""

from __future__ import annotations

import time

import numpy as np

from agents.dqn import engine
from agents.dqn.kernel import N_STATS
from experiments.training import RunBatch, TrainConfig, Trainer


def main(runs: int = 25, repeats: int = 5) -> None:
    trainer = Trainer(RunBatch.build([TrainConfig(learners=("dqn",), cycle="tow1")] * runs, list(range(runs))),
                      engine="fused")
    trainer.train_episode()
    t = time.perf_counter()
    trainer.train_episode()
    episode_s = time.perf_counter() - t
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        _, arrays, counters = engine.pack(trainer, 3)
        engine.unpack(trainer, arrays, counters, np.zeros((runs, N_STATS)), 3)
        times.append(time.perf_counter() - t)
    call_s = float(np.median(times))
    print(f"episode {episode_s:.3f} s; pack + unpack median {call_s * 1e3:.1f} ms "
          f"({call_s / episode_s * 100:.2f} % of the episode)")


if __name__ == "__main__":
    main()
