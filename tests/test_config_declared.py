"""Configuration declared once: the validator, the flags, the batch keys and the DQN settings all read the
declarations in experiments/training/config.py."""

from dataclasses import MISSING, fields

import pytest

from agents.dqn.settings import DQNSettings
from ems.errors import InputError
from experiments.cli import build_parser, train_config
from experiments.training.config import BATCH_KEYS, DECLARED, TrainConfig
from experiments.training.fields import SECTIONS, flag_of


def _args(*argv):
    return build_parser().parse_args(["train", *argv])


def test_every_field_is_declared_with_help_and_a_section():
    for f in DECLARED:
        assert f.metadata.get("help") and f.metadata.get("section") in SECTIONS, f.name


def test_every_settable_field_has_a_flag_with_its_default_in_the_help(capsys):
    with pytest.raises(SystemExit):
        build_parser().parse_args(["train", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    for f in DECLARED:
        if f.metadata["cli"]:
            assert flag_of(f) in text, f.name
    assert "--soc-bins SOC_BINS tabular bins over the SoC range" in text and "(default: 12)" in text
    assert "(default: 64 64)" in text  # the DQN's hidden widths, from DQNSettings


def test_every_flag_sets_its_field():
    cfg = train_config(_args("--learner", "exd", "--learner", "dqn", "--soc-bins", "6", "--alpha1", "0.7",
                             "--dqn-train-every", "2", "--double-dqn", "--s0", "2.5", "--lr", "0.25", "--no-dqn-bias",
                             "--dqn-init", "zeros"))
    assert cfg.learners == ("exd", "dqn") and cfg.soc_bins == 6 and cfg.alpha1 == 0.7 and cfg.lr == 0.25
    assert cfg.dqn_train_every == 2 and cfg.dqn_double is True and cfg.equivalence_s0 == 2.5
    assert cfg.dqn_bias is False and cfg.dqn_init == "zeros"
    every = {f.name for f in DECLARED}
    # every field has a flag; soc0_draw's is --soc0 with a list or a range, cycle_draw's --cycle repeated
    assert every - {"soc0_draw", "cycle_draw"} == {f.name for f in DECLARED if f.metadata["cli"]}, "every field has a flag"
    assert train_config(_args("--soc0", "0.3:0.7")).soc0_draw == "0.3:0.7"
    assert train_config(_args("--cycle", "tow1", "--cycle", "tow3")).cycle_draw == ("tow1", "tow3")


def test_the_dqn_settings_have_one_set_of_defaults():
    # TrainConfig's dqn_* fields take DQNSettings' defaults, and dqn_settings() maps every one of them
    mapped = TrainConfig(learners=("dqn",)).dqn_settings()
    assert mapped == DQNSettings()
    dqn_fields = [f for f in DECLARED if f.name.startswith("dqn_")]
    assert sorted(f.metadata["dqn"] for f in dqn_fields) == sorted(f.name for f in fields(DQNSettings))
    for f in dqn_fields:
        assert f.default is not MISSING and f.default == getattr(DQNSettings(), f.metadata["dqn"]), f.name


def test_batch_keys_come_from_the_declarations():
    assert set(BATCH_KEYS) >= {"cycle", "episodes", "n_levels", "power_bins", "soc_bins", "dtype", "update",
                               "learner_kinds", "reward", "time_bins", "dqn_hidden", "dqn_lr"}
    assert not {"mu", "lr", "soc0", "gamma", "weights", "learners"} & set(BATCH_KEYS)  # per-run values


@pytest.mark.parametrize("argv, message", [
    (("--lr", "0"), "field '--lr': expected a learning rate in (0, 1], got 0.0"),  # --lr once accepted 0
    (("--learner", "exd", "--learner", "sbd", "--mu", "1.5"), "field '--mu': expected a number in [0, 1], got 1.5"),
    (("--soc-bins", "0"), "field '--soc-bins': expected a whole number >= 1, got 0"),
    (("--dqn-lr", "0.1"), "field '--dqn-lr': applies to DQN learners only; add --learner dqn"),
    (("--learner", "dqn", "--dqn-tau", "2"), "field '--dqn-tau': expected a rate in (0, 1], got 2.0"),
])
def test_flag_values_go_through_the_one_validator_and_are_named_by_flag(argv, message):
    with pytest.raises(InputError) as err:
        train_config(_args(*argv))
    assert str(err.value) == message


def test_config_file_then_flags(tmp_path):
    flat = tmp_path / "c.yaml"
    flat.write_text("learners: [sbd, exd]\nmu: 0.9\nsoc_bins: 6\nepisodes: 3\n")
    cfg = train_config(_args("--config", str(flat), "--episodes", "5"))
    assert (cfg.learners, cfg.mu, cfg.soc_bins, cfg.episodes) == (("sbd", "exd"), 0.9, 6, 5)
    study = tmp_path / "s.toml"
    study.write_text('[study]\nname = "x"\n[base]\nlearners = ["exd"]\ngamma = 0.0\n')
    assert train_config(_args("--config", str(study))).gamma == 0.0
    one = tmp_path / "one.toml"  # a single learner written as text, with a DQN flag on the command line
    one.write_text('learners = "dqn"\n')
    assert train_config(_args("--config", str(one), "--dqn-lr", "0.01")).dqn_lr == 0.01
    bad = tmp_path / "b.toml"
    bad.write_text("[base]\nlr = 2\n")
    with pytest.raises(InputError, match=r"b\.toml, field 'lr': expected a learning rate in \(0, 1\], got 2"):
        train_config(_args("--config", str(bad)))
    grid = tmp_path / "g.toml"
    grid.write_text("[base]\nlr = 0.5\n[grid]\nmu = [0.1, 0.9]\n")
    with pytest.raises(InputError, match="use ems sweep"):
        train_config(_args("--config", str(grid)))


def test_version_flag(capsys):
    with pytest.raises(SystemExit) as done:
        build_parser().parse_args(["--version"])
    assert done.value.code == 0 and capsys.readouterr().out.startswith("ems ")


def test_unused_settings_are_stored_at_their_defaults_and_the_config_is_never_mutated():
    tabular = TrainConfig(learners=("sbd",), dqn_lr=0.5, dqn_hidden=(8,))
    assert tabular == TrainConfig(learners=("sbd",)) and hash(tabular) == hash(TrainConfig(learners=("sbd",)))
    assert tabular.dqn_lr == DQNSettings().lr and "dqn_lr" not in tabular.to_dict()
    constant = TrainConfig(learners=("dqn",), dqn_lr=0.5, dqn_lr_end=0.1)  # a constant rate has no end rate
    assert constant.dqn_lr == 0.5 and constant.dqn_lr_end == DQNSettings().lr_end
    linear = TrainConfig(learners=("dqn",), dqn_lr_schedule="linear", dqn_lr_end=0.1)
    assert linear.dqn_lr_end == 0.1
    with pytest.raises(TypeError):
        TrainConfig(("sbd",))  # keywords only: a 40-field configuration is never built by position
    with pytest.raises(AttributeError):
        tabular.dqn_lr = 0.5  # frozen


def test_the_priced_targets_shape_is_soc_reference_and_files_naming_it_soc_ref_still_load():
    """One name per idea: ``soc_ref`` is the SoC guard's threshold (``SupervisorParams.soc_ref``); the shape of
    the priced reward's target is ``soc_reference`` from the flag to ``RewardParams``. Files written before the
    rename (config.json of old run folders, study files) still load, to the same configuration."""
    new = TrainConfig(reward="equivalent-fuel", soc_reference="distance")
    assert TrainConfig.from_dict({"reward": "equivalent-fuel", "soc_ref": "distance"}) == new
    assert new.to_dict()["soc_reference"] == "distance" and "soc_ref" not in new.to_dict()
    assert not hasattr(new, "soc_ref")
    assert train_config(_args("--reward", "equivalent-fuel", "--soc-reference", "distance")) == new
