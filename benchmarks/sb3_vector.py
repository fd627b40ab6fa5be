"""Stable-Baselines3 DQN trained on our batched Gymnasium vector env: an example for SB3 users.

    pip install -e ".[sb3]"          # SB3 is an optional extra, not a core dependency
    python benchmarks/sb3_vector.py [--num-envs 16] [--timesteps 200000] [--reward equivalent-fuel] [--json]

SB3 steps its own ``VecEnv`` type, not Gymnasium's ``VectorEnv``, so :class:`SB3VecEnv` adapts
``gym.make_vec("ems/SeriesHEV-v0", vectorization_mode="vector_entry_point")`` to it: every vehicle still moves
in one batched transition. The two libraries reset differently: SB3 wants the first observation of the next
episode returned on the step that ends an episode (the final one in ``info["terminal_observation"]``, with
``info["TimeLimit.truncated"]``, since our episodes end by truncation), while Gymnasium 1.x resets on the
step after. The adapter resets the finished vehicles at once through the vector env's ``reset_mask``, so
the action SB3 sends next is never ignored.

After training, the greedy policy drives one pass of the cycle on the single env; the script prints its
fuel (MJ), end SoC and episode return beside those of two fixed rules (EGU off; EGU at its top level), all
from the same run.
"""

from __future__ import annotations

import argparse
import json
import time

import gymnasium as gym
import numpy as np

from envs.gym_registration import GYM_ID
from ems.params import RewardParams, TractorParams

try:
    from stable_baselines3.common.vec_env.base_vec_env import VecEnv
except ImportError:  # the example needs the extra; the adapter's base class falls back so that --help works
    VecEnv = object


class SB3VecEnv(VecEnv):
    """Our Gymnasium vector env behind SB3's ``VecEnv`` interface (same-step reset, as SB3 expects)."""

    def __init__(self, vector_env: gym.vector.VectorEnv):
        self.venv = vector_env
        self._actions = None
        super().__init__(vector_env.num_envs, vector_env.single_observation_space, vector_env.single_action_space)

    def reset(self):
        obs, _ = self.venv.reset(seed=self._seeds[0])  # SB3's seed(): one seed for the batch
        self._reset_seeds()
        return obs

    def step_async(self, actions):
        self._actions = np.asarray(actions, dtype=np.int64)

    def step_wait(self):
        obs, reward, terminated, truncated, info = self.venv.step(self._actions)
        done = terminated | truncated
        infos = [{} for _ in range(self.num_envs)]
        if done.any():
            first, _ = self.venv.reset(options={"reset_mask": done})
            for i in np.flatnonzero(done):
                infos[i] = {"terminal_observation": obs[i].copy(),
                            "TimeLimit.truncated": bool(truncated[i] and not terminated[i])}
            obs = np.where(done[:, None], first, obs)
        return obs, reward.astype(np.float32), done, infos

    def close(self):
        self.venv.close()

    def get_attr(self, attr_name, indices=None):
        return [getattr(self.venv, attr_name)] * len(self._indices(indices))

    def set_attr(self, attr_name, value, indices=None):
        setattr(self.venv, attr_name, value)

    def env_method(self, method_name, *args, indices=None, **kwargs):
        raise NotImplementedError("the batched env has no per-vehicle sub-env objects")

    def env_is_wrapped(self, wrapper_class, indices=None):
        return [False] * len(self._indices(indices))

    def _indices(self, indices):
        if indices is None:
            return range(self.num_envs)
        return [indices] if isinstance(indices, int) else list(indices)


def episode(env: gym.Env, act) -> dict:
    """One greedy pass of the cycle on the single env: fuel (MJ), end SoC and return."""
    obs, _ = env.reset()
    fuel_kj, ret, done = 0.0, 0.0, False
    dt_s = env.unwrapped.cycle.dt_s
    while not done:
        obs, reward, terminated, truncated, info = env.step(act(obs))
        fuel_kj += info["fuel_power_kw"] * dt_s
        ret += reward
        done = terminated or truncated
    return {"fuel_MJ": fuel_kj / 1000.0, "soc_end": float(obs[1]), "episode_return": ret}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--num-envs", type=int, default=16)
    parser.add_argument("--timesteps", type=int, default=200_000, help="SB3 env steps in all (all vehicles)")
    parser.add_argument("--reward", choices=["paper", "equivalent-fuel"], default="equivalent-fuel")
    parser.add_argument("--cycle", default="tow1")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args(argv)
    if VecEnv is object:
        parser.error('Stable-Baselines3 is not installed: pip install -e ".[sb3]"')
    from stable_baselines3 import DQN

    params = TractorParams(reward=RewardParams(mode=args.reward))
    venv = SB3VecEnv(gym.make_vec(GYM_ID, num_envs=args.num_envs, vectorization_mode="vector_entry_point",
                                  cycle=args.cycle, params=params))
    model = DQN("MlpPolicy", venv, learning_rate=1e-3, buffer_size=100_000, learning_starts=1_000,
                batch_size=64, gamma=0.9, train_freq=1, gradient_steps=max(1, args.num_envs // 4),
                target_update_interval=1_000, exploration_fraction=0.5, exploration_final_eps=0.02,
                policy_kwargs={"net_arch": [64, 64]}, seed=args.seed, verbose=0)
    t0 = time.perf_counter()
    model.learn(total_timesteps=args.timesteps)
    train_s = time.perf_counter() - t0
    single = gym.make(GYM_ID, cycle=args.cycle, params=params)
    top = single.action_space.n - 1
    out = {"reward": args.reward, "cycle": args.cycle, "num_envs": args.num_envs, "timesteps": args.timesteps,
           "train_s": train_s, "env_steps_per_s": args.timesteps / train_s,
           "sb3_dqn": episode(single, lambda o: int(model.predict(o, deterministic=True)[0])),
           "egu_off": episode(single, lambda o: 0), "egu_top_level": episode(single, lambda o: top)}
    if args.json:
        print(json.dumps(out, indent=2))
    else:
        print(f"SB3 DQN, {args.num_envs} vehicles, {args.timesteps} steps in {train_s:.1f} s "
              f"({out['env_steps_per_s']:.0f} env-steps/s), {args.reward} reward, {args.cycle}:")
        for name in ("sb3_dqn", "egu_off", "egu_top_level"):
            r = out[name]
            print(f"  {name:14s} fuel {r['fuel_MJ']:7.2f} MJ  end SoC {r['soc_end']:.3f}  "
                  f"return {r['episode_return']:12.1f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
