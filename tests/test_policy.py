"""bac.rl.policy.select_action: sampling frequencies, greedy, the authors' uncertainty override."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from bac.rl import policy


def _cov(var):
    return jax.vmap(jnp.diag)(jnp.asarray(var, jnp.float32))


def test_sample_frequencies_and_clipping():
    n = 50_000
    p = jnp.tile(jnp.array([[0.2, 0.5, 0.3]]), (n, 1))
    a, over = policy.select_action(jax.random.PRNGKey(0), p, jnp.zeros((n, 3, 3)))
    assert a.dtype == jnp.int32 and a.shape == (n,) and not bool(over.any())
    np.testing.assert_allclose(np.bincount(np.asarray(a), minlength=3) / n, [0.2, 0.5, 0.3],
                               atol=0.01)
    # Slightly negative / unnormalised means still give valid actions.
    bad = jnp.tile(jnp.array([[-1e-6, 0.9, 0.2]]), (1000, 1))
    a, _ = policy.select_action(jax.random.PRNGKey(1), bad, jnp.zeros((1000, 3, 3)))
    assert not np.any(np.asarray(a) == 0)


def test_greedy_and_override():
    p = jnp.array([[0.6, 0.3, 0.1], [0.6, 0.3, 0.1], [0.6, 0.3, 0.1], [0.2, 0.7, 0.1]])
    var = [[0.5, 0.1, 0.2],   # chosen too uncertain, safest below -> action 1
           [0.5, 0.4, 0.35],  # nothing below threshold -> keep 0
           [0.2, 0.1, 0.05],  # chosen is confident -> keep 0
           [0.1, 0.31, 0.2]]  # chosen 1 uncertain -> action 0
    a, over = policy.select_action(None, p, _cov(var), mode="greedy")
    np.testing.assert_array_equal(a, [0, 0, 0, 1])
    a, over = policy.select_action(None, p, _cov(var), mode="greedy", uncertainty_override=True)
    np.testing.assert_array_equal(a, [1, 0, 0, 0])
    np.testing.assert_array_equal(over, [True, False, False, True])
    a, over = policy.select_action(None, p, _cov(var), mode="greedy", uncertainty_override=True,
                                   threshold=0.6)
    assert not bool(over.any())


def test_jit_and_bad_mode():
    f = jax.jit(lambda k, p, c: policy.select_action(k, p, c, uncertainty_override=True))
    a, over = f(jax.random.PRNGKey(0), jnp.full((4, 3), 1 / 3), jnp.zeros((4, 3, 3)))
    assert a.shape == (4,) and over.dtype == jnp.bool_
    with pytest.raises(ValueError, match="mode"):
        policy.select_action(None, jnp.ones((1, 3)), jnp.zeros((1, 3, 3)), mode="thompson")


def test_eval_selection_follows_eval_uncertainty_override():
    """eval.uncertainty_override picks the evaluator's rule: the authors' override, or argmax."""
    from types import SimpleNamespace

    from bac.base import config
    from bac.eval.settings import settings_from
    from bac.eval.sweep import Model

    p = jnp.array([[0.6, 0.3, 0.1], [0.2, 0.7, 0.1]])
    cov = _cov([[0.5, 0.1, 0.2], [0.1, 0.2, 0.2]])  # row 0: the override fires (0.5 > 0.4)
    agent = SimpleNamespace(config=SimpleNamespace(agent=SimpleNamespace(override_threshold=0.4)),
                            actor=SimpleNamespace(config=SimpleNamespace(softmax="taylor"),
                                                  kind="bayes"), actor_params=None)
    off = settings_from(config.load(None).eval)  # the paper's default: argmax only
    on = settings_from(config.load(None, ["eval.uncertainty_override=true"]).eval)
    a_on, over_on = Model.from_agent("bayes", agent, on.uncertainty_override).select(None, p, cov)
    a_off, over_off = Model.from_agent("bayes", agent, off.uncertainty_override).select(
        None, p, cov)
    np.testing.assert_array_equal(a_on, [1, 1])
    np.testing.assert_array_equal(over_on, [True, False])
    np.testing.assert_array_equal(a_off, [0, 1])
    assert not bool(over_off.any())


def test_threshold_argument_replaces_the_agents_own():
    """Model.from_agent(threshold=t) (eval.override_quantile's path) overrides at t, not at
    agent.override_threshold: the same variances fire at 0.4 and not at 0.6."""
    from types import SimpleNamespace

    from bac.eval.sweep import Model

    p = jnp.array([[0.6, 0.3, 0.1]])
    cov = _cov([[0.5, 0.1, 0.2]])
    agent = SimpleNamespace(config=SimpleNamespace(agent=SimpleNamespace(override_threshold=0.4)),
                            actor=SimpleNamespace(config=SimpleNamespace(softmax="taylor"),
                                                  kind="bayes"), actor_params=None)
    assert bool(Model.from_agent("bayes", agent, True).select(None, p, cov)[1][0])
    at_06 = Model.from_agent("bayes", agent, True, threshold=0.6)
    assert not bool(at_06.select(None, p, cov)[1][0])


def test_clean_variance_quantile_matches_the_closed_form():
    """Pooled over two seeds whose variances are U(0, 1) and U(0, 3) (a pixel of a uniform
    image times the seed's scale), the 0.5 quantile of the mixture is 0.75 (0.5 x + x / 6 = 0.5)
    and the 0.9 quantile 2.4 (0.5 + x / 6 = 0.9 with x > 1)."""
    from _stand_in import NoiseEnv

    from bac.eval.levels import clean_variance_quantile
    from bac.eval.sweep import Model

    def apply(scale, obs):
        var = scale * obs[:, 0, 0, 0]
        return jnp.tile(jnp.array([0.2, 0.5, 0.3]), (obs.shape[0], 1)), jax.vmap(jnp.diag)(
            jnp.stack([var, var, var], -1))

    model = Model("stand-in", apply, jnp.float32(1.0), None)
    seeds = [jnp.float32(1.0), jnp.float32(3.0)]
    q50 = clean_variance_quantile(NoiseEnv(), model, seeds, 0.5, starts=2048)
    q90 = clean_variance_quantile(NoiseEnv(), model, seeds, 0.9, starts=2048)
    assert abs(q50 - 0.75) < 0.05 and abs(q90 - 2.4) < 0.12
