"""Stable-Baselines3 on the batched vector env (benchmarks/sb3_vector.py); skipped without the sb3 extra."""

import importlib.util
import json
import subprocess
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

pytest.importorskip("stable_baselines3")
from stable_baselines3.common.vec_env import DummyVecEnv  # noqa: E402

from envs.gym_registration import GYM_ID  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "benchmarks" / "sb3_vector.py"


def _example():
    spec = importlib.util.spec_from_file_location("sb3_vector", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_adapter_equals_sb3s_own_vec_env_of_the_single_env_across_resets(demand_cycle):
    cycle = demand_cycle([20.0, 150.0, 60.0, 5.0, 110.0])  # 5 steps: episodes end at steps 5, 10, 15
    n = 3
    ours = _example().SB3VecEnv(gym.make_vec(GYM_ID, num_envs=n, vectorization_mode="vector_entry_point",
                                             cycle=cycle))
    theirs = DummyVecEnv([lambda: gym.make(GYM_ID, cycle=cycle)] * n)
    assert np.array_equal(ours.reset(), theirs.reset())
    rng = np.random.default_rng(0)
    ends = 0
    for _ in range(16):
        actions = rng.integers(0, 11, n)
        o1, r1, d1, i1 = ours.step(actions)
        o2, r2, d2, i2 = theirs.step(actions)
        assert np.array_equal(o1, o2) and np.allclose(r1, r2, rtol=1e-6) and np.array_equal(d1, d2)
        for a, b in zip(i1, i2):
            assert ("terminal_observation" in a) == ("terminal_observation" in b)
            if "terminal_observation" in a:
                ends += 1
                assert np.array_equal(a["terminal_observation"], b["terminal_observation"])
                assert a["TimeLimit.truncated"] is True and b["TimeLimit.truncated"] is True
    assert ends == 3 * n


def test_the_example_trains_and_prints_strict_json():
    done = subprocess.run([sys.executable, str(SCRIPT), "--timesteps", "1500", "--num-envs", "4", "--json"],
                          capture_output=True, text=True, timeout=600, cwd=ROOT)
    assert done.returncode == 0, done.stderr
    out = json.loads(done.stdout, parse_constant=lambda c: pytest.fail(f"non-JSON constant {c}"))
    for name in ("sb3_dqn", "egu_off", "egu_top_level"):
        assert np.isfinite(out[name]["fuel_MJ"]) and 0.0 <= out[name]["soc_end"] <= 1.0
    # EGU always at its top level burns the most fuel: the evaluation reads the info's fuel rate
    assert out["egu_top_level"]["fuel_MJ"] > out["egu_off"]["fuel_MJ"]
