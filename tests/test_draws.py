"""bac.base.draws: flat draws reshaped are jax.random's own shaped draws, bit for bit."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from bac.base import draws

SHAPES = [(), (4, 3), (2, 3, 4, 5)]  # few: jax.random's own rank-4 draws compile slowly


@pytest.mark.parametrize("shape", SHAPES)
def test_normal_uniform_bernoulli_equal_jax_random(shape):
    key = jax.random.PRNGKey(7)
    np.testing.assert_array_equal(draws.normal(key, shape), jax.random.normal(key, shape))
    np.testing.assert_array_equal(draws.uniform(key, shape, jnp.float32, -0.5, 2.0),
                                  jax.random.uniform(key, shape, jnp.float32, -0.5, 2.0))
    np.testing.assert_array_equal(draws.bernoulli(key, 0.3, shape),
                                  jax.random.bernoulli(key, 0.3, shape))


def test_equal_under_jit_and_vmap():
    keys = jax.random.split(jax.random.PRNGKey(1), 3)
    shape = (3, 3, 4, 4)
    ours = jax.jit(jax.vmap(lambda k: draws.normal(k, shape)))(keys)
    ref = jax.vmap(lambda k: jax.random.normal(k, shape))(keys)
    np.testing.assert_array_equal(ours, ref)
    np.testing.assert_array_equal(draws.normal(keys[0], shape, jnp.bfloat16),
                                  jax.random.normal(keys[0], shape, jnp.bfloat16))
    # and they are draws: standard-normal moments over the 3 x 144 values
    assert abs(float(ours.mean())) < 0.2 and abs(float(ours.std()) - 1.0) < 0.15
