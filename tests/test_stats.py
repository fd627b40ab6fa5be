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
