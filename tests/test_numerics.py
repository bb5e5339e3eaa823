"""Issue 12 §1, §2, §6: NLL numerics with the batch-norm actor, non-finite updates skipped, one
policy for acting and learning, the KL term's scale."""

from __future__ import annotations

import csv
import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from _stand_in import NoiseEnv

from bac import build, runner
from bac.base import config
from bac.core import variational
from bac.rl import a2c, losses, networks
from bac.rl import rollout as rollout_mod
from bac.rl.critic import make_critic

EIGHTH = [4, 4, 4, 4, 8, 8, 8, 16, 16, 16]  # the authors' layout at an eighth of the width


def _near_identical(key, n=8):
    """n copies of one depth ramp with 1e-3 pixel noise: batch norm sees almost no spread."""
    base = jnp.linspace(0.2, 0.8, 32)[None, :, None] * jnp.ones((32, 32, 1))
    return base[None] + 1e-3 * jax.random.normal(key, (n, 32, 32, 1))


def _naive_nll(y, mean, cov, jitter=1e-3):
    """The former NLL: float32 Cholesky of cov + jitter·I in all n dimensions."""
    s = cov + jitter * jnp.eye(mean.shape[-1])
    chol = jnp.linalg.cholesky(s)
    z = jax.scipy.linalg.solve_triangular(chol, (y - mean)[..., None], lower=True)[..., 0]
    return 0.5 * (jnp.sum(z * z, -1) + 2 * jnp.sum(jnp.log(jnp.diagonal(chol, 0, -2, -1)), -1))


@pytest.mark.slow
def test_near_identical_images_give_finite_loss_and_gradients():
    """Authors' batch-norm layout at init, 8 near-identical images: the propagated covariance is
    > 1e4 and numerically indefinite along the all-ones direction. The jitted NLL and its
    gradient with respect to every parameter are finite (with the former full-dimensional
    Cholesky this exact case gave NaN for both), and so is the training objective."""
    cfg = config.load(None, ["agent.kind=bayes", "agent.loss=paper"])
    actor = networks.make_actor("bayes", "authors", channels=EIGHTH)
    params = jax.jit(actor.init)(jax.random.PRNGKey(0))  # the eager draws, one compile
    obs = _near_identical(jax.random.PRNGKey(1))
    action = jnp.array([0, 1, 2, 0, 1, 2, 0, 1], jnp.int32)
    adv = jnp.linspace(-1.0, 1.0, 8)
    coefs = (jnp.float32(1e-5), jnp.float32(0.0))
    objective = a2c.make_actor_objective(cfg, actor)

    @jax.jit  # one program for the covariance, the NLL's gradient and the objective
    def run(prm, x):
        _, cov = actor.apply(prm, x)
        nll, grads = jax.value_and_grad(
            lambda p: jnp.mean(losses.action_nll(*actor.apply(p, x), action)))(prm)
        loss, aux = objective(prm, x[None], action[None], adv[None], coefs)
        return cov, nll, grads, loss, aux["nll"]

    cov, nll, grads, loss, aux_nll = run(params, obs)
    assert float(jnp.max(jnp.diagonal(cov, axis1=1, axis2=2))) > 1e4
    assert np.isfinite(float(nll))
    assert all(np.all(np.isfinite(np.asarray(g))) for g in jax.tree.leaves(grads))
    assert np.isfinite(float(loss)) and np.isfinite(float(aux_nll))


def test_simplex_nll_matches_float64_reference_at_huge_scale():
    """Softmax covariances of scale 1e6 in float32 against the full-dimensional jittered NLL in
    float64 (numpy, exact enough there): equal within 1e-3 relative."""
    rng = np.random.default_rng(3)
    logits = rng.standard_normal((64, 3))
    p = np.exp(logits) / np.exp(logits).sum(-1, keepdims=True)
    jac = np.einsum("bi,ij->bij", p, np.eye(3)) - np.einsum("bi,bj->bij", p, p)
    a = rng.standard_normal((64, 3, 3))
    cov = 1e7 * np.einsum("bij,bjk,blk->bil", jac, a @ np.swapaxes(a, 1, 2), jac)
    actions = rng.integers(0, 3, 64)
    r = np.eye(3)[actions] - p
    s = cov + 1e-3 * np.eye(3)
    want = 0.5 * (np.einsum("bi,bi->b", r, np.linalg.solve(s, r[..., None])[..., 0])
                  + np.linalg.slogdet(s)[1])
    got = losses.action_nll(jnp.asarray(p, jnp.float32), jnp.asarray(cov, jnp.float32),
                            jnp.asarray(actions))
    np.testing.assert_allclose(np.asarray(got), want, rtol=1e-3)
    assert not np.all(np.isfinite(np.asarray(_naive_nll(
        jnp.asarray(np.eye(3)[actions], jnp.float32), jnp.asarray(p, jnp.float32),
        jnp.asarray(cov, jnp.float32)))))


# ------------------------------------------------------------------------------ KL scale


def _depth_like(key, batch):
    """Depth-like images in [0, 1]: a horizontal ramp of random slope with a near 'wall' band
    of 8 columns at a random place, plus 2 % pixel noise."""
    k1, k2, k3, k4 = jax.random.split(key, 4)
    cols = jnp.arange(32.0)
    slope = jax.random.uniform(k1, (batch, 1, 1), minval=-1, maxval=1)
    ramp = 0.5 + 0.4 * slope * (cols / 31.0 - 0.5)
    start = jax.random.randint(k2, (batch, 1, 1), 0, 24)
    near = jax.random.uniform(k3, (batch, 1, 1), minval=0.05, maxval=0.3)
    img = jnp.where((cols >= start) & (cols < start + 8), near, ramp) * jnp.ones((batch, 32, 32))
    return jnp.clip(img + 0.02 * jax.random.normal(k4, img.shape), 0.0, 1.0)[..., None]


@pytest.mark.slow
def test_kl_term_is_on_the_scale_of_the_nll_at_init():
    """The real authors' layout at init: KL ≈ 1e6 nats. Per datum (the default) at the paper's
    batch (4096 envs × 16 steps) the KL term (≈ 16) is within 10× of the mean NLL of a small
    batch of depth-like images (≈ 2); the authors' 1e-3·KL (≈ 1000) is more than 100× it."""
    cfg = config.load("experiments/paper_bayes.toml")
    assert cfg.agent.kl_scale == "per_datum"
    actor = networks.make_actor("bayes", "authors")
    params = jax.jit(actor.init)(jax.random.PRNGKey(0))  # the eager draws, one compile
    kl = float(jax.jit(variational.kl)(params))
    assert kl > 1e5
    obs = _depth_like(jax.random.PRNGKey(2), 16)
    p, cov = jax.jit(actor.apply)(params, obs)
    nll = float(jnp.mean(losses.action_nll(p, cov, jnp.arange(16) % 3)))
    coef = float(a2c.make_kl_coef(cfg)(jnp.int32(0)))
    assert coef == pytest.approx(1.0 / (4096 * 16))
    assert 0.1 < coef * kl / abs(nll) < 10.0, (coef * kl, nll)
    authors = config.load("experiments/paper_bayes.toml", ["agent.kl_scale=authors"])
    assert float(a2c.make_kl_coef(authors)(jnp.int32(5))) == pytest.approx(1e-3)
    assert 1e-3 * kl > 100 * abs(nll)
    # Per datum, the divisor is every transition seen so far, this update's included.
    assert float(a2c.make_kl_coef(cfg)(jnp.int32(9))) == pytest.approx(1.0 / (10 * 4096 * 16))


# ------------------------------------------------------------------------------ one policy


# the fixture's tests are one xdist group: one worker computes the rollout for both
ON_ROLLOUT = pytest.mark.xdist_group("numerics-rollout")


@pytest.fixture(scope="module")
def rollout_setup():
    cfg = config.load(None, ["agent.kind=bayes", "train.num_envs=4", "agent.rollout_steps=4"])
    env = NoiseEnv()
    actor = networks.make_actor("bayes", "authors", channels=[4] * 7 + [8] * 3)
    critic = make_critic("det")
    a_par = actor.init(jax.random.PRNGKey(0))
    c_par = critic.init(jax.random.PRNGKey(1))
    state, obs = jax.vmap(env.reset)(jax.random.split(jax.random.PRNGKey(2), 4))
    rollout = jax.jit(rollout_mod.make_rollout(cfg, env, actor, critic))
    _, _, traj = rollout(a_par, c_par, state, obs, jax.random.PRNGKey(3))
    return cfg, actor, a_par, traj


@pytest.mark.heavy
@ON_ROLLOUT
def test_update_scores_the_moments_the_rollout_acted_on(rollout_setup):
    """With batch norm, the update's moments of the rollout's observations equal the ones the
    actions were drawn from (float tolerance); scoring the flattened T·N batch, as before,
    does not."""
    _, actor, params, traj = rollout_setup
    probs, cov = jax.jit(a2c.actor_moments, static_argnums=0)(actor, params, traj.obs)
    np.testing.assert_allclose(np.asarray(probs), np.asarray(traj.probs), rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(np.asarray(cov), np.asarray(traj.cov), rtol=1e-4,
                               atol=1e-6 * float(jnp.max(jnp.abs(traj.cov))))
    flat_p, _ = actor.apply(params, traj.obs.reshape((-1, 32, 32, 1)))
    assert np.max(np.abs(np.asarray(flat_p).reshape(probs.shape) - np.asarray(traj.probs))) > 1e-3


@pytest.mark.slow
@ON_ROLLOUT
def test_microbatches_along_steps_equal_the_full_gradient_with_batch_norm(rollout_setup):
    """Parts of whole rollout steps keep each step's batch-norm statistics, so the accumulated
    gradient equals the unsplit one (DET batch-norm actor: the same batch norm, cheaper)."""
    _, _, _, traj = rollout_setup
    cfg = config.load(None, ["agent.kind=det", "train.num_envs=4", "agent.rollout_steps=4"])
    cfg2 = config.load(None, ["agent.kind=det", "train.num_envs=4", "agent.rollout_steps=4",
                              "agent.actor_microbatches=2"])
    actor = networks.make_actor("det", "authors", channels=[4] * 7 + [8] * 3)
    params = jax.jit(actor.init)(jax.random.PRNGKey(4))
    adv = jax.random.normal(jax.random.PRNGKey(5), traj.action.shape)
    coef = (jnp.float32(1e-4), jnp.float32(0.0))
    args = (params, traj.obs, traj.action, adv, coef)
    (l1, _), g1 = jax.jit(a2c.make_actor_grads(cfg, actor))(*args)  # as the update runs them
    (l2, _), g2 = jax.jit(a2c.make_actor_grads(cfg2, actor))(*args)
    assert float(l1) == pytest.approx(float(l2), rel=1e-4)
    for a, b in zip(jax.tree.leaves(g1), jax.tree.leaves(g2), strict=True):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=2e-3,
                                   atol=1e-4 * float(np.max(np.abs(np.asarray(a)))) + 1e-12)


# ------------------------------------------------------------------------------ non-finite


@dataclasses.dataclass(frozen=True)
class NaNAboveNet:
    """Linear softmax on the mean pixel that returns NaN probabilities for bright images."""

    def init(self, key):
        return {"w": 0.01 * jax.random.normal(key, (1, 3)), "b": jnp.zeros(3)}

    def apply(self, params, obs, *, key=None, train=False):
        x = jnp.mean(obs, axis=(1, 2, 3))[:, None]
        p = jax.nn.softmax(x @ params["w"] + params["b"])
        return jnp.where(x > 0.99, jnp.nan, p), jnp.zeros(p.shape + (3,))


@dataclasses.dataclass(frozen=True)
class ValueNet:
    def init(self, key):
        return {"w": jnp.zeros((1, 1)), "b": jnp.zeros(1)}

    def apply(self, params, obs, *, key=None, train=False):
        x = jnp.mean(obs, axis=(1, 2, 3))[:, None]
        v = (x @ params["w"] + params["b"])[:, 0]
        return v, jnp.zeros_like(v)


def test_nonfinite_updates_are_skipped_counted_and_warned(tmp_path):
    """Random images have mean pixel ≈ 0.5, so NaN needs obs of 1: every env shows all-ones
    on a fixed step. Then every update's loss is NaN: the parameters stay at their initial
    values, ``nonfinite_updates`` in metrics.csv counts each update, and the host warns."""

    @dataclasses.dataclass(frozen=True)
    class BrightEnv(NoiseEnv):
        def step(self, state, action):
            new, obs, reward, done, info = NoiseEnv.step(self, state, action)
            return new, jnp.where(new["t"] == 2, 1.0, obs), reward, done, info

    cfg = config.load(None, ["agent.kind=det", "train.num_envs=2", "agent.rollout_steps=3",
                             "train.total_env_steps=24", "log.mcap=false", "log.every_updates=2",
                             "log.segment_updates=2", "train.checkpoint_every_updates=4"])
    comp = build.Components(BrightEnv(), NaNAboveNet(), ValueNet())
    with pytest.warns(RuntimeWarning, match="non-finite"):
        runner.train(cfg, tmp_path / "run", components=comp, quiet=True)
    rows = list(csv.DictReader(open(tmp_path / "run" / "metrics.csv")))
    assert [float(r["nonfinite_updates"]) for r in rows] == [1.0, 2.0, 3.0, 4.0]
    ckpt = np.load(tmp_path / "run" / "checkpoints" / "ckpt-00000004.npz")
    init = NaNAboveNet().init(jax.random.split(jax.random.PRNGKey(0), 4)[0])
    np.testing.assert_array_equal(ckpt["['actor_params']['w']"], np.asarray(init["w"]))


# ------------------------------------------------------------------------------ paper configs


@pytest.mark.slow
@pytest.mark.parametrize("name", ["paper_bayes", "paper_det"])
def test_paper_configs_train_with_finite_metrics(tmp_path, name):
    """The paper configs (authors' batch-norm layout, circuit 2) at CPU size: a few updates, every
    metric finite, no skipped update, chosen-action variance columns present."""
    sets = ["train.num_envs=2", "agent.rollout_steps=4", "agent.actor_microbatches=2",
            "agent.actor_channels=[4,4,4,4,8,8,8,16,16,16]", "train.total_env_steps=16",
            "log.mcap=false", "log.every_updates=2", "log.segment_updates=2",
            "train.checkpoint_every_updates=2", "env.physics=kinematic"]
    cfg = config.load(f"experiments/{name}.toml", sets)
    assert cfg.agent.actor_batch_norm and cfg.agent.actor_layout == "authors"
    runner.train(cfg, tmp_path / "run", quiet=True)
    rows = list(csv.DictReader(open(tmp_path / "run" / "metrics.csv")))
    assert len(rows) == 2
    bad = [(k, v) for r in rows for k, v in r.items() if not math.isfinite(float(v))]
    assert not bad, bad
    assert all(float(r["nonfinite_updates"]) == 0 for r in rows)
    for col in ("chosen_var_median", "chosen_var_p90", "chosen_var_max", "kl_term"):
        assert col in rows[0]
