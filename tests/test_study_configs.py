"""Study files that name their configurations (``[configs.NAME]`` over ``[base]``, with shared ``[sets]``), and
E7's, which is one: its configurations at the reproduction's budgets, and every mistake in such a file named."""

import json
from dataclasses import replace

import pytest

from conftest import one_error_line, write_cycle_slice
from ems.errors import InputError
from experiments.cli import main
from experiments.paper import e7
from experiments.paper.studies import builtin_study
from experiments.sweeps.study import load_study, load_train_config
from experiments.training import TrainConfig

NAMED = """
[study]
name = "named"
seeds = 2

[base]
episodes = 3
cycle = "{cycle}"

[sets.priced]
reward = "equivalent-fuel"
gamma = 0.0

[configs.plain]
learners = ["exd"]

[configs.priced_pair]
label = "SBD+EXD, priced"
sets = ["priced"]
learners = ["sbd", "exd"]
gamma = 0.5
"""


def test_named_configurations_merge_base_then_sets_then_their_own_fields(tmp_path):
    path = tmp_path / "named.toml"
    path.write_text(NAMED.format(cycle="tow1"))
    study = load_study(path)
    base = TrainConfig(episodes=3, cycle="tow1")
    assert study.configs == [replace(base, learners=("exd",)),
                             replace(base, learners=("sbd", "exd"), reward="equivalent-fuel", gamma=0.5)]
    assert study.names == ["plain", "priced_pair"] and study.seeds == [0, 1]
    assert study.labels == ["exd", "SBD+EXD, priced"]  # the configuration's own label where the file gives none
    assert study.sets == {"priced": {"reward": "equivalent-fuel", "gamma": 0.0}}
    cut = study.with_budget(1, 1)
    assert (cut.names, cut.labels, [c.episodes for c in cut.configs], cut.seeds) == (study.names, study.labels,
                                                                                     [1, 1], [0])


def test_ems_sweep_trains_named_configurations(tmp_path, capsys):
    path = tmp_path / "named.toml"
    path.write_text(NAMED.format(cycle=write_cycle_slice(tmp_path, 60)))
    assert main(["sweep", "--config", str(path), "--out", str(tmp_path / "out"), "--quiet", "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)["summary"]
    assert [row["seeds"] for row in summary] == [2, 2]
    assert (tmp_path / "out" / "summary.md").read_text().count("\n| ") == 3  # the header and two configurations


MISTAKES = {
    "a set not in [sets]": ('[configs.a]\nsets = ["nope"]\n', "configs.a.sets", "no set 'nope'"),
    "sets not a list of names": ("[configs.a]\nsets = [1]\n", "configs.a.sets", "a list of set names"),
    "a label not a text": ("[configs.a]\nlabel = 3\n", "configs.a.label", "expected a text"),
    "a bad value in a set": ('[sets.s]\ngamma = 2.0\n[configs.a]\nsets = ["s"]\n', "sets.s.gamma", "gamma"),
    "an unknown field in a configuration": ("[configs.a]\nrate = 0.5\n", "configs.a.rate", "unknown key"),
    "a bad value in base, seen through a configuration": ("[base]\nmu = 7\n[configs.a]\n", "base.mu", "mu"),
    "a grid beside named configurations": ('[grid]\nmu = [0.1]\n[configs.a]\n', "configs", "not both"),
    "sets without configurations": ("[sets.s]\ngamma = 0.0\n", "sets", "add [configs]"),
    "a configuration that is no table": ("[configs]\na = 3\n", "configs.a", "a table of configuration fields"),
}


@pytest.mark.parametrize("case", MISTAKES, ids=list(MISTAKES))
def test_a_mistake_in_named_configurations_names_its_table(tmp_path, capsys, case):
    text, field, words = MISTAKES[case]
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(InputError) as err:
        load_study(path)
    assert (err.value.source, err.value.field) == (str(path), field) and words in str(err.value), str(err.value)
    assert main(["sweep", "--config", str(path), "--out", str(tmp_path / "o"), "--quiet"]) == 2
    one_error_line(capsys, f"field '{field}'")


def test_ems_train_refuses_named_configurations(tmp_path):
    path = tmp_path / "named.toml"
    path.write_text(NAMED.format(cycle="tow1"))
    with pytest.raises(InputError, match="use ems sweep") as err:
        load_train_config(path)
    assert err.value.field == "configs"


def test_e7_is_a_study_file_of_named_configurations():
    study = builtin_study("e7_priced")
    assert study.names == ["paper_exd", "paper_wbd", "priced_exd", "priced_sbd", "priced_wbd", "priced_max",
                           "paper_dqn", "priced_dqn"]
    assert study.labels[-1] == "DQN, priced reward, deviation input"
    assert e7.PRICED_TABULAR == study.sets["priced"] and e7.DQN_LEARNING == study.sets["dqn"]
    # the sets as E7 was first written with them, in Python: what notebooks and benchmarks spread into configurations
    assert e7.PRICED_TABULAR == dict(reward="equivalent-fuel", gamma=0.0, lr=0.5, soc_feature="deviation",
                                     power_bins=80, soc_bins=12, deviation_range=0.1)
    assert e7.DQN_LEARNING == dict(dqn_lr_schedule="linear", dqn_lr_end=1e-4)


def test_e7_entries_take_the_budget_of_their_kind():
    full = {e.key: e for e in e7.entries(125, 25, 30, 25, paper_dqn=True)}
    base = TrainConfig(cycle="tow1", soc0=0.5, episodes=125)
    priced = replace(base, **e7.PRICED_TABULAR)
    assert full["paper_wbd"].config == replace(base, learners=("sbd", "exd"), mu=0.9)
    assert full["priced_max"].config == replace(priced, learners=("sbd", "exd"), lam="maximum")
    assert full["priced_dqn"].config == replace(priced, learners=("dqn",), episodes=30, **e7.DQN_LEARNING)
    assert full["paper_dqn"].config == replace(base, learners=("dqn",), episodes=30, **e7.DQN_LEARNING)
    assert {(e.seeds, e.episodes) for k, e in full.items() if "dqn" not in k} == {(25, 125)}
    quick = {e.key: e for e in e7.entries(30, 5, 2, 2)}  # without paper_dqn: the priced DQN alone
    assert "paper_dqn" not in quick and (quick["priced_dqn"].seeds, quick["priced_dqn"].episodes) == (2, 2)
    assert (quick["priced_exd"].seeds, quick["priced_exd"].config.episodes) == (5, 30)
    assert not any(e.config.has_dqn for e in e7.entries(30, 5, 2, 0, paper_dqn=True))
