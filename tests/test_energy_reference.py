"""The ``energy`` SoC reference: the demand energy delivered so far over the shift's expected demand."""

import numpy as np
import pytest
import torch
from conftest import write_cycle_slice

import ems.cycles as cycles
from ems.params import RewardParams
from experiments.training import RunBatch, TrainConfig, Trainer


def test_the_energy_clock_counts_the_demand_delivered_before_each_step(demand_cycle):
    c = demand_cycle([10.0, 0.0, 30.0, 20.0])
    p = c.progress("energy", expected_demand_kw=10.0)  # expected 40 kJ over the 4 s shift
    assert p.tolist() == pytest.approx([0.0, 0.25, 0.25, 1.0])  # capped at 1 once 40 kJ are delivered
    assert RewardParams(soc_reference="energy").progress_axis == "energy"
    with pytest.raises(ValueError):
        c.progress("energy")
    tow1 = cycles.load("tow1")
    q = tow1.reference_progress(RewardParams(soc_reference="energy"))
    assert bool((np.diff(q) >= 0).all()) and q[0] == 0.0 and q.max() <= 1.0
    # idle minutes stop the clock: unlike time, it does not run ahead when nothing is drawn
    idle = np.asarray(tow1.power_demand_kw) == 0.0
    assert bool((np.diff(q)[idle[:-1]] == 0).all())


def test_fused_and_general_engines_agree_under_the_energy_reference(tmp_path):
    path = write_cycle_slice(tmp_path, 300)
    cfg = TrainConfig(learners=("exd",), episodes=3, cycle=path, reward="equivalent-fuel", gamma=0.0,
                      soc_reference="energy", soc_feature="deviation")
    out = {}
    for engine in ("fused", "general"):
        tr = Trainer(RunBatch.build([cfg] * 2, [0, 1]), engine=engine)
        for _ in range(cfg.episodes):
            tr.train_episode()
        out[engine] = tr.learners.q.clone()
    assert torch.equal(out["fused"], out["general"])


def test_the_scalar_simulator_follows_the_energy_reference_as_the_torch_path():
    from ems import ecms
    from ems.params import TractorParams
    from ems.simulate import simulate

    c = cycles.load("tow2")
    params = TractorParams(reward=RewardParams(soc_reference="energy"))
    socs = torch.tensor([0.3, 0.7], dtype=torch.float64)
    rows = {engine: simulate(c, ecms.AdaptiveECMSController(params=params), socs, params=params, engine=engine,
                             record_traces=False).metrics.rows() for engine in ("scalar", "torch")}
    for a, b in zip(rows["scalar"], rows["torch"]):
        assert a == pytest.approx(b, rel=1e-12)
