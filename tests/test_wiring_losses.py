"""bac.rl.losses: every loss's value and every logged term (aux) against numpy, the defaults,
the floors and the stop-gradients (issue 42's mutation check). tests/test_losses.py holds the
main formulas; here are the numbers the metrics log and the edges."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from bac.rl import losses

T = 5


def _batch():
    logits = np.random.default_rng(3).standard_normal((T, 3))  # the same whatever runs first
    p = np.exp(logits) / np.exp(logits).sum(-1, keepdims=True)
    jac = np.einsum("bi,ij->bij", p, np.eye(3)) - np.einsum("bi,bj->bij", p, p)
    cov = np.einsum("bij,bjk->bik", jac, np.swapaxes(jac, 1, 2)) * 0.01  # cov 1 = 0
    a = np.array([0, 2, 1, 1, 0], np.int32)
    adv = np.array([1.5, -0.5, 0.25, -1.0, 2.0])
    return p.astype(np.float32), cov.astype(np.float32), a, adv.astype(np.float32)


def np_nll(p, cov, a, jitter=1e-3):
    y = np.eye(3)[a]
    s = cov.astype(np.float64) + jitter * np.eye(3)
    r = y - p
    return 0.5 * (np.einsum("bi,bij,bj->b", r, np.linalg.inv(s), r) + np.linalg.slogdet(s)[1])


def np_entropy(p):
    return -np.sum(p * np.log(np.maximum(p, 1e-8)), -1)


def _check(aux, want, rtol=1e-4):
    assert set(aux) == set(want), set(aux) ^ set(want)
    for k, v in want.items():
        np.testing.assert_allclose(float(aux[k]), v, rtol=rtol, atol=1e-7, err_msg=k)


@pytest.mark.parametrize("mode", ["once", "literal"])
def test_bayes_actor_loss_logs_its_terms(mode):
    p, cov, a, adv = _batch()
    kl = 4.0
    nll = np_nll(p, cov, a)
    loss, aux = losses.bayes_actor_loss(p, cov, a, adv, kl, kl_mode=mode)  # kl_weight 1e-3
    pg = np.mean(nll * adv) if mode == "once" else np.mean((nll + 1e-3 * kl) * adv)
    want = pg + 1e-3 * kl if mode == "once" else pg
    np.testing.assert_allclose(float(loss), want, rtol=1e-4)
    _check(aux, {"loss": want, "nll": nll.mean(), "kl": kl, "kl_term": 1e-3 * kl, "pg": pg,
                 "advantage": adv.mean(), "entropy": np_entropy(p).mean()})
    # the jitter is the one given
    loss2, _ = losses.bayes_actor_loss(p, cov, a, adv, kl, kl_mode=mode, jitter=1e-2)
    want2 = (np.mean(np_nll(p, cov, a, 1e-2) * adv) + 1e-3 * kl if mode == "once"
             else np.mean((np_nll(p, cov, a, 1e-2) + 1e-3 * kl) * adv))
    np.testing.assert_allclose(float(loss2), want2, rtol=1e-4)


def test_bayes_actor_loss_without_the_covariance_gradient():
    """cov_gradient=False: the same value, no gradient through S; the mean's gradient kept."""
    p, cov, a, adv = _batch()

    def f(c, m, flag):
        return losses.bayes_actor_loss(m, c, a, adv, 1.0, cov_gradient=flag)[0]

    assert float(f(cov, p, False)) == pytest.approx(float(f(cov, p, True)), rel=1e-6)
    g_off = jax.grad(f, argnums=(0, 1))(jnp.asarray(cov), jnp.asarray(p), False)
    g_on = jax.grad(f, argnums=(0, 1))(jnp.asarray(cov), jnp.asarray(p), True)
    assert not np.any(np.asarray(g_off[0])) and np.any(np.asarray(g_on[0]))
    np.testing.assert_allclose(np.asarray(g_off[1]), np.asarray(g_on[1]), rtol=1e-5)


def test_authors_pg_and_det_losses_log_their_terms():
    p, cov, a, adv = _batch()
    kl = 3.0
    logp = np.log(p[np.arange(T), a])
    nll = np_nll(p, cov, a).mean()
    ent = np_entropy(p).mean()
    loss, aux = losses.authors_actor_loss(p, cov, a, adv, kl)
    want = nll + 0.5 * 1e-3 * kl + np.mean(adv * -logp)
    _check(aux, {"loss": want, "nll": nll, "kl": kl, "kl_term": 0.5e-3 * kl,
                 "pg": np.mean(adv * -logp), "advantage": adv.mean(), "entropy": ent})
    loss, aux = losses.authors_actor_loss(p, cov, a, adv, kl, kl_weight=0.2, jitter=1e-2)
    np.testing.assert_allclose(float(loss), np_nll(p, cov, a, 1e-2).mean() + 0.1 * kl
                               + np.mean(adv * -logp), rtol=1e-4)
    loss, aux = losses.bayes_pg_actor_loss(p, cov, a, adv, kl)
    _check(aux, {"loss": np.mean(-adv * logp) + 1e-3 * kl, "nll": -logp.mean(), "kl": kl,
                 "kl_term": 1e-3 * kl, "pg": np.mean(-adv * logp), "advantage": adv.mean(),
                 "entropy": ent})
    loss, aux = losses.det_actor_loss(p, a, adv)  # entropy_coef 0.01
    _check(aux, {"loss": np.mean(-adv * logp) - 0.01 * ent, "pg": np.mean(-adv * logp),
                 "entropy": ent, "advantage": adv.mean()})
    y = np.eye(3)[a]
    dnll = 0.5 * (np.sum((y - p) ** 2, -1) / 1e-3 + 3 * np.log(1e-3))
    loss, aux = losses.det_nll_actor_loss(p, a, adv)  # entropy_coef 0.01, jitter 1e-3
    _check(aux, {"loss": np.mean(dnll * adv) - 0.01 * ent, "pg": np.mean(dnll * adv),
                 "nll": dnll.mean(), "entropy": ent, "advantage": adv.mean()})
    # no gradient reaches the advantages in any of them
    for f in (lambda x: losses.authors_actor_loss(p, cov, a, x, kl)[0],
              lambda x: losses.bayes_pg_actor_loss(p, cov, a, x, kl)[0],
              lambda x: losses.det_nll_actor_loss(p, a, x)[0]):
        assert not np.any(np.asarray(jax.grad(f)(jnp.asarray(adv))))


def test_critic_losses_log_their_terms():
    m = np.array([0.5, -1.0, 2.0, 0.0], np.float32)
    r = np.array([1.0, -0.5, 1.0, 0.5], np.float32)
    v = np.array([0.1, 0.5, 0.02, 1.0], np.float32)
    loss, aux = losses.det_critic_loss(m, r)
    mse = np.mean((r - m) ** 2)
    _check(aux, {"loss": 0.5 * mse, "value_mse": mse, "value": m.mean()})
    loss, aux = losses.bayes_critic_loss(m, v, r, 2.0)  # kl_weight 1e-3, jitter 1e-3
    s = v + 1e-3
    nll = 0.5 * ((r - m) ** 2 / s + np.log(s))
    _check(aux, {"loss": nll.mean() + 2e-3, "nll": nll.mean(), "kl": 2.0, "kl_term": 2e-3,
                 "value_mse": mse, "value_var": v.mean(), "value": m.mean()})
    g = jax.grad(lambda x: losses.bayes_critic_loss(m, v, x, 2.0)[0])(jnp.asarray(r))
    assert not np.any(np.asarray(g))  # the returns are targets


def test_log_prob_and_entropy_floors():
    p = np.array([[1.0, 0.0, 0.0], [0.2, 0.3, 0.5]], np.float32)
    a = np.array([1, 2], np.int32)
    np.testing.assert_allclose(np.asarray(losses.log_prob(p, a)), [np.log(1e-8), np.log(0.5)],
                               rtol=1e-6)
    np.testing.assert_allclose(np.asarray(losses.entropy(p)), [0.0, np_entropy(p[1:])[0]],
                               rtol=1e-6, atol=1e-7)
    with pytest.raises(ValueError, match=r"kl_mode: must be one of \('once', 'literal'\), "
                                         "got 'twice'"):
        losses.bayes_actor_loss(p, np.zeros((2, 3, 3), np.float32), a, np.ones(2), 0.0,
                                kl_mode="twice")


def test_simplex_basis_is_orthonormal_and_orthogonal_to_ones():
    for n in (2, 3, 5):
        q = np.asarray(losses.simplex_basis(n), np.float64)
        assert q.shape == (n, n - 1)
        np.testing.assert_allclose(q.T @ q, np.eye(n - 1), atol=1e-6)
        np.testing.assert_allclose(q.T @ np.ones(n), 0.0, atol=1e-6)
    q3 = np.asarray(losses.simplex_basis(3))  # the Helmert columns, written out
    np.testing.assert_allclose(q3, [[1 / np.sqrt(2), 1 / np.sqrt(6)],
                                    [-1 / np.sqrt(2), 1 / np.sqrt(6)],
                                    [0.0, -2 / np.sqrt(6)]], atol=1e-6)
    assert losses.simplex_basis(3, jnp.float16).dtype == jnp.float16


def test_gaussian_nll_floor_grows_with_the_trace():
    """S = sym(cov) + (jitter + 1e-5 tr(cov)/n) I: at covariances of 1e4 the relative floor is
    what the value sees, and an asymmetric input is symmetrised first."""
    y = np.array([1.0, 0.0, 0.0])
    m = np.array([0.6, 0.3, 0.1])
    big = np.diag([2e4, 1e4, 3e4])
    floor = 1e-3 + 1e-5 * np.trace(big) / 3
    s = big + floor * np.eye(3)
    r = y - m
    want = 0.5 * (r @ np.linalg.solve(s, r) + np.linalg.slogdet(s)[1])
    with jax.enable_x64(True):
        got = float(losses.gaussian_nll(y, m, big, 1e-3))
        assert got == pytest.approx(want, rel=1e-9)
        skew = np.array([[1.0, 0.4, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
        sym = 0.5 * (skew + skew.T) + (1e-3 + 1e-5) * np.eye(3)
        want = 0.5 * (r @ np.linalg.solve(sym, r) + np.linalg.slogdet(sym)[1])
        assert float(losses.gaussian_nll(y, m, skew)) == pytest.approx(want, rel=1e-9)
        # a trace rounded below zero adds no negative floor
        neg = -1e-9 * np.eye(3)
        s = neg + 1e-3 * np.eye(3)
        want = 0.5 * (r @ np.linalg.solve(s, r) + np.linalg.slogdet(s)[1])
        assert float(losses.gaussian_nll(y, m, neg)) == pytest.approx(want, rel=1e-9)


def test_simplex_nll_is_the_full_nll_on_the_simplex():
    """With cov 1 = 0 and 1^T (y - mean) = 0 the NLL in the complement of 1 (plus
    0.5 log jitter) equals the NLL of cov + jitter I in all n dimensions."""
    p, cov, a, _ = _batch()
    with jax.enable_x64(True):
        got = np.asarray(losses.simplex_nll(np.eye(3)[a], p.astype(np.float64),
                                            cov.astype(np.float64), 1e-2))
    np.testing.assert_allclose(got, np_nll(p.astype(np.float64), cov, a, 1e-2), rtol=1e-5)


def test_gaussian_and_simplex_nll_take_any_leading_axes_and_their_defaults():
    """gaussian_nll and simplex_nll are per row of [..., n]: two leading axes give the rows'
    values one by one; simplex_nll's jitter and bayes_actor_loss's covariance gradient default
    to what their signatures say (1e-3; on)."""
    p, cov, a, adv = _batch()
    y = np.eye(3, dtype=np.float32)[a]
    rows = np.stack([p, p[::-1]]), np.stack([cov, cov[::-1]]), np.stack([y, y[::-1]])
    m2, c2, y2 = (jnp.asarray(x) for x in rows)  # [2, T, ...]
    g = np.asarray(losses.gaussian_nll(y2, m2, c2, 1e-2))
    s = np.asarray(losses.simplex_nll(y2, m2, c2, 1e-2))
    for i in range(2):
        for t in range(T):
            assert g[i, t] == pytest.approx(float(losses.gaussian_nll(
                rows[2][i, t], rows[0][i, t], rows[1][i, t], 1e-2)), rel=1e-5)
    np.testing.assert_allclose(s[0], np_nll(p, cov, a, 1e-2), rtol=1e-4)
    np.testing.assert_allclose(s[1], np_nll(p, cov, a, 1e-2)[::-1], rtol=1e-4)
    np.testing.assert_allclose(np.asarray(losses.simplex_nll(y, p, cov)),
                               np.asarray(losses.simplex_nll(y, p, cov, 1e-3)), rtol=1e-6)

    def f(c, **kw):
        return losses.bayes_actor_loss(p, c, a, adv, 1.0, **kw)[0]

    np.testing.assert_allclose(np.asarray(jax.grad(f)(jnp.asarray(cov))),
                               np.asarray(jax.grad(f)(jnp.asarray(cov), cov_gradient=True)))
    assert np.any(np.asarray(jax.grad(f)(jnp.asarray(cov))))
