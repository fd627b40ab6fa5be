"""The fused DQN engine (agents/dqn/kernel.py, agents/dqn/engine.py) against the general TorchRL pipeline."""

import math
import warnings
from dataclasses import replace

import pytest
import torch
from conftest import write_cycle_slice

from agents.dqn import engine as dqn_engine
from agents.dqn.settings import DQNSettings
from experiments.training import RunBatch, TrainConfig, Trainer

warnings.filterwarnings("ignore", message="To copy construct from a tensor")

BASE = TrainConfig(learners=("dqn",), dqn_hidden=(16, 16), dqn_learning_starts=10, dqn_buffer=400)
VARIANTS = {
    "adam, soft target": BASE,
    "hard target, double DQN, small batches often": replace(BASE, dqn_target="hard", dqn_target_every=5,
                                                           dqn_double=True, dqn_batch=8, dqn_train_every=2),
    "zero init, one hidden layer": replace(BASE, dqn_init="zeros", dqn_hidden=(8,)),
    "linear, no target, SGD, no bias": replace(BASE, dqn_target="none", dqn_optimizer="sgd", dqn_lr=1e-2,
                                               dqn_bias=False, dqn_hidden=()),
    "priced reward, deviation and progress inputs": replace(BASE, reward="equivalent-fuel", gamma=0.0,
                                                            soc_feature="deviation", time_bins=3),
    "tabular then DQN": replace(BASE, learners=("sbd", "dqn"), lam="weighted", mu=0.9),
    "two DQNs then tabular, maximum LAM": replace(BASE, learners=("dqn", "dqn", "exd"), lam="maximum"),
    "learning rate falling linearly over the two episodes": replace(BASE, episodes=2, dqn_lr=1e-2,
                                                                    dqn_lr_schedule="linear", dqn_lr_end=1e-4),
}


@pytest.fixture(scope="module")
def cycle(tmp_path_factory):
    """Four minutes of tow1; the 400-step replay wraps in the second episode."""
    return write_cycle_slice(tmp_path_factory.mktemp("cycles"), 240)


@pytest.fixture(scope="module")
def one_minute(tmp_path_factory):
    """The first minute of ``cycle``: an update every 4 steps once 10 are in the replay (a dozen or more an
    episode), for checks of what an episode sets (its learning rate), not of what a long replay holds."""
    return write_cycle_slice(tmp_path_factory.mktemp("cycles"), 60)


def _trainer(config, seeds, cycle, engine):
    return Trainer(RunBatch.build([replace(config, cycle=cycle)] * len(seeds), seeds), engine=engine)


def _dqn_groups(tr):
    return [g for g in tr.agent.groups if g.kind == "dqn"]


@pytest.mark.parametrize("name", list(VARIANTS))
def test_fused_dqn_follows_the_general_pipeline(name, cycle):
    """Same actions on every step (hence the same metrics to the last bit), weights equal to float rounding."""
    config = VARIANTS[name]
    runs = {}
    for engine in ("general", "fused"):
        tr = _trainer(config, [0, 1, 2], cycle, engine)
        assert tr.engine == engine
        runs[engine] = tr, [tr.train_episode() for _ in range(2)]
    (general, m_general), (fused, m_fused) = runs["general"], runs["fused"]
    for a, b in zip(m_general, m_fused):
        for key in ("oec_MJ", "reward_sum", "end_soc"):
            torch.testing.assert_close(b[key], a[key], rtol=1e-12, atol=0)
    for g_general, g_fused in zip(_dqn_groups(general), _dqn_groups(fused)):
        want, got = g_general.state_dict(), g_fused.state_dict()
        assert want.keys() == got.keys()
        for key, value in want.items():
            if "/rb/data/" in key or not value.is_floating_point():
                assert torch.equal(got[key], value), key  # replay contents, counters, cursors
            else:
                torch.testing.assert_close(got[key], value, rtol=1e-3, atol=1e-4, msg=key)
        assert g_fused.updates == g_general.updates > 0
    for tab_general, tab_fused in ((g, f) for g, f in zip(general.agent.groups, fused.agent.groups) if g.kind == "tabular"):
        torch.testing.assert_close(tab_fused.q, tab_general.q, rtol=1e-6, atol=1e-4)


@pytest.mark.parametrize("engine", ["general", "fused"])
def test_linear_learning_rate_reaches_its_end_and_changes_the_training(engine, one_minute):
    """Under ``dqn_lr_schedule=linear`` the optimizers hold ``lr_at(episode)``: the first episode's rate, then
    ``dqn_lr_end`` at the last; the weights differ from a constant rate's from the second episode on."""
    decay = replace(BASE, episodes=3, dqn_lr=1e-2, dqn_lr_schedule="linear", dqn_lr_end=1e-4)
    trainers = {}
    for name, config in (("constant", replace(decay, dqn_lr_schedule="constant")), ("linear", decay)):
        tr = _trainer(config, [3], one_minute, engine)
        group = _dqn_groups(tr)[0]
        rates = []
        for _ in range(3):
            tr.train_episode()
            rates.append(group.members[0]["opt"].param_groups[0]["lr"])
        trainers[name] = tr, rates
    assert trainers["constant"][1] == [1e-2] * 3
    assert trainers["linear"][1] == pytest.approx([1e-2, (1e-2 + 1e-4) / 2, 1e-4], rel=1e-12)
    assert _dqn_groups(trainers["linear"][0])[0].lr_at(10) == pytest.approx(1e-4)  # held after the last episode
    w = {name: _dqn_groups(tr)[0].members[0]["net"].state_dict() for name, (tr, _) in trainers.items()}
    assert any(not torch.equal(w["linear"][k], w["constant"][k]) for k in w["linear"])


def test_fused_dqn_logs_the_same_figures(cycle):
    """Loss, TD error, gradient norm and max-Q per run, as the general pipeline's logs show them."""
    stats = {}
    for engine in ("general", "fused"):
        tr = _trainer(BASE, [4, 5], cycle, engine)
        stats[engine] = tr.train_episode()
    for key in ("dqn_loss", "dqn_td_error", "dqn_grad_norm", "dqn_max_q"):
        torch.testing.assert_close(stats["fused"][key], stats["general"][key], rtol=1e-3, atol=1e-6, msg=key)


def test_a_run_gives_the_same_numbers_alone_or_in_a_batch(cycle):
    config = VARIANTS["tabular then DQN"]
    alone = _trainer(config, [7], cycle, "fused")
    batch = _trainer(config, [3, 7, 11, 12], cycle, "fused")
    for _ in range(2):
        m_alone, m_batch = alone.train_episode(), batch.train_episode()
        assert torch.equal(m_alone["reward_sum"], m_batch["reward_sum"][1:2])
    for key, value in _dqn_groups(alone)[0].state_dict().items():
        other = _dqn_groups(batch)[0].state_dict()[key]
        if value.dim() >= 1 and value.shape[0] == 1 and other.shape[0] == 4:
            assert torch.equal(other[1:2], value), key
        elif value.dim() >= 2 and value.shape[1] == 1 and other.shape[1] == 4:  # replay slots x runs
            assert torch.equal(other[:, 1:2], value), key


LINEAR_LR = replace(BASE, episodes=3, dqn_lr=1e-2, dqn_lr_schedule="linear", dqn_lr_end=1e-4)


@pytest.mark.parametrize("engine, config", [("fused", BASE), ("fused", LINEAR_LR), ("general", LINEAR_LR)],
                         ids=["fused", "fused, linear rate", "general, linear rate"])
def test_a_run_resumes_from_its_checkpoint_with_the_same_numbers(engine, config, cycle):
    """The pack/unpack round trip keeps every state: weights, Adam's moments and step, replay and cursor; under
    the linear learning rate the resumed optimizers pick up the rate of their episode, not the saved one."""
    straight = _trainer(config, [0, 1], cycle, engine)
    for _ in range(3):
        final = straight.train_episode()
    first = _trainer(config, [0, 1], cycle, engine)
    first.train_episode()
    state = first.checkpoint_state()
    resumed = _trainer(config, [0, 1], cycle, engine)
    resumed.load_checkpoint_state(state, "memory")
    resumed.train_episode()
    again = resumed.train_episode()
    assert torch.equal(again["reward_sum"], final["reward_sum"])
    for key, value in _dqn_groups(straight)[0].state_dict().items():
        assert torch.equal(_dqn_groups(resumed)[0].state_dict()[key], value), key


def test_what_the_kernel_does_not_take_goes_to_the_general_pipeline(cycle):
    interleaved = _trainer(replace(BASE, learners=("sbd", "dqn", "exd"), lam="weighted", mu=0.9), [0], cycle, "auto")
    one_hot = _trainer(replace(BASE, dqn_input="one_hot"), [0], cycle, "auto")
    assert interleaved.engine == one_hot.engine == "general"
    assert _trainer(BASE, [0], cycle, "auto").engine == "fused"
    ok, why = dqn_engine.supported(["dqn"], DQNSettings(buffer_size=dqn_engine.MAX_BUFFER + 1))
    assert not ok and "replay" in why


def test_a_general_checkpoint_resumes_on_the_fused_engine(cycle):
    config = VARIANTS["tabular then DQN"]
    straight = _trainer(config, [0, 1], cycle, "general")
    for _ in range(2):
        straight.train_episode()
    first = _trainer(config, [0, 1], cycle, "general")
    first.train_episode()
    resumed = _trainer(config, [0, 1], cycle, "fused")
    resumed.load_checkpoint_state(first.checkpoint_state(), "memory")
    resumed.train_episode()
    want, got = _dqn_groups(straight)[0].state_dict(), _dqn_groups(resumed)[0].state_dict()
    for key, value in want.items():
        if "/rb/data/" in key or not value.is_floating_point():
            assert torch.equal(got[key], value), key
        else:
            torch.testing.assert_close(got[key], value, rtol=1e-3, atol=1e-4, msg=key)


def test_the_kernels_greedy_pass_reads_the_learners_without_changing_them(cycle):
    """``evaluate_greedy(kernel=True)`` (frozen studies) agrees with the torch pass that ems simulate makes."""
    tr = _trainer(VARIANTS["tabular then DQN"], [0, 1, 2], cycle, "fused")
    tr.train_episode()
    before = {k: v.clone() for k, v in _dqn_groups(tr)[0].state_dict().items()}
    fast, reference = tr.evaluate_greedy(kernel=True), tr.evaluate_greedy()
    for key in ("oec_MJ", "end_soc", "fuel_MJ"):
        torch.testing.assert_close(torch.tensor([r[key] for r in fast]), torch.tensor([r[key] for r in reference]),
                                   rtol=1e-5, atol=0, msg=key)
    for key, value in _dqn_groups(tr)[0].state_dict().items():
        assert torch.equal(value, before[key]), key


def test_the_kernel_reads_and_writes_the_members_one_replay_memory_in_place(cycle):
    """No call copies the replay memory: the kernel's replay arrays are the shared storage's own memory, which
    every member samples, and a greedy pass of an untrained batch allocates none."""
    import numpy as np

    tr = _trainer(VARIANTS["two DQNs then tabular, maximum LAM"], [0, 1], cycle, "fused")
    dqn = _dqn_groups(tr)[0]
    tr.evaluate_greedy(kernel=True)
    assert not dqn.storage.initialized  # acting alone leaves the replay memory unallocated
    tr.train_episode()
    assert all(m["buffer"].storage is dqn.storage for m in dqn.members) and len(dqn.writer) == 240
    _, n, _ = dqn_engine.pack(tr, 2)
    held = dqn.storage._storage
    for name, view in (("observation", n.replay_obs), (("next", "observation"), n.replay_next),
                       ("action", n.replay_action), (("next", "reward"), n.replay_reward)):
        assert np.shares_memory(view, held[name].numpy()), name
    tr.train_episode()  # the 400-slot memory wraps: what the kernel wrote is what the buffer holds
    assert len(dqn.writer) == 400 and int(dqn.writer._writer._cursor) == 80
    assert torch.equal(dqn.members[1]["buffer"].storage[:]["observation"][:5], torch.from_numpy(n.replay_obs[:5]))
    assert not held["next", "done"].any()


def test_a_frozen_dqn_trainer_drives_the_trained_networks_elsewhere(tmp_path, cycle):
    from experiments.training import frozen_trainer
    from ems.simulate import simulate

    config = replace(VARIANTS["tabular then DQN"], cycle=cycle)
    tr = _trainer(config, [3, 4], cycle, "fused")
    tr.train_episode()
    other = write_cycle_slice(tmp_path, 200, start=600, name="other.csv")
    frozen = frozen_trainer(config, [3, 4], None, other, (0.4, 0.6), agent_state=tr.agent.state_dict())
    rows = frozen.evaluate_greedy(kernel=True)  # SoC-major: 0.4 for both seeds, then 0.6
    import ems.cycles

    for i, soc in enumerate((0.4, 0.6)):
        ref = simulate(ems.cycles.load(other), tr.policy(), torch.full((2,), soc), params=tr.params, dtype=tr.dtype,
                       record_traces=False).metrics.rows()
        torch.testing.assert_close(torch.tensor([r["oec_MJ"] for r in rows[2 * i:2 * i + 2]]),
                                   torch.tensor([r["oec_MJ"] for r in ref]), rtol=1e-5, atol=0)


def test_the_kernels_relu_keeps_a_nan_as_torch_does():
    """A NaN pre-activation stays NaN through the kernel's ReLU (as ``torch.relu``), and an overflowing layer
    gives a non-finite value, never a silent 0, so the trainer's finite check stops the run. Only our
    semantics are pinned: whether an overflow sums to inf or NaN depends on the CPU's BLAS (AVX-512 kernels
    give inf where others give NaN), so that case asserts non-finite only."""
    import numpy as np

    from agents.dqn import kernel as dqn_kernel

    sizes = np.array([2, 1, 1], dtype=np.int64)
    acts = np.zeros((3, 2), dtype=np.float32)
    acts[0, :2] = (np.nan, 1.0)  # NaN * w + 1 * w is NaN in any summation order
    dqn_kernel._forward_rows(np.array([1.0, 1.0, 1.0], dtype=np.float32), sizes, False, acts, 1)
    assert np.isnan(acts[1, 0]) and np.isnan(acts[2, 0]) and torch.isnan(torch.relu(torch.tensor(math.nan)))
    overflow = np.array([3e38, -3e38, 1.0], dtype=np.float32)  # W0 [in, out] = [[3e38], [-3e38]], W1 = [[1]]
    acts[:] = 0.0
    acts[0, :2] = 2.0
    dqn_kernel._forward_rows(overflow, sizes, False, acts, 1)
    assert not np.isfinite(acts[2, 0])
