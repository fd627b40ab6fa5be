"""The equivalent-fuel reward, its SoC reference and the optional state features, in every engine."""

import pytest
import torch

from experiments.config import RunBatch, TrainConfig
from experiments.trainer import Trainer

PRICED = [
    dict(reward="equivalent-fuel"),
    dict(reward="equivalent-fuel", soc_ref="constant", equivalence_k=8.0),
    dict(reward="equivalent-fuel", soc_ref="distance", soc_feature="deviation", time_bins=3, gamma=0.0),
    dict(reward="paper", soc_feature="deviation", time_bins=2),
]


def _train(cfg: TrainConfig, engine: str, seeds=(0, 1, 2)):
    tr = Trainer(RunBatch.build([cfg] * len(seeds), list(seeds)), backend=engine)
    hist = [tr.train_episode() for _ in range(cfg.episodes)]
    return tr, hist


@pytest.mark.parametrize("extra", PRICED, ids=lambda d: ",".join(f"{k}={v}" for k, v in d.items()))
@pytest.mark.parametrize("learners", [("exd",), ("sbd", "exd")])
def test_fused_kernel_equals_general_pipeline_under_every_reward_mode(short_speed_cycle, extra, learners):
    cfg = TrainConfig(learners=learners, episodes=3, cycle=short_speed_cycle, soc0=0.45, **extra)
    (tf, hf), (tg, hg) = _train(cfg, "fused"), _train(cfg, "general")
    assert tf.backend == "fused" and tg.backend == "general"
    assert torch.equal(tf.learners.q, tg.learners.q)
    for ef, eg in zip(hf, hg):
        for k in ef:
            assert torch.equal(ef[k], eg[k]), k
    assert torch.equal(torch.tensor([r["oec_MJ"] for r in tf.evaluate_greedy()]),
                       torch.tensor([r["oec_MJ"] for r in tg.evaluate_greedy()]))


@pytest.fixture(scope="module")
def short_speed_cycle(tmp_path_factory):
    """Seven minutes of tow1 as a speed-based cycle (so that the distance reference has a speed trace)."""
    from importlib import resources

    lines = resources.files("ems.cycles").joinpath("data", "tow1.csv").read_text().splitlines()
    header, rows = lines[0], lines[1 + 1600:1 + 2020]
    out = [header] + [",".join([str(t)] + r.split(",")[1:]) for t, r in enumerate(rows)]
    path = tmp_path_factory.mktemp("cycles") / "speed.csv"
    path.write_text("\n".join(out) + "\n")
    return str(path)
