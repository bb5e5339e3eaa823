"""bac.report.stats at its edges and over grids, against scipy (issue 42's mutation check): the
empty, single and zero-spread samples every caller can hand it, the boundaries of Holm's
step-down and of the t quantile's domain, and probabilities that never exceed 1."""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
from scipy import stats as sps

from bac.report import stats


@pytest.mark.parametrize("ci", [stats.mean_ci95, stats.mean_ci95_t])
def test_mean_ci_of_empty_single_and_pair(ci):
    mean, half = ci(np.array([]))
    assert math.isnan(mean) and math.isnan(half)
    assert ci(np.array([3.5])) == (3.5, 0.0)
    x = np.array([1.0, 4.0])  # two samples: the CI is already a number
    q = stats.Z95 if ci is stats.mean_ci95 else sps.t.ppf(0.975, 1)
    assert ci(x) == pytest.approx((2.5, q * np.std(x, ddof=1) / np.sqrt(2)), rel=1e-9)
    assert ci([1, 4]) == pytest.approx(ci(x))  # integers are samples too


def test_moving_average_windows():
    x = np.array([1.0, 3.0, 2.0, 6.0])
    np.testing.assert_array_equal(stats.moving_average(x, 1), x)
    np.testing.assert_allclose(stats.moving_average(x, 2), [1.0, 2.0, 2.5, 4.0])
    np.testing.assert_allclose(stats.moving_average(x, 9), np.cumsum(x) / np.arange(1, 5))
    with pytest.raises(ValueError, match="window must be >= 1, got 0"):
        stats.moving_average(x, 0)


def test_snr_db_ends_and_values():
    assert stats.snr_db(2.0, 0.0) == math.inf
    assert stats.snr_db(0.5, 0.5) == 0.0  # sums below 1 are sums like any other
    assert stats.snr_db(5.0, 0.5) == pytest.approx(10.0)
    assert stats.snr_db(0.5, 5.0) == pytest.approx(-10.0)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no log of 0 behind the -inf
        assert stats.snr_db(0.0, 1.0) == -math.inf


def test_normal_sf_and_t_cdf_against_scipy():
    for z in (-2.0, -0.5, 0.0, 0.7, 1.96, 4.0):
        assert stats.normal_sf(z) == pytest.approx(sps.norm.sf(z), rel=1e-12, abs=1e-15)
    for df in (1.0, 2.5, 9.0):
        assert stats.t_cdf(math.inf, df) == 1.0 and stats.t_cdf(-math.inf, df) == 0.0
        assert stats.t_cdf(0.0, df) == pytest.approx(0.5, abs=1e-15)


def test_one_sided_p_small_and_flat_samples():
    assert math.isnan(stats.one_sided_p(np.array([2.0])))
    assert math.isnan(stats.one_sided_p(np.array([])))
    assert stats.one_sided_p(np.array([0.5, 0.5])) == 0.0  # no spread, positive mean
    assert stats.one_sided_p(np.array([0.0, 0.0])) == 1.0  # zero mean is not > 0
    assert stats.one_sided_p(np.array([-1.0, -1.0])) == 1.0
    x = np.array([0.2, 0.9, -0.1, 0.6])
    z = x.mean() / (x.std(ddof=1) / 2)
    assert stats.one_sided_p(x, t_dist=False) == pytest.approx(sps.norm.sf(z), rel=1e-12)
    assert stats.one_sided_p(x) == pytest.approx(sps.t.sf(z, 3), rel=1e-9)


def test_paired_normal_and_welch_without_spread():
    assert stats.paired_normal(np.zeros(4)) == (0.0, 0.0, 1.0)
    assert stats.paired_normal(np.ones(4)) == (1.0, 0.0, 0.0)
    assert stats.paired_normal(np.full(3, 2.0)) == (2.0, 0.0, 0.0)
    x = np.array([0.5, -0.2, 1.1, 0.3, 0.9])
    se = sps.sem(x)
    mean, ci, p = stats.paired_normal(x)
    assert ci == pytest.approx(sps.norm.ppf(0.975) * se, rel=1e-9)
    assert p == pytest.approx(2 * sps.norm.sf(x.mean() / se), rel=1e-9)
    assert stats.welch([1.0, 1.0], [1.0, 1.0, 1.0]) == (0.0, 0.0, 1.0)
    assert stats.welch([2.0, 2.0], [1.0, 1.0]) == (1.0, 0.0, 0.0)
    assert stats.welch([3, 1, 2], [5, 4]) == pytest.approx(stats.welch([3.0, 1.0, 2.0],
                                                                       [5.0, 4.0]))


def test_holm_boundaries_and_nan():
    # a p-value exactly at its threshold is rejected (p <= alpha / (m - k))
    assert stats.holm([0.025, 0.05]) == [True, True]
    assert stats.holm([0.05]) == [True]
    # NaN (no test possible) counts as p = 1: never rejected, and it stops nobody
    assert stats.holm([math.nan, 0.01]) == [False, True]
    assert stats.holm([0.001, math.nan, 0.02]) == [True, False, True]
    assert stats.holm([]) == []


def test_t_quantile_domain_and_small_quantiles():
    for q in (0.0, 1.0, 1.5, -0.1):
        with pytest.raises(ValueError, match=rf"quantile must be in \(0, 1\), got {q}$"):
            stats.t_quantile(q, 3.0)
    for df in (2.0, 5.0, 30.0):
        assert stats.t_quantile(0.5, df) == pytest.approx(0.0, abs=1e-12)
        for q in (0.52, 0.6, 0.75, 0.999):  # quantiles below and above the first bracket's 1
            assert stats.t_quantile(q, df) == pytest.approx(sps.t.ppf(q, df), abs=1e-9)


def test_betainc_edges_and_both_branches():
    for a, b in ((0.5, 0.5), (3.0, 0.5), (0.5, 12.0)):
        assert stats.betainc(a, b, 0.0) == 0.0 and stats.betainc(a, b, -0.1) == 0.0
        assert stats.betainc(a, b, 1.0) == 1.0
        for x in np.linspace(0.02, 0.98, 25):  # both sides of the (a + 1) / (a + b + 2) switch
            assert stats.betainc(a, b, x) == pytest.approx(sps.beta.cdf(x, a, b), abs=1e-11)


def test_binomial_never_above_one_and_its_ends():
    assert stats.binom_cdf(-1, 5) == 0.0
    assert stats.binom_cdf(5, 5) == 1.0 and stats.binom_cdf(9, 5) == 1.0
    # k = n is 1 by definition, not a sum of terms that rounds to 1 - 1e-16
    assert stats.binom_cdf(2, 2) == 1.0 and stats.binom_cdf(7, 7, 0.3) == 1.0
    # near k = n the summed terms round above 1 (1 + 2.5e-14 here): clipped to a probability
    for k in (54, 55, 56):
        assert stats.binom_cdf(k, 57, 0.5) <= 1.0
        assert stats.binom_cdf(k, 57, 0.5) == pytest.approx(sps.binom.cdf(k, 57, 0.5))
    assert stats.mcnemar_exact(1, 0) == 1.0 and stats.mcnemar_exact(0, 1) == 1.0


def test_auroc_with_an_empty_side():
    assert math.isnan(stats.auroc([], [1.0, 2.0]))
    assert math.isnan(stats.auroc([1.0], []))
    assert math.isnan(stats.paired_auroc([math.nan], [math.nan]))
    assert stats.auroc([1, 3], [2]) == 0.5  # integer scores


def test_float32_samples_are_summed_in_float64():
    """The sweep's numbers arrive as float32; summed in float32, 1e8 + 1 - 1e8 is 0."""
    x = np.array([1e8, 1.0, -1e8], np.float32)
    y = np.array([1e8, 3.0, -1e8, 2.0], np.float32)
    x64, y64 = x.astype(np.float64), y.astype(np.float64)
    assert stats.mean_ci95(x)[0] == pytest.approx(1 / 3)
    assert stats.mean_ci95_t(x)[0] == pytest.approx(1 / 3)
    assert stats.mean_ci95_t(x)[1] == pytest.approx(stats.mean_ci95_t(x64)[1], rel=1e-12)
    d = np.array([10000.1, 10000.3, 10000.2, 10000.45], np.float32) - np.float32(10000.0)
    assert stats.one_sided_p(d) == pytest.approx(stats.one_sided_p(d.astype(np.float64)),
                                                 rel=1e-12)  # float32 sums: 5e-8 off
    assert stats.welch(x, y64) == pytest.approx(stats.welch(x64, y64), rel=1e-12)
    assert stats.welch(x64, y) == pytest.approx(stats.welch(x64, y64), rel=1e-12)
    assert stats.welch(x, y)[0] == pytest.approx(np.mean(x64) - np.mean(y64))
    np.testing.assert_allclose(stats.moving_average(x, 2), [1e8, 5e7 + 0.5, -5e7 + 0.5])
