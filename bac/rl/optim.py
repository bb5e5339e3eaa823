"""The optimisers and per-update coefficient schedules of the A2C trainer, bound from the config.

``make_optimizer``: Adam with its step-size schedule (``make_schedule``) after an optional
global-norm clip (the actor's own, ``actor_clip``), with an optional separate step size for the
posterior variances. ``make_entropy_coef`` and ``make_kl_coef``: the entropy bonus's and the
KL term's factor for update ``u`` (traced). Used by ``bac.rl.a2c``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import optax

from bac.base.config import Config


def make_schedule(base_lr: float, cfg: Config) -> optax.Schedule:
    """Step size per update: optional linear warm-up, then constant / linear / cosine decay."""
    n = cfg.num_updates
    warm = min(cfg.agent.warmup_updates, n - 1) if n > 1 else 0
    decay_steps = max(1, n - warm)
    kind = cfg.agent.lr_schedule
    if kind == "constant":
        main = optax.constant_schedule(base_lr)
    elif kind == "linear":
        main = optax.linear_schedule(base_lr, 0.0, decay_steps)
    else:
        main = optax.cosine_decay_schedule(base_lr, decay_steps)
    if warm == 0:
        return main
    return optax.join_schedules([optax.linear_schedule(0.0, base_lr, warm), main], [warm])


def _rho_labels(params):
    """"rho" for every posterior-variance leaf (a Bayes layer's ``rho``), else "rest"."""
    def label(path, _):
        last = path[-1]
        return "rho" if getattr(last, "key", None) == "rho" else "rest"
    return jax.tree_util.tree_map_with_path(label, params)


def actor_clip(cfg: Config) -> float:
    """The actor's global-norm clip: agent.actor_max_grad_norm, or agent.max_grad_norm when
    that is -1 (0: none). The critic always uses agent.max_grad_norm."""
    a = cfg.agent
    return a.max_grad_norm if a.actor_max_grad_norm < 0 else a.actor_max_grad_norm


def make_optimizer(base_lr: float, cfg: Config, rho_lr: float = 0.0,
                   clip: float | None = None) -> optax.GradientTransformation:
    """Adam (configurable schedule) after optional global-norm clipping (``clip``; None:
    agent.max_grad_norm; 0: none).

    ``rho_lr > 0`` gives the posterior variances (every ``rho`` leaf) their own Adam step size:
    Adam moves a parameter by about its step size per update whatever the gradient's scale, so
    at 1e-3 a ρ of −6.9 needs thousands of updates to change σ² visibly.
    """
    def adam(lr):
        return optax.adam(make_schedule(lr, cfg), eps=cfg.agent.adam_eps)
    step = (adam(base_lr) if rho_lr <= 0 else
            optax.multi_transform({"rest": adam(base_lr), "rho": adam(rho_lr)}, _rho_labels))
    clip = cfg.agent.max_grad_norm if clip is None else clip
    if clip > 0:
        return optax.chain(optax.clip_by_global_norm(clip), step)
    return step


def make_entropy_coef(cfg: Config):
    """entropy_coef(update) -> the entropy bonus weight of this update (bound here from
    agent.entropy_anneal): constant, or linear from agent.entropy_coef to 0 at the last
    update. ``update`` is the number of updates done before this one (traced)."""
    coef, n = cfg.agent.entropy_coef, cfg.num_updates
    if cfg.agent.entropy_anneal == "constant" or n <= 1:
        return lambda update: jnp.float32(coef)

    def entropy_coef(update):
        frac = jnp.clip(update.astype(jnp.float32) / float(n - 1), 0.0, 1.0)
        return jnp.float32(coef) * (1.0 - frac)
    return entropy_coef


# --------------------------------------------------------------------------------------------


AUTHORS_KL_WEIGHT = 1e-3


def make_kl_coef(cfg: Config):
    """kl_coef(update) -> the factor on the KL in both losses (bound here from agent.kl_scale).

    "per_datum": kl_weight / (transitions seen, this update's included) = kl_weight /
    ((update + 1)·N·T). The losses are means over the N·T transitions of a batch, so with
    kl_weight = 1 the objective is the negative ELBO of every transition seen so far, per
    transition. "authors": kl_weight · 1e-3, the authors' 1e-3·KL as written (kl_weight = 1
    reproduces it). ``update`` is the number of updates done before this one (traced).
    """
    a = cfg.agent
    if a.kl_scale == "authors":
        def kl_coef(update):
            return jnp.float32(a.kl_weight * AUTHORS_KL_WEIGHT)
    else:
        def kl_coef(update):
            seen = (update.astype(jnp.float32) + 1.0) * float(cfg.steps_per_update)
            return jnp.float32(a.kl_weight) / seen
    return kl_coef
