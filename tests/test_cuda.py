"""The CUDA path: the general pipeline (tabular and DQN), the TorchRL env and the bench on a GPU.

Every test here needs a CUDA device and is skipped without one (``conftest.py``). On a GPU, Triton and cuBLAS
round differently from the CPU (fused multiply-adds, other summation orders), so results are compared to float
tolerance, not bit for bit."""

import warnings

import pytest
import torch
from conftest import write_cycle_slice

from envs import SeriesHEVEnv
from experiments.speed import bench
from experiments.training import RunBatch, TrainConfig, Trainer

pytestmark = pytest.mark.cuda
warnings.filterwarnings("ignore", message="To copy construct from a tensor")


@pytest.fixture(scope="module")
def cycle(tmp_path_factory):
    return write_cycle_slice(tmp_path_factory.mktemp("cycles"), 200)


def _pair(config, seeds, cycle):
    from dataclasses import replace

    config = replace(config, cycle=cycle)
    cpu = Trainer(RunBatch.build([config] * len(seeds), seeds), engine="general")
    gpu = Trainer(RunBatch.build([config] * len(seeds), seeds, device="cuda"), device="cuda", engine="auto")
    return cpu, gpu


def test_tabular_training_on_cuda_follows_the_cpu(cycle):
    cpu, gpu = _pair(TrainConfig(learners=("sbd", "exd"), lam="weighted", mu=0.9), [0, 1, 2, 3], cycle)
    assert gpu.engine == "general" and gpu.agent.groups[0].q.is_cuda
    for _ in range(2):
        a, b = cpu.train_episode(), gpu.train_episode()
    torch.testing.assert_close(b["oec_MJ"].cpu(), a["oec_MJ"], rtol=1e-4, atol=1e-6)
    torch.testing.assert_close(gpu.agent.groups[0].q.cpu(), cpu.agent.groups[0].q, rtol=1e-4, atol=1e-3)


def test_dqn_training_on_cuda_stays_on_the_device_and_learns(cycle):
    cpu, gpu = _pair(TrainConfig(learners=("dqn",), dqn_learning_starts=10), [0, 1], cycle)
    a, b = cpu.train_episode(), gpu.train_episode()
    group = gpu.agent.groups[0]
    assert all(p.is_cuda for m in group.members for p in m["loss"].parameters())
    assert group.updates == cpu.agent.groups[0].updates > 0
    assert torch.isfinite(b["reward_sum"]).all()
    # the same draws and, before rounding differences reach an argmax, the same actions: close episode sums
    torch.testing.assert_close(b["reward_sum"].cpu(), a["reward_sum"], rtol=2e-2, atol=0)
    assert gpu.agent.first_nonfinite_run() is None


def test_torchrl_env_rolls_out_on_cuda():
    env = SeriesHEVEnv(num_envs=8, device="cuda")
    td = env.rollout(50)
    assert td.device.type == "cuda" and td.batch_size == torch.Size([8, 50])
    assert torch.isfinite(td["next", "reward"]).all()


def test_bench_on_cuda_reports_the_dqn_keys():
    res = bench.run_bench(runs=(1, 1024), repeats=1, device="cuda", weight_study=False)
    assert res["device"].startswith("cuda")
    assert set(res["env_steps_per_s"]["dqn"]) == {"1", "32", "256", "1024"}
    assert all(v > 0 for v in res["env_steps_per_s"]["dqn"].values())
