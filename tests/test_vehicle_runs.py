"""A run's vehicle reaches every cycle load: the envs, the command line and trained policies."""

import dataclasses
import contextlib
import io
import json
import math
from importlib import resources

import numpy as np
import pytest
import torch

import ems.cycles
import ems.vehicles
from ems.errors import InputError
from envs.core import CycleStepper, env_params
from envs.torchrl_env import SeriesHEVEnv
from experiments.cli import main


@pytest.fixture(scope="module")
def speed_csv(tmp_path_factory):
    """Five slow stop-and-go pulses (to 5 m/s), inside both the tractor's and the car's demand caps."""
    speed = []
    for _ in range(5):
        speed += [0.25 * k for k in range(21)] + [5.0] * 20 + [5.0 - 0.5 * k for k in range(1, 11)] + [0.0] * 9
    path = tmp_path_factory.mktemp("cycles") / "slow.csv"
    path.write_text("time_s,speed_mps\n" + "".join(f"{t},{v:.3f}\n" for t, v in enumerate(speed)))
    return path


def _run(argv):
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        rc = main(argv)
    return rc, out.getvalue(), err.getvalue()


def test_the_env_computes_the_demand_with_its_vehicle(speed_csv):
    car, _ = ems.vehicles.load("car")
    tractor_demand = CycleStepper(str(speed_csv)).demand_kw
    car_demand = CycleStepper(str(speed_csv), car).demand_kw
    assert float(car_demand.sum()) < 0.2 * float(tractor_demand.sum())
    want = ems.cycles.load(speed_csv, vehicle=car).power_demand_kw
    np.testing.assert_array_equal(car_demand.double().numpy(), want.astype(np.float32).astype(np.float64))
    env = SeriesHEVEnv(2, cycle=str(speed_csv), vehicle="car")
    assert env.params == car and torch.equal(env.stepper.demand_kw, car_demand)
    assert float(env.egu_levels_kw[-1]) == pytest.approx(car.egu.max_power_kw)
    td = env.rollout(5)
    assert td.shape == (2, 5)


def test_gymnasium_make_takes_a_vehicle(speed_csv):
    import gymnasium as gym

    import envs  # noqa: F401  (registers the id in a source checkout)

    env = gym.make("ems/SeriesHEV-v0", cycle=str(speed_csv), vehicle="car")
    assert env.unwrapped.params == ems.vehicles.load("car")[0]
    assert float(env.unwrapped.observation_space.high[0]) == pytest.approx(140.0)


def test_params_and_vehicle_together_are_refused():
    with pytest.raises(InputError, match="not both"):
        env_params(ems.vehicles.load("car")[0], "car")
    assert env_params() == ems.vehicles.load("tractor")[0]


def test_the_command_line_runs_the_named_vehicle(speed_csv, tmp_path):
    rc, out, err = _run(["cycles", "--cycle", str(speed_csv), "--json"])
    assert rc == 0, err
    tractor = json.loads(out)[0]
    rc, out, err = _run(["cycles", "--cycle", str(speed_csv), "--vehicle", "car", "--json"])
    assert rc == 0, err
    car = json.loads(out)[0]
    assert car["vehicle"] == "car" and tractor["vehicle"] == "tractor"
    assert car["demand_MJ"] < 0.2 * tractor["demand_MJ"] and car["distance_km"] == tractor["distance_km"]
    rows = {}
    for vehicle in ("tractor", "car"):
        rc, out, err = _run(["simulate", "--cycle", str(speed_csv), "--vehicle", vehicle, "--controller",
                             "thermostat", "--json"])
        assert rc == 0, err
        rows[vehicle] = json.loads(out)
    assert rows["car"]["traction_MJ"] < 0.2 * rows["tractor"]["traction_MJ"]
    assert rows["car"]["unmet_demand_kWh"] == 0.0 and 0.0 < rows["car"]["end_soc"] < 0.5
    # a vehicle file by path, the same content as the shipped car
    path = tmp_path / "mycar.toml"
    path.write_text(resources.files("ems.vehicles").joinpath("car.toml").read_text())
    rc, out, err = _run(["simulate", "--cycle", str(speed_csv), "--vehicle", str(path), "--json"])
    assert rc == 0, err
    assert json.loads(out)["traction_MJ"] == rows["car"]["traction_MJ"]


def test_a_malformed_vehicle_file_is_one_error_line(speed_csv, tmp_path):
    text = resources.files("ems.vehicles").joinpath("car.toml").read_text()
    path = tmp_path / "bad.toml"
    path.write_text(text.replace("mass_kg = { value = 1390.0", "mass_kg = { value = -5.0"))
    for command in (["simulate", "--cycle", str(speed_csv)], ["cycles"], ["compare", "--cycle", str(speed_csv)]):
        rc, out, err = _run([*command, "--vehicle", str(path)])
        assert rc == 2 and not out and err.count("\n") == 1, (command, err)
        assert err.startswith(f"error: {path}, field 'chassis.mass_kg': must be > 0"), err
    rc, out, err = _run(["simulate", "--vehicle", "nope"])
    assert rc == 2 and "built-in vehicles" in err


def test_a_policy_runs_only_on_its_vehicle(speed_csv, tmp_path):
    out = tmp_path / "run"
    rc, _, err = _run(["train", "--vehicle", "car", "--cycle", str(speed_csv), "--episodes", "2", "--engine",
                       "general", "--no-tensorboard", "--quiet", "--out", str(out)])
    assert rc == 0, err
    state = torch.load(out / "policy.pt", weights_only=True)
    from agents.policy_data import params_from_plain

    assert state["vehicle"]["name"] == "car"  # and the car's parameters as data (the reward is the training's)
    trained = params_from_plain(type(ems.vehicles.load("car")[0]), state["vehicle_params"])
    car = ems.vehicles.load("car")[0]
    assert dataclasses.replace(trained, reward=car.reward) == car
    assert state["configs"][0]["vehicle"] == "car"
    spec = ["--cycle", str(speed_csv), "--controller", f"policy:{out}", "--json"]
    rc, _, err = _run(["simulate", *spec])
    assert rc == 2 and err.count("\n") == 1 and "trained on vehicle 'car'" in err and "--allow-other-vehicle" in err
    rc, text, err = _run(["simulate", *spec, "--vehicle", "car"])
    assert rc == 0, err
    assert json.loads(text)["vehicle"] == "car"
    rc, text, err = _run(["simulate", *spec, "--allow-other-vehicle"])
    assert rc == 0, err
    assert json.loads(text)["vehicle"] == "tractor"


def test_dp_ecms_and_thermostat_run_on_the_car(speed_csv):
    rows = {}
    for controller in ("dp", "ecms-adaptive", "thermostat"):
        rc, out, err = _run(["simulate", "--vehicle", "car", "--cycle", str(speed_csv), "--soc0", "0.3",
                             "--controller", controller, "--json"])
        assert rc == 0, err
        rows[controller] = json.loads(out)
    assert rows["ecms-adaptive"]["controller"] == "ecms-adaptive:s0=3.4,k=5"  # the car's own default factor
    for row in rows.values():
        assert row["unmet_demand_kWh"] == 0.0 and row["fuel_L"] < 1.0 and math.isfinite(row["charged_oec_MJ"])
    assert rows["dp"]["charged_oec_MJ"] <= min(r["charged_oec_MJ"] for r in rows.values()) + 1e-6
