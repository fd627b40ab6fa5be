"""The reference the speed figures are measured against: one vehicle at a time, in a plain Python loop.

This is how tabular energy-management code is usually written: a Gymnasium env stepped once per vehicle
and step, epsilon-greedy on a NumPy Q-table, random numbers from a NumPy generator. It learns the same
problem as the batched pipeline (not the same random numbers), and is kept only to be timed.
``run_plain`` is the same loop without an environment object (plain Python physics), the faster of the
two usual ways.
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


def run_plain(steps: int = 20000, cycle: str = "tow1", seed: int = 0, lr: float = 0.5, gamma: float = 0.9,
              theta: float = 0.3) -> float:
    """The same learner without any environment object: the physics is the fused kernel's float32 step run
    as plain Python (the twins in ``ems.physics_scalar`` and ``envs.spaces``) on NumPy scalars, the way a
    hand-written loop usually looks."""
    import ems.cycles
    from ems.physics import Powertrain
    from ems.physics_scalar import reward_scalar, step_constants, step_scalar
    from envs.spaces import egu_levels_kw, state_index_scalar

    grid = StateGrid()
    pt = Powertrain()
    k, g = step_constants(pt), grid.scalar_constants()
    ocv, res = (t.numpy() for t in pt.cell_table_points())
    demand = ems.cycles.load(cycle).power_demand_kw.astype(np.float32)
    levels = egu_levels_kw().numpy()
    guard_action = int(np.abs(levels - pt.params.supervisor.guard_power_kw).argmin())
    q = np.zeros((grid.n_states, levels.size), dtype=np.float32)
    rng = np.random.default_rng(seed)
    soc = np.float32(0.5)
    ref = np.float32(0.0)  # the SoC reference: unused by the paper's reward and state
    s = state_index_scalar(demand[0], soc, ref, ref, g, grid.power_bins, grid.soc_bins)
    t0 = time.perf_counter()
    for t in range(steps):
        a = int(rng.integers(levels.size)) if rng.random() < theta else int(q[s].argmax())
        flow = step_scalar(soc, demand[t % demand.size], levels[a], k, ocv, res)
        soc_next, guard = flow[0], flow[12]
        r = reward_scalar(soc, ref, flow[3], flow[6], flow[4], flow[7], flow[10], k)
        a_exec = guard_action if guard else a
        s2 = state_index_scalar(demand[(t + 1) % demand.size], soc_next, ref, ref, g, grid.power_bins, grid.soc_bins)
        q[s, a_exec] += lr * (r + gamma * q[s2].max() - q[s, a_exec])
        soc, s = soc_next, s2
    return steps / (time.perf_counter() - t0)


if __name__ == "__main__":
    print(f"naive loop (Gymnasium env): {run():.0f} env-steps/s")
    print(f"naive loop (plain Python physics): {run_plain():.0f} env-steps/s")
