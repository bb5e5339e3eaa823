"""Small host-side statistics for evaluation (numpy): confidence intervals and reward curves."""

import math

import numpy as np

# Two-sided 95% quantile of the standard normal; CIs use the normal approximation.
Z95 = 1.959963984540054


def mean_ci95(x: np.ndarray) -> tuple[float, float]:
    """Mean of x [n] and the half-width of its 95% CI, Z95 * std(ddof=1) / sqrt(n).

    Normal approximation (fine for the ~200 episodes of a level); half-width 0 when n < 2.
    """
    x = np.asarray(x, np.float64)
    if x.size == 0:
        return float("nan"), float("nan")
    if x.size < 2:
        return float(x.mean()), 0.0
    return float(x.mean()), float(Z95 * x.std(ddof=1) / np.sqrt(x.size))


def moving_average(x: np.ndarray, window: int) -> np.ndarray:
    """Trailing moving average of x [n]: y_i = mean(x[max(0, i-window+1) : i+1]); same length."""
    if window < 1:
        raise ValueError(f"moving-average window must be >= 1, got {window}")
    c = np.cumsum(np.concatenate([[0.0], np.asarray(x, np.float64)]))
    i = np.arange(1, c.size)
    lo = np.maximum(0, i - window)
    return (c[i] - c[lo]) / (i - lo)


def snr_db(signal_sq: float, noise_sq: float) -> float:
    """10 log10(signal_sq / noise_sq) from sums of squares; +inf for zero noise."""
    if noise_sq <= 0.0:
        return float("inf")
    if signal_sq <= 0.0:
        return float("-inf")
    return float(10.0 * np.log10(signal_sq / noise_sq))


# --------------------------------------------------------------------------------------------
# Student t, one- and two-sided tests, Holm's step-down correction, AUROC (numpy/math only:
# scipy is not a dependency).


def _betacf(a: float, b: float, x: float) -> float:
    """Continued fraction of the regularised incomplete beta (modified Lentz, converges for
    x < (a + 1) / (a + b + 2))."""
    tiny, eps = 1e-300, 1e-15
    c, d = 1.0, 1.0 - (a + b) * x / (a + 1.0)
    d = 1.0 / (d if abs(d) > tiny else tiny)
    h = d
    for m in range(1, 500):
        for num in (m * (b - m) * x / ((a + 2 * m - 1) * (a + 2 * m)),
                    -(a + m) * (a + b + m) * x / ((a + 2 * m) * (a + 2 * m + 1))):
            d = 1.0 + num * d
            d = 1.0 / (d if abs(d) > tiny else tiny)
            c = 1.0 + num / c
            c = c if abs(c) > tiny else tiny
            h *= d * c
        if abs(d * c - 1.0) < eps:
            break
    return h


def betainc(a: float, b: float, x: float) -> float:
    """Regularised incomplete beta I_x(a, b) for a, b > 0 and x in [0, 1]."""
    if x <= 0.0:
        return 0.0
    if x >= 1.0:
        return 1.0
    log_front = (math.lgamma(a + b) - math.lgamma(a) - math.lgamma(b)
                 + a * math.log(x) + b * math.log1p(-x))
    if x < (a + 1.0) / (a + b + 2.0):
        return math.exp(log_front) * _betacf(a, b, x) / a
    return 1.0 - math.exp(log_front) * _betacf(b, a, 1.0 - x) / b


def t_cdf(t: float, df: float) -> float:
    """P(T <= t) for Student's t with df > 0 degrees of freedom."""
    if math.isinf(t):
        return 1.0 if t > 0 else 0.0
    tail = 0.5 * betainc(0.5 * df, 0.5, df / (df + t * t))  # P(T > |t|)
    return 1.0 - tail if t >= 0 else tail


def t_quantile(q: float, df: float) -> float:
    """The q-quantile of Student's t (0 < q < 1), by bisection on t_cdf (to ~1e-12)."""
    if not 0.0 < q < 1.0:
        raise ValueError(f"quantile must be in (0, 1), got {q}")
    if q < 0.5:
        return -t_quantile(1.0 - q, df)
    lo, hi = 0.0, 1.0
    while t_cdf(hi, df) < q:
        hi *= 2.0
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if t_cdf(mid, df) < q else (lo, mid)
        if hi - lo < 1e-12 * max(1.0, hi):
            break
    return 0.5 * (lo + hi)


def mean_ci95_t(x: np.ndarray) -> tuple[float, float]:
    """Mean of x [n] and the half-width of its 95% CI from the t distribution with n - 1 df,
    t_{0.975, n-1} * std(ddof=1) / sqrt(n) (for a few training seeds); 0 when n < 2."""
    x = np.asarray(x, np.float64)
    if x.size == 0:
        return float("nan"), float("nan")
    if x.size < 2:
        return float(x.mean()), 0.0
    return float(x.mean()), float(t_quantile(0.975, x.size - 1) * x.std(ddof=1) / np.sqrt(x.size))


def normal_sf(z: float) -> float:
    """P(Z > z) for a standard normal Z."""
    return 0.5 * math.erfc(z / math.sqrt(2.0))


def one_sided_p(x: np.ndarray, t_dist: bool = True) -> float:
    """p-value of H0: mean(x) <= 0 against mean(x) > 0 from the samples x [n].

    t_dist: one-sample t-test (n - 1 df), else the normal approximation. A sample with zero
    spread gives p = 0 (positive mean) or 1.
    """
    x = np.asarray(x, np.float64)
    if x.size < 2:
        return float("nan")
    mean, sd = float(x.mean()), float(x.std(ddof=1))
    if sd == 0.0:
        return 0.0 if mean > 0 else 1.0
    stat = mean / (sd / math.sqrt(x.size))
    return 1.0 - t_cdf(stat, x.size - 1) if t_dist else normal_sf(stat)


def welch(a: np.ndarray, b: np.ndarray) -> tuple[float, float, float]:
    """Welch's unequal-variance t-test of mean(a) - mean(b): (diff, ci95 half-width, two-sided
    p) with the Welch-Satterthwaite degrees of freedom; needs >= 2 samples on each side."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    va, vb = a.var(ddof=1) / a.size, b.var(ddof=1) / b.size
    diff, se = float(a.mean() - b.mean()), math.sqrt(va + vb)
    if se == 0.0:
        return diff, 0.0, 0.0 if diff != 0 else 1.0
    df = (va + vb) ** 2 / (va**2 / (a.size - 1) + vb**2 / (b.size - 1))
    p = 2.0 * (1.0 - t_cdf(abs(diff) / se, df))
    return diff, t_quantile(0.975, df) * se, p


def paired_normal(x: np.ndarray) -> tuple[float, float, float]:
    """(mean, ci95 half-width, two-sided p) of paired differences x [n], normal approximation."""
    mean, ci = mean_ci95(x)
    if ci == 0.0:
        return mean, 0.0, 0.0 if mean != 0 else 1.0
    se = ci / Z95
    return mean, ci, 2.0 * normal_sf(abs(mean) / se)


def holm(p_values, alpha: float = 0.05) -> list[bool]:
    """Holm's step-down rejections at family-wise level alpha: sort the m p-values, reject the
    k-th smallest (k = 0..m-1) while p_(k) <= alpha / (m - k), stop at the first that is not."""
    p = [1.0 if math.isnan(v) else float(v) for v in p_values]
    reject = [False] * len(p)
    for k, i in enumerate(sorted(range(len(p)), key=lambda j: p[j])):
        if p[i] > alpha / (len(p) - k):
            break
        reject[i] = True
    return reject


def auroc(positive: np.ndarray, negative: np.ndarray) -> float:
    """Area under the ROC curve of a score separating positives from negatives:
    P(s_pos > s_neg) + P(s_pos = s_neg) / 2 over all pairs (the Mann-Whitney U / (n_p n_n)),
    from mid-ranks in O(n log n). NaN when either set is empty."""
    pos = np.asarray(positive, np.float64).ravel()
    neg = np.asarray(negative, np.float64).ravel()
    if pos.size == 0 or neg.size == 0:
        return float("nan")
    both = np.concatenate([pos, neg])
    values, inverse, counts = np.unique(both, return_inverse=True, return_counts=True)
    mid_rank = np.cumsum(counts) - 0.5 * (counts - 1)  # 1-based mid-rank of each value
    rank_sum = float(mid_rank[inverse[: pos.size]].sum())
    return (rank_sum - pos.size * (pos.size + 1) / 2.0) / (pos.size * neg.size)


def binom_cdf(k: int, n: int, p: float = 0.5) -> float:
    """P(X <= k) for X ~ Binomial(n, p), summed exactly in log space."""
    if k < 0:
        return 0.0
    if k >= n:
        return 1.0
    logs = [math.lgamma(n + 1) - math.lgamma(i + 1) - math.lgamma(n - i + 1)
            + i * math.log(p) + (n - i) * math.log1p(-p) for i in range(k + 1)]
    top = max(logs)
    return float(min(1.0, math.exp(top) * sum(math.exp(v - top) for v in logs)))


def mcnemar_exact(b: int, c: int) -> float:
    """Two-sided exact McNemar test of paired binary outcomes: b and c are the discordant
    counts (e.g. survived clean but crashed perturbed, and the reverse); under H0 each
    discordant pair goes either way with probability 1/2, so p = min(1, 2 P(X <= min(b, c)))
    with X ~ Binomial(b + c, 1/2). No discordant pair: p = 1."""
    n = int(b) + int(c)
    if n == 0:
        return 1.0
    return min(1.0, 2.0 * binom_cdf(min(int(b), int(c)), n))

def paired_auroc(positive: np.ndarray, negative: np.ndarray) -> float:
    """Paired AUROC: P(s_pos > s_neg) + P(s_pos = s_neg) / 2 over the matched pairs
    (positive[i], negative[i]) only, i.e. the AUROC of the differences against 0 (the
    sign-test statistic). Each state is compared with itself, so the spread between states
    does not enter. Pairs where either value is NaN are dropped; NaN when none is left."""
    pos = np.asarray(positive, np.float64).ravel()
    neg = np.asarray(negative, np.float64).ravel()
    if pos.shape != neg.shape:
        raise ValueError(f"paired_auroc: {pos.shape} values vs {neg.shape}: not paired")
    ok = ~(np.isnan(pos) | np.isnan(neg))
    if not ok.any():
        return float("nan")
    d = pos[ok] - neg[ok]
    return float(np.mean(d > 0) + 0.5 * np.mean(d == 0))
