"""bac.core.gaussian against closed-form moments (numpy by hand), Monte Carlo, check_grads."""

import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads

from bac.core import gaussian

RNG = np.random.default_rng(0)  # reseeded per test (conftest)


def _rand(*shape, scale=1.0):
    return (scale * RNG.standard_normal(shape)).astype(np.float32)


def _pos(*shape, scale=1.0):
    return (scale * RNG.uniform(0.1, 1.0, shape)).astype(np.float32)


def _close(a, b, rtol=2e-5, atol=1e-6):
    np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=rtol, atol=atol)


# ----------------------------------------------------------------------------- numpy references


def np_dense(xm, xv, wm, wv):
    """E[xᵀw], Var[xᵀw] = Σ(v_x v_w + v_x w̄² + x̄² v_w) for independent x, w."""
    wv = np.broadcast_to(wv, wm.shape)
    mean = np.einsum("bi,ij->bj", xm, wm)
    var = np.einsum("bi,ij->bj", xv, wv) + np.einsum("bi,ij->bj", xv, wm**2) + np.einsum(
        "bi,ij->bj", xm**2, wv)
    return mean, var


def np_dense_cov(xm, xv, wm, wv):
    """Cov(y_j, y_k) = Σ_i v_i w̄_ij w̄_ik + δ_jk Σ_i (x̄_i² + v_i) v_w,ij."""
    wv = np.broadcast_to(wv, wm.shape)
    cov = np.einsum("bi,ij,ik->bjk", xv, wm, wm)
    diag = np.einsum("bi,ij->bj", xm**2 + xv, wv)
    cov += diag[:, :, None] * np.eye(wm.shape[1])[None]
    return xm @ wm, cov


def np_conv(xm, xv, wm, wv, stride, pads):
    """Per output position: the dense closed form over the zero-padded patch (loops)."""
    wv = np.broadcast_to(wv, wm.shape)
    kh, kw, _, o = wm.shape
    xm = np.pad(xm, [(0, 0), pads[0], pads[1], (0, 0)])
    xv = np.pad(xv, [(0, 0), pads[0], pads[1], (0, 0)])
    oh = (xm.shape[1] - kh) // stride + 1
    ow = (xm.shape[2] - kw) // stride + 1
    mean = np.zeros((xm.shape[0], oh, ow, o))
    var = np.zeros_like(mean)
    for i in range(oh):
        for j in range(ow):
            pm = xm[:, i * stride:i * stride + kh, j * stride:j * stride + kw, :]
            pv = xv[:, i * stride:i * stride + kh, j * stride:j * stride + kw, :]
            mean[:, i, j] = np.einsum("bhwc,hwco->bo", pm, wm)
            var[:, i, j] = (np.einsum("bhwc,hwco->bo", pv, wv + wm**2)
                            + np.einsum("bhwc,hwco->bo", pm**2, wv))
    return mean, var


def np_same_pads(n, k, s):
    out = -(-n // s)
    total = max((out - 1) * s + k - n, 0)
    return (total // 2, total - total // 2)


def np_max_pool(xm, xv, k, s, pads):
    xm = np.pad(xm, [(0, 0), pads[0], pads[1], (0, 0)], constant_values=-np.inf)
    xv = np.pad(xv, [(0, 0), pads[0], pads[1], (0, 0)])
    oh = (xm.shape[1] - k) // s + 1
    ow = (xm.shape[2] - k) // s + 1
    b, c = xm.shape[0], xm.shape[3]
    mean = np.zeros((b, oh, ow, c))
    var = np.zeros_like(mean)
    for bi, i, j, ci in itertools.product(range(b), range(oh), range(ow), range(c)):
        win_m = xm[bi, i * s:i * s + k, j * s:j * s + k, ci].ravel()
        win_v = xv[bi, i * s:i * s + k, j * s:j * s + k, ci].ravel()
        a = int(np.argmax(win_m))
        mean[bi, i, j, ci], var[bi, i, j, ci] = win_m[a], win_v[a]
    return mean, var


def np_softmax_cov(m, cov):
    e = np.exp(m - m.max(-1, keepdims=True))
    p = e / e.sum(-1, keepdims=True)
    jac = np.einsum("bi,ij->bij", p, np.eye(m.shape[-1])) - np.einsum("bi,bj->bij", p, p)
    return p, np.einsum("bij,bjk,blk->bil", jac, cov, jac)


# ----------------------------------------------------------------------------- closed forms


@pytest.mark.parametrize("per_unit", [True, False])
def test_dense_closed_form(per_unit):
    xm, xv, wm = _rand(4, 7), _pos(4, 7), _rand(7, 5)
    wv = _pos(1, 5) if per_unit else _pos(7, 5)
    m, v = gaussian.dense(xm, xv, wm, wv)
    rm, rv = np_dense(xm, xv, wm, wv)
    _close(m, rm)
    _close(v, rv)
    m0, v0 = gaussian.dense(xm, None, wm, wv)
    _close(v0, np_dense(xm, 0 * xv, wm, wv)[1])
    if per_unit:  # [n_out] broadcasts the same as [1, n_out]
        _close(gaussian.dense(xm, xv, wm, wv[0])[1], rv)


@pytest.mark.parametrize("per_unit", [True, False])
def test_dense_cov_closed_form(per_unit):
    xm, xv, wm = _rand(3, 6), _pos(3, 6), _rand(6, 4)
    wv = _pos(1, 4) if per_unit else _pos(6, 4)
    m, c = gaussian.dense_cov(xm, xv, wm, wv)
    rm, rc = np_dense_cov(xm, xv, wm, wv)
    _close(m, rm)
    _close(c, rc)
    # Its diagonal is the diagonal layer's variance.
    _close(np.diagonal(np.asarray(c), axis1=1, axis2=2), gaussian.dense(xm, xv, wm, wv)[1])


CONV_CASES = [
    # (H, W, C, O, k, stride, padding, per_kernel, fuse: True = grouped, False = none, or a name)
    (7, 6, 3, 4, 3, 1, "SAME", True, True),
    (7, 6, 3, 4, 3, 1, "SAME", True, False),
    (8, 7, 2, 3, 3, 2, "VALID", True, "block"),
    (8, 8, 2, 3, 5, 1, "VALID", True, True),
    (9, 7, 2, 3, 3, 2, "SAME", False, True),
    (9, 7, 2, 3, 4, 2, "VALID", False, False),
    (6, 6, 2, 2, 3, 2, ((1, 2), (0, 1)), True, True),
    (5, 5, 3, 2, 1, 1, "SAME", True, True),
]


@pytest.mark.parametrize("case", CONV_CASES)
def test_conv2d_closed_form(case):
    h, w, c, o, k, s, padding, per_kernel, fuse = case
    xm, xv, wm = _rand(2, h, w, c), _pos(2, h, w, c), _rand(k, k, c, o)
    wv = _pos(o) if per_kernel else _pos(k, k, c, o)
    if padding == "SAME":
        pads = [np_same_pads(h, k, s), np_same_pads(w, k, s)]
    elif padding == "VALID":
        pads = [(0, 0), (0, 0)]
    else:
        pads = padding
    m, v = gaussian.conv2d(xm, xv, wm, wv, stride=s, padding=padding, fuse=fuse)
    rm, rv = np_conv(xm, xv, wm, wv, s, pads)
    _close(m, rm, rtol=1e-4, atol=1e-5)
    _close(v, rv, rtol=1e-4, atol=1e-5)
    _, v0 = gaussian.conv2d(xm, None, wm, wv, stride=s, padding=padding, fuse=fuse)
    _close(v0, np_conv(xm, 0 * xv, wm, wv, s, pads)[1], rtol=1e-4, atol=1e-5)


@pytest.mark.parametrize("name", ["elu", "relu", "tanh"])
def test_activation_closed_form(name):
    m, v = _rand(50, scale=2.0), _pos(50)
    f = {"elu": lambda x: np.where(x > 0, x, np.exp(x) - 1),
         "relu": lambda x: np.maximum(x, 0), "tanh": np.tanh}[name]
    df = {"elu": lambda x: np.where(x > 0, 1.0, np.exp(x)),
          "relu": lambda x: (x > 0).astype(float), "tanh": lambda x: 1 - np.tanh(x) ** 2}[name]
    for fn in (name, {"elu": jax.nn.elu, "relu": jax.nn.relu, "tanh": jnp.tanh}[name]):
        om, ov = gaussian.activation(fn, m, v)
        _close(om, f(m))
        _close(ov, v * df(m) ** 2)


def test_activation_generic_jvp():
    m, v = _rand(40), _pos(40)
    om, ov = gaussian.activation(jnp.sin, m, v)
    _close(om, np.sin(m))
    _close(ov, v * np.cos(m) ** 2)
    with pytest.raises(ValueError, match="fn"):
        gaussian.activation("swish", m, v)


@pytest.mark.parametrize("hw,k,s,padding", [((8, 6), 2, 2, "SAME"), ((7, 7), 2, 2, "SAME"),
                                            ((7, 5), 2, 2, "VALID"), ((9, 8), 3, 2, "SAME"),
                                            ((6, 7), 3, 1, "VALID")])
def test_max_pool_closed_form(hw, k, s, padding):
    xm, xv = _rand(2, *hw, 3), _pos(2, *hw, 3)
    m, v = gaussian.max_pool(xm, xv, window=k, stride=s, padding=padding)
    pads = ([np_same_pads(hw[0], k, s), np_same_pads(hw[1], k, s)] if padding == "SAME"
            else [(0, 0), (0, 0)])
    rm, rv = np_max_pool(xm, xv, k, s, pads)
    _close(m, rm)
    _close(v, rv)


def test_max_pool_ties_take_first():
    xm = np.zeros((1, 2, 2, 1), np.float32)
    xv = np.arange(4, dtype=np.float32).reshape(1, 2, 2, 1) + 1
    m, v = gaussian.max_pool(xm, xv)
    assert float(v[0, 0, 0, 0]) == 1.0


def test_batch_norm_closed_form():
    xm, xv = _rand(4, 5, 5, 3, scale=3.0) + 2, _pos(4, 5, 5, 3)
    m, v = gaussian.batch_norm(xm, xv, eps=1e-4)
    mu = xm.mean(axis=(0, 1, 2))
    var = xm.var(axis=(0, 1, 2))
    _close(m, (xm - mu) / np.sqrt(var + 1e-4), rtol=1e-4, atol=1e-5)
    _close(v, xv / (var + 1e-4), rtol=1e-4)


def test_dropout_mask_squared():
    xm, xv = _rand(1000), _pos(1000)
    m, v = gaussian.dropout(jax.random.PRNGKey(0), xm, xv, 0.2)
    m, v = np.asarray(m), np.asarray(v)
    kept = m != 0
    _close(m[kept], xm[kept] / 0.8)
    _close(v[kept], xv[kept] / 0.64)
    assert np.all(v[~kept] == 0)
    assert 0.7 < kept.mean() < 0.9
    with pytest.raises(ValueError, match="rate"):
        gaussian.dropout(jax.random.PRNGKey(0), xm, xv, 1.0)


@pytest.mark.parametrize("diag", [True, False])
def test_softmax_closed_form(diag):
    m = _rand(5, 3)
    a = _rand(5, 3, 3)
    cov = np.einsum("bij,bkj->bik", a, a) + 0.1 * np.eye(3)
    if diag:
        cov_in = _pos(5, 3)
        ref_cov = np.einsum("bi,ij->bij", cov_in, np.eye(3))
    else:
        cov_in = ref_cov = cov.astype(np.float32)
    p, c = gaussian.softmax(m, cov_in)
    rp, rc = np_softmax_cov(m, ref_cov)
    _close(p, rp)
    _close(c, rc, rtol=1e-4, atol=1e-6)
    _close(c, np.swapaxes(np.asarray(c), 1, 2), rtol=0, atol=0)


# ----------------------------------------------------------------------------- Monte Carlo


def test_dense_cov_monte_carlo():
    key = jax.random.PRNGKey(1)
    n = 100_000
    xm, xv, wm, wv = _rand(6), _pos(6, scale=0.5), _rand(6, 3), _pos(1, 3, scale=0.5)
    kx, kw = jax.random.split(key)
    x = xm + np.sqrt(xv) * jax.random.normal(kx, (n, 6))
    w = wm + np.sqrt(wv) * jax.random.normal(kw, (n, 6, 3))
    y = np.asarray(jnp.einsum("ni,nij->nj", x, w), np.float64)
    m, c = gaussian.dense_cov(xm[None], xv[None], wm, wv)
    scale = np.sqrt(np.diag(np.cov(y.T)))
    np.testing.assert_allclose(y.mean(0), m[0], atol=0.02 * scale.max())
    np.testing.assert_allclose(np.cov(y.T), c[0], atol=0.03 * scale.max() ** 2)


def test_conv_elu_monte_carlo():
    """conv2d then ELU: exact moments for the conv, Taylor within small-variance error."""
    n = 20_000
    xm, xv = _rand(1, 5, 5, 2), _pos(1, 5, 5, 2, scale=0.002)
    wm, wv = _rand(3, 3, 2, 2, scale=0.3), _pos(2, scale=0.0005)
    kx, kw = jax.random.split(jax.random.PRNGKey(2))
    xs = xm + np.sqrt(xv) * jax.random.normal(kx, (n, 5, 5, 2))
    ws = wm + np.sqrt(wv) * jax.random.normal(kw, (n, 3, 3, 2, 2))

    def one(x, w):
        return jax.lax.conv_general_dilated(x[None], w, (1, 1), "SAME",
                                            dimension_numbers=("NHWC", "HWIO", "NHWC"))[0]

    z = np.asarray(jax.lax.map(lambda a: one(*a), (xs, ws), batch_size=2000), np.float64)
    m, v = gaussian.conv2d(xm, xv, wm, wv)
    sd = np.sqrt(v[0])
    # MC standard error of the mean is sd/sqrt(n); of the variance ~ v·sqrt(2/n).
    assert np.all(np.abs(z.mean(0) - m[0]) < 5 * sd / np.sqrt(n) + 1e-6)
    np.testing.assert_allclose(z.var(0), v[0], rtol=6 * np.sqrt(2 / n))
    am, av = gaussian.activation("elu", m, v)
    a = np.where(z > 0, z, np.expm1(np.minimum(z, 0)))
    # Taylor's bias is second order: |E f(z) − f(m)| <= 0.5 max|f''| v, and ELU'' <= 1.
    assert np.all(np.abs(a.mean(0) - am[0]) < 0.5 * v[0] + 5 * sd / np.sqrt(n))
    np.testing.assert_allclose(a.var(0), av[0], rtol=0.1, atol=1e-3 * float(av.max()))


def test_softmax_monte_carlo_small_cov():
    n = 200_000
    m = np.array([0.3, -0.2, 0.5], np.float32)
    a = _rand(3, 3, scale=0.05)
    cov = a @ a.T + 1e-4 * np.eye(3)
    logits = np.asarray(m + jax.random.normal(jax.random.PRNGKey(3), (n, 3)) @ np.linalg.cholesky(
        cov).T.astype(np.float32), np.float64)
    e = np.exp(logits - logits.max(-1, keepdims=True))
    samples = e / e.sum(-1, keepdims=True)
    p, c = gaussian.softmax(m[None], cov[None].astype(np.float32))
    np.testing.assert_allclose(samples.mean(0), p[0], atol=2e-3)
    # First order in the covariance: its error is a share of the matrix's scale, so the tolerance is
    # too (off-diagonal entries can be 100x smaller than the largest and carry the same error).
    mc = np.cov(samples.T)
    np.testing.assert_allclose(mc, c[0], rtol=0.1, atol=0.05 * np.abs(mc).max())


# ----------------------------------------------------------------------------- robustness, grads


@pytest.mark.parametrize("scale", [1e-12, 1e-6, 1.0, 1e3])
def test_variances_finite_and_nonnegative(scale):
    xm, xv = _rand(2, 7, 7, 3), _pos(2, 7, 7, 3, scale=scale)
    wm, wv = _rand(3, 3, 3, 4), _pos(4, scale=scale)
    m, v = gaussian.conv2d(xm, xv, wm, wv)
    outs = [v]
    for fn in ("elu", "relu", jnp.sin):
        outs.append(gaussian.activation(fn, m, v)[1])
    m, v = gaussian.batch_norm(m, v)
    outs.append(v)
    m, v = gaussian.max_pool(m, v)
    outs.append(v)
    flat_m, flat_v = m.reshape(2, -1), v.reshape(2, -1)
    fm, fc = gaussian.dense_cov(flat_m, flat_v, _rand(flat_m.shape[1], 3), _pos(3, scale=scale))
    outs.append(gaussian.dense(flat_m, flat_v, _rand(flat_m.shape[1], 3), _pos(3))[1])
    p, c = gaussian.softmax(fm, fc)
    for o in outs:
        assert np.all(np.isfinite(o)) and np.all(np.asarray(o) >= 0)
    assert np.all(np.isfinite(c)) and np.all(np.isfinite(p))
    assert np.all(np.linalg.eigvalsh(np.asarray(c, np.float64)) > -1e-6 * (1 + np.abs(c).max()))


def test_check_grads():
    with jax.enable_x64(True):
        r = np.random.default_rng(5)
        f64 = lambda *s: r.standard_normal(s)  # noqa: E731
        p64 = lambda *s: r.uniform(0.1, 1.0, s)  # noqa: E731
        xm, xv = f64(2, 5, 5, 2), p64(2, 5, 5, 2)
        wm, wv = f64(3, 3, 2, 3), p64(3)
        kw = dict(order=1, modes=["rev"], atol=1e-4, rtol=1e-4)
        check_grads(lambda a, b, c, d: gaussian.conv2d(a, b, c, d, stride=2), (xm, xv, wm, wv),
                    **kw)
        check_grads(lambda a, b, c, d: gaussian.conv2d(a, b, c, d), (xm, xv, wm, p64(3, 3, 2, 3)),
                    **kw)
        check_grads(lambda a, b: gaussian.activation("elu", a, b), (xm, xv), **kw)
        check_grads(lambda a, b: gaussian.activation(jnp.tanh, a, b), (xm, xv), **kw)
        check_grads(lambda a, b: gaussian.max_pool(a, b), (xm, xv), **kw)
        check_grads(lambda a, b: gaussian.batch_norm(a, b), (xm, xv), **kw)
        dm, dv, dw, dwv = f64(3, 6), p64(3, 6), f64(6, 3), p64(1, 3)
        check_grads(gaussian.dense, (dm, dv, dw, dwv), **kw)
        check_grads(gaussian.dense_cov, (dm, dv, dw, dwv), **kw)
        a = f64(3, 3, 3)
        check_grads(gaussian.softmax, (f64(3, 3), np.einsum("bij,bkj->bik", a, a)), **kw)


# ----------------------------------------------------------------------------- mean-field softmax


def _softmax_mc(m, s, n=100_000, seed=0):
    """Monte Carlo mean and variance of softmax(z), z ~ N(m, s) (numpy, float64)."""
    z = np.random.default_rng(seed).multivariate_normal(m, s, size=n)
    p = np.exp(z - z.max(1, keepdims=True))
    p /= p.sum(1, keepdims=True)
    return p.mean(0), p.var(0)


@pytest.mark.parametrize("scale", [0.3, 1.0, 3.0, 10.0, 30.0])
def test_softmax_mean_field_bounded_and_close_to_monte_carlo(scale):
    """Tolerances (3 actions, |m| ≤ 3, logit std 0.3–30, correlated logits): mean within 0.1
    and variance within 0.05 (absolute) of Monte Carlo (1e5 draws: MC se ≤ 0.002), variance
    ≤ p(1 − p) always. The first-order Taylor fails the variance test from scale 3 on (its
    variances exceed 1 while no probability's can exceed 0.25)."""
    rng = np.random.default_rng(int(scale * 10))
    taylor_err = []
    for i in range(4):
        m = rng.uniform(-3, 3, 3)
        b = rng.standard_normal((3, 3))
        s = scale**2 * (0.5 * np.eye(3) + 0.5 * b @ b.T / 3)
        p, cov = gaussian.softmax_mean_field(jnp.asarray(m, jnp.float32),
                                             jnp.asarray(s, jnp.float32))
        p, cov = np.asarray(p, np.float64), np.asarray(cov, np.float64)
        var = np.diag(cov)
        assert np.all(var <= p * (1 - p) + 1e-7) and np.all(var >= 0)
        np.testing.assert_allclose(p.sum(), 1.0, atol=1e-6)
        assert np.all(np.linalg.eigvalsh(cov) >= -1e-6 * max(var.max(), 1e-12))
        mc_p, mc_v = _softmax_mc(m, s, seed=i)
        np.testing.assert_allclose(p, mc_p, atol=0.1)
        np.testing.assert_allclose(var, mc_v, atol=0.05)
        _, tc = gaussian.softmax(jnp.asarray(m, jnp.float32), jnp.asarray(s, jnp.float32))
        taylor_err.append(np.max(np.abs(np.diag(np.asarray(tc)) - mc_v)))
    if scale >= 3:
        assert max(taylor_err) > 0.05  # the test can tell the two approximations apart


def test_softmax_mean_field_limits_and_gradients():
    """Small covariance: the mean-field moments approach the first-order ones; huge: each
    variance tends to its Bernoulli bound p(1 − p). Gradients finite in float32 at both ends."""
    m = jnp.array([[0.5, -0.2, 1.0]], jnp.float32)
    a = jnp.asarray(RNG.standard_normal((3, 3)), jnp.float32)
    s = a @ a.T + 0.1 * jnp.eye(3)
    pt, ct = gaussian.softmax(m, 1e-6 * s)
    pm, cm = gaussian.softmax_mean_field(m, 1e-6 * s)
    _close(pm, pt, rtol=1e-4, atol=1e-6)
    _close(cm, ct, rtol=2e-2, atol=1e-10)
    pm, cm = gaussian.softmax_mean_field(m, 1e8 * s)
    v = np.diag(np.asarray(cm[0]))
    bound = np.asarray(pm[0]) * (1 - np.asarray(pm[0]))
    np.testing.assert_allclose(v, bound, rtol=1e-2)
    for c in (1e-6 * s, s, 1e8 * s, jnp.zeros((1, 3, 3))):
        g = jax.grad(lambda mm, cc: jnp.sum(gaussian.softmax_mean_field(mm, cc)[1]) + jnp.sum(
            gaussian.softmax_mean_field(mm, cc)[0] ** 2), argnums=(0, 1))(m, c)
        assert all(np.all(np.isfinite(np.asarray(x))) for x in g)


def test_softmax_mean_field_rows_sum_to_zero():
    """Softmax probabilities sum to 1 in every draw, so each covariance row sums to zero (a
    hand fact, not the code's output); the mean-field correction keeps the variances (its
    diagonal equals the variance formula b(1 − 1/√(1 + 2 b s²)) recomputed here for n = 2)."""
    rng = np.random.default_rng(3)
    for n in (2, 3, 5):
        for scale in (0.1, 1.0, 10.0):
            m = rng.uniform(-3, 3, (4, n))
            b = rng.standard_normal((4, n, n))
            s = scale**2 * (0.5 * np.eye(n) + b @ np.swapaxes(b, 1, 2) / n)
            _, cov = gaussian.softmax_mean_field(jnp.asarray(m, jnp.float32),
                                                 jnp.asarray(s, jnp.float32))
            cov = np.asarray(cov, np.float64)
            scale_v = np.max(np.diagonal(cov, axis1=1, axis2=2), axis=-1, keepdims=True)
            np.testing.assert_allclose(cov.sum(-1) / scale_v, 0.0, atol=1e-5)
            np.testing.assert_allclose(cov, np.swapaxes(cov, 1, 2), atol=1e-7)
            if n == 2:  # logit difference d = z0 − z1 has variance s² = Σ00 + Σ11 − 2Σ01
                p0 = np.asarray(gaussian.softmax_mean_field(
                    jnp.asarray(m, jnp.float32), jnp.asarray(s, jnp.float32))[0])[:, 0]
                s2 = s[:, 0, 0] + s[:, 1, 1] - 2 * s[:, 0, 1]
                bb = p0 * (1 - p0)
                want = bb * (1 - 1 / np.sqrt(1 + 2 * bb * s2))
                np.testing.assert_allclose(cov[:, 0, 0], want, rtol=1e-4, atol=1e-9)
                np.testing.assert_allclose(cov[:, 0, 1], -want, rtol=1e-4, atol=1e-9)
