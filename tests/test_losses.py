"""bac.rl.losses against hand-written numpy formulas; stop-gradients; stability."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads

from bac.rl import losses


def _rng(seed=0):
    """A fresh generator per test: each test's numbers do not depend on the order tests run in
    (a module-wide generator gave test_gaussian_nll_matches_numpy_and_is_stable another batch,
    off by 1.4e-3 at jitter 1e-6, whenever a test that draws ran first)."""
    return np.random.default_rng(seed)


def _batch(t=6):
    R = _rng()
    logits = R.standard_normal((t, 3))
    p = np.exp(logits) / np.exp(logits).sum(-1, keepdims=True)
    jac = np.einsum("bi,ij->bij", p, np.eye(3)) - np.einsum("bi,bj->bij", p, p)
    a = R.standard_normal((t, 3, 3)) * 0.1
    cov = np.einsum("bij,bjk,blk->bil", jac, a @ np.swapaxes(a, 1, 2), jac)  # singular, PSD
    actions = R.integers(0, 3, t)
    adv = R.standard_normal(t)
    return [x.astype(np.float32) for x in (p, cov, adv)] + [actions.astype(np.int32)]


def np_nll(y, m, cov, jitter):
    s = cov + jitter * np.eye(m.shape[-1])
    r = y - m
    maha = np.einsum("bi,bij,bj->b", r, np.linalg.inv(s), r)
    return 0.5 * (maha + np.linalg.slogdet(s)[1])


def test_gaussian_nll_matches_numpy_and_is_stable():
    p, cov, _, actions = _batch()
    y = np.eye(3)[actions]
    for jitter in (1e-3, 1e-6):
        got = losses.gaussian_nll(y, p, cov, jitter)
        np.testing.assert_allclose(got, np_nll(y, p.astype(np.float64), cov, jitter), rtol=1e-3)
    np.testing.assert_allclose(losses.action_nll(p, cov, actions, 1e-3),
                               np_nll(y, p, cov, 1e-3), rtol=1e-4)
    const = losses.gaussian_nll(y, p, cov, 1e-3, include_const=True) - losses.gaussian_nll(
        y, p, cov, 1e-3)
    np.testing.assert_allclose(const, 1.5 * np.log(2 * np.pi), rtol=1e-5)
    # Zero covariance (the DET actor) and huge covariance stay finite, gradients too.
    g = jax.grad(lambda m, c: jnp.sum(losses.gaussian_nll(y, m, c, 1e-3)), argnums=(0, 1))
    for c in (np.zeros_like(cov), cov * 1e6):
        assert np.all(np.isfinite(losses.gaussian_nll(y, p, c)))
        assert all(np.all(np.isfinite(x)) for x in g(p, c))
    with jax.enable_x64(True):
        well = cov.astype(np.float64) + 0.1 * np.eye(3)  # finite differences need conditioning
        check_grads(lambda m, c: losses.gaussian_nll(y, m, c), (p.astype(np.float64), well),
                    order=1, modes=["rev"], atol=1e-4, rtol=1e-4)


@pytest.mark.parametrize("mode", ["once", "literal"])
def test_bayes_actor_loss_modes(mode):
    p, cov, adv, actions = _batch()
    kl, beta = 7.0, 1e-2
    nll = np_nll(np.eye(3)[actions], p, cov, 1e-3)
    loss, aux = losses.bayes_actor_loss(p, cov, actions, adv, kl, kl_weight=beta, kl_mode=mode)
    expected = (np.mean(nll * adv) + beta * kl if mode == "once"
                else np.mean((nll + beta * kl) * adv))
    np.testing.assert_allclose(loss, expected, rtol=1e-4)
    for key in ("loss", "nll", "kl", "kl_term", "pg", "advantage", "entropy"):
        assert np.ndim(aux[key]) == 0
    # The advantage is a constant for the actor; d loss / d KL is β (once) or β·mean(A) (literal).
    def f(a, k):
        return losses.bayes_actor_loss(p, cov, actions, a, k, kl_weight=beta, kl_mode=mode)[0]

    ga, gk = jax.grad(f, argnums=(0, 1))(adv, kl)
    assert not np.any(np.asarray(ga))
    np.testing.assert_allclose(gk, beta if mode == "once" else beta * adv.mean(), rtol=1e-5)
    with pytest.raises(ValueError, match="kl_mode"):
        losses.bayes_actor_loss(p, cov, actions, adv, kl, kl_mode="twice")


def test_authors_actor_loss():
    p, cov, adv, actions = _batch()
    kl = 3.0
    nll_authors = np.mean(2 * np_nll(np.eye(3)[actions], p, cov, 1e-3))
    logp = np.log(p[np.arange(len(actions)), actions])
    expected = 0.5 * (nll_authors + 1e-3 * kl) + np.mean(adv * -logp)
    loss, _ = losses.authors_actor_loss(p, cov, actions, adv, kl)
    np.testing.assert_allclose(loss, expected, rtol=1e-4)


def test_det_losses():
    p, _, adv, actions = _batch()
    logp = np.log(p[np.arange(len(actions)), actions])
    ent = -np.sum(p * np.log(p), -1).mean()
    loss, aux = losses.det_actor_loss(p, actions, adv, entropy_coef=0.05)
    np.testing.assert_allclose(loss, np.mean(-adv * logp) - 0.05 * ent, rtol=1e-5)
    np.testing.assert_allclose(aux["entropy"], ent, rtol=1e-5)
    R = _rng(1)
    values, returns = R.standard_normal(6).astype(np.float32), R.standard_normal(6).astype(
        np.float32)
    loss, _ = losses.det_critic_loss(values, returns)
    np.testing.assert_allclose(loss, 0.5 * np.mean((returns - values) ** 2), rtol=1e-5)
    # The actor term treats the advantage as constant; the critic term its returns.
    ga = jax.grad(lambda a: losses.det_actor_loss(p, actions, a)[0])(adv)
    np.testing.assert_array_equal(ga, np.zeros_like(adv))
    gv = jax.grad(lambda v: losses.det_critic_loss(v, returns)[0])(values)
    np.testing.assert_allclose(gv, -(returns - values) / 6, rtol=1e-5)
    gr = jax.grad(lambda r: losses.det_critic_loss(values, r)[0])(returns)
    np.testing.assert_array_equal(gr, np.zeros_like(returns))


def test_bayes_critic_loss():
    R = _rng(2)
    m, r = R.standard_normal(5).astype(np.float32), R.standard_normal(5).astype(np.float32)
    v = R.uniform(0.01, 1.0, 5).astype(np.float32)
    loss, aux = losses.bayes_critic_loss(m, v, r, 2.0, kl_weight=0.1, jitter=1e-3)
    s = v + 1e-3
    expected = np.mean(0.5 * ((r - m) ** 2 / s + np.log(s))) + 0.1 * 2.0
    np.testing.assert_allclose(loss, expected, rtol=1e-5)
    assert np.isfinite(losses.bayes_critic_loss(m, 0 * v, r, 0.0)[0])
