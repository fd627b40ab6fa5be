"""Learner names are read once, into typed values (agents.learner_kinds), and nowhere else."""

import subprocess
from pathlib import Path

import pytest

from agents.learner_kinds import Learner, LearnerKind, parse_learners, stretches
from ems.errors import InputError
from experiments.training import TrainConfig

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize(("name", "kind", "schedule"), [
    ("exd", LearnerKind.TABULAR, "exd"), ("sbd", LearnerKind.TABULAR, "sbd"),
    ("constant:0.1", LearnerKind.TABULAR, "constant:0.1"), ("dqn", LearnerKind.DQN, "exd"),
    ("dqn:rbd", LearnerKind.DQN, "rbd"), ("dqn:constant:0.05", LearnerKind.DQN, "constant:0.05"),
])
def test_each_spelling_parses_to_its_kind_and_schedule_and_writes_back(name, kind, schedule):
    learner = Learner.parse(name)
    assert (learner.kind, learner.schedule) == (kind, schedule)
    assert Learner.parse(learner.name) == learner


def test_a_name_that_is_not_text_is_refused_in_one_message():
    with pytest.raises(InputError, match="learner is named by text"):
        Learner.parse(3)


def test_a_configuration_holds_its_learners_parsed_and_its_kinds_serialise_as_names():
    cfg = TrainConfig(learners=("sbd", "dqn:rbd", "dqn", "exd"))
    assert cfg.learner_specs == parse_learners(cfg.learners)
    assert cfg.learner_kinds == ("tabular", "dqn", "dqn", "tabular") and cfg.has_dqn
    assert [s.label for s in cfg.schedule_specs()] == ["sbd", "rbd", "exd", "exd"]
    assert stretches(cfg.learner_kinds) == [(LearnerKind.TABULAR, 0, 1), (LearnerKind.DQN, 1, 3),
                                            (LearnerKind.TABULAR, 3, 4)]


def test_an_unknown_dqn_schedule_names_the_learner():
    with pytest.raises(InputError, match="'dqn:fast': unknown learner"):
        TrainConfig(learners=("dqn:fast",))


def test_no_module_takes_a_learner_name_apart_but_the_parser():
    found = subprocess.run(["git", "grep", "-n", "-e", 'startswith("dqn:")', "-e", "startswith('dqn:')",
                            "-e", '"dqn:")', "--", "*.py"], cwd=ROOT, capture_output=True, text=True).stdout
    assert [line for line in found.splitlines() if not line.startswith(("agents/learner_kinds.py", "tests/"))] == []
