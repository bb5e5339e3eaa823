"""The ablation's loss options (agent.loss "pg" for bayes, "nll" for det; the actor's own clip)
against closed references: DET's objective on the same weights, and numpy formulas."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from _tiny_actor import TinyBayes

from bac.base import config
from bac.base.errors import UserError
from bac.core import variational
from bac.rl import a2c, losses, networks

NARROW = [4, 4, 4, 4, 4, 4, 4, 8, 8, 8]  # the default recipe's layout, narrower (fast)
LOG_EPS = 1e-8


def _cfg(kind, loss, *more):
    return config.load(None, [f"agent.kind={kind}", f"agent.loss={loss}",
                              "agent.actor_batch_norm=false", *more])


def _batch(t=2, n=6, seed=0):
    k_obs, k_act, k_adv = jax.random.split(jax.random.PRNGKey(seed), 3)
    obs = jax.random.uniform(k_obs, (t, n, 32, 32, 1))
    action = jax.random.randint(k_act, (t, n), 0, 3).astype(jnp.int32)
    adv = jax.random.normal(k_adv, (t, n))
    return obs, action, adv


def _actors(rho):
    bayes = networks.make_actor("bayes", "authors", channels=NARROW, batch_norm=False,
                                mean_std=0.3, rho_init=rho)
    det = networks.make_actor("det", "authors", channels=NARROW, batch_norm=False, mean_std=0.3)
    return bayes, det


def _np_probs(det, params, obs):
    probs = jax.jit(jax.vmap(lambda o, prm: det.apply(prm, o)[0], in_axes=(0, None)))
    return np.asarray(probs(obs, params), np.float64)


def _init(actor, seed):
    """actor.init jitted (the same draws as eagerly; one compile instead of one per op)."""
    return jax.jit(actor.init)(jax.random.PRNGKey(seed))


def _value_and_grad(f, *args):
    """jit(value_and_grad(f)) at args: one compiled program instead of op-by-op dispatch."""
    return jax.jit(jax.value_and_grad(f, has_aux=True))(*args)


@pytest.mark.heavy
def test_pg_with_vanishing_variance_is_det_loss_and_gradients():
    """Bayes "pg" with σ² = softplus(−40) ≈ 4e-18 and no KL term: the loss, its entropy term
    and the gradient with respect to every weight mean equal DET's objective (and gradient)
    on the posterior-mean weights, and the loss equals a numpy −A·log π − β·H."""
    bayes_actor, det_actor = _actors(rho=-40.0)
    bparams = _init(bayes_actor, 3)
    dparams = _det_params_like(det_actor, bparams)
    obs, action, adv = _batch()
    beta = jnp.float32(0.07)
    coefs = (jnp.float32(0.0), beta)  # no KL: DET has none
    f_bayes = a2c.make_actor_objective(_cfg("bayes", "pg"), bayes_actor)
    f_det = a2c.make_actor_objective(_cfg("det", "paper"), det_actor)
    (lb, auxb), gb = _value_and_grad(f_bayes, bparams, obs, action, adv, coefs)
    (ld, auxd), gd = _value_and_grad(f_det, dparams, obs, action, adv, coefs)
    p = _np_probs(det_actor, dparams, obs).reshape(-1, 3)
    a, A = np.asarray(action).reshape(-1), np.asarray(adv, np.float64).reshape(-1)
    logp = np.log(np.maximum(p[np.arange(len(a)), a], LOG_EPS))
    ent = -np.sum(p * np.log(np.maximum(p, LOG_EPS)), -1).mean()
    want = np.mean(-A * logp) - 0.07 * ent
    np.testing.assert_allclose(float(lb), want, rtol=1e-4)
    np.testing.assert_allclose(float(ld), want, rtol=1e-4)
    np.testing.assert_allclose(float(auxb["entropy"]), ent, rtol=1e-4)
    for (path, g_mean), g_w in zip(_mean_grads(gb), jax.tree.leaves(gd), strict=True):
        scale = float(np.max(np.abs(g_w))) + 1e-12
        np.testing.assert_allclose(np.asarray(g_mean), np.asarray(g_w), atol=1e-4 * scale,
                                   err_msg=str(path))
    assert float(optax.tree.norm(gd)) > 0.0  # the comparison is not of two zero gradients


def _det_params_like(det_actor, bparams):
    """The DET actor's params holding the Bayes actor's weight means, leaf by leaf."""
    means = [lay["mean"] for lay in variational.layers(bparams)]
    template = jax.eval_shape(det_actor.init, jax.random.PRNGKey(0))
    leaves, tree = jax.tree.flatten(template)
    assert [x.shape for x in leaves] == [m.shape for m in means]
    return jax.tree.unflatten(tree, means)


def _mean_grads(grads):
    """[(layer index, grad of its mean)] of a Bayes params gradient, in layer order."""
    return [(i, lay["mean"]) for i, lay in enumerate(variational.layers(grads))]


def test_pg_adds_the_kl_once():
    """Bayes "pg": loss(kl_coef) − loss(0) = kl_coef · KL(params), whatever the advantages."""
    bayes_actor, _ = _actors(rho=-5.0)
    params = _init(bayes_actor, 1)
    obs, action, adv = _batch(seed=2)
    f = jax.jit(a2c.make_actor_objective(_cfg("bayes", "pg"), bayes_actor))
    l0, _ = f(params, obs, action, adv, (jnp.float32(0.0), jnp.float32(0.0)))
    l1, aux = f(params, obs, action, adv, (jnp.float32(1e-3), jnp.float32(0.0)))
    kl = float(jax.jit(variational.kl)(params))
    assert kl > 0
    np.testing.assert_allclose(float(l1) - float(l0), 1e-3 * kl, rtol=1e-3)
    np.testing.assert_allclose(float(aux["kl"]), kl, rtol=1e-5)


def test_det_nll_matches_numpy_formula():
    """DET "nll": mean_t(A_t · 0.5·[‖y_t − π_t‖²/j + 3·log j]) − β·H with j = 1e-3, against
    numpy on the DET actor's own probabilities; its gradient is finite and non-zero."""
    _, det_actor = _actors(rho=-6.9)
    params = _init(det_actor, 4)
    obs, action, adv = _batch(seed=5)
    beta, j = 0.05, 1e-3
    f = a2c.make_actor_objective(_cfg("det", "nll"), det_actor)
    (loss, aux), grads = _value_and_grad(
        f, params, obs, action, adv, (jnp.float32(0.0), jnp.float32(beta)))
    p = _np_probs(det_actor, params, obs).reshape(-1, 3)
    a, A = np.asarray(action).reshape(-1), np.asarray(adv, np.float64).reshape(-1)
    y = np.eye(3)[a]
    nll = 0.5 * (np.sum((y - p) ** 2, -1) / j + 3 * np.log(j))
    ent = -np.sum(p * np.log(np.maximum(p, LOG_EPS)), -1).mean()
    np.testing.assert_allclose(float(loss), np.mean(A * nll) - beta * ent, rtol=1e-4)
    np.testing.assert_allclose(float(aux["nll"]), nll.mean(), rtol=1e-4)
    norm = float(optax.tree.norm(grads))
    assert np.isfinite(norm) and norm > 0


def test_det_nll_loss_function_direct():
    """losses.det_nll_actor_loss on hand probabilities (no network) against numpy."""
    p = np.array([[0.7, 0.2, 0.1], [0.1, 0.3, 0.6]], np.float32)
    a = np.array([0, 2], np.int32)
    adv = np.array([1.5, -0.5], np.float32)
    loss, aux = losses.det_nll_actor_loss(p, a, adv, entropy_coef=0.0, jitter=1e-2)
    y = np.eye(3)[a]
    nll = 0.5 * (np.sum((y - p) ** 2, -1) / 1e-2 + 3 * np.log(1e-2))
    np.testing.assert_allclose(float(loss), np.mean(adv * nll), rtol=1e-5)


def test_actor_clip_is_the_actors_own():
    """agent.actor_max_grad_norm clips the actor only. With Adam's eps = 1 and step size 1 the
    first update is −ĝ/(|ĝ| + 1) per entry of the clipped gradient ĝ: a gradient of norm 100
    (four entries of 50) becomes entries of 17.5 under the actor's clip of 35, and of 0.25
    under the critic's agent.max_grad_norm of 0.5; −1 inherits agent.max_grad_norm."""
    cfg = _cfg("bayes", "paper", "agent.actor_max_grad_norm=35", "agent.adam_eps=1.0")
    assert a2c.actor_clip(cfg) == 35.0
    assert a2c.actor_clip(_cfg("bayes", "paper")) == 0.5
    assert a2c.actor_clip(_cfg("bayes", "paper", "agent.actor_max_grad_norm=0")) == 0.0
    g = {"w": jnp.full((4,), 50.0)}
    for tx, entry in ((a2c.make_optimizer(1.0, cfg, clip=a2c.actor_clip(cfg)), 17.5),
                      (a2c.make_optimizer(1.0, cfg), 0.25),
                      (a2c.make_optimizer(1.0, cfg, clip=0.0), 50.0)):
        upd, _ = tx.update(g, tx.init(g), g)
        np.testing.assert_allclose(np.asarray(upd["w"]), -entry / (entry + 1.0), rtol=1e-5)


@pytest.mark.parametrize("kind,loss", [("det", "pg"), ("det", "authors"), ("bayes", "nll")])
def test_loss_of_the_other_kind_is_one_line_error(kind, loss):
    with pytest.raises(UserError, match=f"agent.loss: '{loss}' is not a loss of agent.kind"):
        _cfg(kind, loss)


def test_actor_clip_between_minus_one_and_zero_is_an_error():
    with pytest.raises(UserError, match="agent.actor_max_grad_norm"):
        _cfg("bayes", "paper", "agent.actor_max_grad_norm=-0.5")


def test_nll_without_covariance_gradient_treats_s_as_a_constant():
    """agent.nll_cov_gradient=false: the loss value is the paper loss's, and its gradient is
    that of A·0.5·[(y − p)ᵀ S₀⁻¹ (y − p) + log det S₀] with S₀ the forward pass's covariance
    fed in as a numpy constant (so no gradient reaches it); with the gradient on, the
    gradients differ (the covariance carries one)."""
    # the objective's stop-gradient, not the network: the stand-in actor (cheap to compile)
    bayes_actor = TinyBayes()
    params = bayes_actor.init(None)
    params["layer"]["rho"] = jnp.full((3,), -3.0)  # σ² ≈ 0.05: a covariance that matters
    obs, action, adv = _batch(seed=9)
    coefs = (jnp.float32(0.0), jnp.float32(0.0))
    on = a2c.make_actor_objective(_cfg("bayes", "paper"), bayes_actor)
    off = a2c.make_actor_objective(_cfg("bayes", "paper", "agent.nll_cov_gradient=false"),
                                   bayes_actor)
    (l_on, _), g_on = _value_and_grad(on, params, obs, action, adv, coefs)
    (l_off, _), g_off = _value_and_grad(off, params, obs, action, adv, coefs)
    np.testing.assert_allclose(float(l_off), float(l_on), rtol=1e-6)
    covs = jax.jit(jax.vmap(lambda o, prm: bayes_actor.apply(prm, o)[1], in_axes=(0, None)))
    cov0 = np.asarray(covs(obs, params))

    def reference(prm):
        p = jax.vmap(lambda o: bayes_actor.apply(prm, o)[0])(obs).reshape(-1, 3)
        nll = losses.action_nll(p, jnp.asarray(cov0.reshape(-1, 3, 3)), action.reshape(-1))
        return jnp.mean(nll * adv.reshape(-1))

    g_ref = jax.jit(jax.grad(reference))(params)
    for a, b in zip(jax.tree.leaves(g_off), jax.tree.leaves(g_ref), strict=True):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-4,
                                   atol=1e-6 * (float(np.max(np.abs(b))) + 1e-12))
    diff = max(float(np.max(np.abs(np.asarray(a) - np.asarray(b))))
               for a, b in zip(jax.tree.leaves(g_on), jax.tree.leaves(g_off), strict=True))
    assert diff > 1e-3 * float(optax.tree.norm(g_on))
