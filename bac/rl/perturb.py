"""Test-time observation perturbations: Gaussian noise and white-box gradient attacks.

Everything here is pure and takes explicit PRNG keys. Observations are batches of normalised depth
images `obs [B, H, W, C]` in [0, 1] (dimensionless). A perturbation level (sigma for the noise,
epsilon for the attacks) is a scalar or a per-sample array `[B]`, traced or not, so one compiled
evaluation serves every level. Gaussian noise is given either in metres on the raw depth
(`gaussian_metres`, the authors' setting) or on the normalised image (`gaussian`); attack budgets
are always normalised. Each perturbation returns `(perturbed, noise)` where
`noise = perturbed - obs` is the perturbation actually applied (after clipping / projection); the
SNR is computed from that.

Attacks (FGSM, PGD) are white-box: they differentiate `loss_fn(obs) -> [B]`, normally built with
`action_loss` from the actor's full forward pass. For the Bayesian actor that forward pass is the
moment propagation, so the gradient flows through it (through the mean path for `"ce"`, through
both mean and covariance for `"nll"`).
"""

from collections.abc import Callable

import jax
import jax.numpy as jnp

from bac.base import draws
from bac.rl import losses

ATTACK_LOSSES = ("ce", "nll")
# Added to the predictive covariance in the Gaussian NLL, as in the authors' NLL.
_NLL_REG = 1e-3


def _per_sample(level: jax.Array, x: jax.Array) -> jax.Array:
    """Reshape a scalar or [B] array so it broadcasts against x [B, ...] (dtype kept)."""
    level = jnp.asarray(level)
    return jnp.reshape(level, level.shape + (1,) * (x.ndim - level.ndim))


def gaussian(
    key: jax.Array, obs: jax.Array, sigma: jax.Array, clip: bool = True
) -> tuple[jax.Array, jax.Array]:
    """Additive Gaussian noise N(0, sigma^2) on every pixel.

    obs [B, ...] in [0, 1]; sigma scalar or [B] (>= 0). With `clip` the result is clipped to
    [0, 1] (then the applied noise is no longer exactly Gaussian near 0 and 1).
    Returns (perturbed [B, ...], noise = perturbed - obs [B, ...]).
    """
    raw = _per_sample(sigma, obs).astype(obs.dtype) * draws.normal(key, obs.shape, obs.dtype)
    perturbed = obs + raw
    if clip:
        perturbed = jnp.clip(perturbed, 0.0, 1.0)
    return perturbed, perturbed - obs


NOISE_SPACES = ("metres", "normalised")


def depth_to_obs(depth: jax.Array, max_depth: float) -> jax.Array:
    """The env's observation pipeline (envs/env.py `Env._obs`): planar depth in metres divided
    by max_depth (the camera's far plane, 8 m), with no clipping. depth [B, ...] -> [B, ...]."""
    return depth / max_depth


def gaussian_metres(
    key: jax.Array, obs: jax.Array, sigma: jax.Array, max_depth: float
) -> tuple[jax.Array, jax.Array]:
    """The authors' noise: N(0, sigma^2) with sigma in METRES added to the raw depth image,
    which then goes through the observation pipeline (depth / max_depth) unclipped.

    obs [B, ...] normalised depth (depth / max_depth); sigma scalar or [B] in metres (>= 0);
    max_depth in metres. The applied noise in normalised units is N(0, (sigma / max_depth)^2),
    and the perturbed observation may leave [0, 1] (the pipeline does not clip).
    Returns (perturbed [B, ...], noise = perturbed - obs [B, ...]), both normalised.
    """
    sigma_m = _per_sample(sigma, obs).astype(obs.dtype)
    depth = obs * jnp.asarray(max_depth, obs.dtype)
    noisy_depth = depth + sigma_m * draws.normal(key, obs.shape, obs.dtype)
    perturbed = depth_to_obs(noisy_depth, jnp.asarray(max_depth, obs.dtype))
    return perturbed, perturbed - obs


def action_loss(
    probs_mean: jax.Array, probs_cov: jax.Array, action: jax.Array, kind: str = "ce"
) -> jax.Array:
    """Per-sample loss of the actor for a target action; the attacks maximise it.

    probs_mean [B, A], probs_cov [B, A, A], action [B] int. Returns [B].
    - "ce":  -log p_mean(a)  (cross-entropy of the mean action probabilities).
    - "nll": Gaussian NLL of the one-hot target under the predictive moments,
             (y - p)^T (S + 1e-3 I)^-1 (y - p) + log det(S + 1e-3 I), as the authors' actor NLL,
             computed stably by `losses.action_nll` (x2: the authors omit the 0.5).
             For a deterministic actor (S = 0) this is 1000 |y - p|^2 + const.
    """
    if kind == "ce":
        return -losses.log_prob(probs_mean, action)
    if kind == "nll":
        # The authors' NLL omits the 0.5; the stable simplex NLL is shared with training.
        return 2.0 * losses.action_nll(probs_mean, probs_cov, action, _NLL_REG)
    raise ValueError(f"attack_loss must be one of {ATTACK_LOSSES}, got {kind!r}")


def _project(x: jax.Array, obs: jax.Array, eps: jax.Array) -> jax.Array:
    """Project x onto the L-inf ball of radius eps around obs, intersected with [0, 1]."""
    return jnp.clip(jnp.clip(x, obs - eps, obs + eps), 0.0, 1.0)


def _loss_and_grad(loss_fn: Callable, x: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Per-sample losses [B] and d(sum loss)/dx. Samples are independent only if loss_fn is."""
    losses, vjp = jax.vjp(loss_fn, x)
    return losses, vjp(jnp.ones_like(losses))[0]


def sign_attack(
    key: jax.Array,
    loss_fn: Callable,
    obs: jax.Array,
    eps: jax.Array,
    steps: jax.Array,
    step_size: jax.Array,
    random_start: jax.Array,
    keep_best: jax.Array,
    per_sample: bool = True,
) -> tuple[jax.Array, jax.Array]:
    """Iterated signed-gradient ascent in the L-inf ball (FGSM and PGD are special cases).

    x_0 = obs, or a uniform point of the ball if `random_start`; then `steps` times
    x <- P(x + alpha sign(grad loss)), alpha = step_size * eps, P the projection onto the eps
    ball around obs intersected with [0, 1]. With `keep_best` it returns, per sample, the
    iterate of highest loss (x_0 included), else the last iterate; with per_sample=False the
    best is chosen for the whole batch by the summed loss (exact when the samples are coupled,
    e.g. by batch-norm statistics, where a per-sample mix of iterates was never evaluated).
    Every argument after obs except per_sample may
    be traced (steps too: the loop is a while loop), so one compiled function serves FGSM and
    PGD. loss_fn(x [B, ...]) -> [B]; eps scalar or [B]. Returns (perturbed, noise).
    """
    eps = _per_sample(eps, obs).astype(obs.dtype)
    alpha = jnp.asarray(step_size, obs.dtype) * eps
    start = draws.uniform(key, obs.shape, obs.dtype, -1.0, 1.0) * eps
    x0 = jnp.where(random_start, _project(obs + start, obs, eps), obs)

    def take_better(best_x, best_loss, x, loss):
        if per_sample:
            better = (loss > best_loss) | ~keep_best
        else:
            total_better = jnp.sum(loss) > jnp.sum(best_loss)
            better = jnp.broadcast_to(total_better | ~keep_best, loss.shape)
        return jnp.where(_per_sample(better, x), x, best_x), jnp.where(better, loss, best_loss)

    def body(_, carry):
        x, best_x, best_loss = carry
        loss, grad = _loss_and_grad(loss_fn, x)
        best_x, best_loss = take_better(best_x, best_loss, x, loss)
        return _project(x + alpha * jnp.sign(grad), obs, eps), best_x, best_loss

    init = (x0, x0, jnp.full(obs.shape[:1], -jnp.inf, obs.dtype))
    x, best_x, best_loss = jax.lax.fori_loop(0, steps, body, init)
    # The last iterate's loss costs one more forward pass, needed only when keeping the best.
    def no_loss(x):
        return jnp.full(x.shape[:1], jnp.inf, x.dtype)

    final_loss = jax.lax.cond(keep_best, loss_fn, no_loss, x)
    best_x, _ = take_better(best_x, best_loss, x, final_loss)
    return best_x, best_x - obs


def fgsm(loss_fn: Callable, obs: jax.Array, eps: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Fast gradient sign method: x = P(obs + eps sign(grad loss(obs))), P onto [0, 1].

    loss_fn(obs [B, ...]) -> [B]; eps scalar or [B] (>= 0). Returns (perturbed, noise).
    """
    key = jax.random.PRNGKey(0)  # unused: no random start
    return sign_attack(key, loss_fn, obs, eps, 1, 1.0, False, False)


def pgd(
    key: jax.Array,
    loss_fn: Callable,
    obs: jax.Array,
    eps: jax.Array,
    steps: int,
    step_size: float,
    random_start: bool = True,
    per_sample: bool = True,
) -> tuple[jax.Array, jax.Array]:
    """Projected gradient ascent on the loss in the L-inf ball of radius eps (Madry et al.).

    `steps` iterations of x <- P(x + alpha sign(grad)), alpha = step_size * eps (step_size is a
    fraction of eps because eps spans orders of magnitude); starts from a uniform point of the
    ball with `random_start`. Returns the iterate with the highest loss per sample (start point
    included; for the whole batch when not per_sample, see sign_attack) as (perturbed, noise).
    Costs steps + 1 forward and `steps` backward passes.
    """
    return sign_attack(key, loss_fn, obs, eps, steps, step_size, random_start, True, per_sample)
