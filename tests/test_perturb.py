"""bac.rl.perturb: noise statistics, SNR, attack losses, FGSM and PGD against references.

Every jitted function sees one batch shape ([16, 32, 32, 1]) so it compiles once per file.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from bac.report import stats
from bac.rl import networks, perturb

# Narrow actors: same layouts and moment propagation as the real ones, cheap to compile.
CHANNELS = [4, 4, 4, 4, 8, 8, 8, 8, 8, 8]


def _obs(key, b=16):
    """Random depth-like images in the interior of [0, 1] (so small attacks are not clipped)."""
    return jax.random.uniform(key, (b, 32, 32, 1), jnp.float32, 0.3, 0.7)


PGD_STEPS = 10


def _attack_fns(apply, params, kind):
    """Jitted (loss(obs, a) [B], fgsm(obs, a, eps), pgd(key, obs, a, eps)) for one actor."""

    def loss(obs, action):
        pm, pc = apply(params, obs)
        return perturb.action_loss(pm, pc, action, kind)

    def fgsm(obs, action, eps):
        return perturb.fgsm(lambda x: loss(x, action), obs, eps)

    def pgd(key, obs, action, eps):
        # batch-norm couples the batch, so the best iterate is picked for the whole batch
        return perturb.pgd(key, lambda x: loss(x, action), obs, eps, PGD_STEPS, 0.25,
                           per_sample=False)

    return jax.jit(loss), jax.jit(fgsm), jax.jit(pgd)


@pytest.fixture(scope="module", params=["bayes", "det"])
def actor(request):
    """(kind, apply, params, {loss kind: jitted attack fns}) of a narrow random-init actor.

    Module-scoped so each function compiles once for the whole file.
    """
    net = networks.make_actor(request.param, channels=CHANNELS)
    params = net.init(jax.random.PRNGKey(3))
    apply = jax.jit(lambda p, o: net.apply(p, o))
    kinds = ("ce", "nll") if request.param == "bayes" else ("ce",)
    return request.param, apply, params, {k: _attack_fns(apply, params, k) for k in kinds}


# ------------------------------------------------------------------------------------ noise


def test_gaussian_noise_statistics_unclipped():
    obs = jnp.full((64, 32, 32, 1), 0.5, jnp.float32)
    sigma = 0.2
    noisy, noise = perturb.gaussian(jax.random.PRNGKey(0), obs, sigma, clip=False)
    n = np.asarray(noise, np.float64).ravel()
    # mean within 5 standard errors of 0; std within 2 % (n = 65536: rel. s.e. of std ~ 0.3 %)
    assert abs(n.mean()) < 5 * sigma / np.sqrt(n.size)
    assert abs(n.std() / sigma - 1) < 0.02
    np.testing.assert_allclose(np.asarray(noisy), np.asarray(obs) + np.asarray(noise), atol=1e-7)
    assert noisy.min() < 0.0 or noisy.max() > 1.0  # unclipped really is unclipped


def test_gaussian_noise_per_sample_sigma_and_clip():
    obs = jax.random.uniform(jax.random.PRNGKey(1), (4, 32, 32, 1))
    sigmas = jnp.array([0.0, 1e-3, 0.1, 0.5])
    raw, raw_noise = perturb.gaussian(jax.random.PRNGKey(2), obs, sigmas, clip=False)
    stds = np.asarray(raw_noise).reshape(4, -1).std(axis=1)
    assert stds[0] == 0.0
    np.testing.assert_allclose(stds[1:], sigmas[1:], rtol=0.1)
    clipped, noise = perturb.gaussian(jax.random.PRNGKey(2), obs, sigmas, clip=True)
    assert float(clipped.min()) >= 0.0 and float(clipped.max()) <= 1.0
    # clipping is applied to the same draw, and the returned noise is what was really added
    np.testing.assert_allclose(np.asarray(clipped), np.clip(np.asarray(raw), 0, 1), atol=1e-7)
    np.testing.assert_allclose(np.asarray(noise), np.asarray(clipped - obs), atol=1e-7)


def test_snr_matches_numpy():
    rng = np.random.default_rng(0)
    x = rng.uniform(0, 1, (8, 32, 32, 1)).astype(np.float32)
    n = rng.normal(0, 0.1, x.shape).astype(np.float32)
    want = 10 * np.log10(np.sum(x.astype(np.float64) ** 2) / np.sum(n.astype(np.float64) ** 2))
    sx, sn = np.sum(x.astype(np.float64) ** 2), np.sum(n.astype(np.float64) ** 2)
    got = stats.snr_db(float(sx), float(sn))
    assert got == pytest.approx(want, abs=1e-9)
    assert stats.snr_db(1.0, 0.0) == np.inf


# ----------------------------------------------------------------------------- attack losses


def test_action_loss_against_closed_forms():
    rng = np.random.default_rng(1)
    logits = rng.normal(size=(5, 3))
    p = np.exp(logits) / np.exp(logits).sum(1, keepdims=True)
    a_half = rng.normal(size=(5, 3, 3)) * 0.1
    # A softmax covariance J A Aᵀ Jᵀ (J = diag(p) − p pᵀ), the only kind the actors produce:
    # the all-ones vector is in its null space, which the shared stable NLL relies on.
    jac = np.einsum("bi,ij->bij", p, np.eye(3)) - np.einsum("bi,bj->bij", p, p)
    cov = jac @ a_half @ np.transpose(a_half, (0, 2, 1)) @ jac
    action = np.array([0, 1, 2, 1, 0])
    ce = perturb.action_loss(jnp.asarray(p), jnp.asarray(cov), jnp.asarray(action), "ce")
    np.testing.assert_allclose(np.asarray(ce), -np.log(p[np.arange(5), action]), rtol=1e-5)
    want = []
    for i in range(5):
        r = np.eye(3)[action[i]] - p[i]
        s = cov[i] + 1e-3 * np.eye(3)
        want.append(r @ np.linalg.inv(s) @ r + np.log(np.linalg.det(s)))
    nll = perturb.action_loss(jnp.asarray(p), jnp.asarray(cov), jnp.asarray(action), "nll")
    np.testing.assert_allclose(np.asarray(nll), want, rtol=1e-4)
    with pytest.raises(ValueError, match="attack_loss"):
        perturb.action_loss(jnp.asarray(p), jnp.asarray(cov), jnp.asarray(action), "hinge")


def test_fgsm_matches_closed_form_on_linear_softmax():
    # loss = -log softmax(W^T x)[a]: d loss / dx = W (p - y), so FGSM is x + eps sign(W (p - y)).
    rng = np.random.default_rng(2)
    w = rng.normal(size=(6, 3)).astype(np.float32)
    x = rng.uniform(0.3, 0.7, (4, 6)).astype(np.float32)
    a = np.array([0, 2, 1, 0])

    def loss_fn(xx):
        p = jax.nn.softmax(xx @ w)
        return perturb.action_loss(p, jnp.zeros((4, 3, 3)), jnp.asarray(a), "ce")

    eps = 0.05
    adv, noise = perturb.fgsm(loss_fn, jnp.asarray(x), eps)
    logits = x @ w
    p = np.exp(logits) / np.exp(logits).sum(1, keepdims=True)
    grad = (p - np.eye(3)[a]) @ w.T
    np.testing.assert_allclose(np.asarray(adv), x + eps * np.sign(grad), atol=1e-6)
    np.testing.assert_allclose(np.asarray(noise), eps * np.sign(grad), atol=1e-6)


# ------------------------------------------------------------------ attacks on the real actors


# the NLL attack is meant for the Bayesian actor: DET gets the cross-entropy one only
@pytest.mark.parametrize("actor,loss_kind", [("bayes", "ce"),
                                             pytest.param("bayes", "nll", marks=pytest.mark.heavy),
                                             ("det", "ce")], indirect=["actor"])
def test_fgsm_raises_loss_within_eps(actor, loss_kind):
    kind, apply, params, fns = actor
    loss, fgsm, _ = fns[loss_kind]
    obs = _obs(jax.random.PRNGKey(4))
    action = jnp.argmax(apply(params, obs)[0], axis=-1)
    # FGSM is a first-order step: the random-init Bayes actor's NLL is far from linear at 1e-2.
    # The NLL depends on the predictive covariance, so raising it needs the gradient through the
    # variance propagation, not only through the mean path.
    eps = 0.01 if loss_kind == "ce" else 1e-3
    adv, noise = fgsm(obs, action, eps)
    assert float(jnp.max(jnp.abs(adv - obs))) <= eps + 1e-6
    assert float(adv.min()) >= 0.0 and float(adv.max()) <= 1.0
    np.testing.assert_allclose(np.asarray(noise), np.asarray(adv - obs), atol=1e-7)
    before, after = np.asarray(loss(obs, action)), np.asarray(loss(adv, action))
    assert after.mean() > before.mean()
    assert np.mean(after > before) >= 0.8


def test_pgd_at_least_fgsm_and_within_eps(actor):
    kind, apply, params, fns = actor
    loss, fgsm, pgd = fns["ce"]
    obs = _obs(jax.random.PRNGKey(6))
    action = jnp.argmax(apply(params, obs)[0], axis=-1)
    for eps in (0.01, 0.1):
        adv_f, _ = fgsm(obs, action, eps)
        adv_p, noise_p = pgd(jax.random.PRNGKey(7), obs, action, eps)
        assert float(jnp.max(jnp.abs(noise_p))) <= eps + 1e-6
        assert float(adv_p.min()) >= 0.0 and float(adv_p.max()) <= 1.0
        l_f, l_p = np.asarray(loss(adv_f, action)), np.asarray(loss(adv_p, action))
        assert l_p.mean() >= l_f.mean() - 1e-5, (eps, l_p.mean(), l_f.mean())


def test_no_nan_at_strongest_levels(actor):
    kind, apply, params, fns = actor
    loss, fgsm, pgd = fns["ce"]
    obs = jax.random.uniform(jax.random.PRNGKey(8), (16, 32, 32, 1))
    action = jnp.argmax(apply(params, obs)[0], axis=-1)
    noisy, _ = perturb.gaussian(jax.random.PRNGKey(9), obs, 0.5)
    outs = [noisy, fgsm(obs, action, 0.2)[0], pgd(jax.random.PRNGKey(10), obs, action, 0.2)[0]]
    for x in outs:
        pm, pc = apply(params, x)
        for arr in (x, pm, pc, loss(x, action)):
            assert bool(jnp.all(jnp.isfinite(arr)))


# ------------------------------------------------------------------------- noise in metres


def test_gaussian_metres_std_mean_and_no_clipping():
    # sigma in metres on the raw depth -> std sigma / 8 on the normalised image; images near
    # 0 and near 1 keep zero-mean noise (no clipping), and values leave [0, 1].
    obs = jnp.concatenate([jnp.full((32, 32, 32, 1), 0.01), jnp.full((32, 32, 32, 1), 0.99)])
    sigma = jnp.concatenate([jnp.full((32,), 0.4), jnp.full((32,), 2.0)])
    out, noise = jax.jit(perturb.gaussian_metres, static_argnums=3)(
        jax.random.PRNGKey(5), obs, sigma, 8.0)
    n = np.asarray(noise, np.float64)
    for sl, s_m in ((slice(0, 32), 0.4), (slice(32, 64), 2.0)):
        x = n[sl].ravel()
        se = (s_m / 8.0) / np.sqrt(x.size)
        assert abs(x.mean()) < 4 * se  # no clipping bias
        assert x.std() == pytest.approx(s_m / 8.0, rel=0.01)
    np.testing.assert_allclose(np.asarray(out) - np.asarray(obs), n, atol=1e-7)
    assert float(out.min()) < 0.0 and float(out.max()) > 1.0


def test_depth_to_obs_is_the_env_pipeline():
    # The metres noise goes through the env's own normalisation: envs/env.py Env._obs.
    from types import SimpleNamespace

    from envs import env as env_mod

    depth = np.random.default_rng(1).uniform(0.05, 8.0, (32, 32)).astype(np.float32)
    fake_env = SimpleNamespace(max_depth=env_mod.FAR)
    want = np.asarray(env_mod.Env._obs(fake_env, jnp.asarray(depth)))[..., 0]
    got = np.asarray(perturb.depth_to_obs(jnp.asarray(depth), env_mod.FAR))
    np.testing.assert_array_equal(got, want)
    assert env_mod.FAR == 8.0
