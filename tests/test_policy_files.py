"""Policy files as data: a policy acts without its training inputs, and a hostile file is refused in one line."""

import json
import time

import pytest
import torch
from conftest import write_cycle_slice, edited_copy, one_error_line

import ems.cycles
from agents.policy_data import MAX_RUNS, vehicle_plain, vehicle_record
from ems.params import TractorParams
from experiments.cli import main
from experiments.training import load_policy_file


@pytest.fixture(scope="module")
def policies(tmp_path_factory):
    """A tabular and a DQN policy trained on a cycle file that is deleted afterwards."""
    folder = tmp_path_factory.mktemp("policies")
    cycle = write_cycle_slice(folder, 200, start=1500)
    common = ["--episodes", "1", "--runs", "2", "--cycle", cycle, "--no-tensorboard", "--quiet", "--engine", "general"]
    assert main(["train", "--learner", "exd", "--out", str(folder / "tab"), *common]) == 0
    assert main(["train", "--learner", "dqn", "--dqn-hidden", "8", "--dqn-learning-starts", "10",
                 "--out", str(folder / "dqn"), *common]) == 0
    (folder / "short.csv").unlink()
    return folder


@pytest.mark.parametrize("kind", ["tab", "dqn"])
def test_a_policy_acts_after_its_training_cycle_is_gone_and_reads_no_path_inside(policies, tmp_path, capsys,
                                                                              monkeypatch, kind):
    src = policies / kind / "policy.pt"
    # another part of tow1 than the training slice (a whole named cycle, 80 minutes of tow2, costs a minute here)
    other = write_cycle_slice(tmp_path, 300, start=600, name="other.csv")
    assert main(["simulate", "--json", "--cycle", other, "--controller", f"policy:{src}@1"]) == 0
    before = json.loads(capsys.readouterr().out)
    assert before["oec_MJ"] > 0
    loaded = []
    real_load = ems.cycles.load
    monkeypatch.setattr(ems.cycles, "load", lambda name, *a, **k: loaded.append(str(name)) or real_load(name, *a, **k))
    hostile = edited_copy(src, tmp_path / "p.pt", lambda s: [c.update(cycle="/etc/passwd") for c in s["configs"]])
    assert main(["simulate", "--json", "--cycle", other, "--controller", f"policy:{hostile}@1"]) == 0
    assert json.loads(capsys.readouterr().out)["oec_MJ"] == before["oec_MJ"]
    assert loaded == [other]  # the --cycle, never the path inside the file


def test_a_policy_records_its_vehicle(policies):
    pol = load_policy_file(f"{policies / 'tab'}@1")
    assert pol.vehicle_params == TractorParams()
    assert pol.vehicle == vehicle_record(vehicle_plain(TractorParams())) and pol.vehicle["name"] == "tractor"
    assert len(pol.vehicle["sha256"]) == 64
    dqn = load_policy_file(f"{policies / 'dqn'}@0")
    assert dqn.vehicle == pol.vehicle


def test_a_policy_written_before_a_parameter_was_added_loads_at_its_default(policies, tmp_path):
    def older(state):  # as a writer before RewardParams.budget_share: without it, its record hashing that
        del state["vehicle_params"]["reward"]["budget_share"]
        state["vehicle"] = vehicle_record(state["vehicle_params"], state["vehicle"]["name"])

    path = edited_copy(policies / "tab" / "policy.pt", tmp_path / "old.pt", older)
    assert load_policy_file(f"{path}@1").vehicle_params == TractorParams()
    forged = edited_copy(path, tmp_path / "forged.pt", lambda s: s["vehicle_params"]["battery"].update(n_cells=9000))
    with pytest.raises(ValueError, match="sha256"):
        load_policy_file(f"{forged}@1")


def _old_ensemble(state):
    state.clear()
    config = {"learners": ["dqn"], "dqn_hidden": [60000, 60000], "cycle": "/etc/passwd"}
    state.update({"format": "ems-ensemble-policy-v1", "configs": [config] * 2, "seeds": torch.tensor([0, 1]),
                  "agent": {}})


@pytest.mark.parametrize("kind, edit, words", [
    ("dqn", _old_ensemble, ("older version", "ems-ensemble-policy-v1")),
    ("tab", lambda s: s.update(format="ems-policy-v1"), ("older version",)),
    ("tab", lambda s: s.update(configs=[{}] * 100_000), ("configs must be 2 tables",)),
    ("tab", lambda s: s.update(seeds=torch.zeros(MAX_RUNS + 1, dtype=torch.long)), ("runs; a policy holds",)),
    ("tab", lambda s: s.update(seeds=torch.tensor([-1, 1])), ("seeds", "-1")),
    ("tab", lambda s: s.update(seeds=torch.tensor([2**40, 1])), ("seeds", str(2**40))),
    ("tab", lambda s: s.update(weights=torch.full((2, 1), float("nan"))), ("LAM weights", "NaN")),
    ("tab", lambda s: s.update(threshold=torch.tensor([float("nan"), 0.5], dtype=torch.float64)),
     ("threshold", "[0, 1]")),
    ("tab", lambda s: s["groups"][0].update(q=s["groups"][0]["q"].to_sparse()), ("q must be a dense tensor",)),
    ("tab", lambda s: s["groups"][0].update(q=s["groups"][0]["q"].transpose(2, 3).contiguous().transpose(2, 3)),
     ("q must be a contiguous tensor",)),
    ("tab", lambda s: s["groups"][0].update(q=s["groups"][0]["q"].long()), ("q must be torch.float32",)),
    ("tab", lambda s: s["vehicle_params"]["egu"].update(max_power_kw=500.0), ("vehicle record",)),
    ("tab", lambda s: s["vehicle_params"]["egu"].update(max_power_kw=float("nan")), ("max_power_kw",)),
    ("tab", lambda s: s["grid"].update(power_bins=10 ** 9), ("grid.power_bins",)),
    ("dqn", lambda s: s["groups"][0]["members"][0][0].update(weight=torch.zeros(1).expand(2, 60000, 2)),
     ("weight must be a contiguous tensor",)),
    ("dqn", lambda s: s["groups"][0]["members"][0][0].update(weight=torch.zeros(2, 60000, 2)), ("weight must be",)),
    ("dqn", lambda s: s["groups"][0].update(reward_scale=float("nan")), ("normalisation",)),
])
def test_a_hostile_policy_file_is_refused_in_one_line_at_once(policies, tmp_path, capsys, kind, edit, words):
    bad = edited_copy(policies / kind / "policy.pt", tmp_path / "bad.pt", edit)
    t0 = time.perf_counter()
    assert main(["simulate", "--cycle", "tow2", "--controller", f"policy:{bad}"]) == 2
    assert time.perf_counter() - t0 < 5.0
    one_error_line(capsys, str(bad), *words)


def test_the_copy_of_a_policy_is_checked_against_the_memory_available(policies, capsys, monkeypatch):
    import ems.resources

    monkeypatch.setattr(ems.resources, "available_memory_bytes", lambda: 1000)
    src = policies / "dqn" / "policy.pt"
    assert main(["simulate", "--cycle", "tow2", "--controller", f"policy:{src}"]) == 2
    one_error_line(capsys, "the policy's tables and weights", "this machine has 1.0 kB available")


def test_a_nan_threshold_is_refused_by_the_c_export_too(policies):
    from dataclasses import replace

    from ems.errors import InputError
    from experiments.export.policy import policy_table, table_c_header

    pol = load_policy_file(f"{policies / 'tab'}@0")
    table = replace(policy_table(pol, 0), threshold=float("nan"))
    with pytest.raises(InputError, match="threshold"):
        table_c_header(table, "EMS_X_H")
