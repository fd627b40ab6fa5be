"""The ``budget`` SoC reference: SoC_ref plus the pack charge of a share of the demand expected over the rest."""

from dataclasses import replace

import numpy as np
import pytest
import torch
from conftest import write_cycle_slice

import ems.cycles as cycles
from ems.ecms_budget import BudgetECMSController
from ems.errors import InputError
from ems.params import RewardParams, TractorParams
from ems.physics import Powertrain
from ems.simulate import simulate
from experiments.training import RunBatch, TrainConfig, Trainer

BUDGET = TractorParams(reward=RewardParams(mode="equivalent-fuel", soc_reference="budget", budget_share=0.5))


def test_the_demand_estimate_blends_the_prior_with_the_demand_seen_and_reads_nothing_ahead(demand_cycle):
    c = demand_cycle([10.0, 0.0, 30.0, 20.0])
    left = c.expected_demand_left_kJ(prior_kw=5.0, tau_s=2.0)
    # rate (5 * 2 + demand so far) / (2 + t) times the time left (4 - t s, at least one step)
    want = [10.0 / 2.0 * 4.0, 20.0 / 3.0 * 3.0, 20.0 / 4.0 * 2.0, 50.0 / 5.0 * 1.0]
    assert left.tolist() == pytest.approx(want, rel=1e-15)
    changed = demand_cycle([10.0, 0.0, 30.0, 99.0])  # only the last step differs: no estimate sees it coming
    assert changed.expected_demand_left_kJ(prior_kw=5.0, tau_s=2.0).tolist() == left.tolist()
    with pytest.raises(ValueError):
        c.expected_demand_left_kJ(prior_kw=0.0)


def test_the_reference_holds_the_share_of_the_expected_demand_above_soc_ref_whatever_the_start():
    c = cycles.load("tow2")
    bat, ref = BUDGET.battery, BUDGET.supervisor.soc_ref
    held = c.reference_progress(BUDGET.reward, BUDGET)
    kJ_per_soc = bat.n_cells * bat.cell_capacity_Ah * 3.6 * bat.ocv_at(ref)
    want = 0.5 * c.expected_demand_left_kJ(BUDGET.reward.expected_demand_kw) / kJ_per_soc
    np.testing.assert_allclose(held, want, rtol=1e-15)
    assert held[0] > 0.1 and held[-1] < 1e-3  # tow2's expected hour of demand at the start, a second at the end
    pt = Powertrain(BUDGET, dtype=torch.float64)
    soc0 = torch.tensor([0.3, 0.5, 0.7], dtype=torch.float64)
    target = pt.soc_reference(soc0, torch.tensor(held[100], dtype=torch.float64))
    assert torch.equal(target, torch.full((3,), ref + held[100], dtype=torch.float64))
    with pytest.raises(ValueError, match="pack"):
        c.reference_progress(BUDGET.reward)  # it needs the vehicle


def test_the_budget_ecms_expects_the_same_demand_as_the_cycles_estimate():
    """One estimate, two implementations: the rule accumulates the demand as it drives, the cycle sums it ahead."""
    c = cycles.load("tow3")
    params = TractorParams()
    ctl = BudgetECMSController(c.duration_s, params=params)
    seen = []
    share_of = ctl.__class__.__call__

    def spy(self, obs):  # the rule's expected remaining demand, from its share and the usable energy
        out = share_of(self, obs)
        seen.append(float(self._demand_kJ[0]))
        return out

    ctl.__class__ = type("Spy", (BudgetECMSController,), {"__call__": spy})
    simulate(c, ctl, torch.tensor([0.6], dtype=torch.float64), params=params, dtype=torch.float64,
             record_traces=False, engine="torch")
    done = np.cumsum(np.asarray(c.power_demand_kw, dtype=np.float64)) * c.dt_s  # demand through each step
    np.testing.assert_allclose(seen, done, rtol=1e-12)
    prior, tau = params.reward.expected_demand_kw, cycles.DEMAND_PRIOR_S
    t = np.arange(len(c)) * c.dt_s
    rate = (prior * tau + np.concatenate([[0.0], done[:-1]])) / (tau + t)
    np.testing.assert_allclose(c.expected_demand_left_kJ(prior), rate * np.maximum(c.duration_s - t, c.dt_s),
                               rtol=1e-12)


def test_the_scalar_simulator_follows_the_budget_reference_as_the_torch_path():
    from ems import ecms

    c = cycles.load("tow2")
    socs = torch.tensor([0.3, 0.7], dtype=torch.float64)
    rows = {engine: simulate(c, ecms.AdaptiveECMSController(k=10.0, params=BUDGET), socs, params=BUDGET,
                             engine=engine, record_traces=False).metrics.rows() for engine in ("scalar", "torch")}
    for a, b in zip(rows["scalar"], rows["torch"]):
        assert a == pytest.approx(b, rel=1e-12)
    linear = replace(BUDGET, reward=replace(BUDGET.reward, soc_reference="linear"))
    other = simulate(c, ecms.AdaptiveECMSController(k=10.0, params=linear), socs, params=linear,
                     record_traces=False).metrics.rows()
    assert other != rows["torch"]  # the reference reaches the rule


@pytest.mark.parametrize("learners", [("exd",), ("dqn",)])
def test_fused_and_general_engines_agree_under_the_budget_reference(tmp_path, learners):
    path = write_cycle_slice(tmp_path, 240)
    cfg = TrainConfig(learners=learners, episodes=2, cycle=path, reward="equivalent-fuel", gamma=0.0,
                      soc_reference="budget", budget_share=0.4, soc_feature="deviation", dqn_hidden=(8,),
                      dqn_learning_starts=10, dqn_buffer=400)
    out = {}
    for engine in ("fused", "general"):
        tr = Trainer(RunBatch.build([cfg] * 2, [0, 1]), engine=engine)
        assert tr.engine == engine
        out[engine] = [tr.train_episode() for _ in range(cfg.episodes)]
    for a, b in zip(out["general"], out["fused"]):
        for key in ("oec_MJ", "reward_sum", "end_soc"):
            torch.testing.assert_close(b[key], a[key], rtol=1e-12, atol=0)
    shifted = replace(cfg, budget_share=0.1)
    tr = Trainer(RunBatch.build([shifted] * 2, [0, 1]), engine="fused")
    other = [tr.train_episode() for _ in range(cfg.episodes)]
    assert not torch.equal(other[-1]["reward_sum"], out["fused"][-1]["reward_sum"])  # the share reaches the reward


def test_what_the_budget_reference_cannot_serve_is_refused_in_one_line():
    with pytest.raises(InputError, match="time bins"):
        TrainConfig(soc_reference="budget", time_bins=4)
    with pytest.raises(InputError, match="budget_share"):
        TrainConfig(soc_reference="budget", budget_share=0.0)
    with pytest.raises(ValueError, match="share"):
        RewardParams(soc_reference="budget", budget_share=-1.0)
    from envs.gym_env import SeriesHEVGymEnv

    from envs.gym_vector import SeriesHEVVectorEnv
    from envs.torchrl_env import SeriesHEVEnv

    env = SeriesHEVGymEnv("tow1", params=BUDGET)
    env.reset(options={"cycle_offset": 3600})  # a whole cycle: its start
    env.step(0)
    with pytest.raises(InputError, match="cycle's start"):
        env.reset(options={"cycle_offset": 60})
    for make in (lambda off: SeriesHEVGymEnv("tow1", params=BUDGET, cycle_offset=off),
                 lambda off: SeriesHEVVectorEnv(2, "tow1", params=BUDGET, cycle_offset=off),
                 lambda off: SeriesHEVEnv(2, "tow1", params=BUDGET, cycle_offset=off)):
        make(0)
        with pytest.raises(InputError, match="cycle's start"):
            make(60)


def test_ems_simulate_runs_the_adaptive_ecms_on_the_budget_reference(capsys):
    import json

    from ems import ecms
    from experiments.cli import main

    assert main(["simulate", "--json", "--cycle", "tow3", "--soc0", "0.7", "--controller",
                 "ecms-adaptive:2.85,10,budget=0.5"]) == 0
    got = json.loads(capsys.readouterr().out)
    want = simulate(cycles.load("tow3"), ecms.AdaptiveECMSController(2.85, 10.0, params=BUDGET), 0.7,
                    params=BUDGET, record_traces=False).metrics.row(0)
    assert got["charged_oec_MJ"] == pytest.approx(want["charged_oec_MJ"], rel=1e-12)
    assert main(["simulate", "--json", "--cycle", "tow3", "--soc0", "0.7", "--controller", "ecms-adaptive:2.85,10"]) == 0
    assert json.loads(capsys.readouterr().out)["charged_oec_MJ"] != got["charged_oec_MJ"]  # the time-linear target
    for bad in ("ecms-adaptive:2.85,10,budgets", "ecms-adaptive:2.85,10,budget=-1", "ecms-adaptive:2.85,10,budget=x"):
        assert main(["simulate", "--cycle", "tow3", "--controller", bad]) != 0
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and "ecms-adaptive[:S0,K[,budget[=SHARE]]]" in err[0]


def test_a_budget_configuration_writes_its_share_and_a_rule_runs_only_on_its_own_reference():
    cfg = TrainConfig(reward="equivalent-fuel", soc_reference="budget", budget_share=0.3)
    assert cfg.to_dict()["budget_share"] == 0.3
    assert "budget_share" not in TrainConfig(reward="equivalent-fuel", soc_reference="budget").to_dict()  # the vehicle's
    assert TrainConfig.from_dict(cfg.to_dict()) == cfg
    from experiments.training import tractor_params

    for vehicle, share in (("tractor", 0.4), ("car", 0.25)):  # each vehicle file's energy_management.budget_share
        plain = TrainConfig(vehicle=vehicle, reward="equivalent-fuel", soc_reference="budget")
        assert tractor_params(plain).reward.budget_share == share
        assert tractor_params(replace(plain, budget_share=0.3)).reward.budget_share == 0.3
    from ems import ecms

    rule = ecms.AdaptiveECMSController(2.85, 10.0, params=BUDGET)
    assert rule.name == "ecms-adaptive:s0=2.85,k=10,budget=0.5"
    with pytest.raises(ValueError, match="SoC reference"):
        simulate(cycles.load("tow2"), rule, 0.5, record_traces=False)  # the default params: time-linear


def test_a_policy_on_the_budget_reference_without_its_share_is_refused(tmp_path):
    from conftest import edited_copy

    from agents.policy_data import vehicle_record
    from experiments.cli import main
    from experiments.training import load_policy_file

    cycle = write_cycle_slice(tmp_path, 120)
    assert main(["train", "--learner", "exd", "--reward", "equivalent-fuel", "--soc-reference", "budget",
                 "--soc-feature", "deviation",
                 "--episodes", "1", "--runs", "1", "--cycle", cycle, "--no-tensorboard", "--quiet",
                 "--out", str(tmp_path / "run")]) == 0
    policy = load_policy_file(f"{tmp_path / 'run'}@0")
    assert policy.vehicle_params.reward.soc_reference == "budget"

    def drop_share(state):
        del state["vehicle_params"]["reward"]["budget_share"]
        state["vehicle"] = vehicle_record(state["vehicle_params"], state["vehicle"]["name"])

    path = edited_copy(tmp_path / "run" / "policy.pt", tmp_path / "p.pt", drop_share)
    with pytest.raises(ValueError, match="budget_share"):
        load_policy_file(f"{path}@0")
    # its C export says how a deployment computes the soc_reference input
    assert main(["export", f"{tmp_path / 'run'}@0", "--out", str(tmp_path / "p.h")]) == 0
    header = (tmp_path / "p.h").read_text()
    assert "soc_reference: 0.28 + 0.4 * R(t) / " in header and "(the budget reference)" in header
