"""The equivalent-fuel reward, its SoC reference and the optional state features, in every engine."""

import pytest
import torch

from experiments.training import RunBatch, TrainConfig, Trainer

PRICED = [
    dict(reward="equivalent-fuel"),
    dict(reward="equivalent-fuel", soc_reference="constant", equivalence_k=8.0),
    dict(reward="equivalent-fuel", soc_reference="distance", soc_feature="deviation", time_bins=3, gamma=0.0),
    dict(reward="paper", soc_feature="deviation", time_bins=2),
]


def _train(cfg: TrainConfig, engine: str, seeds=(0, 1, 2)):
    tr = Trainer(RunBatch.build([cfg] * len(seeds), list(seeds)), engine=engine)
    hist = [tr.train_episode() for _ in range(cfg.episodes)]
    return tr, hist


@pytest.mark.parametrize("extra", PRICED, ids=lambda d: ",".join(f"{k}={v}" for k, v in d.items()))
@pytest.mark.parametrize("learners", [("exd",), ("sbd", "exd")])
def test_fused_kernel_equals_general_pipeline_under_every_reward_mode(short_speed_cycle, extra, learners):
    cfg = TrainConfig(learners=learners, episodes=3, cycle=short_speed_cycle, soc0=0.45, **extra)
    (tf, hf), (tg, hg) = _train(cfg, "fused"), _train(cfg, "general")
    assert tf.engine == "fused" and tg.engine == "general"
    assert torch.equal(tf.learners.q, tg.learners.q)
    for ef, eg in zip(hf, hg):
        for k in ef:
            assert torch.equal(ef[k], eg[k]), k
    assert torch.equal(torch.tensor([r["oec_MJ"] for r in tf.evaluate_greedy()]),
                       torch.tensor([r["oec_MJ"] for r in tg.evaluate_greedy()]))


@pytest.fixture(scope="module")
def short_speed_cycle(tmp_path_factory):
    """Three and a half minutes of tow1 as a speed-based cycle (so that the distance reference has a speed trace:
    it moves three quarters of the time, 1 km in all). The general pipeline's cost is per step, and these modes
    change what every step computes, not what happens late in a cycle: the time bins and both references are
    fractions of the cycle, whatever its length."""
    from importlib import resources

    lines = resources.files("ems.cycles").joinpath("data", "tow1.csv").read_text().splitlines()
    header, rows = lines[0], lines[1 + 1600:1 + 1810]
    out = [header] + [",".join([str(t)] + r.split(",")[1:]) for t, r in enumerate(rows)]
    path = tmp_path_factory.mktemp("cycles") / "speed.csv"
    path.write_text("\n".join(out) + "\n")
    return str(path)


def test_priced_per_step_optimum_is_not_battery_first_where_the_paper_reward_is(demand_cycle):
    from dataclasses import replace

    from ems.params import RewardParams, TractorParams
    from ems.physics import Powertrain

    levels = torch.linspace(0.0, 86.2, 11, dtype=torch.float64)
    soc = torch.full((11,), 0.35, dtype=torch.float64)
    demand = torch.full((11,), 150.0, dtype=torch.float64)  # a tow's pull, well inside the pack's limits
    best = {}
    for mode in ("paper", "equivalent-fuel"):
        pt = Powertrain(replace(TractorParams(), reward=replace(RewardParams(), mode=mode)), dtype=torch.float64)
        flow = pt.step(soc, demand, levels)
        # 45 % through a shift from SoC0 50 %: the reference is at 40 %, the pack five points below it
        ref = pt.soc_reference(torch.full_like(soc, 0.5), 0.45)
        best[mode] = int(pt.reward(soc, flow, ref).argmax())
        assert float(flow.unmet_demand_kw.max()) == 0.0
    assert best["paper"] == 0  # battery first: the engine stays off
    assert best["equivalent-fuel"] == 10  # priced: the engine carries the peak at its best efficiency


def test_the_priced_reward_needs_its_reference():
    from dataclasses import replace

    from ems.params import RewardParams, TractorParams
    from ems.physics import Powertrain

    pt = Powertrain(replace(TractorParams(), reward=replace(RewardParams(), mode="equivalent-fuel")))
    flow = pt.step(torch.tensor([0.5]), torch.tensor([100.0]), torch.tensor([0.0]))
    with pytest.raises(ValueError, match="reference"):
        pt.reward(torch.tensor([0.5]), flow)


def test_tuned_ecms_factor_is_not_zero_on_tow1_and_beats_battery_first():
    import ems.cycles
    from ems import ecms
    from ems.simulate import simulate

    cycle = ems.cycles.load("tow1")
    s, tuned = ecms.tune_metrics(cycle, 0.5)
    end = tuned.end_soc
    assert 2.0 < float(s[0]) < 4.0
    battery_first = simulate(cycle, ecms.ECMSController(0.0), 0.5, record_traces=False).metrics
    assert float(tuned.oec_MJ[0]) < 0.99 * float(battery_first.oec_MJ[0])
    assert float(end[0]) >= 0.279


def test_train_cli_with_the_priced_reward_reports_greedy_oec(tmp_path, capsys, short_speed_cycle):
    import json

    from experiments.cli import main

    assert main(["train", "--json", "--no-tensorboard", "--reward", "equivalent-fuel", "--gamma", "0",
                 "--soc-feature", "deviation", "--power-bins", "40", "--episodes", "2", "--runs", "2",
                 "--cycle", short_speed_cycle, "--out", str(tmp_path / "r")]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["config"]["reward"] == "equivalent-fuel" and out["config"]["power_bins"] == 40
    assert all(r["greedy"]["oec_MJ"] > 0 for r in out["runs"])
    assert main(["simulate", "--json", "--cycle", short_speed_cycle, "--controller",
                 f"policy:{tmp_path / 'r'}@1"]) == 0
    sim = json.loads(capsys.readouterr().out)
    assert sim["oec_MJ"] == pytest.approx(out["runs"][1]["greedy"]["oec_MJ"], rel=1e-6)


def test_simulate_json_reports_the_ecms_factor(capsys, short_speed_cycle):
    import json

    from experiments.cli import main

    assert main(["simulate", "--json", "--cycle", short_speed_cycle, "--controller", "ecms-adaptive:2.5,4"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["ecms_s0"] == 2.5 and out["ecms_k"] == 4.0
    assert main(["simulate", "--json", "--cycle", short_speed_cycle, "--controller", "ecms-fixed:2.85"]) == 0
    assert json.loads(capsys.readouterr().out)["ecms_equivalence"] == [2.85]
    assert main(["simulate", "--cycle", short_speed_cycle, "--controller", "ecms-adaptive:x"]) == 2


def test_both_envs_step_under_the_priced_reward_with_the_episode_reference(short_speed_cycle):
    from dataclasses import replace

    from ems.params import RewardParams, TractorParams
    from envs import SeriesHEVEnv
    from envs.gym_env import SeriesHEVGymEnv

    params = replace(TractorParams(), reward=replace(RewardParams(), mode="equivalent-fuel"))
    env = SeriesHEVEnv(num_envs=2, cycle=short_speed_cycle, soc0=torch.tensor([0.45, 0.6]), cycle_offset=[0, 100],
                       params=params)
    td = env.reset()
    gym_env = SeriesHEVGymEnv(cycle=short_speed_cycle, soc0=0.6, cycle_offset=100, params=params)
    gym_env.reset()
    n = env.cycle_steps
    for t in range(5):
        td["action"] = torch.tensor([3, 7])
        soc = td["soc"].reshape(2).clone()
        td = env.step(td)["next"]
        _, gym_reward, *_ = gym_env.step(7)
        pt = env.stepper.powertrain
        demand = env.stepper.demand_kw[torch.tensor([t, (100 + t) % n])]
        flow = pt.step(soc, demand, env.egu_levels_kw[torch.tensor([3, 7])])
        # the reference falls from each vehicle's SoC0 with the time since its own episode started
        ref = pt.soc_reference(env.soc0, torch.full((2,), t / n, dtype=soc.dtype))
        assert torch.allclose(td["reward"].reshape(2), pt.reward(soc, flow, ref).float(), rtol=1e-5)
        assert gym_reward == pytest.approx(float(td["reward"][1]), rel=1e-4)


def test_dqn_sees_the_deviation_and_the_progress_as_continuous_inputs(short_speed_cycle):
    from agents.dqn.learners import DQNLearners
    from agents.ensemble import AgentState

    cfg = TrainConfig(learners=("dqn",), episodes=1, cycle=short_speed_cycle, soc0=0.45, reward="equivalent-fuel",
                      gamma=0.0, soc_feature="deviation", deviation_range=0.05, time_bins=4, dqn_learning_starts=50)
    tr = Trainer(RunBatch.build([cfg] * 2, [0, 1]))
    (group,) = [g for g in tr.agent.groups if isinstance(g, DQNLearners)]
    assert group.extra_inputs == ("deviation", "progress") and group.in_features == 4
    soc, ref = torch.tensor([0.40, 0.47]), torch.tensor([0.42, 0.42])
    state = AgentState(torch.zeros(2, dtype=torch.long), torch.tensor([10.0, 20.0]), soc, ref, torch.tensor(0.25))
    x = group.features(state)
    assert torch.allclose(x[:, 2], (soc - ref) / 0.05) and torch.equal(x[:, 3], torch.full((2,), 0.25))
    metrics = tr.train_episode()
    assert torch.isfinite(metrics["oec_MJ"]).all() and group.updates > 0
    # the plain features stay (demand, SoC) alone
    plain = Trainer(RunBatch.build([TrainConfig(learners=("dqn",), episodes=1, cycle=short_speed_cycle)], [0]))
    assert [g for g in plain.agent.groups if isinstance(g, DQNLearners)][0].in_features == 2
