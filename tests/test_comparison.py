"""experiments.analysis.comparison: notebook 03's figures, paired tests and conclusion, on hand-made per-seed
results."""

import json
from dataclasses import replace
from types import SimpleNamespace

import numpy as np
import pytest
import torch
from scipy import stats as sps

from experiments.analysis.comparison import (RECORD_MIME, YARDSTICK, Comparison, MethodRuns, conclusion_markdown,
                                    table_markdown)

DP_MJ = 200.0
NEURAL = {"DQN", "SBD+DQN mu=0.9"}


def _curve(episodes: int, seeds: int, end: float = 0.5) -> np.ndarray:
    """Training efficiency rising linearly from 0.3 to ``end`` in every seed, as float32 like the trainer's."""
    return np.repeat(np.linspace(0.3, end, episodes)[:, None], seeds, 1).astype(np.float32)


def _comparison(pct_dp: dict, episodes: int = 6, wall_s=None, thermostat_pct: float = 110.0) -> Comparison:
    """Every method with the given greedy OEC per seed (in % of DP), the same training curve and wall time 1 s."""
    wall_s = wall_s or {}
    methods = {}
    for name, pct in pct_dp.items():
        pct = np.asarray(pct, dtype=np.float64)
        methods[name] = MethodRuns(_curve(episodes, pct.size), pct * DP_MJ / 100, np.full(pct.size, 0.3),
                                   wall_s.get(name, 1.0), name in NEURAL)
    return Comparison(methods, DP_MJ, thermostat_pct * DP_MJ / 100, 0.29, 0.45, 3600, 0.5)


NOISE = [0.3, -0.2, 0.1, -0.4, 0.2]  # per-seed noise around a method's mean, in points of DP


def _methods(exd: float, dqn: float, dqn_noise=NOISE) -> dict:
    """The notebook's six methods; EXD and DQN at the given means, the others far from DP."""
    return {YARDSTICK: [104 + n for n in NOISE], "EXD 20 bins": [103 - n for n in NOISE],
            "EXD": [exd + n for n in NOISE], "SBD+EXD mu=0.9": [106 + n for n in NOISE[::-1]],
            "DQN": [dqn + n for n in dqn_noise], "SBD+DQN mu=0.9": [108 + n for n in NOISE]}


def test_paired_p_value_and_difference_are_scipys():
    c = _comparison(_methods(exd=101.0, dqn=101.5, dqn_noise=[0.9, -0.5, 0.4, 0.0, -0.1]))
    verdict = c.compare("DQN", "EXD")
    dqn, exd = c.summary("DQN").pct_dp, c.summary("EXD").pct_dp
    expected = sps.ttest_rel(dqn, exd)
    assert verdict.test.p_value == pytest.approx(expected.pvalue, rel=1e-12)
    assert verdict.test.mean_diff == pytest.approx(float(np.mean(dqn - exd)), abs=1e-12)
    assert verdict.text == (f"DQN is {abs(np.mean(dqn - exd)):.2f} percentage points of DP above EXD "
                            f"(p = {expected.pvalue:.2g}, paired over seeds)")
    assert "below DQN" in c.compare("EXD", "DQN").text


def test_level_when_the_difference_is_noise():
    c = _comparison(_methods(exd=101.0, dqn=101.05, dqn_noise=[0.9, -0.5, 0.4, -0.6, -0.1]))
    assert not c.compare("DQN", "EXD").significant
    assert "the best tabular and the best DQN-based learner end level within the noise" in conclusion_markdown(c)


@pytest.mark.parametrize("exd, dqn, better", [(101.0, 102.0, "tabular"), (102.0, 101.0, "DQN-based")])
def test_better_when_one_kind_is_significantly_nearer_dp(exd, dqn, better):
    c = _comparison(_methods(exd=exd, dqn=dqn, dqn_noise=[0.35, -0.2, 0.05, -0.4, 0.25]))
    text = conclusion_markdown(c)
    assert c.compare("DQN", "EXD").test.p_value < 0.05
    assert f"On this budget the {better} learners end closer to the optimum:" in text
    assert "level within the noise" not in text


def test_best_of_each_kind_skips_the_yardstick():
    methods = _methods(exd=101.0, dqn=101.5)
    methods[YARDSTICK] = [99 + n for n in NOISE]  # nearest DP of all, yet only a yardstick
    methods["SBD+DQN mu=0.9"] = [100 + n for n in NOISE]  # the best neural method
    c = _comparison(methods)
    assert (c.best(neural=False), c.best(neural=True)) == ("EXD", "SBD+DQN mu=0.9")
    best = "of the best of each kind, SBD+DQN mu=0.9 is 1.00 percentage points of DP below EXD"
    assert best in conclusion_markdown(c)


def test_conclusion_states_the_run():
    c = _comparison(_methods(exd=101.0, dqn=101.5), wall_s={"DQN": 700.0, "EXD": 0.25})
    text = conclusion_markdown(c)
    assert text.startswith("**Conclusion (5 seeds x 6 episodes of 3600 steps, from SoC 50 %, priced reward).**")
    assert "Training the DQN took 700.0 s against 0.25 s for EXD\n(2800 x; engines not recorded)." in text
    engines = {n: replace(m, engine="fused" if n in ("EXD", "DQN") else "general") for n, m in c.methods.items()}
    text = conclusion_markdown(replace(c, methods=engines))
    assert "(2800 x; both in a fused Numba kernel)." in text
    assert Comparison.from_dict(replace(c, methods=engines).to_dict()).methods["DQN"].engine == "fused"
    assert "(200.0 MJ): EXD paper reward 104.00 %, EXD 20 bins 103.00 %, EXD 101.00 %" in text
    assert "the thermostat is at 110.00 %, and the DQN alone beats it." in text
    assert "their training curves differ by at most\n0.00 percentage points" in text
    # linear 0.3 .. 0.5 over 6 episodes: final (mean of the last five) 0.42, reached 95 % of it at episode 4
    assert "Env steps per run to reach 95 % of the final training efficiency: EXD paper reward 14.4 k," in text


def test_summary_of_hand_made_curves():
    eff = np.array([[0.40, 0.30], [0.50, 0.48], [0.60, 0.50], [0.60, 0.50], [0.60, 0.50], [0.60, 0.50]],
                   dtype=np.float32)
    run = MethodRuns(eff, np.array([210.0, 230.0]), np.array([0.28, 0.32]), 3.0)
    c = Comparison({"only": run}, DP_MJ, 220.0, 0.29, 0.45, 100, 0.5)
    s = c.summary("only")
    assert s.first == pytest.approx(35.0, abs=1e-4)
    # final: mean of the last five episodes, 0.58 and 0.496; 95 % of that first reached at episodes 3 and 2
    assert s.final.mean == pytest.approx(53.8, abs=1e-4)
    assert s.steps95.mean == pytest.approx(250.0)
    np.testing.assert_allclose(s.pct_dp, [105.0, 115.0])
    assert s.end_soc == pytest.approx(0.30)
    assert s.pct_dp_summary.ci_high - s.pct_dp_summary.ci_low == pytest.approx(
        2 * sps.t.ppf(0.975, 1) * np.std([105.0, 115.0], ddof=1) / np.sqrt(2))


@pytest.mark.parametrize("dqn, verdict",
                         [(101.0, "beats it"), (110.0, "is level with it"), (120.0, "is worse than it")])
def test_dqn_against_the_thermostat(dqn, verdict):
    c = _comparison(_methods(exd=101.0, dqn=dqn), thermostat_pct=110.0)
    assert f"and the DQN alone {verdict}." in conclusion_markdown(c)


def test_one_seed_has_no_t_test():
    c = _comparison({n: v[:1] for n, v in _methods(exd=101.0, dqn=102.0).items()})
    assert "(too few seeds for a t-test, paired over seeds)" in c.compare("DQN", "EXD").text
    assert "level within the noise" in conclusion_markdown(c)


def test_constant_difference_is_not_called_too_few_seeds():
    c = _comparison(_methods(exd=101.0, dqn=101.5, dqn_noise=NOISE))  # DQN = EXD + 0.5 on every seed
    text = c.compare("DQN", "EXD").text
    assert "too few seeds" not in text and "every seed differs by the same" in text


def test_record_round_trips_through_json():
    c = _comparison(_methods(exd=101.0, dqn=101.5), wall_s={"DQN": 703.5, "EXD": 0.26})
    bundle = c.mimebundle()
    assert set(bundle) == {"text/plain", RECORD_MIME}
    back = Comparison.from_dict(json.loads(json.dumps(bundle[RECORD_MIME], sort_keys=True)))  # as .ipynb files
    assert list(back.methods) == list(c.methods)
    assert back.methods["EXD"].efficiency.dtype == np.float32
    assert np.array_equal(back.methods["EXD"].efficiency, c.methods["EXD"].efficiency)
    assert conclusion_markdown(back) == conclusion_markdown(c)
    assert table_markdown(back) == table_markdown(c)


def test_table_has_a_row_per_method_and_the_thermostat():
    c = _comparison(_methods(exd=101.0, dqn=101.5))
    lines = table_markdown(c).splitlines()
    assert len(lines) == 2 + 6 + 1
    assert lines[4].startswith("| EXD | 30.00 | 42.00 | 101.00 | ")
    assert lines[-1] == "| thermostat | | | 110.00 | | 29.00 | | |"


def test_from_results_reads_training_results():
    history = torch.tensor(_curve(4, 3))
    result = SimpleNamespace(history={"energy_efficiency": history}, wall_s=2.5, engine="fused",
                             greedy=[{"oec_MJ": 210.0 + i, "end_soc": 0.3} for i in range(3)])
    c = Comparison.from_results({"EXD": result, "DQN": result}, {"DQN"}, DP_MJ,
                                {"oec_MJ": 230.0, "end_soc": 0.29, "energy_efficiency": 0.4}, 3600, 0.5)
    assert (c.seeds, c.episodes) == (3, 4)
    assert c.methods["DQN"].neural and not c.methods["EXD"].neural
    np.testing.assert_array_equal(c.methods["EXD"].greedy_oec_MJ, [210.0, 211.0, 212.0])
    assert c.methods["DQN"].engine == "fused"  # the conclusion names the engine that trained each side
    with pytest.raises(ValueError, match="greedy"):
        Comparison.from_results({"EXD": SimpleNamespace(history={}, wall_s=1.0, greedy=[], engine="fused")}, set(), DP_MJ,
                                {"oec_MJ": 1.0, "end_soc": 0.3, "energy_efficiency": 0.4}, 10, 0.5)


def test_inconsistent_inputs_are_refused():
    with pytest.raises(ValueError, match="seeds"):
        MethodRuns(_curve(3, 2), np.ones(3), np.ones(3), 1.0)
    with pytest.raises(ValueError, match="same episodes and seeds"):
        Comparison({"a": MethodRuns(_curve(3, 2), np.ones(2), np.ones(2), 1.0),
                    "b": MethodRuns(_curve(4, 2), np.ones(2), np.ones(2), 1.0)}, DP_MJ, 1.0, 0.3, 0.4, 10, 0.5)
    with pytest.raises(ValueError, match="needs the methods"):
        conclusion_markdown(_comparison({"EXD": [101.0, 102.0], "DQN": [101.0, 103.0]}))
