"""Statistics over seeds: mean, spread, 95 % confidence intervals, paired comparisons on common seeds and
seeds against one deterministic figure."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np
from scipy import stats as sps


@dataclass(frozen=True)
class Summary:
    """Mean, sample standard deviation and Student-t 95 % confidence interval of ``n`` values."""

    mean: float
    std: float
    ci_low: float
    ci_high: float
    n: int

    @property
    def half_width(self) -> float:
        return 0.5 * (self.ci_high - self.ci_low)

    def to_dict(self) -> dict:
        return asdict(self)


def summarize(values, confidence: float = 0.95) -> Summary:
    x = np.asarray(values, dtype=np.float64).ravel()
    n = x.size
    if n == 0:
        nan = float("nan")
        return Summary(nan, nan, nan, nan, 0)
    mean = float(x.mean())
    if n == 1:
        nan = float("nan")
        return Summary(mean, nan, nan, nan, 1)  # one value has no spread: no interval
    std = float(x.std(ddof=1))
    half = float(sps.t.ppf(0.5 + confidence / 2, n - 1)) * std / math.sqrt(n)
    return Summary(mean, std, mean - half, mean + half, n)


def band(curves, confidence: float = 0.95):
    """Per-episode mean and CI of ``[episodes, seeds]`` curves: three arrays ``(mean, low, high)``."""
    c = np.asarray(curves, dtype=np.float64)
    n = c.shape[1]
    mean = c.mean(1)
    if n < 2:
        return mean, mean, mean
    half = sps.t.ppf(0.5 + confidence / 2, n - 1) * c.std(1, ddof=1) / math.sqrt(n)
    return mean, mean - half, mean + half


@dataclass(frozen=True)
class Paired:
    """Paired comparison of method A against method B on the same seeds (difference ``A - B``)."""

    mean_diff: float
    ci_low: float
    ci_high: float
    p_value: float  # two-sided paired t-test
    p_wilcoxon: float  # two-sided Wilcoxon signed-rank test (no normality assumption)
    n: int

    def to_dict(self) -> dict:
        return asdict(self)


# [decision] differences within this fraction of the figures are ties: a float32 run and a float64 rule that take the
# same actions differ by up to 4e-8 of their charged OEC (E8's DQN against the adaptive ECMS), and the signed-rank
# test would otherwise rank that rounding as evidence; every figure the reports print is 100x coarser
TIE_RELATIVE = 1e-6


def paired(a, b, confidence: float = 0.95) -> Paired:
    """Mean difference ``a - b`` with its CI (from the differences as they are), the paired t-test and the signed-rank
    test (both on the differences with ties to rounding, :data:`TIE_RELATIVE`, set to zero)."""
    a = np.asarray(a, dtype=np.float64).ravel()
    b = np.asarray(b, dtype=np.float64).ravel()
    if a.shape != b.shape:
        raise ValueError("paired comparisons need the same seeds on both sides")
    diff = a - b
    s = summarize(diff, confidence)
    d = np.where(np.abs(diff) <= TIE_RELATIVE * np.maximum(np.abs(a), np.abs(b)), 0.0, diff)
    if d.size < 2:
        nan = float("nan")
        return Paired(s.mean, s.ci_low, s.ci_high, nan, nan, int(d.size))
    if np.all(d == d[0]):
        # identical differences: the t statistic is undefined; the exact sign test still bounds the evidence
        p_exact = 1.0 if d[0] == 0 else min(1.0, 2.0 * 0.5 ** d.size)
        return Paired(s.mean, s.ci_low, s.ci_high, float("nan"), p_exact, int(d.size))
    p_t = float(sps.ttest_1samp(d, 0.0).pvalue)
    try:
        p_w = float(sps.wilcoxon(d).pvalue)
    except ValueError:
        p_w = float("nan")
    return Paired(s.mean, s.ci_low, s.ci_high, p_t, p_w, int(d.size))


def against_reference(values, reference: float, confidence: float = 0.95) -> Paired:
    """Seeds of a learner against a deterministic controller's one figure on the same cell (``values - reference``):
    a one-sample test of the differences, which is :func:`paired` with the reference on every seed (the t-test
    is then Student's one-sample test, the Wilcoxon test the signed-rank test of the differences about zero)."""
    a = np.asarray(values, dtype=np.float64).ravel()
    if not np.isfinite(reference):
        raise ValueError(f"the reference must be a finite number, got {reference!r}")
    return paired(a, np.full_like(a, float(reference)), confidence)
