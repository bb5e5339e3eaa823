"""Small host-side statistics for evaluation (numpy): confidence intervals and reward curves."""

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
