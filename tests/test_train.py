import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from conftest import write_cycle_slice

from experiments.cli import main
from experiments.training import TrainConfig, train


@pytest.fixture(scope="module")
def short_cycle(tmp_path_factory):
    """Ten minutes of tow1's busiest part as a demand-based cycle."""
    return write_cycle_slice(tmp_path_factory.mktemp("cycles"), 600)


@pytest.fixture(scope="module")
def five_minutes(tmp_path_factory):
    """The first half of ``short_cycle``, for step-by-step checks of the general pipeline, whose cost is per step
    whatever the batch: the second five minutes add steps of the same kind (demand left unmet on the peaks, the
    SoC falling from 0.5 to 0.44 over the first half, to 0.39 over both; neither reaches the SoC guard)."""
    return write_cycle_slice(tmp_path_factory.mktemp("cycles"), 300)


def _train_json(capsys, *args):
    assert main(["train", "--json", "--no-tensorboard", *args]) == 0
    return json.loads(capsys.readouterr().out)


@pytest.mark.parametrize("backend", ["fused", "general"])
def test_a_run_is_the_same_alone_or_inside_a_batch(capsys, tmp_path, five_minutes, backend):
    common = ["--learner", "sbd", "--learner", "exd", "--lam", "weighted", "--mu", "0.9", "--episodes", "3",
              "--cycle", five_minutes, "--engine", backend]
    alone = _train_json(capsys, *common, "--seed", "3", "--runs", "1", "--out", str(tmp_path / "a"))
    batch = _train_json(capsys, *common, "--seed", "0", "--runs", "8", "--out", str(tmp_path / "b"))
    assert alone["runs"][0]["seed"] == batch["runs"][3]["seed"] == 3
    assert alone["runs"][0]["episodes"] == batch["runs"][3]["episodes"]
    assert alone["runs"][0]["greedy"] == batch["runs"][3]["greedy"]
    qa = torch.load(tmp_path / "a" / "policy.pt", weights_only=True)["groups"][0]["q"]
    qb = torch.load(tmp_path / "b" / "policy.pt", weights_only=True)["groups"][0]["q"]
    assert torch.equal(qa[0], qb[3])
    # different seeds give different runs
    assert batch["runs"][0]["episodes"] != batch["runs"][1]["episodes"]


def test_same_seed_twice_gives_identical_runs(short_cycle):
    cfg = TrainConfig(learners=("rbd",), episodes=2, cycle=short_cycle)
    a = train([cfg], [11], progress=False, compare_thermostat=False)
    b = train([cfg], [11], progress=False, compare_thermostat=False)
    for k in a.history:
        assert torch.equal(a.history[k], b.history[k])


def test_fused_path_equals_general_pipeline(short_cycle):
    """Every LAM method at two proportions mu, four seeds each, as the runs of one batch (the method and mu are
    per run: each run draws its own stream, so it makes the steps it would make alone), once per update rule
    (the rule is batch-wide)."""
    from experiments.training import RunBatch
    from experiments.training import Trainer

    seeds = [0, 1, 2, 3]
    for update in ("executed", "literal"):
        cfgs = [TrainConfig(learners=("sbd", "exd"), lam=lam, mu=mu, episodes=3, cycle=short_cycle, update=update)
                for lam in ("maximum", "random", "weighted") for mu in (0.2, 0.9) for _ in seeds]
        runs = {}
        for backend in ("fused", "general"):
            tr = Trainer(RunBatch.build(cfgs, seeds * 6), engine=backend)
            assert tr.agent.lam_table is not None  # two learners: the weighted runs look their snaps up
            runs[backend] = tr, [tr.train_episode() for _ in range(3)]
        (tf, hf), (tg, hg) = runs["fused"], runs["general"]
        assert torch.equal(tf.learners.q, tg.learners.q), update
        for ef, eg in zip(hf, hg):
            for k in ef:
                assert torch.equal(ef[k], eg[k]), (update, k)
        # the batch mixes what it claims: seed 0 ends apart under each method, and mu moves only the weighted one
        assert len({float(x) for x in hf[-1]["oec_MJ"][0::4]}) == 4, update


MANY_LEARNERS = [  # (learners, levels, LAM, weights, update, whether the weighted lookup table is built)
    (("sbd", "exd", "rbd"), 5, "maximum", None, "executed", False),
    (("rbd", "sbd", "exd", "constant:0.1"), 9, "maximum", None, "executed", False),
    (("sbd", "exd", "rbd"), 21, "random", None, "literal", False),
    (("sbd", "exd", "rbd", "constant:0.2"), 7, "random", None, "executed", False),
    (("sbd", "exd", "rbd", "exd"), 7, "weighted", (0.4, 0.3, 0.2, 0.1), "executed", True),
    (("sbd", "exd", "rbd"), 13, "weighted", (0.5, 0.3, 0.2), "executed", False),  # (literal: tables overflow by episode 3)
    (("sbd", "exd", "rbd", "exd"), 21, "weighted", None, "executed", False),
    (("sbd", "exd"), 11, "weighted", None, "literal", False),
]


@pytest.mark.parametrize("learners, n_levels, lam, weights, update, table", MANY_LEARNERS,
                         ids=lambda v: "+".join(v) if isinstance(v, tuple) and isinstance(v[0], str) else None)
def test_fused_path_equals_general_pipeline_for_more_learners_and_without_the_weighted_table(
        five_minutes, monkeypatch, learners, n_levels, lam, weights, update, table):
    """3 and 4 learners, 5-21 levels, every LAM method, and the weighted method computed per step (the lookup table
    not built) as well as looked up; the greedy evaluation too (its general path never uses the table)."""
    import agents.lam
    from experiments.training import RunBatch
    from experiments.training import Trainer

    if lam == "weighted" and not table:
        monkeypatch.setattr(agents.lam, "MAX_TABLE_ENTRIES", 0)  # as if the table were too large to build
    cfg = TrainConfig(learners=learners, lam=lam, mu=0.7, weights=weights, n_levels=n_levels, episodes=3,
                      cycle=five_minutes, update=update)
    seeds = [0, 1, 2, 5]
    runs = {}
    for engine in ("fused", "general"):
        tr = Trainer(RunBatch.build([cfg] * len(seeds), seeds), engine=engine)
        assert tr.engine == engine and (tr.agent.lam_table is not None) == table
        runs[engine] = (tr, [tr.train_episode() for _ in range(3)])
    (tf, hf), (tg, hg) = runs["fused"], runs["general"]
    assert torch.equal(tf.learners.q, tg.learners.q)
    for ef, eg in zip(hf, hg):
        for k in ef:
            assert torch.equal(ef[k], eg[k]), k
    assert tf.evaluate_greedy() == tg.evaluate_greedy()
    assert not torch.equal(tf.learners.q[0], tf.learners.q[1])  # the seeds made different runs


def test_every_schedule_learns_on_tow1_over_25_seeds(capsys):
    """SPEC E1 shape: 125 episodes on tow1 from SoC 50 %, 25 seeds each, one batch of 75 runs."""
    configs, seeds = [], []
    for name in ("exd", "sbd", "rbd"):
        configs += [TrainConfig(learners=(name,), episodes=125, cycle="tow1", soc0=0.5)] * 25
        seeds += list(range(25))
    result = train(configs, seeds, progress=False)
    eff = result.history["energy_efficiency"]  # [125, 75]
    first, last = eff[:10].mean(0), eff[-10:].mean(0)
    for k, name in enumerate(("exd", "sbd", "rbd")):
        sel = slice(25 * k, 25 * (k + 1))
        print(f"{name}: first 10 {100 * float(first[sel].mean()):.2f} %, last 10 {100 * float(last[sel].mean()):.2f} %")
        assert float(last[sel].mean()) > float(first[sel].mean())
    greedy_oec = sum(g["oec_MJ"] for g in result.greedy) / len(result.greedy)
    print(f"greedy OEC {greedy_oec:.2f} MJ beside thermostat {result.thermostat['oec_MJ']:.2f} MJ")
    assert greedy_oec > 0 and result.thermostat["oec_MJ"] > 0


def test_train_prints_the_greedy_policy_beside_the_thermostat(capsys, tmp_path, short_cycle):
    assert main(["train", "--learner", "exd", "--episodes", "2", "--cycle", short_cycle, "--out",
                 str(tmp_path / "r"), "--quiet"]) == 0
    out = capsys.readouterr().out
    assert "greedy policy:  OEC" in out and "thermostat:     OEC" in out
    # the trained policy runs through the same simulate command
    assert main(["simulate", "--cycle", short_cycle, "--controller", f"policy:{tmp_path / 'r'}", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["oec_MJ"] > 0


def test_tensorboard_tags_read_back(tmp_path, short_cycle):
    from tbparse import SummaryReader

    cfg = TrainConfig(learners=("sbd", "exd"), lam="weighted", mu=0.9, episodes=3, cycle=short_cycle)
    train([cfg] * 3, [0, 1, 2], tmp_path / "tb_run", progress=False)
    df = SummaryReader(str(tmp_path / "tb_run" / "tb")).scalars
    tags = set(df["tag"])
    for tag in ("charts/energy_efficiency", "charts/energy_efficiency_std", "ems/oec_MJ", "ems/end_soc",
                "ems/fuel_L", "charts/SPS", "e2e/theta_0_sbd", "e2e/theta_1_exd"):
        assert tag in tags, tag
    theta = df[df["tag"] == "e2e/theta_1_exd"].sort_values("step")["value"].tolist()
    assert theta == pytest.approx([0.8, 0.64, 0.512], rel=1e-6)


def _wait_for_checkpoint(path, min_episodes=0, timeout_s=120):
    """Poll until ``path`` exists (and holds at least ``min_episodes`` episodes)."""
    deadline = time.time() + timeout_s
    while time.time() < deadline:
        if path.exists() and (min_episodes == 0 or torch.load(path, weights_only=True)["episodes_done"] >= min_episodes):
            return
        time.sleep(0.05)


def _train_cmd(out, cycle, episodes, backend):
    return [sys.executable, "-m", "experiments.cli", "train", "--learner", "sbd", "--learner", "exd", "--lam",
            "weighted", "--mu", "0.9", "--episodes", str(episodes), "--runs", "2", "--seed", "4", "--cycle", cycle,
            "--out", str(out), "--quiet", "--engine", backend]


def _reference_and_victim(tmp_path, cycle, episodes, stderr=subprocess.DEVNULL):
    """An uninterrupted fused run in ``ref``, and a general-pipeline run of the same batch started in ``victim``."""
    ref, victim = tmp_path / "ref", tmp_path / "victim"
    subprocess.run(_train_cmd(ref, cycle, episodes, "fused"), check=True, capture_output=True)
    proc = subprocess.Popen(_train_cmd(victim, cycle, episodes, "general"), stdout=subprocess.DEVNULL,
                            stderr=stderr, text=True)
    return ref, victim, proc


def _same_tables(ref, out) -> bool:
    return torch.equal(torch.load(ref / "policy.pt", weights_only=True)["groups"][0]["q"],
                       torch.load(out / "policy.pt", weights_only=True)["groups"][0]["q"])


def test_sigkill_then_resume_ends_with_the_same_q_tables(tmp_path, short_cycle):
    episodes = 8
    ref, killed, proc = _reference_and_victim(tmp_path, short_cycle, episodes)
    ckpt = killed / "checkpoint.pt"
    _wait_for_checkpoint(ckpt, min_episodes=2)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    done = torch.load(ckpt, weights_only=True)["episodes_done"]
    assert 2 <= done < episodes, "the run was not killed part-way"
    # without --resume the folder is refused; with it the run continues (the general pipeline resumed by the fused
    # kernel: both give the same numbers)
    again = subprocess.run(_train_cmd(killed, short_cycle, episodes, "fused"), capture_output=True, text=True)
    assert again.returncode == 2 and "--resume" in again.stderr
    subprocess.run(_train_cmd(killed, short_cycle, episodes, "fused") + ["--resume"], check=True, capture_output=True)
    assert _same_tables(ref, killed)
    ra = json.loads((ref / "result.json").read_text())
    rb = json.loads((killed / "result.json").read_text())
    assert ra["runs"] == rb["runs"]


def test_checkpoint_with_pickled_code_is_refused_and_never_runs(tmp_path, short_cycle, capsys):
    marker = tmp_path / "pwned"

    class Evil:
        def __reduce__(self):
            return (os.system, (f"touch {marker}",))

    out = tmp_path / "run"
    out.mkdir()
    torch.save({"format": "ems-train-checkpoint-v1", "payload": Evil()}, out / "checkpoint.pt")
    rc = main(["train", "--episodes", "2", "--cycle", short_cycle, "--out", str(out), "--resume", "--quiet"])
    err = capsys.readouterr().err
    assert rc == 2 and "refused to load" in err and err.count("\n") == 1
    assert not marker.exists()
    torch.save({"q": Evil()}, tmp_path / "policy.pt")
    assert main(["simulate", "--controller", f"policy:{tmp_path / 'policy.pt'}"]) == 2
    assert not marker.exists()


def test_bad_train_arguments_exit_2(capsys, short_cycle):
    for bad in (["--learner", "nope"], ["--episodes", "0"], ["--mu", "1.5", "--learner", "sbd", "--learner", "exd"],
                ["--lam", "weighted"], ["--learner", "sbd", "--learner", "exd", "--weights", "0.5", "0.6"],
                ["--cycle", "/no/such.csv"], ["--learner", "constant:3"]):
        assert main(["train", "--quiet", "--no-tensorboard", *bad]) == 2, bad
        err = capsys.readouterr().err
        assert err.startswith("error: ") and err.count("\n") == 1, err


def test_truncated_checkpoint_is_refused_in_one_line(tmp_path, short_cycle, capsys):
    out = tmp_path / "run"
    assert main(["train", "--episodes", "1", "--cycle", short_cycle, "--out", str(out), "--quiet"]) == 0
    data = (out / "checkpoint.pt").read_bytes()
    (out / "checkpoint.pt").write_bytes(data[: len(data) // 2])
    capsys.readouterr()
    rc = main(["train", "--episodes", "2", "--cycle", short_cycle, "--out", str(out), "--resume", "--quiet"])
    err = capsys.readouterr().err
    assert rc == 2 and "refused to load" in err and err.count("\n") == 1


def test_ctrl_c_finishes_the_episode_saves_and_resumes_to_the_same_tables(tmp_path, short_cycle):
    episodes = 6
    ref, out, proc = _reference_and_victim(tmp_path, short_cycle, episodes, stderr=subprocess.PIPE)
    ckpt = out / "checkpoint.pt"
    _wait_for_checkpoint(ckpt)
    time.sleep(0.3)  # somewhere inside the next episode
    proc.send_signal(signal.SIGINT)
    err = proc.communicate(timeout=120)[1]
    assert proc.returncode == 130, err
    done = torch.load(ckpt, weights_only=True)["episodes_done"]
    assert 1 <= done < episodes
    subprocess.run(_train_cmd(out, short_cycle, episodes, "fused") + ["--resume"], check=True, capture_output=True)
    assert _same_tables(ref, out)


@pytest.mark.skipif(shutil.which("g++") is None and shutil.which("c++") is None,
                    reason="torch.compile on the CPU needs a C++ compiler")
def test_compiled_general_pipeline_equals_the_fused_kernel(short_cycle):
    from experiments.training import RunBatch
    from experiments.training import Trainer

    cfg = TrainConfig(learners=("sbd", "exd"), lam="weighted", mu=0.9, episodes=2, cycle=short_cycle)
    trainers = {backend: Trainer(RunBatch.build([cfg] * 3, [0, 1, 2]), engine=backend)
                for backend in ("fused", "compiled")}
    hist = {backend: [tr.train_episode() for _ in range(2)] for backend, tr in trainers.items()}
    assert torch.equal(trainers["fused"].learners.q, trainers["compiled"].learners.q)
    for ef, ec in zip(hist["fused"], hist["compiled"]):
        for k in ef:
            assert torch.equal(ef[k], ec[k]), k


def test_summary_names_the_episodes_it_averages_and_the_speed_after_the_first(capsys, tmp_path, short_cycle):
    from experiments.training import summary_lines

    result = train([TrainConfig(learners=("exd",), episodes=5, cycle=short_cycle)] * 2, [0, 1], progress=False,
                   compare_thermostat=False)
    text = "\n".join(summary_lines(result))
    assert "first 5 episodes" in text and "last 5" in text and "10 episodes" not in text
    steady = result.env_steps_per_s_after_first
    assert steady is not None and f"{steady / 1e6:.2f} M after the first" in text
    assert 0 < result.first_episode_s < result.wall_s
    assert result.to_json()["env_steps_per_s_after_first"] == steady
    one = train([TrainConfig(learners=("exd",), episodes=1, cycle=short_cycle)], [0], progress=False,
                compare_thermostat=False, evaluate=False)
    assert one.env_steps_per_s_after_first is None and "first episode" in "\n".join(summary_lines(one))


def test_unknown_learner_says_what_is_expected_once(capsys):
    assert main(["train", "--learner", "foo", "--episodes", "1"]) == 2
    err = capsys.readouterr().err
    assert err.count("expected") == 1 and "unknown learner" in err and "dqn:SCHEDULE" in err
