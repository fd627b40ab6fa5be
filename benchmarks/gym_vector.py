"""Env-steps per second of the Gymnasium vector env against the single env, side by side in one run.

    python benchmarks/gym_vector.py [--num-envs 64] [--seconds 3]

The single env is ``gym.make("ems/SeriesHEV-v0")`` stepped in a Python loop (one vehicle per call, as
SB3 and other Gymnasium clients run it without a vector env); Gymnasium's ``sync`` vector mode steps
``num_envs`` of them in turn; the vector env is ``gym.make_vec(..., vectorization_mode="vector_entry_point")``,
every vehicle in one batched transition. Prints the rates and the ratios (the figures to quote: the
machine's speed cancels).
"""

from __future__ import annotations

import argparse
import json
import time

import gymnasium as gym
import numpy as np

import envs


def rate(step, batch: int, seconds: float) -> float:
    step()  # warm-up
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        step()
        n += 1
    return n * batch / (time.perf_counter() - t0)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--num-envs", type=int, default=64)
    parser.add_argument("--seconds", type=float, default=3.0)
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args(argv)
    rng = np.random.default_rng(0)
    single = gym.make(envs.GYM_ID)
    single.reset(seed=0)
    vec = gym.make_vec(envs.GYM_ID, num_envs=args.num_envs, vectorization_mode="vector_entry_point")
    vec.reset(seed=0)
    sync = gym.make_vec(envs.GYM_ID, num_envs=args.num_envs, vectorization_mode="sync")
    sync.reset(seed=0)
    acts = rng.integers(0, 11, size=(1024, args.num_envs))
    i = [0]

    def step_single():
        single.step(int(acts[i[0] % 1024, 0]))
        i[0] += 1

    def step_vec():
        vec.step(acts[i[0] % 1024])
        i[0] += 1

    def step_sync():
        sync.step(acts[i[0] % 1024])
        i[0] += 1

    out = {"single_env_steps_per_s": rate(step_single, 1, args.seconds),
           "sync_env_steps_per_s": rate(step_sync, args.num_envs, args.seconds),
           "vector_env_steps_per_s": rate(step_vec, args.num_envs, args.seconds), "num_envs": args.num_envs}
    out["vector_vs_single"] = out["vector_env_steps_per_s"] / out["single_env_steps_per_s"]
    out["vector_vs_sync"] = out["vector_env_steps_per_s"] / out["sync_env_steps_per_s"]
    if args.json:
        print(json.dumps(out))
    else:
        print(f"single env: {out['single_env_steps_per_s']:,.0f} env-steps/s; sync vector mode x{args.num_envs}: "
              f"{out['sync_env_steps_per_s']:,.0f}; vector_entry_point x{args.num_envs}: "
              f"{out['vector_env_steps_per_s']:,.0f} env-steps/s; {out['vector_vs_sync']:.1f}x sync, "
              f"{out['vector_vs_single']:.1f}x the single env")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
