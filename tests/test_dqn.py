"""DQN base learners: the tabular special case, batching, mixed ensembles, checkpoints and the CLI."""

import json
import warnings

import pytest
import torch
from conftest import same_data, write_cycle_slice

from agents.dqn.learners import DQNLearners
from agents.dqn.network import StackedLinear
from agents.dqn.settings import DQNSettings
from agents.ensemble import AgentState
from agents.schedules import BatchedSchedule, ScheduleSpec
from agents.tabular import TabularLearners
from experiments.cli import main
from experiments.training import RunBatch, TrainConfig, Trainer, train

warnings.filterwarnings("ignore", message="To copy construct from a tensor")

S, A = 240, 11


@pytest.fixture(scope="module")
def short_cycle(tmp_path_factory):
    """Five minutes of tow1's busiest part as a demand-based cycle."""
    return write_cycle_slice(tmp_path_factory.mktemp("cycles"), 300)


@pytest.fixture(scope="module")
def two_minutes(tmp_path_factory):
    """The first two minutes of ``short_cycle``, for the general pipeline (its cost is per step): two episodes of
    it replay 240 steps and make some 50 gradient steps per run after the first 10-20."""
    return write_cycle_slice(tmp_path_factory.mktemp("cycles"), 120)


def _state(index):
    zeros = torch.zeros(index.shape)
    return AgentState(index, zeros, zeros)


def test_one_hot_linear_dqn_makes_the_tabular_updates():
    """One-hot input, no hidden layer, no bias, zero init, no target network, a replay of one, SGD at lr."""
    R, lr = 3, 0.5
    gamma = torch.tensor([0.9, 0.5, 0.0])
    sched = BatchedSchedule([ScheduleSpec("exd")] * R, shape=(R, 1))
    tab = TabularLearners(sched, S, A)
    dqn = DQNLearners(sched, torch.arange(R), S, A, gamma,
                      DQNSettings(hidden=(), input="one_hot", lr=lr, optimizer="sgd", batch_size=1, buffer_size=1,
                                  learning_starts=1, train_every=1, target="none", reward_scale=1.0, bias=False,
                                  init="zeros"))
    layer = next(m for m in dqn.members[0]["net"].modules() if isinstance(m, StackedLinear))
    g = torch.Generator().manual_seed(0)
    # a short fixed trajectory that revisits a few states, so the targets use values already learned
    states = torch.randint(0, 6, (41, R), generator=g)
    for t in range(40):
        s, s_next = _state(states[t]), _state(states[t + 1])
        executed = torch.randint(0, A, (R,), generator=g)
        reward = -torch.rand(R, generator=g) * 100
        tab.learn(s, executed, reward, s_next, torch.full((R,), lr), gamma, executed.unsqueeze(-1))
        dqn.learn(s, executed, reward, s_next, None, None, executed.unsqueeze(-1), episode=1, step=t)
        q_dqn = layer.weight.detach().transpose(1, 2)  # [R, S, A]
        torch.testing.assert_close(q_dqn, tab.q[:, 0], rtol=1e-6, atol=1e-5)
    assert float(tab.q.abs().sum()) > 0
    # and they propose the same greedy actions with the same values
    probe = _state(torch.arange(R))
    pt, vt = tab.propose(probe)
    pd, vd = dqn.propose(probe)
    assert torch.equal(pt, pd)
    torch.testing.assert_close(vt, vd)


def _dqn_config(cycle, **kw):
    base = dict(learners=("dqn",), episodes=2, cycle=cycle, dqn_hidden=(16,), dqn_learning_starts=20,
                dqn_batch=8, dqn_buffer=500)
    base.update(kw)
    return TrainConfig(**base)


def test_a_dqn_run_is_the_same_alone_or_inside_a_batch(two_minutes):
    cfg = _dqn_config(two_minutes)
    alone = Trainer(RunBatch.build([cfg], [5]), engine="general")
    batch = Trainer(RunBatch.build([cfg] * 3, [4, 5, 6]), engine="general")
    ha = [alone.train_episode() for _ in range(2)]
    hb = [batch.train_episode() for _ in range(2)]
    for ea, eb in zip(ha, hb):
        assert torch.equal(ea["oec_MJ"][0], eb["oec_MJ"][1])  # bit for bit on the CPU
    wa = alone.agent.groups[0].members[0]["loss"].value_network_params
    wb = batch.agent.groups[0].members[0]["loss"].value_network_params
    for (k, va), (_, vb) in zip(wa.items(True, True), wb.items(True, True)):
        assert torch.equal(va[0], vb[1]), k
    # different seeds start from different networks
    first = next(iter(wb.values(True, True)))
    assert not torch.equal(first[0], first[1])


def test_mixed_ensemble_trains_from_the_cli(capsys, tmp_path, short_cycle):
    args = ["train", "--json", "--no-tensorboard", "--learner", "sbd", "--learner", "dqn", "--lam", "weighted",
            "--mu", "0.9", "--episodes", "2", "--runs", "2", "--cycle", short_cycle, "--dqn-hidden", "16",
            "--dqn-learning-starts", "20", "--out", str(tmp_path / "mixed")]
    assert main(args) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["engine"] == "fused"  # the DQN kernel takes one tabular and one DQN group
    assert len(out["runs"]) == 2 and len(out["runs"][0]["episodes"]) == 2
    assert 0 < out["runs"][0]["greedy"]["energy_efficiency"] < 1
    policy = torch.load(tmp_path / "mixed" / "policy.pt", weights_only=True)
    assert policy["format"] == "ems-policy-v2" and [g["kind"] for g in policy["groups"]] == ["tabular", "dqn"]
    # the saved policy drives ems simulate: run 1 gives the training's own greedy evaluation of run 1 (the
    # same decisions; the training evaluates in float32, ems simulate in float64)
    assert main(["simulate", "--json", "--cycle", short_cycle, "--controller",
                 f"policy:{tmp_path / 'mixed' / 'policy.pt'}@1"]) == 0
    sim = json.loads(capsys.readouterr().out)
    assert sim["oec_MJ"] == pytest.approx(out["runs"][1]["greedy"]["oec_MJ"], rel=1e-6)
    assert sim["end_soc"] == pytest.approx(out["runs"][1]["greedy"]["end_soc"], rel=1e-6)
    assert sim["oec_MJ"] != pytest.approx(out["runs"][0]["greedy"]["oec_MJ"], rel=1e-6)  # run 0 differs
    # a policy whose network weights are not finite is refused in one line
    bad = tmp_path / "bad.pt"
    policy["groups"][1]["members"][0][0]["weight"].view(-1)[0] = float("nan")
    torch.save(policy, bad)
    assert main(["simulate", "--cycle", short_cycle, "--controller", f"policy:{bad}"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and "NaN or infinite" in err and err.count("\n") == 1


def test_dqn_alone_from_the_cli_and_bad_settings_exit_2(capsys, tmp_path, short_cycle):
    assert main(["train", "--json", "--no-tensorboard", "--learner", "dqn:sbd", "--episodes", "1", "--cycle",
                 short_cycle, "--dqn-hidden", "8", "8", "--double-dqn", "--dqn-target", "hard",
                 "--out", str(tmp_path / "d")]) == 0
    capsys.readouterr()
    assert main(["train", "--learner", "dqn", "--dqn-target", "sometimes", "--out", str(tmp_path / "x")]) == 2
    assert main(["train", "--learner", "dqn:warm", "--out", str(tmp_path / "y")]) == 2
    assert main(["train", "--learner", "dqn", "--double-dqn", "--dqn-target", "none", "--out", str(tmp_path / "z")]) == 2
    assert main(["train", "--learner", "exd", "--dqn-lr", "0.1", "--out", str(tmp_path / "w")]) == 2
    err = capsys.readouterr().err
    assert "dqn:warm" in err and "double DQN" in err and "--dqn-lr" in err and err.count("error:") == 4


def _dqnloss_step(learners, m, episode, step):
    """The update with TorchRL's ``DQNLoss`` computing target and loss in one call (what gradient_step writes out)."""
    R, B = learners.n_runs, learners.settings.batch_size
    m["sampler"].key = (episode, step)
    batch = m["buffer"].sample().reshape(R, B)
    loss = m["loss"](batch)["loss"].reshape(R, B)
    m["opt"].zero_grad(set_to_none=True)
    (0.5 * loss.mean(-1).sum()).backward()
    learners._record_update(loss.detach(), m["opt"], len(learners.members))
    m["opt"].step()
    if m["updater"] is not None:
        m["updater"].step()


@pytest.mark.parametrize("kw", [dict(), dict(target="hard", target_every=3, double_dqn=True), dict(target="none"),
                                dict(optimizer="sgd", lr=0.05, hidden=(8, 5), bias=False)])
def test_the_written_out_update_is_dqnloss_bit_for_bit(kw):
    """gradient_step's TD target and loss against DQNLoss's: the same weights, target, moments and log figures."""
    R = 3
    settings = DQNSettings(hidden=kw.pop("hidden", (16,)), batch_size=5, buffer_size=37, learning_starts=8,
                           train_every=2, **kw)
    sched = BatchedSchedule([ScheduleSpec("exd")] * (2 * R), shape=(R, 2))
    made = [DQNLearners(sched, torch.arange(R) + 11, S, A, torch.tensor([0.9, 0.5, 0.0]), settings,
                        extra_inputs=("deviation",)) for _ in range(2)]
    made[1].gradient_step = lambda m, episode, step: _dqnloss_step(made[1], m, episode, step)
    g = torch.Generator().manual_seed(1)
    rand = lambda: AgentState(torch.zeros(R, dtype=torch.long), torch.rand(R, generator=g) * 250,  # noqa: E731
                              torch.rand(R, generator=g), torch.rand(R, generator=g))
    for t in range(60):
        s0, s1, a, r = rand(), rand(), torch.randint(0, A, (R,), generator=g), -torch.rand(R, generator=g) * 100
        for learners in made:
            learners.learn(s0, a, r, s1, None, None, None, episode=1 + t // 30, step=t % 30)
    assert made[0].updates == 27
    ours, theirs = made[0].state_dict(), made[1].state_dict()
    assert ours.keys() == theirs.keys()
    for k in ours:
        assert torch.equal(ours[k], theirs[k]), k
    stats = made[0].take_episode_stats(), made[1].take_episode_stats()
    assert all(torch.equal(stats[0][k], stats[1][k]) for k in stats[0]) and stats[0].keys() == stats[1].keys()


@pytest.mark.parametrize("optimizer, starts", [("sgd", 1), ("adam", 10_000)])
def test_dqn_state_round_trips_with_empty_optimizer_state(optimizer, starts):
    """SGD keeps no state, and Adam none before its first step: both must still load back."""
    R = 2
    sched = BatchedSchedule([ScheduleSpec("exd")] * R, shape=(R, 1))
    settings = DQNSettings(hidden=(8,), optimizer=optimizer, learning_starts=starts, batch_size=4, train_every=1)
    a = DQNLearners(sched, torch.arange(R), S, A, torch.full((R,), 0.9), settings)
    g = torch.Generator().manual_seed(1)
    for t in range(12):
        s0 = AgentState(torch.zeros(R, dtype=torch.long), torch.rand(R, generator=g) * 200, torch.rand(R, generator=g))
        s1 = AgentState(torch.zeros(R, dtype=torch.long), torch.rand(R, generator=g) * 200, torch.rand(R, generator=g))
        a.learn(s0, torch.randint(0, A, (R,), generator=g), -torch.rand(R, generator=g), s1, None, None, None,
                episode=1, step=t)
    b = DQNLearners(sched, torch.arange(R), S, A, torch.full((R,), 0.9), settings)
    b.load_state_dict(a.state_dict())
    assert len(b.members[0]["buffer"]) == 12 and b.env_steps == 12
    for (k, va), (_, vb) in zip(a.state_dict().items(), b.state_dict().items()):
        assert torch.equal(va, vb), k


def test_dqn_checkpoint_resume_continues_identically(tmp_path, short_cycle):
    cfg = _dqn_config(short_cycle, episodes=3, dqn_target="hard", dqn_target_every=5, learners=("exd", "dqn"),
                      lam="maximum")
    straight = train([cfg] * 2, [0, 1], tmp_path / "a", progress=False, tensorboard=False, evaluate=False,
                     compare_thermostat=False)
    short = _dqn_config(short_cycle, episodes=2, dqn_target="hard", dqn_target_every=5, learners=("exd", "dqn"),
                        lam="maximum")
    train([short] * 2, [0, 1], tmp_path / "b", progress=False, tensorboard=False, evaluate=False,
          compare_thermostat=False)
    # continue the 2-episode run to 3 episodes from its checkpoint
    ckpt = torch.load(tmp_path / "b" / "checkpoint.pt", weights_only=True)
    tr = Trainer(RunBatch.build([cfg] * 2, [0, 1]), engine="general")
    tr.agent.load_state_dict(ckpt["agent"])
    tr.episodes_done = 2
    last = tr.train_episode()
    assert torch.equal(last["oec_MJ"], straight.history["oec_MJ"][-1])


@pytest.mark.parametrize("engine", ["general", "fused"])
def test_study_shards_of_dqn_runs_write_the_policy_a_local_batch_writes(two_minutes, tmp_path, engine):
    # Ray shards merge back into one batch folder: for DQN and mixed ensembles, a policy.pt of the learners'
    # weights equal to the local batch's (runs own their streams, so a shard's runs match the batch's)
    from agents.policy import safe_load
    from experiments.sweeps import sharding

    cfg = TrainConfig(learners=("exd", "dqn"), episodes=2, cycle=two_minutes, dqn_hidden=(8,), dqn_learning_starts=10,
                      dqn_batch=4, dqn_buffer=200)
    seeds = [0, 1, 2]
    train([cfg] * 3, seeds, tmp_path / "local", progress=False, tensorboard=False, engine=engine)

    def shard(part):
        spec = {"configs": [cfg.to_dict()] * len(part), "seeds": part, "key": "k" + "".join(map(str, part)),
                "positions": list(range(len(part)))}
        payload = sharding.train_shard(spec, engine=engine)
        sharding.save_shard(tmp_path / "shards", payload)

    shard([0, 1])
    shard([2])
    group = sharding.merge_group([cfg] * 3, seeds, sharding.finished_runs(tmp_path / "shards"))
    sharding.write_group_outputs(group, tmp_path / "merged", "ray")
    local, merged = safe_load(tmp_path / "local" / "policy.pt"), safe_load(tmp_path / "merged" / "policy.pt")
    assert merged.keys() == local.keys()
    for k in local:
        assert same_data(merged[k], local[k]), k


def test_linear_learning_rate_schedule_is_declared_once_and_needs_its_horizon():
    """lr_at falls linearly over the episodes and holds; the schedule needs the horizon; the config leaves the
    new fields out at their defaults (older DQN checkpoints and study labels stay as they were) and resets an
    unused dqn_lr_end under the constant schedule."""
    sched = BatchedSchedule([ScheduleSpec("exd")] * 2, shape=(2, 1))
    linear = DQNSettings(hidden=(4,), lr=1e-3, lr_schedule="linear", lr_end=1e-4)
    with pytest.raises(ValueError, match="number of episodes"):
        DQNLearners(sched, torch.arange(2), S, A, torch.zeros(2), linear)
    dqn = DQNLearners(sched, torch.arange(2), S, A, torch.zeros(2), linear, episodes=10)
    assert [dqn.lr_at(e) for e in (1, 10, 11)] == pytest.approx([1e-3, 1e-4, 1e-4], rel=1e-12)
    assert dqn.lr_at(4) == pytest.approx(1e-3 - 3 * (0.9e-3 / 9), rel=1e-12)
    single = DQNLearners(sched, torch.arange(2), S, A, torch.zeros(2), linear, episodes=1)
    assert single.lr_at(1) == 1e-3
    plain = TrainConfig(learners=("dqn",))
    assert "dqn_lr_schedule" not in plain.to_dict() and "dqn_lr_end" not in plain.to_dict()
    assert TrainConfig(learners=("dqn",), dqn_lr_end=1e-5) == plain  # unused under the constant schedule
    decaying = TrainConfig(learners=("dqn",), dqn_lr_schedule="linear", dqn_lr_end=1e-5)
    assert decaying.to_dict()["dqn_lr_end"] == 1e-5 and decaying.dqn_settings().lr_end == 1e-5
    assert TrainConfig.from_dict(decaying.to_dict()) == decaying
