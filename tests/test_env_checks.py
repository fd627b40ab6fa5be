"""The three envs (Gymnasium, its vector env, TorchRL) accept and refuse the same inputs, with the same words
(issue #28): the checks live in envs/checks.py."""

import math
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch

import envs
from ems.errors import InputError
from envs import SeriesHEVEnv, checks

KINDS = ("gym", "vector", "torchrl")


def test_these_tests_run_this_checkout():
    root = Path(__file__).resolve().parents[1]
    assert Path(envs.__file__).resolve().parents[1] == root and Path(checks.__file__).resolve().parents[1] == root


def _make(kind, cycle, **kwargs):
    if kind == "gym":
        kwargs.pop("num_envs", None)
        return gym.make(envs.GYM_ID, cycle=cycle, **kwargs).unwrapped
    if kind == "vector":
        kwargs.setdefault("num_envs", 1)
        return gym.make_vec(envs.GYM_ID, vectorization_mode="vector_entry_point", cycle=cycle, **kwargs).unwrapped
    kwargs.setdefault("num_envs", 1)
    return SeriesHEVEnv(cycle=cycle, dtype=torch.float64, **kwargs)


def _reset(kind, env, options=None):
    return env.reset(options=options)


def _step(kind, env, action, td=None):
    """One step of one vehicle with ``action`` (a batch of one for the batched envs); the reward."""
    if kind == "gym":
        return env.step(action)[1]
    if kind == "vector":
        return float(env.step([action])[1][0])
    td = env.reset() if td is None else td
    if isinstance(action, str):
        td["action"] = action  # tensordict keeps it as non-tensor data
    else:
        td["action"] = torch.tensor([action], dtype=torch.float64 if isinstance(action, float) else None)
    return float(env.step(td)["next", "reward"][0])


def _refusal(fn) -> str:
    with pytest.raises(InputError) as err:
        fn()
    assert isinstance(err.value, ValueError) and "\n" not in str(err.value)
    return str(err.value)


BAD_INIT = {
    "soc0=7": ({"soc0": 7}, "field 'soc0': initial SoC must lie in [0, 1], got 7"),
    "soc0=nan": ({"soc0": math.nan}, "field 'soc0': initial SoC must lie in [0, 1], got nan"),
    "soc0=-0.1": ({"soc0": -0.1}, "field 'soc0': initial SoC must lie in [0, 1], got -0.1"),
    "soc0 a string": ({"soc0": "0.5"}, "field 'soc0': initial SoC must be a number in [0, 1], got '0.5'"),
    "soc0 a bool": ({"soc0": True}, "field 'soc0': initial SoC must be a number in [0, 1], got True"),
    "offset 2.5": ({"cycle_offset": 2.5}, "field 'cycle_offset': cycle offset must be a whole number of steps, "
                   "got 2.5"),
}


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("case", BAD_INIT, ids=list(BAD_INIT))
def test_the_same_bad_initial_conditions_are_refused_alike(demand_cycle, kind, case):
    kwargs, message = BAD_INIT[case]
    assert _refusal(lambda: _make(kind, demand_cycle([10.0] * 4), **kwargs)) == message


@pytest.mark.parametrize("kind", ("vector", "torchrl"))
@pytest.mark.parametrize("n", [2.5, 0, -1, True, "2", 2.0])
def test_num_envs_is_a_whole_number_from_one(demand_cycle, kind, n):
    assert _refusal(lambda: _make(kind, demand_cycle([10.0] * 4), num_envs=n)) == (
        f"field 'num_envs': num_envs must be a whole number >= 1, got {n!r}")
    assert _make(kind, demand_cycle([10.0] * 4), num_envs=np.int64(2)).num_envs == 2


BAD_OPTIONS = {
    "soc0 nan": ({"soc0": math.nan}, "field 'soc0': initial SoC must lie in [0, 1], got nan"),
    "soc0 7": ({"soc0": 7}, "field 'soc0': initial SoC must lie in [0, 1], got 7"),
    "soc0 a string": ({"soc0": "0.3"}, "field 'soc0': initial SoC must be a number in [0, 1], got '0.3'"),
    "offset 1.5": ({"cycle_offset": 1.5}, "field 'cycle_offset': cycle offset must be a whole number of steps, "
                   "got 1.5"),
    "misspelled key": ({"soc_0": 0.4}, "field 'options': unknown reset option 'soc_0'; known: soc0, cycle_offset"),
    "not a dict": ("soc0", "field 'options': reset options must be a dict, got str"),
}


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("case", BAD_OPTIONS, ids=list(BAD_OPTIONS))
def test_the_same_bad_reset_options_are_refused_alike(demand_cycle, kind, case):
    options, message = BAD_OPTIONS[case]
    if kind == "vector" and "known:" in message:  # the vector env also takes a reset mask, and says so
        message += ", reset_mask"
    env = _make(kind, demand_cycle([10.0] * 4))
    assert _refusal(lambda: _reset(kind, env, options)) == message


BAD_ACTIONS = [2.7, 2.0, np.float64(2.7), "3", True, np.bool_(False), 11, -1, None]


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("action", BAD_ACTIONS, ids=repr)
def test_the_same_bad_actions_are_refused_alike(demand_cycle, kind, action):
    if kind == "torchrl" and action is None:
        pytest.skip("a tensordict cannot hold None")
    env = _make(kind, demand_cycle([10.0] * 4))
    _reset(kind, env)
    shown = repr(action.item() if isinstance(action, np.generic) else action)
    assert _refusal(lambda: _step(kind, env, action)) == (
        f"field 'action': action {shown} is not in 0..10 (an EGU level index, a whole number)")


@pytest.mark.parametrize("action", [3, np.int64(3), np.array(3), torch.tensor(3), np.uint8(3)], ids=repr)
def test_integer_actions_of_every_kind_are_accepted_with_the_same_reward(demand_cycle, action):
    cycle = demand_cycle([40.0, 120.0, 60.0])
    rewards = []
    for kind in KINDS:
        env = _make(kind, cycle)
        _reset(kind, env)
        rewards.append(_step(kind, env, action if kind != "torchrl" else int(action)))
    assert math.isfinite(rewards[0]) and rewards[1] == rewards[0]
    assert rewards[2] == pytest.approx(rewards[0], rel=1e-6)  # TorchRL's reward is float32


def test_batched_refusals_name_the_vehicle(demand_cycle):
    cycle = demand_cycle([10.0] * 4)
    vec = _make("vector", cycle, num_envs=3)
    vec.reset()
    tail = "is not in 0..10 (an EGU level index, a whole number)"
    assert _refusal(lambda: vec.step(np.array([0, 11, 0]))) == f"field 'action': action 11 (vehicle 1) {tail}"
    assert "shape (2,)" in _refusal(lambda: vec.step(np.array([0, 0])))
    assert _refusal(lambda: vec.reset(options={"soc0": [0.4, 0.5, 1.5]})) == (
        "field 'soc0': initial SoC must lie in [0, 1], got 1.5 (vehicle 2)")
    assert "reset mask must be booleans" in _refusal(lambda: vec.reset(options={"reset_mask": [1, 0, 0]}))
    trl = _make("torchrl", cycle, num_envs=3)
    td = trl.reset()
    td["action"] = torch.tensor([0, 11, 0])
    assert _refusal(lambda: trl.step(td)) == f"field 'action': action 11 (vehicle 1) {tail}"
    assert _refusal(lambda: trl.reset(options={"soc0": [0.4, 0.5, 1.5]})) == (
        "field 'soc0': initial SoC must lie in [0, 1], got 1.5 (vehicle 2)")
    assert "expected one value or 3, got 2" in _refusal(lambda: trl.reset(options={"soc0": [0.4, 0.5]}))


def test_torchrl_reset_options_start_that_episode_as_the_gymnasium_env_does(demand_cycle):
    from ems.params import RewardParams, TractorParams

    cycle = demand_cycle([0.0, 40.0, 120.0, 230.0, 10.0, 80.0])
    params = TractorParams(reward=RewardParams(mode="equivalent-fuel"))  # its reward reads the episode's SoC0
    trl = _make("torchrl", cycle, params=params)
    single = _make("gym", cycle, params=params)
    for options in ({"soc0": 0.35, "cycle_offset": 2}, None):
        td = trl.reset(options=options)
        obs, _ = single.reset(options=options)
        assert float(td["soc"][0]) == pytest.approx(obs[1]) and float(td["observation"][0, 0]) == obs[0]
        for a in (0, 5, 10):
            td["action"] = torch.tensor([a])
            td = trl.step(td)
            assert float(td["next", "reward"][0]) == pytest.approx(single.step(a)[1], rel=1e-6)
            td = td["next"]
    assert float(trl.reset()["soc"][0]) == 0.5  # an option lasts one episode
