"""bac.rl.networks: full-covariance reference, Monte Carlo over sampled weights, PSD, interfaces."""

import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from bac.core import gaussian, variational
from bac.rl import networks
from bac.rl.critic import make_critic

NARROW = (4, 4, 4, 4, 6, 6, 6, 8, 8, 8)  # the authors' layout, narrower channels


@pytest.fixture(scope="module")
def authors():
    net = networks.make_actor("bayes", "authors")
    params = net.init(jax.random.PRNGKey(0))
    return net, params, jax.jit(net.apply)


def _images(kind, b=4, seed=0):
    r = np.random.default_rng(seed)
    if kind == "random":
        return r.uniform(0, 1, (b, 32, 32, 1)).astype(np.float32)
    if kind == "noisy":
        base = np.linspace(0, 1, 32, dtype=np.float32)[None, None, :, None]
        return np.clip(base + 0.3 * r.standard_normal((b, 32, 32, 1)), 0, 1).astype(np.float32)
    if kind == "zeros":
        return np.zeros((b, 32, 32, 1), np.float32)
    return np.ones((b, 32, 32, 1), np.float32)


# ----------------------------------------------------------------------------- full-covariance ref
#
# The authors' representation: per channel, the full spatial covariance [B, C, HW, HW]. Convs read
# only its diagonal (as their code does) but write a full spatial covariance (the shared weights
# correlate output positions); elementwise maps scale it by g gᵀ; pooling selects rows/columns at
# the argmax of the mean. Written with explicit index matrices in float64 numpy.


def _softplus(x):
    return np.log1p(np.exp(x))


def _same_pads(n, k, s):
    out = -(-n // s)
    total = max((out - 1) * s + k - n, 0)
    return total // 2, total - total // 2


def _patch_index(h, w, k, stride, padding):
    """[N_out, k*k] flat input position (or -1 for padding) of each patch element."""
    if padding == "VALID":
        (pt, _), (pl, _) = (0, 0), (0, 0)
        oh, ow = (h - k) // stride + 1, (w - k) // stride + 1
    else:
        pt, pl = _same_pads(h, k, stride)[0], _same_pads(w, k, stride)[0]
        oh, ow = -(-h // stride), -(-w // stride)
    idx = np.full((oh * ow, k * k), -1)
    for i, j, dy, dx in itertools.product(range(oh), range(ow), range(k), range(k)):
        y, x = i * stride + dy - pt, j * stride + dx - pl
        if 0 <= y < h and 0 <= x < w:
            idx[i * ow + j, dy * k + dx] = y * w + x
    return idx, (oh, ow)


def _ref_conv(m, cov, wm, s2, stride, padding):
    """m [B, H, W, C], cov [B, C, HW, HW] -> mean [B, H', W', O], cov [B, O, N', N']."""
    b, h, w, c = m.shape
    k, o = wm.shape[0], wm.shape[3]
    idx, (oh, ow) = _patch_index(h, w, k, stride, padding)
    n_out = oh * ow
    var = np.diagonal(cov, axis1=2, axis2=3)  # [B, C, HW]: only the diagonal is read
    xm = m.reshape(b, h * w, c)
    # Linear map per output channel: A[o, p, q*C + c] = W[dy, dx, c, o] for q = idx[p, dy*k+dx].
    a = np.zeros((o, n_out, h * w * c))
    wflat = wm.reshape(k * k, c, o)
    pos, off = np.nonzero(idx >= 0)
    q = idx[pos, off]
    for ci in range(c):  # (p, q) pairs are distinct for a fixed channel: plain assignment
        a[:, pos, q * c + ci] = wflat[off, ci, :].T
    x = xm.reshape(b, -1)
    v = np.transpose(var, (0, 2, 1)).reshape(b, -1)
    mean = np.einsum("opq,bq->bpo", a, x)
    cov_out = np.stack([(a * v[bi]) @ np.swapaxes(a, 1, 2) for bi in range(b)])
    # Weight-variance part: σ_k² (Σ_a x̄_i[a] x̄_j[a] + δ_ij Σ_a v_i[a]) over patch elements a.
    patches = np.zeros((b, n_out, k * k, c))
    pvar = np.zeros_like(patches)
    patches[:, pos, off] = xm[:, q]
    pvar[:, pos, off] = np.transpose(var, (0, 2, 1))[:, q]
    pp = np.einsum("bpec,bqec->bpq", patches, patches, optimize=True)
    pp += np.einsum("bpec->bp", pvar)[:, :, None] * np.eye(n_out)
    cov_out += s2[None, :, None, None] * pp[:, None]
    return mean.reshape(b, oh, ow, o), cov_out


def _ref_elu(m, cov):
    g = np.where(m > 0, 1.0, np.exp(np.minimum(m, 0)))  # [B, H, W, C]
    b, h, w, c = m.shape
    g = np.transpose(g.reshape(b, h * w, c), (0, 2, 1))
    return np.where(m > 0, m, np.expm1(np.minimum(m, 0))), cov * g[..., :, None] * g[..., None, :]


def _ref_bn(m, cov, eps):
    mu = m.mean(axis=(0, 1, 2))
    var = m.var(axis=(0, 1, 2))
    return (m - mu) / np.sqrt(var + eps), cov / (var + eps)[None, :, None, None]


def _ref_pool(m, cov):
    b, h, w, c = m.shape
    oh, ow = -(-h // 2), -(-w // 2)
    mean = np.zeros((b, oh, ow, c))
    sel = np.zeros((b, c, oh * ow), int)
    for bi, ci, i, j in itertools.product(range(b), range(c), range(oh), range(ow)):
        cands = [(y, x) for y in (2 * i, 2 * i + 1) for x in (2 * j, 2 * j + 1) if y < h and x < w]
        vals = [m[bi, y, x, ci] for y, x in cands]
        y, x = cands[int(np.argmax(vals))]
        mean[bi, i, j, ci] = m[bi, y, x, ci]
        sel[bi, ci, i * ow + j] = y * w + x
    cov_out = np.stack([np.stack([cov[bi, ci][np.ix_(sel[bi, ci], sel[bi, ci])]
                                  for ci in range(c)]) for bi in range(b)])
    return mean, cov_out


def ref_actor(cfg, params, obs):
    """Full-covariance reference of the authors' actor (eval mode). Returns (p, cov) float64."""
    m = obs.astype(np.float64)
    b = m.shape[0]
    cov = np.zeros((b, 1, 32 * 32, 32 * 32))
    for i, s in enumerate(cfg.convs):
        lay = params[f"conv{i + 1}"]
        s2 = _softplus(np.asarray(lay["rho"], np.float64)).reshape(-1)
        m, cov = _ref_conv(m, cov, np.asarray(lay["mean"], np.float64), s2, s.stride, s.padding)
        m, cov = _ref_elu(m, cov)
        m, cov = _ref_bn(m, cov, cfg.bn_eps)
        if s.pool:
            m, cov = _ref_pool(m, cov)
    # Flatten HWC; the stored covariance is block-diagonal over channels.
    _, h, w, c = m.shape
    x = m.reshape(b, -1)
    sig = np.zeros((b, h * w * c, h * w * c))
    for ci in range(c):
        pos = np.arange(h * w) * c + ci
        sig[:, pos[:, None], pos[None, :]] = cov[:, ci]
    fc = params["fc"]
    wm = np.asarray(fc["mean"], np.float64)
    s2 = _softplus(np.asarray(fc["rho"], np.float64)).reshape(-1)
    lm = x @ wm
    second = np.sum(x * x, -1) + np.trace(sig, axis1=1, axis2=2)
    lcov = np.einsum("iu,bij,jv->buv", wm, sig, wm) + second[:, None, None] * np.diag(s2)[None]
    e = np.exp(lm - lm.max(-1, keepdims=True))
    p = e / e.sum(-1, keepdims=True)
    jac = np.einsum("bi,ij->bij", p, np.eye(3)) - np.einsum("bi,bj->bij", p, p)
    return p, np.einsum("bij,bjk,blk->bil", jac, lcov, jac)


@pytest.mark.parametrize("rho", [-6.9, -4.6])
def test_diagonal_matches_full_covariance_reference(rho):
    net = networks.make_actor("bayes", "authors", channels=NARROW, rho_init=rho)
    params = net.init(jax.random.PRNGKey(3))
    obs = _images("random", b=3, seed=1)
    rp, rc = ref_actor(net.config, params, obs)
    with jax.enable_x64(True):
        p64 = jax.tree_util.tree_map(lambda a: jnp.asarray(np.asarray(a, np.float64)), params)
        p, c = jax.jit(net.apply)(p64, jnp.asarray(obs, jnp.float64))
        p, c = np.asarray(p), np.asarray(c)
    assert p.dtype == np.float64
    np.testing.assert_allclose(p, rp, rtol=1e-5)
    for bi in range(3):
        np.testing.assert_allclose(c[bi], rc[bi], rtol=1e-5, atol=1e-5 * np.abs(rc[bi]).max())


# ----------------------------------------------------------------------------- Monte Carlo chains


def _mc_weights(key, lay, n):
    eps = jax.random.normal(key, (n, *lay["mean"].shape))
    return lay["mean"] + jnp.sqrt(variational.variance(lay)) * eps


def test_monte_carlo_dense_chain():
    """Deterministic x -> Bayes dense -> ELU -> Bayes dense (full cov) -> softmax.

    Each layer's inputs are independent (the first layer's outputs use disjoint weights), so only
    the Taylor steps approximate; variances are kept small so that error is small.
    """
    n = 50_000
    k1, k2, k3, k4, kx = jax.random.split(jax.random.PRNGKey(4), 5)
    l1 = variational.init(k1, (16, 12), mean_std=0.3, rho_init=variational.softplus_inverse(1e-3))
    l2 = variational.init(k2, (12, 3), mean_std=0.3, rho_init=variational.softplus_inverse(1e-3))
    x = jax.random.normal(kx, (16,))
    w1, w2 = _mc_weights(k3, l1, n), _mc_weights(k4, l2, n)
    h = jnp.einsum("i,nij->nj", x, w1)
    logits = jnp.einsum("nj,njk->nk", jax.nn.elu(h), w2)
    probs = np.asarray(jax.nn.softmax(logits), np.float64)
    logits = np.asarray(logits, np.float64)
    m, v = gaussian.dense(x, None, l1["mean"], variational.variance(l1))
    np.testing.assert_allclose(np.asarray(h).var(0), v, rtol=0.02)
    m, v = gaussian.activation("elu", m, v)
    lm, lc = gaussian.dense_cov(m, v, l2["mean"], variational.variance(l2))
    # Taylor's mean bias through ELU is at most 0.5·v_j per hidden unit (ELU'' <= 1).
    bias = np.abs(np.asarray(l2["mean"])).T @ (0.5 * np.asarray(v))
    assert np.all(np.abs(logits.mean(0) - lm) < bias + 5 * np.sqrt(np.diag(lc) / n))
    np.testing.assert_allclose(np.cov(logits.T), lc, rtol=0.05, atol=0.05 * np.abs(lc).max())
    p, c = gaussian.softmax(lm, lc)
    np.testing.assert_allclose(probs.mean(0), p, atol=0.01)
    np.testing.assert_allclose(np.cov(probs.T), c, rtol=0.1, atol=0.1 * np.abs(c).max())


def test_monte_carlo_conv_chain():
    """Deterministic image -> Bayes 3×3 conv -> ELU -> Bayes 1×1 conv, per-element moments.

    A 1×1 conv reads one position's channels, which come from different (independent) kernels.
    """
    n = 20_000
    kx, k1, k2, k3, k4 = jax.random.split(jax.random.PRNGKey(5), 5)
    x = jax.random.uniform(kx, (1, 6, 6, 1))
    rho = variational.softplus_inverse(3e-3)
    l1 = variational.init(k1, (3, 3, 1, 4), mean_std=0.3, rho_init=rho)
    l2 = variational.init(k2, (1, 1, 4, 3), mean_std=0.3, rho_init=rho)
    w1, w2 = _mc_weights(k3, l1, n), _mc_weights(k4, l2, n)

    def one(ws):
        h = jax.lax.conv_general_dilated(x, ws[0], (1, 1), "SAME",
                                         dimension_numbers=("NHWC", "HWIO", "NHWC"))
        return jnp.einsum("bhwc,co->bhwo", jax.nn.elu(h), ws[1][0, 0])[0]

    z = np.asarray(jax.lax.map(one, (w1, w2), batch_size=5000), np.float64)
    m, v = gaussian.conv2d(x, None, l1["mean"], variational.variance(l1))
    m, v = gaussian.activation("elu", m, v)
    m, v = gaussian.conv2d(m, v, l2["mean"], variational.variance(l2))
    sd = np.sqrt(np.asarray(v[0]))
    assert np.all(np.abs(z.mean(0) - m[0]) < 0.05 * sd + 5 * sd / np.sqrt(n))
    np.testing.assert_allclose(z.var(0), v[0], rtol=0.08)


# ----------------------------------------------------------------------------- network properties


@pytest.mark.parametrize("kind", ["random", "noisy", "zeros", "ones"])
def test_actor_cov_symmetric_psd(authors, kind):
    _, params, apply = authors
    p, c = apply(params, _images(kind))
    p, c = np.asarray(p, np.float64), np.asarray(c, np.float64)
    assert np.all(np.isfinite(p)) and np.all(np.isfinite(c))
    np.testing.assert_allclose(p.sum(-1), 1.0, rtol=1e-5)
    np.testing.assert_array_equal(c, np.swapaxes(c, 1, 2))
    eig = np.linalg.eigvalsh(c)
    assert np.all(eig >= -1e-6 * (1.0 + np.abs(c).max(axis=(1, 2)))[:, None])


def test_bayes_mean_equals_det_with_mean_weights(authors):
    net, params, apply = authors
    det = networks.make_actor("det", "authors")
    obs = _images("random")
    p, _ = apply(params, obs)
    pd, cd = jax.jit(det.apply)(variational.means(params), obs)
    np.testing.assert_allclose(p, pd, rtol=1e-5, atol=1e-6)
    assert not np.any(np.asarray(cd))
    assert jax.tree_util.tree_structure(det.init(jax.random.PRNGKey(0))) == \
        jax.tree_util.tree_structure(variational.sample(jax.random.PRNGKey(1), params))


def test_paper_layout_and_vmap():
    for kind in ("bayes", "det"):
        net = networks.make_actor(kind, "paper")
        params = net.init(jax.random.PRNGKey(0))
        assert params["fc"]["mean" if kind == "bayes" else "w"].shape == (4 * 4 * 128, 3)
        obs = jnp.asarray(_images("random", b=6)).reshape(2, 3, 32, 32, 1)
        p, c = jax.jit(jax.vmap(lambda o, n=net, q=params: n.apply(q, o)))(obs)
        assert p.shape == (2, 3, 3) and c.shape == (2, 3, 3, 3)


def test_dropout_in_train_mode(authors):
    net, params, _ = authors
    obs = _images("random")
    with pytest.raises(ValueError, match="key"):
        net.apply(params, obs, train=True)
    f = jax.jit(lambda k: net.apply(params, obs, key=k, train=True))
    a, b, c = f(jax.random.PRNGKey(1)), f(jax.random.PRNGKey(1)), f(jax.random.PRNGKey(2))
    np.testing.assert_array_equal(a[0], b[0])
    assert not np.allclose(a[0], c[0])


def test_critics():
    obs = _images("random")
    det, bayes = make_critic("det"), make_critic("bayes")
    pd, pb = det.init(jax.random.PRNGKey(0)), bayes.init(jax.random.PRNGKey(0))
    assert pd["dense1"]["w"].shape == (64, 400)  # VALID: 32→15→6→2, pool → 1×1×64
    vm, vv = jax.jit(det.apply)(pd, obs)
    assert vm.shape == (4,) and not np.any(np.asarray(vv))
    bm, bv = jax.jit(bayes.apply)(pb, obs)
    assert bm.shape == bv.shape == (4,) and np.all(np.asarray(bv) > 0)
    dm, _ = jax.jit(det.apply)(variational.means(pb), obs)
    np.testing.assert_allclose(bm, dm, rtol=1e-5, atol=1e-6)


def test_bad_inputs():
    with pytest.raises(ValueError, match="kind"):
        networks.make_actor("mc")
    with pytest.raises(ValueError, match="layout"):
        networks.make_actor("bayes", "resnet")
    with pytest.raises(ValueError, match="bogus"):
        networks.make_actor("bayes", bogus=1)
    with pytest.raises(ValueError, match="channels"):
        networks.make_actor("bayes", channels=(4, 4))
    with pytest.raises(ValueError, match="bogus"):
        make_critic("det", bogus=1)
    net = networks.make_actor("det")
    with pytest.raises(ValueError, match="obs"):
        net.apply(net.init(jax.random.PRNGKey(0)), jnp.zeros((2, 28, 28, 1)))


@pytest.mark.heavy
def test_jit_grad_through_actors_and_critics():
    """Reverse mode under jit (reduce_window needs constant inits for its VJP), params and obs."""
    obs = jnp.asarray(_images("random", b=2))
    for net in (networks.make_actor("bayes", channels=NARROW), networks.make_actor(
            "det", channels=NARROW), make_critic("bayes"), make_critic("det")):
        params = net.init(jax.random.PRNGKey(0))

        def f(p, o, n=net):
            mean, var = n.apply(p, o, key=jax.random.PRNGKey(1), train=True)
            weights = jnp.arange(1.0, 4.0) if mean.ndim > 1 else 1.0  # softmax sums to 1
            return jnp.sum(mean * weights) + jnp.sum(var)

        gp, go = jax.jit(jax.grad(f, argnums=(0, 1)))(params, obs)
        leaves = jax.tree_util.tree_leaves(gp)
        assert all(np.all(np.isfinite(x)) for x in leaves) and np.all(np.isfinite(go))
        assert np.any(np.asarray(go) != 0)
