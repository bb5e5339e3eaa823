"""Moments of the softmax of a Gaussian logit vector: (mean [..., n], cov [..., n, n]) -> the
action probabilities' mean and covariance. ``softmax`` is the paper's first-order Taylor,
``softmax_mean_field`` a mean-field approximation whose variances stay within p(1 - p);
``SOFTMAX_MOMENTS`` names both (agent.softmax_moments). Re-exported by ``bac.core.gaussian``
with the other propagation primitives."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np


def softmax(logit_mean, logit_cov):
    """Softmax by first-order Taylor: p = softmax(m), cov = J Σ Jᵀ with J = diag(p) − p pᵀ.

    Args:
      logit_mean: [..., n]. logit_cov: [..., n, n], or [..., n] read as a diagonal.
    Returns:
      (p [..., n], cov [..., n, n]), cov symmetrised.
    """
    p = jax.nn.softmax(logit_mean, axis=-1)
    jac = p[..., :, None] * jnp.eye(p.shape[-1], dtype=p.dtype) - p[..., :, None] * p[..., None, :]
    if logit_cov.shape == logit_mean.shape:
        cov = jnp.einsum("...ij,...j,...kj->...ik", jac, logit_cov, jac)
    else:
        cov = jac @ logit_cov @ jnp.swapaxes(jac, -1, -2)
    return p, 0.5 * (cov + jnp.swapaxes(cov, -1, -2))


# Probit scale of the logistic function: σ(x) ≈ Φ(√(π/8)·x), so E[σ(x)] ≈ σ(μ/√(1 + π/8·s²))
# for x ~ N(μ, s²).
_PROBIT_SCALE2 = np.pi / 8.0
_TINY = 1e-20


def _full_cov(logit_mean, logit_cov):
    if logit_cov.shape == logit_mean.shape:
        return logit_cov[..., :, None] * jnp.eye(logit_mean.shape[-1], dtype=logit_cov.dtype)
    return logit_cov


def softmax_mean_field(logit_mean, logit_cov):
    """Bounded moments of softmax(z), z ~ N(m, Σ): a mean-field / probit approximation.

    Mean: E[p_i] = E[1 / Σ_j exp(−(z_i − z_j))] is approximated by scaling every pairwise
    logit difference by its own probit factor, p̄_i ∝ 1 / Σ_j exp(−(m_i − m_j)/√(1 + π/8·d_ij)),
    d_ij = Σ_ii + Σ_jj − 2Σ_ij, then renormalised to sum to 1.
    Variance: p_i = σ(ℓ_i) with the log-odds ℓ_i = z_i − log Σ_{j≠i} exp z_j, linearised to
    variance s_i² = gᵢᵀ Σ gᵢ, gᵢ = e_i − softmax over j≠i of m. For b = p̄_i(1 − p̄_i),
      var_i = b · (1 − 1/√(1 + 2 b s_i²)),
    which is ≤ b (the largest variance of a [0, 1] variable with mean p̄_i), tends to b as
    s → ∞ (the probability becomes a coin flip between 0 and 1) and to the first-order value
    b² s_i² as s → 0. In the two-class case it is within ~12 % of Monte Carlo for |μ| ≤ 4 and
    any s (experiments/check_uncertainty.py compares both approximations on the actor).
    Covariance: the first-order covariance K = J̄ Σ J̄ᵀ at p̄ supplies the correlations; it is
    rescaled to the variances above, D K D with D = diag(√(var_i / K_ii)), and its
    off-diagonals then corrected by the least change that makes every row sum to zero
    (``_zero_sum_offdiag``; the variances are kept).

    Args:
      logit_mean: [..., n]. logit_cov: [..., n, n], or [..., n] read as a diagonal.
    Returns:
      (p̄ [..., n], cov [..., n, n]).
    """
    n = logit_mean.shape[-1]
    sigma = _full_cov(logit_mean, logit_cov)
    diag = jnp.diagonal(sigma, axis1=-2, axis2=-1)
    d = jnp.maximum(diag[..., :, None] + diag[..., None, :] - 2.0 * sigma, 0.0)
    gap = (logit_mean[..., :, None] - logit_mean[..., None, :]) / jnp.sqrt(
        1.0 + _PROBIT_SCALE2 * d)
    p = jnp.exp(-jax.nn.logsumexp(-gap, axis=-1))  # 1 / Σ_j exp(−gap_ij); j = i gives 1
    p = p / jnp.sum(p, axis=-1, keepdims=True)
    eye = jnp.eye(n, dtype=logit_mean.dtype)
    others = jnp.where(eye > 0, -jnp.inf, logit_mean[..., None, :])  # row i: the logits j ≠ i
    g = eye - jax.nn.softmax(others, axis=-1)  # [..., i, j]: d ℓ_i / d z_j
    s2 = jnp.maximum(jnp.einsum("...ij,...jk,...ik->...i", g, sigma, g), 0.0)
    b = p * (1.0 - p)
    x = 2.0 * b * s2
    root = jnp.sqrt(1.0 + x)
    var = b * x / (root * (1.0 + root))  # = b (1 − 1/√(1 + x)) without cancellation
    jac = p[..., :, None] * eye - p[..., :, None] * p[..., None, :]
    k = jac @ sigma @ jnp.swapaxes(jac, -1, -2)
    k = 0.5 * (k + jnp.swapaxes(k, -1, -2))
    k_diag = jnp.diagonal(k, axis1=-2, axis2=-1)
    # Rescale only where the first-order variance is representable; the floors keep the
    # gradient of the square root finite (both max() pass no gradient below their floor).
    usable = k_diag > _TINY
    ratio = jnp.where(usable, var / jnp.where(usable, k_diag, 1.0), 1.0)
    root_ratio = jnp.sqrt(jnp.maximum(ratio, 1e-12))
    cov = k * root_ratio[..., :, None] * root_ratio[..., None, :]
    return p, _zero_sum_offdiag(cov * (1.0 - eye), var)


def _zero_sum_offdiag(off, var):
    """A covariance with diagonal ``var`` whose rows sum to zero, as any softmax's do.

    The per-class variances come from separate log-odds, so the rescaled first-order
    off-diagonals ``off`` (zero diagonal) do not exactly cancel them row by row. The smallest
    (Frobenius) symmetric zero-diagonal correction Δ with (off + Δ)·1 = −var is
    Δ_ij = a_i + a_j (i ≠ j), a_i = (r_i − S)/(n − 2), S = Σr/(2n − 2), r = −var − off·1
    (n = 2: Δ_12 = r_1 = r_2). The diagonal (what every metric reads) is unchanged. For n = 3
    the zero-sum matrix with a given diagonal is unique; it is PSD iff every σ_i ≤ σ_j + σ_k.

    Args: off [..., n, n] (zero diagonal), var [..., n]. Returns cov [..., n, n].
    """
    n = var.shape[-1]
    eye = jnp.eye(n, dtype=var.dtype)
    r = -var - jnp.sum(off, axis=-1)
    if n == 1:
        return var[..., :, None] * eye
    if n == 2:
        a = 0.5 * r
    else:
        s = jnp.sum(r, axis=-1, keepdims=True) / (2.0 * n - 2.0)
        a = (r - s) / (n - 2.0)
    delta = (a[..., :, None] + a[..., None, :]) * (1.0 - eye)
    return off + delta + var[..., :, None] * eye


SOFTMAX_MOMENTS = {"taylor": softmax, "mean_field": softmax_mean_field}
