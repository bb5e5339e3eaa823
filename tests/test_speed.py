"""Speed paths that must not change results, and the CLI's persistent compilation cache.

im2col convolutions (``agent.conv_impl = "im2col"``) are checked against a direct numpy
correlation loop (the reference) and against XLA's convolution, forward and backward; the
compilation cache (``bac.base.cache``) for its folder rules and for reaching ``bac train``
subprocesses; the default XLA flags (``bac.base.xla_flags``) for keeping the user's flags, and
the code they select against XLA's other code generator.
"""

from __future__ import annotations

import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from bac import side_by_side
from bac.base import cache, config, xla_flags
from bac.core import linear
from bac.rl import networks


def _numpy_conv(x, w, strides, pads, groups=1):
    """Cross-correlation by explicit loops over output positions: x [B,H,W,C], w [kh,kw,C/g,O]."""
    x = np.pad(x, [(0, 0), pads[0], pads[1], (0, 0)])
    kh, kw, cg, n_out = w.shape
    og = n_out // groups
    oh = (x.shape[1] - kh) // strides[0] + 1
    ow = (x.shape[2] - kw) // strides[1] + 1
    out = np.zeros((x.shape[0], oh, ow, n_out), np.float64)
    for i in range(oh):
        for j in range(ow):
            win = x[:, i * strides[0]:i * strides[0] + kh, j * strides[1]:j * strides[1] + kw]
            for g in range(groups):
                out[:, i, j, g * og:(g + 1) * og] = np.einsum(
                    "bhwc,hwco->bo", win[..., g * cg:(g + 1) * cg], w[..., g * og:(g + 1) * og])
    return out


CASES = [  # (input shape, kernel, strides, pads, groups)
    ((2, 9, 9, 1), (5, 5, 1, 4), (1, 1), ((0, 0), (0, 0)), 1),   # the actor's conv1 (VALID)
    ((2, 7, 7, 4), (3, 3, 4, 4), (1, 1), ((1, 1), (1, 1)), 1),   # SAME 3x3
    ((2, 4, 4, 8), (1, 1, 8, 8), (1, 1), ((0, 0), (0, 0)), 1),   # conv10's 1x1
    ((2, 15, 15, 3), (4, 4, 3, 5), (2, 2), ((0, 0), (0, 0)), 1),  # the critic's 4x4/2
    ((2, 6, 6, 6), (3, 3, 3, 4), (1, 1), ((1, 1), (1, 1)), 2),   # grouped (conv_fusion)
]


@pytest.mark.parametrize("xs, ws, strides, pads, groups", CASES)
def test_im2col_conv_equals_numpy_reference_and_lax(xs, ws, strides, pads, groups):
    rng = np.random.default_rng(0)
    x = rng.normal(size=xs).astype(np.float32)
    w = rng.normal(size=ws).astype(np.float32)
    ref = _numpy_conv(x.astype(np.float64), w.astype(np.float64), strides, pads, groups)
    g = rng.normal(size=ref.shape).astype(np.float32)

    @jax.jit
    def out_and_grads(a, b):
        outs = {impl: linear.conv(a, b, strides, pads, groups, impl=impl)
                for impl in linear.CONV_IMPLS}
        grads = {impl: jax.grad(lambda p, q, impl=impl: jnp.sum(
            linear.conv(p, q, strides, pads, groups, impl=impl) * g), argnums=(0, 1))(a, b)
            for impl in linear.CONV_IMPLS}
        return outs, grads

    outs, grads = out_and_grads(x, w)
    for impl, out in outs.items():
        np.testing.assert_allclose(np.asarray(out), ref, rtol=1e-5, atol=1e-5, err_msg=impl)
    # backward: both impls give the gradients of the same sums
    for a, b in zip(grads["lax"], grads["im2col"], strict=True):
        np.testing.assert_allclose(np.asarray(b), np.asarray(a), rtol=1e-4, atol=1e-4)


def test_actor_with_im2col_convs_matches_lax(kind="bayes"):  # mean and variance paths
    obs = jax.random.uniform(jax.random.PRNGKey(1), (4, 32, 32, 1))
    nets = {impl: networks.make_actor(kind, "authors", channels=[4] * 7 + [8] * 3,
                                      batch_norm=False, mean_std=0.2, conv_impl=impl)
            for impl in linear.CONV_IMPLS}
    params = nets["lax"].init(jax.random.PRNGKey(0))
    both = jax.jit(lambda p, o: [nets[i].apply(p, o) for i in linear.CONV_IMPLS])
    (p_lax, c_lax), (p_col, c_col) = both(params, obs)
    np.testing.assert_allclose(np.asarray(p_col), np.asarray(p_lax), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(np.asarray(c_col), np.asarray(c_lax), rtol=1e-4, atol=1e-9)
    assert float(jnp.max(jnp.abs(p_lax - 1 / 3))) > 1e-3  # a non-trivial policy was compared
    with pytest.raises(ValueError, match="conv_impl"):
        networks.make_actor(kind, conv_impl="fft")


def test_conv_impl_config_key_is_validated_and_bound_at_build():
    from bac import build
    from bac.base.errors import UserError

    with pytest.raises(UserError, match="agent.conv_impl"):
        config.load(None, ["agent.conv_impl=fft"])
    actor, critic = build.build_networks(config.load(None, ["agent.conv_impl=im2col"]))
    assert actor.config.conv_impl == critic.config.conv_impl == "im2col"
    assert config.load(None).agent.conv_impl == "lax"


# ------------------------------------------------------------------ the compilation cache


def test_cache_folder_rules(tmp_path):
    home = {"XDG_CACHE_HOME": str(tmp_path / "xdg")}
    assert cache.resolve(dict(home)) == tmp_path / "xdg" / "bac" / "jax"
    assert cache.resolve({}) == cache.Path.home() / ".cache" / "bac" / "jax"
    assert cache.resolve({**home, "BAC_CACHE_DIR": str(tmp_path / "c")}) == tmp_path / "c"
    assert cache.resolve({**home, "BAC_CACHE_DIR": ""}) is None  # off
    assert cache.resolve({"JAX_COMPILATION_CACHE_DIR": "/x"}) is None  # left to JAX


def test_enable_sets_jax_and_the_environment_children_inherit(tmp_path):
    old = jax.config.jax_compilation_cache_dir
    env = {"BAC_CACHE_DIR": str(tmp_path / "new" / "jax")}
    try:
        assert cache.enable(env) == tmp_path / "new" / "jax"
        assert (tmp_path / "new" / "jax").is_dir()
        assert jax.config.jax_compilation_cache_dir == str(tmp_path / "new" / "jax")
        assert env["BAC_CACHE_DIR"] == str(tmp_path / "new" / "jax")
    finally:
        jax.config.update("jax_compilation_cache_dir", old)
    off = {"BAC_CACHE_DIR": ""}
    assert cache.enable(off) is None and off["BAC_CACHE_DIR"] == ""
    blocked = tmp_path / "file"
    blocked.write_text("")
    bad = {"BAC_CACHE_DIR": str(blocked / "jax")}  # under a file: cannot be created
    assert cache.enable(bad) is None and bad["BAC_CACHE_DIR"] == ""


def test_side_by_side_children_get_the_cache_folder(tmp_path, monkeypatch):
    seen = []

    class Child:
        def __init__(self, cmd, env, **kw):
            seen.append(env)

        def wait(self, timeout=None):
            return 0

        def poll(self):
            return 0

    monkeypatch.setenv("BAC_CACHE_DIR", str(tmp_path / "cache"))
    monkeypatch.setattr(subprocess, "Popen", Child)
    cfgs = {"a": config.load(None), "b": config.load(None)}
    side_by_side.train_all(cfgs, {n: tmp_path / n for n in cfgs}, lambda s: None)
    assert [e["BAC_CACHE_DIR"] for e in seen] == [str(tmp_path / "cache")] * 2


# --------------------------------------------------------------------------------------------
# the XLA flags bac sets by default (bac.base.xla_flags)


def test_xla_defaults_keep_the_users_flags_and_can_be_turned_off():
    flag = "--xla_cpu_use_fusion_emitters=false"
    assert xla_flags.with_defaults("") == flag
    assert xla_flags.with_defaults("--a=1") == f"--a=1 {flag}"
    # a flag the user names keeps the user's value (with or without the leading dashes)
    assert xla_flags.with_defaults("--xla_cpu_use_fusion_emitters=true") == \
        "--xla_cpu_use_fusion_emitters=true"
    env = {"XLA_FLAGS": "--xla_force_host_platform_device_count=4"}
    xla_flags.apply(env)
    assert env["XLA_FLAGS"] == f"--xla_force_host_platform_device_count=4 {flag}"
    off = {"BAC_XLA_DEFAULTS": "0"}
    xla_flags.apply(off)
    assert "XLA_FLAGS" not in off
    # XLA 0.11 stops at an unknown flag: a newer jaxlib (or none found) gets none of them
    for version in ((0, 11), (1, 0), None):
        newer = {"XLA_FLAGS": "--a=1"}
        xla_flags.apply(newer, version=lambda v=version: v)
        assert newer == {"XLA_FLAGS": "--a=1"}, version
    older = {}
    xla_flags.apply(older, version=lambda: (0, 10))
    assert older == {"XLA_FLAGS": flag}
    assert xla_flags.jaxlib_version()[:2] == tuple(int(x) for x in jax.__version__.split(".")[:2])
    # `import bac` applies them before JAX's backend starts (a fresh process)
    env = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", "BAC_XLA_DEFAULTS")}
    out = subprocess.run([sys.executable, "-c", "import os, bac; print(os.environ['XLA_FLAGS'])"],
                         capture_output=True, text=True, env=env, check=True).stdout
    assert out.strip() == flag


GRADIENT_SCRIPT = """
import sys
import jax, jax.numpy as jnp, numpy as np
from bac.rl import networks
rng = np.random.default_rng(0)
obs = jnp.asarray(rng.uniform(size=(8, 32, 32, 1)), jnp.float32)
actor = networks.make_actor("bayes", "authors", channels=[4] * 7 + [8] * 3, batch_norm=False,
                            mean_std=0.2)
# weights drawn in numpy (actor.init's random ops compile one by one, in each process)
shapes = jax.eval_shape(actor.init, jax.random.PRNGKey(0))
params = {k: {"mean": jnp.asarray(0.2 * rng.normal(size=v["mean"].shape), jnp.float32),
              "rho": jnp.full(v["rho"].shape, -4.0, jnp.float32)} for k, v in shapes.items()}
def loss(p, o):
    probs, cov = actor.apply(p, o)
    var = jnp.diagonal(cov, 0, 1, 2)
    return jnp.sum(jnp.log(probs[:, 0])) + jnp.sum(jnp.log(var)), (probs, cov)
out = jax.jit(jax.value_and_grad(loss, has_aux=True))(params, obs)
np.savez(sys.argv[1], *[np.asarray(x) for x in jax.tree.leaves(out)])
"""


@pytest.mark.heavy
def test_actor_gradient_is_the_same_with_fusion_emitters_on_and_off(tmp_path):
    """The default turns XLA:CPU's fusion emitters off; the other code generator must compute
    the same Bayes actor outputs and parameter gradients (within float32 rounding). XLA reads
    the flag once per process, so each setting runs in its own."""
    outs = []
    for on in ("true", "false"):
        f = tmp_path / f"{on}.npz"
        env = dict(os.environ, XLA_FLAGS=f"--xla_cpu_use_fusion_emitters={on}",
                   JAX_ENABLE_COMPILATION_CACHE="false")  # each compiles its own program
        subprocess.run([sys.executable, "-c", GRADIENT_SCRIPT, str(f)], env=env, check=True,
                       capture_output=True)
        with np.load(f) as z:
            outs.append([z[k] for k in sorted(z.files, key=lambda k: int(k.split("_")[1]))])
    assert len(outs[0]) > 3
    for a, b in zip(*outs, strict=True):  # float32 sums in another order: 1e-5 of the scale
        np.testing.assert_allclose(b, a, rtol=1e-5, atol=1e-5 * float(np.max(np.abs(a))))
    assert all(float(np.max(np.abs(g))) > 0 for g in outs[0][3:])  # every gradient compared
