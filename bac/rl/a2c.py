"""Advantage actor-critic (Bayesian or deterministic) as pure, jit-able functions.

``make_train(cfg, env, actor, critic)`` returns a ``Trainer`` whose functions are pure in
(state, key): ``init(key) -> TrainState``; ``update(state) -> (state, metrics, trace)`` does one
rollout of T steps over N vmapped envs (``lax.scan``) and one Adam step of actor and critic;
``run(state, n)`` scans ``n`` updates; ``train(key)`` is a whole run, so
``jax.vmap(trainer.train)(keys)`` trains several seeds in one program.

Shapes: N = train.num_envs, T = agent.rollout_steps, obs [N, 32, 32, 1], 3 actions.

One policy acts and learns. The actor's outputs depend on its whole input batch (batch norm uses
the batch's own statistics), so the update applies it to each rollout step's N observations
separately (``actor_moments``), exactly as the rollout did: the moments the loss scores are
those the actions were drawn from. With MC-dropout or noise augmentation on (``bac.rl.augment``)
it scores what the actor ran on, ``Transition.actor_in``: the same noisy images, and each
step's same dropout masks; otherwise no dropout anywhere (nor in evaluation). Gradient
accumulation (``agent.actor_microbatches``) splits along whole rollout steps.

An update whose losses or gradients are not finite is skipped: parameters and optimiser states
are kept, ``nonfinite_updates`` counts it (cumulative) and the host warns.
"""

from __future__ import annotations

import functools
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import optax

from bac.base.config import Config
from bac.core import variational
from bac.rl import augment, losses, returns, rollout
from bac.rl.optim import (  # noqa: F401 - also read as a2c.<name>
    AUTHORS_KL_WEIGHT,
    actor_clip,
    make_entropy_coef,
    make_kl_coef,
    make_optimizer,
    make_schedule,
)


class TrainState(NamedTuple):
    """Everything a run needs to continue; all leaves are jax arrays (checkpointed as is)."""

    actor_params: Any
    critic_params: Any
    actor_opt: Any
    critic_opt: Any
    env_state: Any
    obs: jax.Array  # [N, 32, 32, 1]
    key: jax.Array  # raw uint32 PRNG key [2]
    update: jax.Array  # int32 scalar: updates done
    stats: dict  # running episode statistics (see rollout.init_stats)


class Trainer(NamedTuple):
    init: Any
    update: Any
    run: Any
    train: Any
    actor_tx: Any
    critic_tx: Any


# --------------------------------------------------------------------------------------------
# losses


def _flat(x):
    """[T, N, ...] -> [T*N, ...]."""
    return x.reshape((-1,) + x.shape[2:])


def make_critic_loss(cfg: Config, critic):
    """critic_loss(params, obs [B, ...], targets [B], kl_coef) -> (loss, values [B]).

    det: 0.5 * mean (target - V)^2. bayes: Gaussian NLL of the target under the predictive
    (mean, var) plus kl_coef * KL of the critic posterior (kl_coef from ``make_kl_coef``).
    """
    if cfg.agent.critic_kind == "det":
        def critic_loss(params, obs, targets, kl_coef):
            mean, _ = critic.apply(params, obs)
            return losses.det_critic_loss(mean, targets)[0], mean
        return critic_loss
    kl_of = functools.partial(variational.kl, form=cfg.agent.kl_form)

    def bayes_critic_loss(params, obs, targets, kl_coef):
        mean, var = critic.apply(params, obs)
        loss, _ = losses.bayes_critic_loss(mean, var, targets, kl_of(params), kl_weight=kl_coef)
        return loss, mean
    return bayes_critic_loss


def actor_moments(actor, params, obs):
    """The actor applied to each rollout step's batch, as when acting (no dropout).

    obs [T, N, 32, 32, 1] -> (probs [T, N, A], cov [T, N, A, A]); batch norm normalises over the
    N envs of each step, exactly as ``rollout.make_rollout`` does. obs may be the rollout's
    ``Transition.actor_in`` (``augment.ActorInput``): its images, each step's dropout masks.
    """
    if isinstance(obs, augment.ActorInput):
        return augment.moments(actor, params, obs)
    return jax.vmap(lambda o: actor.apply(params, o))(obs)


def make_actor_objective(cfg: Config, actor):
    """objective(params, obs [T, N, 32, 32, 1], action [T, N] int32, adv [T, N], coefs) ->
    (loss, aux) of the configured agent: the actor applied per rollout step (``actor_moments``),
    its terms (bac.rl.losses) on the flattened batch, advantages held constant. coefs:
    (kl_coef, entropy_coef) of this update (``make_kl_coef``, ``make_entropy_coef``); aux: nll,
    kl, kl_term, entropy.
    """
    a = cfg.agent
    zero = jnp.float32(0.0)
    if a.kind == "det" and a.loss == "nll":
        def score(params, probs, cov, action, adv, coefs):
            loss, aux = losses.det_nll_actor_loss(probs, action, adv, entropy_coef=coefs[1])
            return loss, {"nll": aux["nll"], "kl": zero, "kl_term": zero,
                          "entropy": aux["entropy"]}
    elif a.kind == "det":
        def score(params, probs, cov, action, adv, coefs):
            loss, aux = losses.det_actor_loss(probs, action, adv, entropy_coef=coefs[1])
            nll = -jnp.mean(losses.log_prob(probs, action))
            return loss, {"nll": nll, "kl": zero, "kl_term": zero, "entropy": aux["entropy"]}
    else:
        terms = {"paper": functools.partial(losses.bayes_actor_loss, kl_mode=a.kl_mode,
                                            cov_gradient=a.nll_cov_gradient),
                 "authors": losses.authors_actor_loss,
                 "pg": losses.bayes_pg_actor_loss}[a.loss]
        kl_of = functools.partial(variational.kl, form=a.kl_form)

        def score(params, probs, cov, action, adv, coefs):
            kl_coef, entropy_coef = coefs
            kl = kl_of(params)
            loss, aux = terms(probs, cov, action, adv, kl, kl_weight=kl_coef)
            return loss - entropy_coef * aux["entropy"], {
                "nll": aux["nll"], "kl": kl, "kl_term": aux["kl_term"],
                "entropy": aux["entropy"]}

    def objective(params, obs, action, adv, coefs):
        probs, cov = actor_moments(actor, params, obs)
        return score(params, _flat(probs), _flat(cov), _flat(action), _flat(adv), coefs)
    return objective


# --------------------------------------------------------------------------------------------
# update


def accumulate(grad_fn, microbatches: int):
    """grad_fn(params, *batch, extra) -> (value, grads), split along the batch's leading axis
    into ``microbatches`` equal parts whose results are averaged (lax.scan: 1/M of the
    activation memory). The parts must be independent given params (here: whole rollout
    steps, so batch norm sees what it saw when acting); the mean then equals the unsplit one."""
    m = microbatches
    if m == 1:
        return grad_fn

    def split(x):
        return x.reshape((m, x.shape[0] // m) + x.shape[1:])

    def accumulated(params, *args):
        *batch, extra = args
        parts = jax.tree.map(split, tuple(batch))  # a batch entry may be a pytree (actor_in)

        def one(part):
            return grad_fn(params, *part, extra)
        shapes = jax.eval_shape(one, jax.tree.map(lambda x: x[0], parts))
        zero = jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), shapes)

        def body(acc, part):
            return jax.tree.map(lambda a, b: a + b / m, acc, one(part)), None
        return jax.lax.scan(body, zero, parts)[0]
    return accumulated


def make_actor_grads(cfg: Config, actor):
    """grads(params, obs, action, adv, coefs) -> ((loss, aux), grads) of the actor objective
    over a rollout [T, N, ...], accumulated over ``agent.actor_microbatches`` parts of whole
    rollout steps (``accumulate``)."""
    grad_of = jax.value_and_grad(make_actor_objective(cfg, actor), has_aux=True)
    return accumulate(grad_of, cfg.agent.actor_microbatches)


def _all_finite(*trees) -> jax.Array:
    """True when every floating leaf of the trees is finite (bool scalar)."""
    ok = jnp.bool_(True)
    for leaf in jax.tree.leaves(trees):
        if jnp.issubdtype(leaf.dtype, jnp.inexact):
            ok = ok & jnp.all(jnp.isfinite(leaf))
    return ok


def _keep_if(ok, new, old):
    """``new`` where ``ok`` (bool scalar) else ``old``, leaf by leaf."""
    return jax.tree.map(lambda n, o: jnp.where(ok, n, o), new, old)


class Losses(NamedTuple):
    """One update's losses and what the metrics read of them (all from the same batch)."""

    actor: jax.Array
    critic: jax.Array
    actor_aux: dict
    kl_coef: jax.Array
    values: jax.Array  # [T*N] V(s_t)
    advantages: jax.Array  # [T, N]
    actor_grads: Any
    critic_grads: Any


def _named_layers(params, prefix=""):
    """[(name, Bayes layer)] of a params tree, names joined by "_" (sorted keys)."""
    if variational.is_layer(params):
        return [(prefix, params)]
    if not isinstance(params, dict):
        return []
    return [pair for k in sorted(params)
            for pair in _named_layers(params[k], f"{prefix}_{k}" if prefix else k)]


def posterior_metrics(old_params, new_params, prefix: str) -> dict:
    """How the posterior moves: per Bayes layer the 10th / 50th / 90th percentile of its
    σ² = softplus(ρ) values (one per kernel, or per weight) after the update, and the mean
    |Δρ| of the update over every ρ of the tree. {} for a tree without Bayes layers (DET).
    Cheap: ρ has at most one value per weight, and per kernel (the default) ≤ 128 per layer."""
    named = _named_layers(new_params)
    if not named:
        return {}
    out = {}
    for name, lay in named:
        q = jnp.quantile(variational.variance(lay).reshape(-1), jnp.array([0.1, 0.5, 0.9]))
        out[f"{prefix}sigma2_{name}_p10"] = q[0]
        out[f"{prefix}sigma2_{name}_median"] = q[1]
        out[f"{prefix}sigma2_{name}_p90"] = q[2]
    steps = [jnp.abs(n["rho"] - o["rho"]).reshape(-1)
             for (_, n), o in zip(named, variational.layers(old_params), strict=True)]
    out[f"{prefix}rho_step_abs_mean"] = jnp.mean(jnp.concatenate(steps))
    return out


def update_metrics(steps_per_update: int, new: TrainState, traj: rollout.Transition,
                   out: Losses, old: TrainState | None = None,
                   actor_clip_norm: float = 0.0) -> dict:
    """{name: float32 scalar} logged per update (metrics.csv columns).

    With ``old`` (the state before the update) and Bayesian networks, also the posterior's
    movement (``posterior_metrics``): actor columns ``sigma2_<layer>_{p10,median,p90}`` and
    ``rho_step_abs_mean``, the critic's prefixed ``critic_``; "kl" is the actor's KL (nats).
    """
    stats, aux = new.stats, out.actor_aux
    metrics = {
        "update": new.update.astype(jnp.float32),
        "env_steps": new.update.astype(jnp.float32) * steps_per_update,
        "episode_reward_mean": stats["last_episode_reward"],
        "moving_average_reward": stats["moving_average_reward"],
        "cumulative_reward": stats["cumulative_reward"],
        "episodes": stats["episodes"].astype(jnp.float32),
        "reward_per_step": jnp.mean(traj.reward),
        "actor_loss": out.actor, "critic_loss": out.critic, "nll": aux["nll"], "kl": aux["kl"],
        "kl_term": aux["kl_term"], "kl_coef": out.kl_coef,
        "nonfinite_updates": stats["nonfinite_updates"].astype(jnp.float32),
        "entropy": aux["entropy"], "action_variance": jnp.mean(traj.chosen_var),
        **rollout.chosen_variance_stats(traj.chosen_var),
        "override_rate": jnp.mean(traj.overridden.astype(jnp.float32)),
        "collision_rate": jnp.mean(traj.collision.astype(jnp.float32)),
        "value_mean": jnp.mean(out.values), "advantage_mean": jnp.mean(out.advantages),
        "actor_grad_norm": optax.tree.norm(out.actor_grads),
        # 1 when this update's actor gradient was clipped (its mean over updates is the
        # clip fraction); 0 when the actor has no clip
        "actor_clipped": ((actor_clip_norm > 0) & (optax.tree.norm(out.actor_grads)
                                                   > actor_clip_norm)).astype(jnp.float32),
        "critic_grad_norm": optax.tree.norm(out.critic_grads),
    }
    for name, term in traj.reward_terms.items():
        metrics[f"reward_{name}"] = jnp.mean(term)
    if old is not None:
        metrics.update(posterior_metrics(old.actor_params, new.actor_params, ""))
        metrics.update(posterior_metrics(old.critic_params, new.critic_params, "critic_"))
    return metrics


def _apply(finite, ts: TrainState, a_upd, actor_opt, c_upd, critic_opt):
    """(actor_params, critic_params, actor_opt, critic_opt) after the optimiser step, or those
    of ``ts`` unchanged where ``finite`` is False."""
    return (_keep_if(finite, optax.apply_updates(ts.actor_params, a_upd), ts.actor_params),
            _keep_if(finite, optax.apply_updates(ts.critic_params, c_upd), ts.critic_params),
            _keep_if(finite, actor_opt, ts.actor_opt), _keep_if(finite, critic_opt, ts.critic_opt))


def make_update(cfg: Config, env, actor, critic, actor_tx, critic_tx, bootstrap="needed"):
    """update(ts) -> (ts, metrics {name: scalar}, trace {env-0 arrays}); pure and jit-able.

    Every configured choice (estimator, losses, KL weight, advantage normalisation) is bound
    here, once; the traced function reads no config strings. ``bootstrap``: which V(final_obs)
    the rollout computes (``rollout.make_rollout``; "every_step" is the reference).
    """
    a = cfg.agent
    run_rollout = rollout.make_rollout(cfg, env, actor, critic, bootstrap)
    kl_coef_of = make_kl_coef(cfg)
    entropy_coef_of = make_entropy_coef(cfg)
    targets_of = returns.make_targets(a.advantage, a.gamma)
    critic_grads = jax.value_and_grad(make_critic_loss(cfg, critic), has_aux=True)
    actor_grads = make_actor_grads(cfg, actor)
    normalise = returns.standardise if a.normalize_advantages else (lambda adv: adv)
    ema, num_envs = cfg.log.moving_average, cfg.train.num_envs

    def update(ts: TrainState):
        key, k_roll, _ = jax.random.split(ts.key, 3)  # (third: the old loss key, unused)
        env_state, obs, traj = run_rollout(ts.actor_params, ts.critic_params, ts.env_state,
                                           ts.obs, k_roll, ts.stats.get("noise_sigma"))
        targets = targets_of(traj.reward, traj.next_value, traj.terminated, traj.truncated)
        kl_coef = kl_coef_of(ts.update)
        # Critic first: its forward pass also gives V(s_t) for the advantages.
        (c_loss, values), c_grads = critic_grads(ts.critic_params, _flat(traj.obs),
                                                 _flat(targets), kl_coef)
        adv = normalise(targets - jax.lax.stop_gradient(values).reshape(targets.shape))
        actor_in = traj.obs if traj.actor_in is None else traj.actor_in
        (a_loss, aux), a_grads = actor_grads(ts.actor_params, actor_in, traj.action, adv,
                                             (kl_coef, entropy_coef_of(ts.update)))
        a_upd, actor_opt = actor_tx.update(a_grads, ts.actor_opt, ts.actor_params)
        c_upd, critic_opt = critic_tx.update(c_grads, ts.critic_opt, ts.critic_params)
        # A non-finite loss or gradient would poison the parameters and Adam's moments for
        # good: skip the step (the rollout still happened) and count it.
        finite = _all_finite(a_loss, c_loss, a_grads, c_grads, a_upd, c_upd)
        actor_params, critic_params, actor_opt, critic_opt = _apply(
            finite, ts, a_upd, actor_opt, c_upd, critic_opt)
        stats = rollout.episode_stats(ts.stats, traj, ema, num_envs)
        stats["nonfinite_updates"] = ts.stats["nonfinite_updates"] + (~finite).astype(jnp.int32)
        stats.update(augment.carried(traj))  # each env's noise sigma, when augmenting
        new = TrainState(actor_params=actor_params, critic_params=critic_params,
                         actor_opt=actor_opt, critic_opt=critic_opt, env_state=env_state,
                         obs=obs, key=key, update=ts.update + 1, stats=stats)
        out = Losses(a_loss, c_loss, aux, kl_coef, values, adv, a_grads, c_grads)
        return new, update_metrics(cfg.steps_per_update, new, traj, out, ts,
                                   actor_clip(cfg)), \
            rollout.trace(env, traj, env_state)

    return update


def make_init(cfg: Config, env, actor, critic, actor_tx, critic_tx):
    """init(key) -> TrainState: fresh params, optimiser states and N reset envs."""

    def init(key):
        k_actor, k_critic, k_env, k_run = jax.random.split(key, 4)
        actor_params = actor.init(k_actor)
        critic_params = critic.init(k_critic)
        env_state, obs = jax.vmap(env.reset)(jax.random.split(k_env, cfg.train.num_envs))
        return TrainState(actor_params=actor_params, critic_params=critic_params,
                          actor_opt=actor_tx.init(actor_params),
                          critic_opt=critic_tx.init(critic_params), env_state=env_state,
                          obs=obs, key=k_run, update=jnp.int32(0),
                          stats=augment.init_stats(cfg, k_run, rollout.init_stats()))

    return init


def make_train(cfg: Config, env, actor, critic) -> Trainer:
    """All pure functions of a run (see module docstring)."""
    rho_lr = cfg.agent.rho_learning_rate if cfg.agent.kind == "bayes" else 0.0
    actor_tx = make_optimizer(cfg.agent.learning_rate, cfg, rho_lr, actor_clip(cfg))
    critic_tx = make_optimizer(cfg.agent.critic_learning_rate, cfg)
    init = make_init(cfg, env, actor, critic, actor_tx, critic_tx)
    update = make_update(cfg, env, actor, critic, actor_tx, critic_tx)

    def run(ts: TrainState, num_updates: int):
        """Scan ``num_updates`` updates (static); metrics and traces stacked on axis 0."""
        def body(ts, _):
            ts, metrics, trace = update(ts)
            return ts, (metrics, trace)
        ts, (metrics, trace) = jax.lax.scan(body, ts, None, length=num_updates)
        return ts, metrics, trace

    def train(key):
        """A whole run from a key: (final TrainState, metrics [num_updates])."""
        ts, metrics, _ = run(init(key), cfg.num_updates)
        return ts, metrics

    return Trainer(init=init, update=update, run=run, train=train, actor_tx=actor_tx,
                   critic_tx=critic_tx)
