"""``ems bench --json`` prints every figure the README quotes (the figures themselves are not asserted), and the C
reference it times the fused kernel against runs the kernel's step: the same numbers from the same inputs."""

import json
import math

import numpy as np
import pytest

from agents import fused
from experiments.cli import main
from experiments.speed import bench
from experiments.training import RunBatch, Trainer, TrainConfig


def test_bench_json_has_every_path_and_figure(capsys, monkeypatch):
    # 200 env steps per run and timed DQN episode, not 1000: the DQN figures are timed at 1, 32 and 256 runs
    # whatever --runs says, and at 1000 steps they took two thirds of this test
    monkeypatch.setattr(bench, "DQN_STEPS", 200)
    assert main(["bench", "--json", "--runs", "1", "2", "--repeats", "1", "--no-weight-study"]) == 0
    res = json.loads(capsys.readouterr().out)
    rates = res["env_steps_per_s"]
    assert set(rates) >= {"naive_loop", "general_eager", "general_compiled", "fused", "dqn", "c_reference"}
    for path in ("general_eager", "fused"):
        assert set(rates[path]) == {"1", "2"} and all(v > 0 for v in rates[path].values())
    assert rates["naive_loop"]["1"] > 0 and rates["naive_python"]["1"] > 0
    assert set(rates["dqn"]) == set(rates["dqn_general"]) == {"1", "32", "256"}
    assert res["dqn_batch_speedup"]["32"] > 1 and set(res["dqn_fused_vs_general"]) == {"1", "32", "256"}
    # the DQN kernel against the BLAS yardstick of its minibatch products, timed in the same run
    assert set(res["dqn_vs_blas_reference"]) == set(rates["dqn_blas_reference"]) == {"1", "32", "256"}
    assert all(math.isfinite(v) and v > 0 for v in res["dqn_vs_blas_reference"].values())
    assert all(v > 0 for v in rates["dqn_blas_reference"].values())
    assert res["ratio_vs_naive"]["fused"]["1"] > 1
    assert res["decision_latency_us"] > 0
    c = res["c_reference"]
    if res["fused_vs_c_reference"] is None:  # no C compiler here: skipped, with the reason
        assert c["note"] and set(rates["c_reference"].values()) == {None}
    else:
        assert c["note"] is None and c["build"].split()[0] and c["threads"] >= 1
        assert set(res["fused_vs_c_reference"]) == {"1", "2"}
        assert all(math.isfinite(v) and v > 0 for v in res["fused_vs_c_reference"].values())
        assert all(v > 0 for v in rates["c_reference"].values())
        assert c["agrees_with_kernel"] == {"1": True, "2": True}


def test_bench_without_a_compiler_reports_null_and_why(capsys, monkeypatch):
    monkeypatch.setenv("CC", "no-such-compiler-here")
    assert main(["bench", "--json", "--runs", "1", "--repeats", "1", "--no-weight-study", "--no-dqn"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert res["fused_vs_c_reference"] is None and res["env_steps_per_s"]["c_reference"] == {"1": None}
    assert "no C compiler" in res["c_reference"]["note"]
    assert res["env_steps_per_s"]["fused"]["1"] > 0  # the kernel is still timed


def _reference():
    mod, why = bench.c_reference_status()
    if mod is None:
        pytest.skip(f"C reference unavailable: {why}")
    return mod


def _batch(n_runs=4, n_episodes=2, **fields):
    cfg = TrainConfig(**fields)
    tr = Trainer(RunBatch.build([cfg] * n_runs, list(range(n_runs))), engine="fused")
    return tr.kernel_batch(1, n_episodes)


CONFIGS = {
    "weighted (the bench's)": dict(learners=("sbd", "exd"), lam="weighted", mu=0.9),
    "maximum, literal update": dict(learners=("sbd", "exd"), lam="maximum", update="literal"),
    "random of three, priced reward, deviation and time bins": dict(
        learners=("sbd", "exd", "rbd"), lam="random", reward="equivalent-fuel", gamma=0.0, soc_feature="deviation",
        time_bins=4),
    "one learner": dict(learners=("exd",)),
    "priced on the budget reference": dict(learners=("exd",), reward="equivalent-fuel", gamma=0.0,
                                           soc_feature="deviation", soc_reference="budget", budget_share=0.4),
}


@pytest.mark.parametrize("name", list(CONFIGS))
def test_c_reference_learns_as_the_kernel_bit_for_bit(name):
    mod = _reference()
    b = _batch(**CONFIGS[name])
    ref = mod.CReference(b)
    other = mod.CReference(b._replace(seeds=b.seeds + 100))  # other seeds: other draws, so other tables
    c_sums, c_soc, c_reward, c_bad = ref.run()
    other.run()
    k_sums, k_soc, k_reward = fused.run_episodes(b)  # in place on b.q, from the same tables the copies started at
    assert (c_bad == -1).all()
    np.testing.assert_array_equal(ref.q, b.q)
    np.testing.assert_array_equal(c_sums, k_sums.numpy())
    np.testing.assert_array_equal(c_soc, k_soc.numpy())
    np.testing.assert_array_equal(c_reward, k_reward.numpy())
    assert (b.q != 0).mean() > 0.05 and not np.array_equal(other.q, b.q)


def test_c_reference_physics_agrees_with_the_kernel_on_fixed_actions():
    """No exploration, no learning, zero tables: every step proposes EGU off and the SoC guard takes over below
    28 %, the same action sequence in both; the physics' sums and end SoC then agree to float rounding."""
    mod = _reference()
    b = _batch(n_runs=2, n_episodes=1, learners=("sbd", "exd"), lam="weighted", mu=0.9)
    ref = mod.CReference(b)
    c_sums, c_soc, _, _ = ref.run(explore=False, learn=False)
    k_sums, k_soc, _ = fused.run_episodes(b, explore=False, learn=False)
    np.testing.assert_allclose(c_sums, k_sums.numpy(), rtol=1e-6)
    np.testing.assert_allclose(c_soc, k_soc.numpy(), rtol=1e-6)
    guard_steps = c_sums[0, :, 7]  # ems.metrics.METRIC_SUMS: steps under the SoC guard
    assert (guard_steps > 0).all() and (guard_steps < b.demand_kw.shape[0]).all()  # both branches ran
    assert np.all((c_soc > 0.2) & (c_soc < 0.5)) and (ref.q == 0).all()


def test_c_reference_refuses_a_changed_constants_layout(monkeypatch):
    mod = _reference()
    from ems import physics_scalar

    monkeypatch.setattr(physics_scalar, "K_DT_S", physics_scalar.K_DT_S + 1)
    with pytest.raises(mod.Unavailable, match="changed layout"):
        mod.check_layouts()
