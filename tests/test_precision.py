"""agent.compute_dtype = "bfloat16" and agent.conv_fusion: the products' operands in bfloat16
with float32 accumulation (against float64 references on the rounded operands), everything else
in float32 (read off the traced program), the networks and a few training updates within stated
tolerances of float32, and the fused mean/variance convs equal to the unfused ones."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from _stand_in import NoiseEnv
from jax import lax

from bac import build
from bac.base import config
from bac.base.errors import UserError
from bac.core import gaussian, linear
from bac.rl import networks
from bac.rl.critic import make_critic

BF16 = jnp.bfloat16
# bfloat16 keeps 8 significant bits (7 stored + the implicit one): its unit roundoff is 2^-8, the
# largest relative error of rounding a float32 to it.
U = 2.0**-8
RNG = np.random.default_rng(0)  # reseeded per test (conftest)


def _rand(*shape):
    return RNG.standard_normal(shape).astype(np.float32)


def _rounded(x):
    """float32 -> bfloat16 -> float64: exactly the operand a bfloat16 product sees."""
    return np.asarray(jnp.asarray(x).astype(BF16).astype(jnp.float32), np.float64)


def _conv64(x, w, pads):
    with jax.enable_x64(True):
        return np.asarray(lax.conv_general_dilated(
            jnp.asarray(x, jnp.float64), jnp.asarray(w, jnp.float64), (1, 1), pads,
            dimension_numbers=linear.DIMS))


# ----------------------------------------------------------------------------- primitives


def test_bf16_conv_and_matmul_round_operands_and_accumulate_in_float32():
    """Forward: the float64 product of the bfloat16-rounded operands, to float32 accumulation
    (|error| <= 1e-5 · Σ|x||w|, far below bfloat16's 2^-8). Backward: the float64 vjp of the
    rounded operands and rounded cotangent, rounded once to bfloat16 (relative error <= 2^-8,
    plus float32 accumulation)."""
    x, w, g = _rand(2, 6, 5, 3), _rand(3, 3, 3, 4), _rand(2, 6, 5, 4)
    a, b = _rand(5, 7), _rand(7, 3)
    pads = ((1, 1), (1, 1))

    @jax.jit
    def run(x, w, g, a, b):
        out, vjp = jax.vjp(lambda p, q: linear.conv(p, q, (1, 1), pads, compute_dtype=BF16),
                           x, w)
        return out, vjp(g), linear.matmul(a, b, compute_dtype=BF16), linear.matmul(a, b)

    out, (dx, dw), ab, ab32 = run(x, w, g, a, b)
    assert out.dtype == dx.dtype == dw.dtype == ab.dtype == ab32.dtype == jnp.float32
    scale = _conv64(np.abs(_rounded(x)), np.abs(_rounded(w)), pads)
    assert np.all(np.abs(np.asarray(out) - _conv64(_rounded(x), _rounded(w), pads))
                  <= 1e-5 * scale + 1e-30)
    with jax.enable_x64(True):
        _, ref_vjp = jax.vjp(lambda p, q: lax.conv_general_dilated(
            p, q, (1, 1), pads, dimension_numbers=linear.DIMS), jnp.asarray(_rounded(x)),
            jnp.asarray(_rounded(w)))
        rdx, rdw = (np.asarray(t) for t in ref_vjp(jnp.asarray(_rounded(g))))
    for got, ref in ((dx, rdx), (dw, rdw)):
        np.testing.assert_allclose(np.asarray(got), ref, rtol=U, atol=1e-5 * np.abs(ref).max())
    np.testing.assert_allclose(np.asarray(ab), _rounded(a) @ _rounded(b), rtol=1e-5,
                               atol=1e-5 * (np.abs(_rounded(a)) @ np.abs(_rounded(b))).max())
    np.testing.assert_allclose(np.asarray(ab32), a.astype(np.float64) @ b, rtol=1e-5)


def _eqns(jaxpr):
    """Every equation of a closed jaxpr, sub-jaxprs (custom_vjp, pjit, scan) included."""
    for eqn in jaxpr.eqns:
        yield eqn
        for p in eqn.params.values():
            for sub in p if isinstance(p, tuple | list) else (p,):
                inner = getattr(sub, "jaxpr", sub)
                if hasattr(inner, "eqns"):
                    yield from _eqns(inner)


def _products(jaxpr):
    return [e for e in _eqns(jaxpr) if e.primitive.name in ("conv_general_dilated",
                                                            "dot_general")]


def _np_params(net, seed=0):
    """Parameters of ``net``'s shapes from numpy (no compile): means N(0, mean_std²), ρ at its
    init value."""
    r, cfg = np.random.default_rng(seed), net.config
    shapes = jax.eval_shape(net.init, jax.random.PRNGKey(0))

    def leaf(path, s):
        if path[-1].key == "rho":
            return np.full(s.shape, cfg.rho_init, np.float32)
        return (cfg.mean_std * r.standard_normal(s.shape)).astype(np.float32)

    return jax.tree_util.tree_map_with_path(leaf, shapes)


def test_bf16_actor_only_its_products_are_bf16_forward_and_backward():
    """The traced program of the Bayes actor's loss gradient (authors' layout, narrow): every
    conv and FC product, forward and backward, has bfloat16 operands (the custom vjp keeps JAX
    from promoting the backward to float32) and the forward ones return float32; the only other
    products are the softmax moments' [3, 3] Jacobian products, in float32; no other operation
    yields bfloat16 except casts (variances, batch norm, softmax moments stay float32)."""
    net = networks.make_actor("bayes", "authors", channels=[2] * 7 + [4] * 3,
                              compute_dtype="bfloat16")
    params = _np_params(net)
    obs = jnp.zeros((2, 32, 32, 1))

    def loss(p):
        probs, cov = net.apply(p, obs)
        return jnp.sum(probs * jnp.arange(3.0)) + jnp.sum(cov)

    def softmax_moments(e):
        return all(v.aval.dtype == jnp.float32 and v.aval.shape[-2:] == (3, 3) for v in e.invars)

    fwd = jax.make_jaxpr(net.apply)(params, obs).jaxpr
    prods = [e for e in _products(fwd) if not softmax_moments(e)]
    assert len(prods) == 1 + 2 * 9 + 2  # conv1 (no input variance), 2 per conv, the FC's 2
    assert all(v.aval.dtype == BF16 for e in prods for v in e.invars)
    assert all(e.outvars[0].aval.dtype == jnp.float32 for e in prods)
    others = [e for e in _eqns(fwd) if e not in prods and e.primitive.name
              not in ("convert_element_type", "custom_vjp_call", "custom_vjp_call_jaxpr")]
    assert not [e for e in others for v in e.outvars if v.aval.dtype == BF16]
    back = [e for e in _products(jax.make_jaxpr(jax.grad(loss))(params).jaxpr)
            if not softmax_moments(e)]
    assert len(back) >= 3 * len(prods) - 1  # forward, input and weight gradients (not obs')
    assert all(v.aval.dtype == BF16 for e in back for v in e.invars)


# ----------------------------------------------------------------------------- fusion


def test_fused_mean_and_variance_convs_equal_the_unfused():
    """"grouped" and "block" compute the same sums as two convs (the block kernel's zeros add
    exact zeros): float32 to a few ulps of the output scale, gradients included (SAME stride 1,
    VALID stride 2 and explicit padding; one compiled program)."""
    xm, xv = _rand(3, 7, 6, 4), np.abs(_rand(3, 7, 6, 4))
    wm, wv = 0.3 * _rand(3, 3, 4, 5), np.abs(_rand(5)) * 1e-2
    cases = [(1, "SAME"), (2, "VALID"), (1, ((1, 2), (0, 1)))]

    def loss(fuse, stride, padding, *a):
        m, v = gaussian.conv2d(*a, stride=stride, padding=padding, fuse=fuse)
        return jnp.sum(jnp.sin(m)) + jnp.sum(jnp.sqrt(v)), (m, v)

    @jax.jit
    def run(*a):
        return {(fuse, i): jax.grad(loss, argnums=(3, 4, 5, 6), has_aux=True)(fuse, s, p, *a)
                for fuse in linear.FUSE_MODES for i, (s, p) in enumerate(cases)}

    out = run(xm, xv, wm, wv)
    for (fuse, i), (grads, moments) in out.items():
        ref_grads, ref_moments = out[("none", i)]
        for a, b in zip((*moments, *grads), (*ref_moments, *ref_grads), strict=True):
            np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-6,
                                       atol=1e-6 * float(np.abs(np.asarray(b)).max()),
                                       err_msg=f"{fuse} {cases[i]}")
    with pytest.raises(ValueError, match="fuse"):
        gaussian.conv2d(xm, xv, wm, wv, fuse="stacked")


# ----------------------------------------------------------------------------- networks

SMALL = {"channels": [4, 4, 4, 4, 4, 4, 4, 8, 8, 8], "batch_norm": False, "mean_std": 0.2}


@pytest.fixture(scope="module")
def both_dtypes():
    """(float32, bfloat16) outputs of the authors' actor and of the small default layout
    (experiments/default.toml) on the same float32 parameters and images: one compiled program."""
    nets = {(name, d): networks.make_actor("bayes", "authors", compute_dtype=d, **opts)
            for name, opts in (("authors", {}), ("small", SMALL))
            for d in ("float32", "bfloat16")}
    params = {name: _np_params(nets[(name, "float32")], seed=1) for name in ("authors", "small")}
    obs = jnp.asarray(RNG.uniform(0, 1, (6, 32, 32, 1)).astype(np.float32))

    @jax.jit
    def run(params, obs):
        return {f"{n}/{d}": net.apply(params[n], obs) for (n, d), net in nets.items()}

    return {k: tuple(np.asarray(a, np.float64) for a in v) for k, v in run(params, obs).items()}


# Tolerances. Each product rounds both operands by at most U, so every conv or dense output is
# off by at most 2U relative in the variance sums (all terms >= 0) and 2U·Σ|x||w| in the means.
# Without batch norm, 10 convs and the FC compound to at most 2·11·U ≈ 0.086 relative in the
# variances; the probabilities, softmax of logits a few units wide, move by far less than 2U.
# With the authors' batch norm the mean errors are divided by each channel's batch std, which
# cannot be bounded a priori (a channel that barely varies over the batch magnifies them
# without limit); on these images the measured worst case is |Δp| ≈ 0.0096 (2.5U) and 6 % in
# the variances (16 other images: 0.016 and 5.5 %), and the test allows three times the larger
# (BN_P, BN_VAR). Measured for the small layout: |Δp| ≈ 7.7e-4 and 0.7 % in the variances.
SMALL_P, SMALL_VAR = 2 * U, 2 * 11 * U
BN_P, BN_VAR = 12 * U, 0.18


@pytest.mark.parametrize("name,tol_p,tol_var", [("small", SMALL_P, SMALL_VAR),
                                                ("authors", BN_P, BN_VAR)])
def test_bf16_actor_matches_float32(both_dtypes, name, tol_p, tol_var):
    p32, c32 = both_dtypes[f"{name}/float32"]
    p16, c16 = both_dtypes[f"{name}/bfloat16"]
    assert np.all(np.isfinite(p16)) and np.all(np.isfinite(c16))
    dp = np.abs(p16 - p32).max()
    assert 0 < dp <= tol_p, dp  # > 0: bfloat16 really ran
    v32, v16 = np.diagonal(c32, axis1=1, axis2=2), np.diagonal(c16, axis1=1, axis2=2)
    assert np.abs(v16 / v32 - 1).max() <= tol_var
    scale = v32.max(axis=-1)[:, None, None]  # off-diagonals: relative to the largest variance
    assert np.abs(c16 - c32).max(axis=(1, 2)).max() <= tol_var * scale.max()


def test_compute_dtype_config_is_validated_and_bound_at_build():
    with pytest.raises(UserError, match="agent.compute_dtype"):
        config.load(None, ["agent.compute_dtype=float16"])
    with pytest.raises(UserError, match="agent.conv_fusion"):
        config.load(None, ["agent.conv_fusion=stacked"])
    cfg = config.load(None, ["agent.compute_dtype=bfloat16", "agent.conv_fusion=block"])
    actor, critic = build.build_networks(cfg)
    assert actor.config.compute_dtype == critic.config.compute_dtype == "bfloat16"
    assert actor.config.fuse == critic.config.fuse == "block"
    assert config.load(None).agent.compute_dtype == "float32"  # CPU has no fast bfloat16
    with pytest.raises(ValueError, match="compute_dtype"):
        make_critic("det", compute_dtype="half")


# ----------------------------------------------------------------------------- training


@pytest.mark.slow  # two trainers with conv nets: minutes of XLA:CPU compile on 2 busy cores
def test_bf16_training_updates_track_float32():
    """Three updates of the small default actor (Bayes) and a narrow deterministic critic from
    the same state and keys, in float32 and bfloat16: finite, and the losses, values and
    predicted variances within tolerance of float32. Tolerance: the first rollout's moments are
    within the network tolerances above (small layout); the losses are batch means, in which
    the operand roundings (<= U each) average out, and the later updates differ also by Adam
    steps (<= lr = 1e-3 per weight) from gradients whose norms differ by a few %. Measured: the
    losses, KL, entropy and chosen-action variance within 0.3 %, value_mean within 2e-4 of
    values near 0, gradient norms within 2.2 %; allowed: 5U ≈ 2 % or 1e-3 absolute, and 10 %
    for the gradient norms."""
    from bac.rl import a2c

    sets = ["agent.kind=bayes", "agent.actor_channels=[4,4,4,4,4,4,4,8,8,8]",
            "agent.actor_batch_norm=false", "agent.actor_init_std=0.2",
            "agent.critic_channels=[4,4,4]", "agent.critic_hidden=[8]", "train.num_envs=4",
            "agent.rollout_steps=3", "train.total_env_steps=36"]
    trainers = {}
    for d in ("float32", "bfloat16"):
        cfg = config.load(None, [*sets, f"agent.compute_dtype={d}"])
        trainers[d] = a2c.make_train(cfg, NoiseEnv(walls=None), *build.build_networks(cfg))

    @jax.jit
    def both(key):
        ts0 = trainers["float32"].init(key)  # the same float32 state for both
        return {d: t.run(ts0, 3)[1:] for d, t in trainers.items()}

    out = both(jax.random.PRNGKey(0))
    (m32, tr32), (m16, tr16) = out["float32"], out["bfloat16"]
    for k, v in m16.items():
        assert np.all(np.isfinite(np.asarray(v))), k
    assert float(m16["nonfinite_updates"][-1]) == 0
    # The first rollout acts with the same parameters: env 0's last-step moments.
    np.testing.assert_allclose(np.asarray(tr16["probs"][0]), np.asarray(tr32["probs"][0]),
                               atol=SMALL_P)
    v16, v32 = (np.diagonal(np.asarray(t["cov"][0])) for t in (tr16, tr32))
    np.testing.assert_allclose(v16, v32, rtol=SMALL_VAR)
    for k in ("actor_loss", "critic_loss", "nll", "kl", "entropy", "value_mean",
              "action_variance", "actor_grad_norm", "critic_grad_norm"):
        rtol = 0.1 if k.endswith("grad_norm") else 5 * U
        np.testing.assert_allclose(np.asarray(m16[k]), np.asarray(m32[k]), rtol=rtol, atol=1e-3,
                                   err_msg=k)
