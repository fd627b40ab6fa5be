"""experiments.analysis.stats: the summaries and tests that every study's CI and p-value comes from."""

import numpy as np
import pytest
from scipy import stats as sps

from experiments.analysis.stats import against_reference, paired, summarize


def test_summary_interval_is_students():
    x = np.array([1.0, 2.0, 4.0, 7.0])
    s = summarize(x)
    half = sps.t.ppf(0.975, 3) * x.std(ddof=1) / 2.0
    assert s.mean == pytest.approx(3.5) and s.n == 4
    assert (s.ci_low, s.ci_high) == pytest.approx((3.5 - half, 3.5 + half))


def test_against_reference_is_the_one_sample_test():
    rng = np.random.default_rng(3)
    x = 100.4 + 0.2 * rng.standard_normal(25)
    r = against_reference(x, 100.5)
    assert r.n == 25
    assert r.mean_diff == pytest.approx(x.mean() - 100.5)
    assert r.p_value == pytest.approx(sps.ttest_1samp(x, 100.5).pvalue)
    assert r.p_wilcoxon == pytest.approx(sps.wilcoxon(x - 100.5).pvalue)
    assert r.ci_low < r.mean_diff < r.ci_high


def test_against_reference_tells_below_from_level():
    x = np.linspace(99.0, 99.5, 25)
    below = against_reference(x, 100.0)
    assert below.ci_high < 0 and below.p_value < 1e-10
    level = against_reference(x, float(x.mean()))
    assert level.mean_diff == pytest.approx(0.0, abs=1e-12) and level.p_value > 0.99


def test_against_reference_identical_seeds_fall_back_on_the_sign_test():
    r = against_reference(np.full(25, 100.2), 100.5)
    assert np.isnan(r.p_value) and r.p_wilcoxon == pytest.approx(2 * 0.5**25)
    assert paired(np.full(3, 1.0), np.full(3, 1.0)).p_wilcoxon == 1.0


def test_against_reference_refuses_a_missing_reference():
    with pytest.raises(ValueError, match="finite"):
        against_reference([1.0, 2.0], float("nan"))


def test_differences_of_float_rounding_are_ties_not_evidence():
    """A float32 learner that acts as a float64 rule does differs from it by ~4e-8 of the figure (E8's DQN against
    the adaptive ECMS on US06): those seeds are ties, so 20 of them beside 5 real differences do not make a test
    significant, and 25 of them are a tie throughout."""
    ref = 8.9
    rounding = ref * (1 + np.linspace(1e-8, 4e-8, 20))  # the float32 runs read a hair high
    x = np.concatenate([rounding, ref + np.array([1.9, 0.18, 0.03, 0.87, 0.3])])
    raw = sps.wilcoxon(x - ref).pvalue  # what the signed-rank test reads without the ties
    r = against_reference(x, ref)
    assert raw < 1e-3 < 0.01 < r.p_wilcoxon
    assert r.p_wilcoxon == pytest.approx(sps.wilcoxon(np.r_[np.zeros(20), x[20:] - ref]).pvalue)
    assert r.p_value == pytest.approx(sps.ttest_1samp(np.r_[np.zeros(20), x[20:] - ref], 0.0).pvalue)
    assert r.mean_diff == pytest.approx(float(np.mean(x - ref)))  # the interval keeps the differences as they are
    tie = against_reference(rounding, ref)
    assert np.isnan(tie.p_value) and tie.p_wilcoxon == 1.0
