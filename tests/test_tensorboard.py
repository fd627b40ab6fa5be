"""TensorBoard logs read back from the event files: every tag the README lists is written, and nothing else;
the env-step axis, per-run curves and the DQN's learning figures hold the values they claim."""

import re
from pathlib import Path

import pytest
from conftest import write_cycle_slice

from experiments.cli import main

ROOT = Path(__file__).resolve().parents[1]


def _readme_tags() -> list[str]:
    text = ROOT.joinpath("README.md").read_text()
    table = text.split("* TensorBoard tags of `ems train`", 1)[1].split("\n\n", 2)[1]
    return [t for row in table.splitlines()[2:] for t in re.findall(r"`([^`]+)`", row.split("|")[1])]


def _matches(tag: str, pattern: str) -> bool:
    regex = re.escape(pattern).replace(re.escape("<i>"), r"\d+").replace(re.escape("<learner>"), r"[\w:.=-]+")
    regex = regex.replace(re.escape("<metric>"), r"\w+").replace(re.escape("<s>"), r"\d+")
    regex = regex.replace(re.escape("hparam/greedy_*"), r"hparam/greedy_\w+")
    if pattern == "<tag>_std":
        return tag.endswith("_std")
    return re.fullmatch(regex, tag) is not None


@pytest.fixture(scope="module")
def dqn_run(tmp_path_factory):
    folder = tmp_path_factory.mktemp("tb")
    cycle = write_cycle_slice(folder, 120, start=1600)
    out = folder / "run"
    assert main(["train", "--learner", "exd", "--learner", "dqn", "--episodes", "3", "--runs", "2", "--cycle", cycle,
                 "--out", str(out), "--quiet", "--tb-per-run", "--dqn-learning-starts", "10", "--dqn-batch", "8",
                 "--dqn-hidden", "16", "--json"]) == 0
    from tbparse import SummaryReader

    reader = SummaryReader(str(out / "tb"), extra_columns={"dir_name"})
    return reader.scalars, reader.text, reader.hparams


def test_every_tag_written_is_in_the_readme_and_every_readme_tag_is_written(dqn_run):
    scalars, text, hparams = dqn_run
    written = set(scalars["tag"]) | set(text["tag"])
    listed = _readme_tags()
    assert listed, "the README lists the tags"
    unlisted = sorted(t for t in written if not any(_matches(t, p) for p in listed))
    assert not unlisted, f"tags written but not in the README: {unlisted}"
    missing = [p for p in listed if not any(_matches(t, p) for t in written)]
    assert not missing, f"README tags never written: {missing}"
    # the hyperparameter table's entries are the configuration's own fields
    from experiments.training.config import DECLARED

    assert set(hparams["tag"]) <= {f.name for f in DECLARED}


def test_env_steps_axis_and_per_run_curves(dqn_run):
    scalars, _, _ = dqn_run
    steps = scalars[scalars["tag"] == "charts/env_steps"].sort_values("step")
    assert steps["value"].tolist() == [120.0, 240.0, 360.0] and steps["step"].tolist() == [1, 2, 3]
    by_steps = scalars[scalars["tag"] == "env_steps/energy_efficiency"].sort_values("step")
    by_episode = scalars[scalars["tag"] == "charts/energy_efficiency"].sort_values("step")
    assert by_steps["step"].tolist() == [120, 240, 360]
    assert by_steps["value"].tolist() == pytest.approx(by_episode["value"].tolist())
    runs = sorted({t for t in scalars["tag"] if t.startswith("per_run/energy_efficiency/")})
    assert runs == ["per_run/energy_efficiency/run0_seed0", "per_run/energy_efficiency/run1_seed1"]
    mean = by_episode["value"].tolist()
    each = [scalars[scalars["tag"] == r].sort_values("step")["value"].tolist() for r in runs]
    assert [sum(v) / 2 for v in zip(*each)] == pytest.approx(mean, rel=1e-6)


def test_dqn_learning_figures_are_finite_and_positive(dqn_run):
    scalars, _, _ = dqn_run
    for tag in ("dqn/loss", "dqn/td_error", "dqn/grad_norm"):
        values = scalars[scalars["tag"] == tag]["value"]
        assert len(values) == 3 and (values > 0).all() and values.notna().all(), tag
    max_q = scalars[scalars["tag"] == "dqn/max_q"]["value"]
    assert len(max_q) == 3 and max_q.notna().all()


def test_a_tabular_run_writes_no_dqn_tags(tmp_path):
    cycle = write_cycle_slice(tmp_path, 60, start=1600)
    assert main(["train", "--episodes", "2", "--cycle", cycle, "--out", str(tmp_path / "r"), "--quiet"]) == 0
    from tbparse import SummaryReader

    tags = set(SummaryReader(str(tmp_path / "r" / "tb")).scalars["tag"])
    assert "charts/env_steps" in tags and not any(t.startswith(("dqn/", "per_run/")) for t in tags)
