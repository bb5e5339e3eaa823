"""bac.eval.methods: the uncertainty methods of the benchmark on constructed cases (closed forms
and a numpy Monte Carlo reference), and their equal interface."""

import dataclasses
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from bac.agent import Agent
from bac.base import config
from bac.build import build_networks
from bac.core import variational
from bac.eval import methods
from bac.rl import networks

CHANNELS = "[4,4,4,4,8,8,8,8,8,8]"
OBS = jax.random.uniform(jax.random.PRNGKey(3), (4, 32, 32, 1))


def _agent(kind: str, seed: int = 0, rho: float | None = None, batch_norm: bool = False,
           sets: tuple = ()) -> Agent:
    cfg = config.load(None, [f"agent.kind={kind}", f"agent.actor_channels={CHANNELS}",
                             f"agent.actor_batch_norm={str(batch_norm).lower()}", *sets])
    actor, _ = build_networks(cfg)
    # the init's shapes, filled from numpy (actor.init's random ops compile slowly on a CPU)
    rng = np.random.default_rng(seed)
    params = jax.tree.map(lambda x: jnp.asarray(0.3 * rng.normal(size=x.shape), x.dtype),
                          jax.eval_shape(actor.init, jax.random.PRNGKey(0)))
    if kind == "bayes":
        params = {k: {**v, "rho": jnp.full_like(v["rho"], -6.9 if rho is None else rho)}
                  for k, v in params.items()}
    return Agent(cfg, actor, params, 0, Path(f"/runs/{kind}-{seed}"))


def _own_probs(agent, obs=OBS) -> np.ndarray:
    return np.asarray(agent.actor.apply(agent.actor_params, obs)[0], np.float64)


def test_identical_members_zero_disagreement_and_their_own_probabilities():
    a = _agent("det", 1)
    model = methods.ensemble([a, dataclasses.replace(a), dataclasses.replace(a)])
    pm, pc = jax.jit(model.apply)(model.params, OBS)
    assert np.all(np.asarray(pc) == 0.0)  # exactly zero, not merely small
    np.testing.assert_allclose(np.asarray(pm), _own_probs(a), rtol=1e-5, atol=1e-7)


def test_two_members_closed_form_mean_and_variance():
    a, b = _agent("det", 1), _agent("det", 2)
    p1, p2 = _own_probs(a), _own_probs(b)
    assert np.abs(p1 - p2).max() > 1e-3  # the members do disagree
    model = methods.ensemble([a, b])
    pm, pc = (np.asarray(x, np.float64) for x in jax.jit(model.apply)(model.params, OBS))
    np.testing.assert_allclose(pm, (p1 + p2) / 2, rtol=1e-5, atol=1e-7)
    # unbiased covariance of two vectors: (p1 - p2)(p1 - p2)^T / 2
    d = p1 - p2
    np.testing.assert_allclose(pc, d[:, :, None] * d[:, None, :] / 2, rtol=1e-4, atol=1e-8)
    chosen = pm.argmax(-1)
    rows = np.arange(len(chosen))
    np.testing.assert_allclose(pc[rows, chosen, chosen], d[rows, chosen] ** 2 / 2,
                               rtol=1e-4, atol=1e-8)


@pytest.mark.slow  # compiles the sampler (random ops: ~15 s on 2 cores)
def test_sampler_with_a_point_posterior_is_the_mean_network():
    a = _agent("bayes", 4, rho=-200.0)  # softplus(-200) = 0 in float32: σ = 0
    model = methods.bayes_sampling(a, samples=4)
    pm, pc = jax.jit(model.apply)(model.params, OBS)
    # zero up to rounding: the K identical networks run side by side (vmap), not bitwise alike
    np.testing.assert_allclose(np.asarray(pc), 0.0, atol=1e-12)
    mean_net = variational.means(a.actor_params)  # deterministic weights = the means
    want = np.asarray(a.actor.apply(mean_net, OBS)[0])
    np.testing.assert_allclose(np.asarray(pm), want, rtol=1e-5, atol=1e-7)


@pytest.mark.slow  # compiles the sampler (random ops: ~15 s on 2 cores)
@pytest.mark.parametrize("batch_norm", [False, True])
def test_sampler_against_numpy_monte_carlo_of_the_same_samples(batch_norm):
    a = _agent("bayes", 5, rho=-3.0, batch_norm=batch_norm)  # σ² = 0.049: samples differ
    k = 6
    model = methods.bayes_sampling(a, samples=k)
    pm, pc = (np.asarray(x, np.float64) for x in jax.jit(model.apply)(model.params, OBS))
    keys = jax.random.split(jax.random.PRNGKey(methods.SAMPLING_KEY), k)
    cfg = a.actor.config
    stats = None
    if batch_norm:  # documented: every sample uses the mean network's batch statistics
        stats = networks.actor_forward(cfg, a.actor_params, OBS, return_bn_stats=True)[-1]
    one = jax.jit(lambda w: networks.actor_forward(cfg, w, OBS, bn_stats=stats)[0])
    draw = jax.jit(variational.sample)
    probs = np.stack([np.asarray(one(draw(kk, a.actor_params)), np.float64)
                      for kk in keys])  # [K, B, A], each sample's network on its own
    np.testing.assert_allclose(pm, probs.mean(0), rtol=1e-5, atol=1e-7)
    want = np.stack([np.cov(probs[:, b, :], rowvar=False, ddof=1) for b in range(OBS.shape[0])])
    assert want.max() > 1e-6  # a real spread to compare
    np.testing.assert_allclose(pc, want, rtol=1e-3, atol=1e-9)


@pytest.mark.slow  # compiles every method's forward pass and gradient (~40 s on 2 cores)
def test_every_method_has_the_same_interface():
    bayes = [_agent("bayes", s) for s in (0, 1)]
    dets = [_agent("det", s) for s in (2, 3, 4)]
    dropout = [_agent("det", s, sets=("agent.dropout=0.2",)) for s in (5, 6)]
    augmented = [_agent("det", s, sets=("agent.train_noise_sigma_max=1.0",)) for s in (7, 8)]
    key = jax.random.PRNGKey(0)
    got = {}
    for name in methods.METHODS:
        model, seeds = methods.build(name, bayes, dets, samples=3, dropout=dropout,
                                     augmented=augmented)
        assert model.name == name
        assert len(seeds) == {"ensemble": 1, "det": 3}.get(name, 2)
        def outputs(x, m=model, p=seeds[-1]):  # the moments and the attacks' gradient
            attack = m.attack_apply or m.apply
            return m.apply(p, x), jax.grad(lambda y: attack(p, y)[0][:, 0].sum())(x)

        (pm, pc), g = jax.jit(outputs)(OBS)
        action, over = model.select(key, pm, pc)
        got[name] = (pm.shape, pm.dtype, pc.shape, pc.dtype, action.shape, action.dtype,
                     over.dtype)
        np.testing.assert_allclose(np.asarray(pm).sum(-1), 1.0, rtol=1e-5)
        np.testing.assert_array_equal(np.asarray(action), np.asarray(pm).argmax(-1))
        # the attacks' gradient through attack_apply exists and is finite
        assert g.shape == OBS.shape and bool(jnp.all(jnp.isfinite(g)))
        if name in ("det", "det-augmented"):
            assert np.all(np.asarray(pc) == 0.0)
        else:
            var = np.diagonal(np.asarray(pc), axis1=-2, axis2=-1)
            assert var.max() > 0 and var.min() >= -1e-9
    assert len(set(got.values())) == 1, got


def test_bad_method_choices_are_one_line_errors():
    b, d = _agent("bayes"), _agent("det")
    with pytest.raises(ValueError, match="mc-dropout: needs the --dropout run"):
        methods.build("mc-dropout", [b], [d])
    with pytest.raises(ValueError, match="mc-dropout: /runs/det-0 was trained without it "
                       r"\(agent.dropout = 0\)"):
        methods.build("mc-dropout", [b], [d], dropout=[d])
    with pytest.raises(ValueError, match=r"det-augmented: /runs/det-0 .*agent.train_noise_sigma_"):
        methods.build("det-augmented", [b], [d], augmented=[d])
    with pytest.raises(ValueError, match="at least 2"):
        methods.build("ensemble", [b], [d])
    with pytest.raises(ValueError, match="needs a 'det' actor"):
        methods.ensemble([d, b])
    with pytest.raises(ValueError, match="samples"):
        methods.bayes_sampling(b, samples=1)
