"""bac.eval.corrupt: each depth-sensor corruption's statistics against its definition, levels
traced (one compile per family), and numpy references."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from bac.eval import corrupt

KEY = jax.random.PRNGKey(7)


def test_dropped_pixels_fraction_and_values():
    obs = jnp.full((64, 32, 32, 1), 0.4)
    f = jax.jit(corrupt.dropped_pixels)
    for level in (0.0, 0.1, 0.5):
        out = np.asarray(f(KEY, obs, level))
        dropped = out != np.float32(0.4)
        n = dropped.size
        assert abs(dropped.mean() - level) < 4 * np.sqrt(max(level * (1 - level), 1e-4) / n)
        vals = out[dropped]
        assert set(np.unique(vals)) <= {0.0, 1.0}
        if level > 0:  # half to 0, half to max range
            assert abs(np.mean(vals == 1.0) - 0.5) < 0.02


def test_range_noise_grows_with_depth_squared():
    depths = np.array([1.0, 2.0, 4.0])  # metres
    obs = jnp.asarray(np.broadcast_to(depths[:, None, None, None] / 8.0, (3, 32, 32, 1)))
    obs = jnp.tile(obs, (40, 1, 1, 1))
    k = 0.01  # 1/m: sigma = k d^2 = 0.01, 0.04, 0.16 m
    out = np.asarray(jax.jit(corrupt.range_noise, static_argnums=3)(KEY, obs, k, 8.0))
    err = (out - np.asarray(obs)) * 8.0
    for i, d in enumerate(depths):
        sd = err[i::3].std()
        assert sd == pytest.approx(k * d * d, rel=0.05)
    # level 0 is the identity
    np.testing.assert_array_equal(np.asarray(corrupt.range_noise(KEY, obs, 0.0, 8.0)),
                                  np.asarray(obs))


def test_row_blur_is_a_causal_box_mean():
    obs = jax.random.uniform(KEY, (2, 4, 10, 1))
    f = jax.jit(corrupt.row_blur)
    x = np.asarray(obs)
    for length in (1, 3, 10):
        got = np.asarray(f(KEY, obs, float(length)))
        want = np.empty_like(x)
        for j in range(10):
            lo = max(0, j - length + 1)
            want[..., j, :] = x[..., lo:j + 1, :].mean(axis=-2)
        np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(np.asarray(f(KEY, obs, 0.3)), x, atol=1e-6)  # < 1: identity


def test_occlusion_patch_area_and_place():
    obs = jnp.full((32, 32, 1), 0.7)
    f = jax.jit(corrupt.occlusion)
    for level, side in ((0.0, 0), (0.25, 8), (0.5, 16), (1.0, 32)):
        out = np.asarray(f(KEY, obs, level))
        near = out[..., 0] == 0.0
        assert near.sum() == side * side
        if side:  # centred
            rows, cols = np.nonzero(near)
            assert rows.min() + rows.max() == 31 and cols.min() + cols.max() == 31


def test_apply_names_every_family_and_rejects_others():
    obs = jnp.full((2, 8, 8, 1), 0.5)
    for fam in corrupt.FAMILIES:
        out = corrupt.apply(fam, KEY, obs, 0.2)
        assert out.shape == obs.shape and float(out.min()) >= 0 and float(out.max()) <= 1
    with pytest.raises(ValueError, match="family"):
        corrupt.apply("fog", KEY, obs, 0.1)
