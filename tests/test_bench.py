"""``ems bench --json`` prints every figure the README quotes (the figures themselves are not asserted)."""

import json

from experiments.cli import main


def test_bench_json_has_every_path_and_figure(capsys):
    assert main(["bench", "--json", "--runs", "1", "2", "--repeats", "1", "--no-weight-study"]) == 0
    res = json.loads(capsys.readouterr().out)
    rates = res["env_steps_per_s"]
    assert set(rates) >= {"naive_loop", "general_eager", "general_compiled", "fused", "dqn"}
    for path in ("general_eager", "fused"):
        assert set(rates[path]) == {"1", "2"} and all(v > 0 for v in rates[path].values())
    assert rates["naive_loop"]["1"] > 0 and rates["naive_python"]["1"] > 0
    assert set(rates["dqn"]) == {"1", "32"} and res["dqn_batch_speedup"]["32"] > 1
    assert res["ratio_vs_naive"]["fused"]["1"] > 1
    assert res["decision_latency_us"] > 0
