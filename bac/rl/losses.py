"""Losses for the Bayesian and deterministic A2C; each returns (loss, aux) with named scalars.

Shapes: T is the flattened batch of transitions (rollout steps × envs), A the number of actions.
Advantages are always held constant for the actor (``lax.stop_gradient`` inside).

The KL term with negative advantages. The paper's Eq. 2 weights the whole ELBO term of each
transition by its advantage, J = Σ_t (NLL_t + β·KL)·A_t. When advantages are negative that
*maximises* the KL, pushing the posterior away from the prior for no reason. The default here
(``kl_mode="once"``) applies the KL once, unweighted: J = mean_t(NLL_t·A_t) + β·KL.
``kl_mode="literal"`` keeps Eq. 2 as written: J = mean_t((NLL_t + β·KL)·A_t).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

KL_MODES = ("once", "literal")
LOG_EPS = 1e-8


def _check_choice(name, value, choices):
    if value not in choices:
        raise ValueError(f"{name}: must be one of {choices}, got {value!r}")


# Floor added to the covariance's diagonal relative to its mean eigenvalue (trace / n). float32
# rounding in forming J Σ Jᵀ is of the order eps·‖Σ‖; an absolute jitter of 1e-3 is below that
# once the covariance reaches ~1e4, so Cholesky would see an indefinite matrix. 1e-5 is ~100
# float32 eps: enough to dominate the rounding, far below the eigenvalues it protects.
REL_JITTER = 1e-5


def _stable_spd(cov, jitter):
    """sym(cov) + (jitter + REL_JITTER · trace/n) · I: positive definite in float32."""
    n = cov.shape[-1]
    s = 0.5 * (cov + jnp.swapaxes(cov, -1, -2))
    # The trace of a PSD matrix is ≥ 0; clipping keeps the floor ≥ jitter if rounding says less.
    scale = jnp.maximum(jnp.trace(s, axis1=-2, axis2=-1) / n, 0.0)
    floor = jitter + REL_JITTER * scale
    return s + floor[..., None, None] * jnp.eye(n, dtype=cov.dtype)


def gaussian_nll(y, mean, cov, jitter=1e-3, include_const=False):
    """Negative log-likelihood of ``y`` under N(mean, S), S = cov + (jitter + 1e-5·tr(cov)/n)·I.

    0.5·[(y − μ)ᵀ S⁻¹ (y − μ) + log det S] (+ 0.5·n·log 2π if include_const), by Cholesky (no
    pseudo-inverse). The floor relative to the trace (``REL_JITTER``) keeps S positive definite
    under float32 rounding for covariances of any scale; for covariances ≲ 1e2 it is below the
    jitter and the value is that of cov + jitter·I. For action probabilities use
    ``action_nll``, which also removes the softmax covariance's exact null direction.

    Args:
      y, mean: [..., n]. cov: [..., n, n], symmetric PSD up to rounding. jitter: > 0.
    Returns:
      [...] nats.
    """
    n = mean.shape[-1]
    chol = jnp.linalg.cholesky(_stable_spd(cov, jitter))
    r = (y - mean)[..., None]
    z = jax.scipy.linalg.solve_triangular(chol, r, lower=True)[..., 0]
    maha = jnp.sum(z * z, axis=-1)
    logdet = 2.0 * jnp.sum(jnp.log(jnp.diagonal(chol, axis1=-2, axis2=-1)), axis=-1)
    out = 0.5 * (maha + logdet)
    return out + 0.5 * n * jnp.log(2.0 * jnp.pi) if include_const else out


def simplex_basis(n, dtype=jnp.float32):
    """Orthonormal basis [n, n−1] of the complement of the all-ones vector (Helmert columns)."""
    q = np.zeros((n, n - 1))
    for k in range(1, n):
        q[:k, k - 1] = 1.0
        q[k, k - 1] = -float(k)
        q[:, k - 1] /= np.sqrt(k * (k + 1))
    return jnp.asarray(q, dtype)


def simplex_nll(y, mean, cov, jitter=1e-3):
    """Gaussian NLL of a point ``y`` of the probability simplex under (mean, cov), per row.

    Why not a Cholesky of cov + jitter·I in n dimensions: the moments of softmax probabilities
    are degenerate. Every draw sums to 1, so the covariance has the all-ones vector in its null
    space (the first-order covariance J Σ Jᵀ does exactly: J·1 = 0) and y − mean is orthogonal to
    it. With the batch-norm actor the covariance reaches 1e4–1e6, and float32 rounding of the
    zero eigenvalue is then larger than the jitter: the matrix is indefinite and the NLL NaN.
    Here the NLL is computed in the (n−1)-dimensional complement of 1 (orthonormal basis Q,
    ``simplex_basis``), where r = Qᵀ(y − mean) and S = Qᵀ cov Q are what carries information,
    by ``gaussian_nll`` (whose trace-relative floor absorbs the rounding that remains). Adding
    0.5·log(jitter) for the dropped direction makes the value equal, in exact arithmetic, to the
    authors' NLL of cov + jitter·I whenever cov·1 = 0 and 1ᵀ(y − mean) = 0 (the pseudo-inverse
    / eigenvalue-floor route of their SVD reaches the same number with a decomposition whose
    gradient is undefined at repeated eigenvalues, which is why it is not used here).

    Args:
      y, mean: [..., n] (rows summing to 1). cov: [..., n, n]. jitter: > 0.
    Returns:
      [...] nats (half the authors' NLL, which omits the 0.5).
    """
    q = simplex_basis(mean.shape[-1], mean.dtype)
    r = (y - mean) @ q
    s = jnp.swapaxes(q, -1, -2) @ cov @ q
    return gaussian_nll(r, jnp.zeros_like(r), s, jitter) + 0.5 * jnp.log(jitter)


def action_nll(probs_mean, probs_cov, actions, jitter=1e-3):
    """Gaussian NLL of the one-hot action under (probs_mean, probs_cov): [T] (``simplex_nll``)."""
    y = jax.nn.one_hot(actions, probs_mean.shape[-1], dtype=probs_mean.dtype)
    return simplex_nll(y, probs_mean, probs_cov, jitter)


def log_prob(probs, actions):
    """log π(a_t) from probabilities [T, A] and actions [T] (clipped away from 0)."""
    p = jnp.take_along_axis(probs, actions[:, None].astype(jnp.int32), axis=-1)[:, 0]
    return jnp.log(jnp.maximum(p, LOG_EPS))


def entropy(probs):
    """Categorical entropy per row [T] (nats)."""
    return -jnp.sum(probs * jnp.log(jnp.maximum(probs, LOG_EPS)), axis=-1)


def bayes_actor_loss(probs_mean, probs_cov, actions, advantages, kl, *, kl_weight=1e-3,
                     kl_mode="once", jitter=1e-3, cov_gradient=True):
    """The paper's ELBO-weighted advantage loss (to minimise).

    kl_mode="once" (default): mean_t(NLL_t · A_t) + kl_weight · KL.
    kl_mode="literal" (Eq. 2): mean_t((NLL_t + kl_weight · KL) · A_t).
    See the module docstring for why the default differs. A_t is stop-gradient; so is the
    covariance when ``cov_gradient`` is False (agent.nll_cov_gradient).

    Args:
      probs_mean [T, A], probs_cov [T, A, A], actions [T] int, advantages [T], kl scalar.
      kl_weight: β, e.g. 1/(number of transitions per epoch) for a per-datum ELBO, or the
        authors' 1e-3.
    """
    _check_choice("kl_mode", kl_mode, KL_MODES)
    adv = lax.stop_gradient(advantages)
    # cov_gradient=False: S enters the value but not the gradient (the ablation of the
    # advantage-weighted log det S, which otherwise rewards a large covariance where A < 0)
    cov = probs_cov if cov_gradient else lax.stop_gradient(probs_cov)
    nll = action_nll(probs_mean, cov, actions, jitter)
    if kl_mode == "once":
        pg = jnp.mean(nll * adv)
        loss = pg + kl_weight * kl
    else:
        pg = jnp.mean((nll + kl_weight * kl) * adv)
        loss = pg
    aux = {"loss": loss, "nll": jnp.mean(nll), "kl": kl, "kl_term": kl_weight * kl,
           "pg": pg, "advantage": jnp.mean(adv), "entropy": jnp.mean(entropy(probs_mean))}
    return loss, aux


def authors_actor_loss(probs_mean, probs_cov, actions, advantages, kl, *, kl_weight=1e-3,
                       jitter=1e-3):
    """The authors' actor loss: 0.5·(NLL_authors + kl_weight·KL) + mean_t[A_t·(−log p(a_t))].

    NLL_authors = (y − p)ᵀ S⁻¹ (y − p) + log det S averaged over t (= 2·``action_nll``); the
    advantage does not weight the NLL. Use with ``variational.kl(form="authors")`` to match them.
    """
    adv = lax.stop_gradient(advantages)
    nll = jnp.mean(action_nll(probs_mean, probs_cov, actions, jitter))  # = 0.5·NLL_authors
    pg = jnp.mean(adv * -log_prob(probs_mean, actions))
    loss = nll + 0.5 * kl_weight * kl + pg
    aux = {"loss": loss, "nll": nll, "kl": kl, "kl_term": 0.5 * kl_weight * kl, "pg": pg,
           "advantage": jnp.mean(adv), "entropy": jnp.mean(entropy(probs_mean))}
    return loss, aux


def bayes_pg_actor_loss(probs_mean, probs_cov, actions, advantages, kl, *, kl_weight=1e-3):
    """The standard A2C surrogate on the Bayes actor: mean_t(−A_t log p̄(a_t)) + kl_weight·KL.

    p̄ are the propagated mean probabilities; the covariance is unused (so with σ² → 0 this is
    ``det_actor_loss`` of the posterior-mean network, entropy aside). The ablation's "pg" arm:
    the Bayesian network and its KL, with DET's policy-gradient surrogate.
    """
    del probs_cov
    adv = lax.stop_gradient(advantages)
    logp = log_prob(probs_mean, actions)
    pg = jnp.mean(-adv * logp)
    loss = pg + kl_weight * kl
    aux = {"loss": loss, "nll": -jnp.mean(logp), "kl": kl, "kl_term": kl_weight * kl,
           "pg": pg, "advantage": jnp.mean(adv), "entropy": jnp.mean(entropy(probs_mean))}
    return loss, aux


def det_nll_actor_loss(probs, actions, advantages, *, entropy_coef=0.01, jitter=1e-3):
    """The Bayes surrogate on a deterministic actor: mean_t(A_t·NLL_t) − entropy_coef·H.

    NLL_t is the Gaussian NLL of the one-hot action under N(π_t, jitter·I), i.e.
    0.5·[‖y − π‖² / jitter + n·log jitter]: the paper's loss with no Bayesian part (its
    covariance is the jitter alone). The ablation's "det, loss nll" arm.
    """
    adv = lax.stop_gradient(advantages)
    zero_cov = jnp.zeros(probs.shape + probs.shape[-1:], probs.dtype)
    nll = action_nll(probs, zero_cov, actions, jitter)
    pg = jnp.mean(nll * adv)
    ent = jnp.mean(entropy(probs))
    loss = pg - entropy_coef * ent
    return loss, {"loss": loss, "pg": pg, "nll": jnp.mean(nll), "entropy": ent,
                  "advantage": jnp.mean(adv)}


def det_actor_loss(probs, actions, advantages, *, entropy_coef=0.01):
    """DET A2C actor loss: mean_t(−A_t log π(a_t)) − entropy_coef · mean entropy."""
    adv = lax.stop_gradient(advantages)
    pg = jnp.mean(-adv * log_prob(probs, actions))
    ent = jnp.mean(entropy(probs))
    loss = pg - entropy_coef * ent
    return loss, {"loss": loss, "pg": pg, "entropy": ent, "advantage": jnp.mean(adv)}


def det_critic_loss(values, returns):
    """0.5·mean_t (R_t − V_t)² (returns held constant)."""
    err = lax.stop_gradient(returns) - values
    loss = 0.5 * jnp.mean(err * err)
    return loss, {"loss": loss, "value_mse": 2.0 * loss, "value": jnp.mean(values)}


def bayes_critic_loss(value_mean, value_var, returns, kl, *, kl_weight=1e-3, jitter=1e-3):
    """Gaussian NLL of the return under N(value_mean, value_var + jitter) + kl_weight · KL.

    NLL_t = 0.5·[(R_t − μ_t)² / s_t + log s_t], s_t = value_var + jitter (no 2π constant).
    """
    r = lax.stop_gradient(returns)
    s = value_var + jitter
    nll = 0.5 * ((r - value_mean) ** 2 / s + jnp.log(s))
    loss = jnp.mean(nll) + kl_weight * kl
    aux = {"loss": loss, "nll": jnp.mean(nll), "kl": kl, "kl_term": kl_weight * kl,
           "value_mse": jnp.mean((r - value_mean) ** 2), "value_var": jnp.mean(value_var),
           "value": jnp.mean(value_mean)}
    return loss, aux
