"""The whole pipeline on the car (issue 26): controllers, training (tabular fused and general, DQN), frozen
policies, export, study files, Ray shard specs and both envs, on short budgets."""

import contextlib
import io
import json
import shutil
from importlib import resources

import gymnasium as gym
import pytest
import torch
from gymnasium.utils.env_checker import check_env
from torchrl.envs.utils import check_env_specs

import ems.cycles
import ems.vehicles
from envs.torchrl_env import SeriesHEVEnv
from experiments.cli import main
from experiments.training import TrainConfig
from experiments.training.trainer import tractor_params

CAR, _ = ems.vehicles.load("car")


def _run(argv):
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        rc = main(argv)
    return rc, out.getvalue(), err.getvalue()


def _json(argv) -> dict:
    rc, out, err = _run(argv + ["--json"])
    assert rc == 0, err
    return json.loads(out.strip().splitlines()[-1])


@pytest.mark.parametrize("controller", ["thermostat", "ecms-adaptive", "ecms-budget", "dp:0.0005"])
def test_controllers_simulate_the_car_on_us06(controller):
    out = _json(["simulate", "--vehicle", "car", "--cycle", "us06", "--soc0", "0.5", "--controller", controller])
    assert out["vehicle"] == "car" and out["unmet_demand_kWh"] == 0.0
    assert 0.28 <= out["end_soc"] < 0.5 and out["charged_oec_MJ"] > 0


def test_ecms_budget_calibrates_on_a_cycle_the_vehicle_can_drive():
    from ems.ecms_budget import BudgetECMSController, default_calibration

    assert default_calibration(ems.vehicles.load("tractor")[0]) == "tow1"
    assert default_calibration(CAR) == "udds"  # tow1 asks the car for more than its 140 kW cap
    ctl = BudgetECMSController(1370.0, params=CAR)
    assert ctl.prior_kw == CAR.reward.expected_demand_kw


def test_the_equivalence_factor_follows_the_vehicle_unless_given():
    assert TrainConfig().equivalence_s0 is None
    assert tractor_params(TrainConfig()).reward.equivalence_s0 == 2.85
    assert tractor_params(TrainConfig(vehicle="car")).reward.equivalence_s0 == CAR.reward.equivalence_s0 == 3.4
    assert tractor_params(TrainConfig(vehicle="car", equivalence_s0=2.5)).reward.equivalence_s0 == 2.5
    assert "equivalence_s0" not in TrainConfig(vehicle="car").to_dict()  # the default is not written


def test_the_expected_demand_is_0p8_of_the_mean_on_day_mixed():
    demand = torch.as_tensor(ems.cycles.load("day_mixed", vehicle=CAR).power_demand_kw, dtype=torch.float64)
    assert CAR.reward.expected_demand_kw == pytest.approx(0.8 * float(demand.mean()), abs=0.01)


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """A tabular run trained 1 episode on udds in each engine, and a DQN run in the general one."""
    root = tmp_path_factory.mktemp("car_runs")
    runs = {"fused": ["--engine", "fused"], "general": ["--engine", "general"],
            "dqn": ["--engine", "general", "--learner", "dqn", "--dqn-batch", "16", "--dqn-learning-starts", "64",
                    "--dqn-hidden", "16"]}
    for name, extra in runs.items():
        rc, _, err = _run(["train", "--vehicle", "car", "--cycle", "udds", "--episodes", "1", "--out",
                           str(root / name), "--no-tensorboard", "--quiet"] + extra)
        assert rc == 0, err
    return root


@pytest.mark.parametrize("run", ["fused", "general", "dqn"])
def test_a_car_policy_runs_on_the_car_and_is_refused_on_the_tractor(trained, run):
    spec = f"policy:{trained / run}"
    out = _json(["simulate", "--vehicle", "car", "--cycle", "us06", "--controller", spec])
    assert out["vehicle"] == "car" and out["unmet_demand_kWh"] == 0.0
    rc, _, err = _run(["simulate", "--cycle", "tow1", "--controller", spec])
    assert rc != 0 and "trained on vehicle 'car'" in err


def test_export_records_the_car(trained, tmp_path):
    rc, _, err = _run(["export", str(trained / "general"), "--out", str(tmp_path / "car.h")])
    assert rc == 0, err
    text = (tmp_path / "car.h").read_text()
    assert "Vehicle: car (sha256 " in text
    assert "{0, 7, 14," in text and "/* 26 */}" in text  # the car's demand axis (0..140 kW) and EGU levels


def test_a_study_file_trains_the_car(tmp_path):
    study = tmp_path / "car.toml"
    study.write_text('[study]\nname = "car"\nseeds = 1\n\n[base]\nepisodes = 1\ncycle = "udds"\nvehicle = "car"\n'
                     '\n[grid]\nlearners = [["exd"], ["sbd"]]\n')
    rc, out, err = _run(["sweep", "--config", str(study), "--out", str(tmp_path / "sweep"), "--engine", "general",
                         "--quiet"])
    assert rc == 0, err
    assert "| exd | 1 |" in out and "| sbd | 1 |" in out


def test_a_shard_carries_a_custom_vehicle_file(tmp_path):
    from experiments.sweeps.sharding import plan_shards, train_shard
    from experiments.sweeps.study import Study

    vehicle = tmp_path / "my_car.toml"
    shutil.copyfile(resources.files("ems.vehicles").joinpath("car.toml"), vehicle)
    config = TrainConfig(vehicle=str(vehicle), cycle="udds", episodes=1)
    (shard,) = plan_shards(Study(name="s", configs=[config], seeds=[0]), set(), 1)
    spec = json.loads(json.dumps(shard.spec()))  # plain data, as Ray sends it
    assert spec["vehicle_toml"] == vehicle.read_text()
    vehicle.unlink()  # the worker's machine has no copy
    result = train_shard(spec, engine="general")
    assert "error" not in result and result["cycle_steps"] == len(ems.cycles.load("udds", vehicle=CAR))
    named = plan_shards(Study(name="s", configs=[TrainConfig(vehicle="car", cycle="udds", episodes=1)], seeds=[0]),
                        set(), 1)[0].spec()
    assert named["vehicle_toml"] is None  # a shipped vehicle is named, not shipped


def test_the_envs_run_the_car():
    env = SeriesHEVEnv(3, cycle="udds", vehicle="car")
    check_env_specs(env)
    td = env.rollout(20)
    assert td.batch_size == torch.Size([3, 20])
    genv = gym.make("ems/SeriesHEV-v0", cycle="udds", vehicle="car")
    check_env(genv.unwrapped, skip_render_check=True)
    genv.reset(seed=0)
    for _ in range(5):
        *_, info = genv.step(genv.action_space.n - 1)
    assert info["egu_request_kw"] == pytest.approx(CAR.egu.max_power_kw)  # the top level is the car's 26 kW
