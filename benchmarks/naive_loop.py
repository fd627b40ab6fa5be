"""The reference the speed figures are measured against: one vehicle at a time, in a plain Python loop.

This is how tabular energy-management code is usually written: a Gymnasium env stepped once per vehicle
and step, epsilon-greedy on a NumPy Q-table, random numbers from a NumPy generator. It learns the same
problem as the batched pipeline (not the same random numbers), and is kept only to be timed.
"""

from __future__ import annotations

import time

import numpy as np

from envs.gym_env import SeriesHEVGymEnv
from envs.spaces import StateGrid


def run(steps: int = 2000, cycle: str = "tow1", seed: int = 0, lr: float = 0.5, gamma: float = 0.9,
        theta: float = 0.3) -> float:
    """Env-steps per second of ``steps`` learning steps of one EXD-like Q-learner."""
    env = SeriesHEVGymEnv(cycle=cycle)
    grid = StateGrid()
    q = np.zeros((grid.n_states, env.action_space.n))
    rng = np.random.default_rng(seed)

    def index(obs) -> int:
        pb = min(max(int((obs[0] - grid.power_min_kw) * grid.power_bins / (grid.power_max_kw - grid.power_min_kw)),
                     0), grid.power_bins - 1)
        sb = min(max(int((obs[1] - grid.soc_min) * grid.soc_bins / (grid.soc_max - grid.soc_min)), 0),
                 grid.soc_bins - 1)
        return pb * grid.soc_bins + sb

    obs, _ = env.reset(seed=seed)
    s = index(obs)
    t0 = time.perf_counter()
    for _ in range(steps):
        a = int(rng.integers(q.shape[1])) if rng.random() < theta else int(q[s].argmax())
        obs, r, terminated, truncated, info = env.step(a)
        s2 = index(obs)
        a_exec = info["executed_action"]
        q[s, a_exec] += lr * (r + gamma * q[s2].max() - q[s, a_exec])
        s = s2
        if terminated or truncated:
            obs, _ = env.reset()
            s = index(obs)
    return steps / (time.perf_counter() - t0)


if __name__ == "__main__":
    print(f"naive loop: {run():.0f} env-steps/s")
