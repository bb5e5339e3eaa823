"""bac.core.variational: shapes, init statistics, KL against a per-weight sum by hand, sampling."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from bac.core import variational


def _np_kl_per_weight(mean, var, prior_var):
    """Σ over every weight of KL(N(μ, σ²) || N(0, σ_p²)), σ² broadcast to each weight."""
    var = np.broadcast_to(var, mean.shape)
    ratio = var / prior_var
    return float(np.sum(0.5 * (ratio + mean**2 / prior_var - 1 - np.log(ratio))))


def test_init_shapes_and_statistics():
    lay = variational.init(jax.random.PRNGKey(0), (3, 3, 32, 64))
    assert lay["rho"].shape == (1, 1, 1, 64)
    assert abs(float(jnp.std(lay["mean"])) - 0.05) < 0.002  # 0.05 is the standard deviation
    np.testing.assert_allclose(variational.variance(lay), np.log1p(np.exp(-6.9)), rtol=1e-6)
    assert 0.99e-3 < float(variational.variance(lay)[0, 0, 0, 0]) < 1.02e-3
    full = variational.init(jax.random.PRNGKey(0), (5, 4), variance="weight")
    assert full["rho"].shape == (5, 4)
    with pytest.raises(ValueError, match="variance"):
        variational.init(jax.random.PRNGKey(0), (5, 4), variance="layer")


def test_softplus_inverse():
    for v in (1e-6, 1e-3, 1e-2, 1.0):
        np.testing.assert_allclose(np.log1p(np.exp(variational.softplus_inverse(v))), v, rtol=1e-6)


@pytest.mark.parametrize("variance", ["kernel", "weight"])
@pytest.mark.parametrize("prior_var", [1.0, 0.1])
def test_kl_counts_every_weight(variance, prior_var):
    k1, k2, k3 = jax.random.split(jax.random.PRNGKey(1), 3)
    params = {
        "conv1": variational.init(k1, (3, 3, 2, 4), variance=variance, rho_init=-3.0),
        "block": {"fc": variational.init(k2, (8, 3), variance=variance, rho_init=-1.0)},
        "bias": jax.random.normal(k3, (3,)),  # deterministic leaves are ignored
    }
    params["conv1"]["rho"] = params["conv1"]["rho"] + 0.1 * jnp.arange(4.0)
    expected = sum(
        _np_kl_per_weight(np.asarray(lay["mean"], np.float64),
                          np.log1p(np.exp(np.asarray(lay["rho"], np.float64))), prior_var)
        for lay in (params["conv1"], params["block"]["fc"]))
    got = float(variational.kl(params, prior_var=prior_var))
    np.testing.assert_allclose(got, expected, rtol=1e-5)
    assert float(variational.kl(jax.tree_util.tree_map(jnp.zeros_like, params))) > 0  # σ²≠σ_p²


def test_kl_zero_at_prior_and_authors_form():
    lay = {"mean": jnp.zeros((4, 3)), "rho": jnp.full((1, 3), variational.softplus_inverse(0.5))}
    np.testing.assert_allclose(float(variational.kl({"a": lay}, prior_var=0.5)), 0.0, atol=1e-6)
    lay = variational.init(jax.random.PRNGKey(2), (4, 3))
    m, v = np.asarray(lay["mean"]), np.log1p(np.exp(np.asarray(lay["rho"])))
    expected = np.sum(m**2) - np.mean(1 + np.log(v) - v)
    np.testing.assert_allclose(float(variational.kl({"a": lay, "b": lay}, form="authors")),
                               2 * expected, rtol=1e-5)
    with pytest.raises(ValueError, match="form"):
        variational.kl({"a": lay}, form="renyi")
    with pytest.raises(ValueError, match="prior_var"):
        variational.kl({"a": lay}, prior_var=0.0)


def test_sample_moments_and_structure():
    rho = variational.softplus_inverse(0.04)
    lay = variational.init(jax.random.PRNGKey(3), (6, 5), rho_init=rho)
    params = {"fc": {**lay, "b": jnp.ones(5)}}
    keys = jax.random.split(jax.random.PRNGKey(4), 20_000)
    ws = jax.vmap(lambda k: variational.sample(k, params)["fc"]["w"])(keys)
    np.testing.assert_allclose(ws.mean(0), lay["mean"], atol=0.01)
    np.testing.assert_allclose(ws.var(0), 0.04, rtol=0.05)
    one = variational.sample(jax.random.PRNGKey(0), params)
    assert set(one["fc"]) == {"w", "b"}
    np.testing.assert_array_equal(variational.means(params)["fc"]["w"], lay["mean"])
