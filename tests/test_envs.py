import gymnasium as gym
import pytest
import torch
from gymnasium.utils.env_checker import check_env
from torchrl.envs import TransformedEnv
from torchrl.envs.utils import check_env_specs

import envs
from envs import SeriesHEVEnv, StateGrid, TabularStateTransform


@pytest.mark.parametrize("num_envs", [1, 7, 256])
def test_check_env_specs(num_envs):
    env = SeriesHEVEnv(num_envs=num_envs, soc0=torch.linspace(0.3, 0.7, num_envs))
    check_env_specs(env)
    check_env_specs(TransformedEnv(env, TabularStateTransform()))
    rollout = env.rollout(5)
    assert rollout.batch_size == torch.Size([num_envs, 5])
    assert rollout["next", "reward"].shape == (num_envs, 5, 1)


def test_gymnasium_env_passes_check_env():
    env = gym.make(envs.GYM_ID)
    check_env(env.unwrapped)
    obs, _ = env.reset(options={"soc0": 0.6})
    assert obs.shape == (2,) and abs(obs[1] - 0.6) < 1e-6


def test_batched_env_equals_single_envs(demand_cycle):
    cycle = demand_cycle([float(x) for x in torch.linspace(0, 240, 40)])
    n = 256
    soc0 = torch.linspace(0.21, 0.79, n)
    offsets = torch.arange(n) % len(cycle)
    g = torch.Generator().manual_seed(1)
    actions = torch.randint(0, 11, (6, n), generator=g)
    batch = SeriesHEVEnv(num_envs=n, cycle=cycle, soc0=soc0, cycle_offset=offsets)
    td = batch.reset()
    outs = []
    for k in range(6):
        td["action"] = actions[k]
        out, td = batch.step_and_maybe_reset(td)
        outs.append(out["next"].clone())
    for i in range(0, n, 17):
        single = SeriesHEVEnv(num_envs=1, cycle=cycle, soc0=soc0[i], cycle_offset=offsets[i])
        tdi = single.reset()
        for k in range(6):
            tdi["action"] = actions[k, i:i + 1]
            outi, tdi = single.step_and_maybe_reset(tdi)
            for key in ("observation", "soc", "reward", ("flow", "fuel_power_kw"), ("flow", "executed_action")):
                assert torch.equal(outi["next", key][0], outs[k][key][i]), (i, k, key)


def test_truncation_at_cycle_end_and_partial_reset(demand_cycle):
    cycle = demand_cycle([20.0] * 5)
    env = SeriesHEVEnv(num_envs=3, cycle=cycle, soc0=0.5, cycle_offset=torch.tensor([0, 2, 4]))
    td = env.reset()
    assert td["observation"][:, 0].tolist() == [20.0, 20.0, 20.0]
    for k in range(5):
        td["action"] = torch.zeros(3, dtype=torch.long)
        td = env.step(td)
        flags = td["next", "truncated"].squeeze(-1).tolist()
        assert flags == [k == 4] * 3
        assert not td["next", "terminated"].any()
        td = td["next"]
    soc_end = td["soc"].clone()
    # reset only vehicle 1
    td["_reset"] = torch.tensor([[False], [True], [False]])
    td = env.reset(td)
    assert td["cycle_step"].squeeze(-1).tolist() == [5, 0, 5]
    assert float(td["soc"][1]) == pytest.approx(0.5)
    assert torch.equal(td["soc"][[0, 2]], soc_end[[0, 2]])


def test_guard_action_is_reported_as_executed():
    env = SeriesHEVEnv(num_envs=2, soc0=torch.tensor([0.25, 0.5]))
    td = env.reset()
    td["action"] = torch.tensor([0, 3])
    out = env.step(td)["next"]
    assert out["flow", "executed_action"].tolist() == [10, 3]
    assert out["flow", "guard_active"].squeeze(-1).tolist() == [True, False]


def test_tabular_transform_index_and_one_hot():
    grid = StateGrid()
    env = TransformedEnv(SeriesHEVEnv(num_envs=4, soc0=torch.tensor([0.1, 0.25, 0.5, 0.95])), TabularStateTransform(grid))
    td = env.reset()
    idx = td["state_index"]
    obs = td["observation"]
    assert torch.equal(idx, grid.index(obs[:, 0], obs[:, 1]))
    assert torch.equal(td["state_onehot"].argmax(-1), idx)
    assert td["state_onehot"].sum(-1).tolist() == [1.0] * 4
    soc_bins = (idx % grid.soc_bins).tolist()
    assert soc_bins[0] == 0 and soc_bins[3] == grid.soc_bins - 1  # out-of-range SoC clamps to the end bins
    assert grid.index(torch.tensor([253.0]), torch.tensor([0.8])).item() == grid.n_states - 1
    # a NaN on any axis lands in that axis's first bin (as the C export bins it), never in a garbage index
    timed = StateGrid(time_bins=4)
    nan = torch.tensor([float("nan")])
    got = timed.index(torch.tensor([253.0]), torch.tensor([0.8]), progress=nan)
    assert got.item() == timed.n_states - timed.time_bins
    assert timed.index(nan, nan, progress=nan).item() == 0


def _vector_pair(cycle, n, **kwargs):
    from gymnasium.vector import SyncVectorEnv

    from envs.gym_env import SeriesHEVGymEnv

    ours = gym.make_vec(envs.GYM_ID, num_envs=n, vectorization_mode="vector_entry_point", cycle=cycle, **kwargs)
    ref = SyncVectorEnv([lambda: SeriesHEVGymEnv(cycle=cycle, **kwargs) for _ in range(n)])
    return ours, ref


@pytest.mark.parametrize("priced", [False, True])
def test_vector_env_equals_gymnasiums_sync_vector_env_across_autoresets(demand_cycle, priced):
    import numpy as np

    from ems.params import RewardParams, TractorParams
    from envs.gym_vector import SeriesHEVVectorEnv

    cycle = demand_cycle([0.0, 40.0, 120.0, 230.0, 10.0, 80.0, 60.0])
    params = TractorParams(reward=RewardParams(mode="equivalent-fuel")) if priced else TractorParams()
    ours, ref = _vector_pair(cycle, 4, params=params)
    assert isinstance(ours.unwrapped, SeriesHEVVectorEnv)
    assert ours.metadata["autoreset_mode"] == gym.vector.AutoresetMode.NEXT_STEP
    assert ours.action_space == ref.action_space and ours.observation_space == ref.observation_space
    options = {"soc0": 0.3, "cycle_offset": 2}
    oa, _ = ours.reset(seed=0, options=options)
    ob, _ = ref.reset(seed=0, options=options)
    assert np.array_equal(oa, ob)
    rng = np.random.default_rng(0)
    truncations = 0
    for _ in range(3 * len(cycle) + 2):  # several episodes: truncation, then the next-step autoreset
        act = rng.integers(0, 11, size=4)
        oa, ra, ta, ua, ia = ours.step(act)
        ob, rb, tb, ub, ib = ref.step(act)
        assert np.array_equal(oa, ob) and np.array_equal(ra, rb)
        assert np.array_equal(ta, tb) and np.array_equal(ua, ub)
        assert ours.observation_space.contains(oa)
        for key in ("egu_power_kw", "fuel_power_kw", "executed_action"):
            stepped = ib.get(f"_{key}", np.zeros(4, dtype=bool))  # Sync gives no key when every env reset
            assert np.array_equal(ia[f"_{key}"], stepped)
            if stepped.any():
                assert np.array_equal(ia[key][stepped], ib[key][stepped])
        truncations += int(ua.sum())
    assert truncations >= 8


def test_vector_env_partial_reset_and_bad_actions():
    import numpy as np

    env = gym.make_vec(envs.GYM_ID, num_envs=3, vectorization_mode="vector_entry_point", soc0=0.6)
    env.reset(seed=1)
    for _ in range(5):
        obs, *_ = env.step(np.array([0, 0, 0]))
    obs, _ = env.reset(options={"reset_mask": np.array([True, False, False]), "soc0": [0.4, 0.9, 0.9]})
    assert obs[0, 1] == pytest.approx(0.4) and obs[1, 1] < 0.6 and obs[2, 1] < 0.6
    with pytest.raises(ValueError, match="not in"):
        env.step(np.array([0, 11, 0]))
    with pytest.raises(ValueError, match="not in"):
        env.step(np.array([0, 0]))


def test_torchrl_step_counter_composes_without_touching_our_state(demand_cycle):
    # our step index is `cycle_step`; TorchRL's StepCounter writes `step_count`, and must not change a reward
    from torchrl.envs import StepCounter

    torch.manual_seed(0)
    actions = torch.randint(0, 11, (12, 2))
    cycle = demand_cycle([20.0, 80.0, 150.0, 5.0, 60.0, 120.0, 40.0, 90.0, 10.0, 70.0])
    plain = SeriesHEVEnv(num_envs=2, cycle=cycle, soc0=0.5)
    counted = TransformedEnv(SeriesHEVEnv(num_envs=2, cycle=cycle, soc0=0.5), StepCounter(max_steps=7))
    td_a, td_b = plain.reset(), counted.reset()
    for k in range(6):
        td_a["action"], td_b["action"] = actions[k], actions[k]
        td_a, td_b = plain.step(td_a), counted.step(td_b)
        assert torch.equal(td_a["next", "reward"], td_b["next", "reward"])
        assert td_b["next", "step_count"].flatten().tolist() == [k + 1] * 2
        assert torch.equal(td_a["next", "cycle_step"], td_b["next", "cycle_step"])
        td_a, td_b = td_a["next"], td_b["next"]
