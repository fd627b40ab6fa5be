"""Drawn cycles in study files (``[base] cycle = [A, B]``, a grid over cycle lists) and in Ray shards, which ship
every drawn cycle file's text to their worker (issue 25)."""

import shutil

import numpy as np
import pytest
from conftest import write_cycle_slice

from experiments.sweeps.sharding import plan_shards, train_shard
from experiments.sweeps.study import load_study, run_study
from experiments.training import RunBatch, TrainConfig, Trainer


@pytest.fixture(scope="module")
def study(tmp_path_factory):
    """A study of exd and sbd+exd over two drawn cycle files of unequal length, and a grid point of one of them."""
    folder = tmp_path_factory.mktemp("drawn")
    a = write_cycle_slice(folder, 100, start=1700, name="a.csv")
    b = write_cycle_slice(folder, 70, start=2500, name="b.csv")
    path = folder / "study.toml"
    path.write_text(f"""
[study]
name = "drawn"
seeds = 3

[base]
episodes = 3
cycle = ["{a}", "{b}"]

[grid]
learners = [["exd"], ["sbd", "exd"]]
""")
    return path, a, b


def _alone(config: TrainConfig, seed: int) -> dict:
    tr = Trainer(RunBatch.build([config], [seed]))
    for _ in range(config.episodes):
        tr.train_episode()
    return {k: v[:, 0] for k, v in tr.history_tensors().items()}


def test_a_study_file_carries_the_drawn_cycles_into_its_batch(tmp_path, study):
    path, a, b = study
    s = load_study(path)
    assert [c.cycle_draw for c in s.configs] == [(a, b), (a, b)] and s.configs[0].cycle == a
    results = run_study(s, tmp_path / "out", progress=False)
    for res in results:
        for j, seed in enumerate(res.seeds):  # each run as it trains alone
            alone = _alone(res.config, seed)
            for k, v in alone.items():
                assert np.array_equal(res.history[k][:, j], v.numpy()), k
    traction = results[0].history["energy_efficiency"] * results[0].history["oec_MJ"]
    assert len({round(float(x), 6) for x in traction.reshape(-1)}) > 1  # the runs drove both cycles


def test_a_shard_ships_every_drawn_cycle_file_and_trains_as_the_local_backend(tmp_path, study):
    path, a, b = study
    s = load_study(path)
    local = run_study(s, tmp_path / "local", progress=False)
    shards = plan_shards(s, set(), shard_runs=2)
    specs = [sh.spec() for sh in shards]
    assert all(set(sp["cycle_files"]) == {a, b} for sp in specs)
    originals = {p: open(p).read() for p in (a, b)}
    try:  # the worker has no copy of the files
        for p in (a, b):
            shutil.move(p, p + ".away")
        outs = [train_shard(sp) for sp in specs]
    finally:
        for p in (a, b):
            shutil.move(p + ".away", p)
    assert {p: open(p).read() for p in (a, b)} == originals
    by_run = {}
    for sh, out in zip(shards, outs):
        assert "error" not in out
        for j, (c, seed) in enumerate(zip(sh.configs, sh.seeds)):
            by_run[(c.learners, seed)] = {k: v[:, j] for k, v in out["history"].items()}
    for res in local:
        for j, seed in enumerate(res.seeds):
            got = by_run[(res.config.learners, seed)]
            for k, v in got.items():
                assert np.array_equal(res.history[k][:, j], v.numpy()), k
