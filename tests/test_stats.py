"""bac.report.stats: t distribution, tests, Holm's correction and AUROC against closed forms, tables
and brute-force numpy references."""

import math

import numpy as np
import pytest

from bac.report import stats


def test_t_quantile_matches_tables():
    # two-sided 95% critical values of Student's t (standard tables)
    for df, want in ((1, 12.706), (2, 4.303), (4, 2.776), (10, 2.228), (30, 2.042)):
        assert stats.t_quantile(0.975, df) == pytest.approx(want, abs=6e-4)
    assert stats.t_quantile(0.025, 4) == pytest.approx(-2.776, abs=6e-4)
    assert stats.t_quantile(0.975, 1e6) == pytest.approx(stats.Z95, abs=1e-4)


def test_t_cdf_closed_forms():
    for t in (-3.0, -0.7, 0.0, 0.4, 1.3, 9.0):
        assert stats.t_cdf(t, 1) == pytest.approx(0.5 + math.atan(t) / math.pi, abs=1e-12)
        assert stats.t_cdf(t, 2) == pytest.approx(0.5 + t / (2 * math.sqrt(2 + t * t)),
                                                  abs=1e-12)


def test_mean_ci95_t_over_seeds():
    x = np.array([3.0, 5.0, 4.0])
    mean, ci = stats.mean_ci95_t(x)
    assert mean == 4.0 and ci == pytest.approx(4.303 * 1.0 / math.sqrt(3), abs=1e-3)


def test_one_sided_p_and_welch():
    # t = mean / (sd / sqrt n) = 1 / (1 / sqrt 2) = sqrt 2 with 1 df: p = 1 - F_1(sqrt 2)
    x = np.array([1.0 - math.sqrt(0.5), 1.0 + math.sqrt(0.5)])
    want = 0.5 - math.atan(math.sqrt(2)) / math.pi
    assert stats.one_sided_p(x) == pytest.approx(want, abs=1e-9)
    # equal sizes and variances: Welch df = 2n - 2; t = 2 / sqrt(2/3 + 2/3)... by hand
    a, b = np.array([1.0, 2.0, 3.0]), np.array([3.0, 4.0, 5.0])
    diff, ci, p = stats.welch(a, b)
    se = math.sqrt(1 / 3 + 1 / 3)
    assert diff == -2.0 and ci == pytest.approx(2.776 * se, abs=1e-3)
    assert p == pytest.approx(2 * (1 - stats.t_cdf(2 / se, 4)))
    assert 0.05 < p < 0.1  # |t| = 2.449 with 4 df: between the 90% and 95% critical values


def test_holm_hand_computed():
    # sorted p: 0.005 <= .05/4, 0.01 <= .05/3, 0.03 > .05/2 -> stop: the first two rejected
    assert stats.holm([0.01, 0.04, 0.03, 0.005]) == [True, False, False, True]
    # 0.001 <= .0125, 0.011 <= .0167, 0.02 <= .025, 0.04 <= .05: all rejected
    assert stats.holm([0.04, 0.001, 0.02, 0.011]) == [True, True, True, True]
    # the smallest fails: nothing rejected, though 0.03 < 0.05 on its own
    assert stats.holm([0.03, 0.2]) == [False, False]


def test_auroc_against_brute_force_pairs():
    rng = np.random.default_rng(0)
    for pos, neg in ((rng.integers(0, 5, 60), rng.integers(0, 5, 45)),  # many ties
                     (rng.normal(0.5, 1, 30), rng.normal(0, 1, 70))):
        pos, neg = pos.astype(float), neg.astype(float)
        brute = np.mean([(p > n) + 0.5 * (p == n) for p in pos for n in neg])
        assert stats.auroc(pos, neg) == pytest.approx(brute, abs=1e-12)
    assert stats.auroc([1.0, 1.0], [1.0]) == 0.5
    assert stats.auroc([2.0, 3.0], [0.0, 1.0]) == 1.0 and stats.auroc([0.0], [1.0]) == 0.0


def test_mcnemar_exact_hand_computed():
    # b = 1, c = 6: 7 discordant pairs; P(X <= 1) = (1 + 7) / 2^7 = 1/16, two-sided 1/8
    assert stats.mcnemar_exact(1, 6) == pytest.approx(0.125, abs=1e-12)
    assert stats.mcnemar_exact(6, 1) == pytest.approx(0.125, abs=1e-12)
    # b = 0, c = 5: 2 * (1/2)^5 = 1/16
    assert stats.mcnemar_exact(0, 5) == pytest.approx(0.0625, abs=1e-12)
    # b = 2, c = 10: 2 * (1 + 12 + 66) / 4096 = 158 / 4096
    assert stats.mcnemar_exact(2, 10) == pytest.approx(158 / 4096, abs=1e-12)
    assert stats.mcnemar_exact(3, 3) == 1.0 and stats.mcnemar_exact(0, 0) == 1.0
    assert stats.binom_cdf(3, 10, 0.3) == pytest.approx(0.6496107184, abs=1e-9)

def test_paired_auroc_counts_each_pair_once():
    # hand-counted: differences +1, 0, -2, +3 -> (2 + 0.5) / 4; NaN pairs dropped
    assert stats.paired_auroc([2, 1, 0, 4, np.nan], [1, 1, 2, 1, 0]) == pytest.approx(0.625)
    assert stats.paired_auroc([1.0, 2.0], [1.0, 2.0]) == 0.5
    assert math.isnan(stats.paired_auroc([np.nan], [1.0]))
    with pytest.raises(ValueError, match="not paired"):
        stats.paired_auroc([1.0, 2.0], [1.0])
