"""The wiring of training and of the sweep's perturbations, against independent references
(issue 42): counts over 1e5 dithered actions, the actor objective of the Bayes arm written
out in numpy, the critic's bootstrap values from hand-known observations, and the metres
noise's moments through the evaluator."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from _tiny_actor import TinyBayes, moments

from bac import eval as ev
from bac.base import config
from bac.core import variational
from bac.eval import sweep
from bac.eval.levels import episode_keys
from bac.eval.settings import PERTURBATIONS
from bac.rl import a2c, returns, rollout
from envs.contract import EnvContract

LOG_EPS = 1e-8

# ----------------------------------------------------------------------------- the dither


def _within(count, n, p, k=4.0):
    """count of n Bernoulli(p) trials within k standard errors of n p."""
    return abs(count - n * p) <= k * np.sqrt(n * p * (1 - p)) + 1e-9


@pytest.mark.parametrize("num_actions,rate", [(3, 0.3), (5, 0.05)])
def test_dither_changes_at_its_rate_to_a_uniform_other_action(num_actions, rate):
    n = 100_000
    k_act, k_dither = jax.random.split(jax.random.PRNGKey(num_actions))
    action = jax.random.randint(k_act, (n,), 0, num_actions).astype(jnp.int32)
    out = np.asarray(sweep.dither(k_dither, action, num_actions, rate))
    a = np.asarray(action)
    assert out.dtype == np.int32 and out.shape == (n,)
    assert out.min() >= 0 and out.max() < num_actions
    changed = out != a
    assert _within(changed.sum(), n, rate), changed.mean()
    # a replaced action is never itself, and each of the other actions equally often
    p = 1.0 / (num_actions - 1)
    for k in range(num_actions):
        new = np.bincount(out[changed & (a == k)], minlength=num_actions)
        assert new[k] == 0
        m = new.sum()
        for j in range(num_actions):
            if j != k:
                assert _within(new[j], m, p), (k, new)
    # entries not changed keep their action: the unchanged share is 1 - rate exactly
    assert np.array_equal(out[~changed], a[~changed])


def test_dither_matrix_draws_each_row_of_its_flip_matrix():
    n = 60_000
    k_act, k_dither = jax.random.split(jax.random.PRNGKey(12))
    action = jax.random.randint(k_act, (n,), 0, 3).astype(jnp.int32)
    flips = np.array([[0.7, 0.2, 0.1], [0.0, 1.0, 0.0], [0.5, 0.0, 0.5]])
    out = np.asarray(sweep.dither_matrix(k_dither, action, jnp.asarray(flips)))
    assert out.dtype == np.int32
    a = np.asarray(action)
    for k in range(3):
        new = np.bincount(out[a == k], minlength=3)
        for j in range(3):
            if flips[k, j] == 0:
                assert new[j] == 0, (k, new)  # an impossible flip never happens
            else:
                assert _within(new[j], new.sum(), flips[k, j]), (k, new)


def test_dither_rate_per_entry_and_its_ends():
    n = 40_000
    action = jnp.zeros((n,), jnp.int32)
    rate = jnp.concatenate([jnp.zeros(n // 2), jnp.full(n // 2, 0.5)])  # per entry
    out = np.asarray(sweep.dither(jax.random.PRNGKey(7), action, 3, rate))
    assert (out[: n // 2] == 0).all()
    assert _within((out[n // 2:] != 0).sum(), n // 2, 0.5)
    every = np.asarray(sweep.dither(jax.random.PRNGKey(8), action, 3, 1.0))
    assert (every != 0).all() and _within((every == 1).sum(), n, 0.5)
    assert (np.asarray(sweep.dither(jax.random.PRNGKey(9), action, 3, 0.0)) == 0).all()


# --------------------------------------------------------------------- the actor objective


def _np_kl(params) -> float:
    """Closed-form KL of every mean-field layer to N(0, 1), written out in numpy."""
    total = 0.0
    for lay in variational.layers(params):
        mean = np.asarray(lay["mean"], np.float64)
        var = np.broadcast_to(np.log1p(np.exp(np.asarray(lay["rho"], np.float64))), mean.shape)
        total += 0.5 * np.sum(var - 1.0 - np.log(var) + mean**2)
    return float(total)


def _np_nll(p, cov, a, jitter=1e-3):
    """0.5 [(y - p)^T (S + jI)^-1 (y - p) + log det (S + jI)] of the one-hot action, float64."""
    y = np.eye(p.shape[-1])[a]
    s = cov + jitter * np.eye(p.shape[-1])
    r = (y - p)[..., None]
    maha = (np.swapaxes(r, -1, -2) @ np.linalg.solve(s, r))[:, 0, 0]
    return 0.5 * (maha + np.linalg.slogdet(s)[1])


@pytest.fixture(scope="module")
def objective_batch():
    k_obs, k_act, k_adv = jax.random.split(jax.random.PRNGKey(11), 3)
    obs = jax.random.uniform(k_obs, (2, 5, 32, 32, 1))
    action = jax.random.randint(k_act, (2, 5), 0, 3).astype(jnp.int32)
    adv = jax.random.normal(k_adv, (2, 5))
    return obs, action, adv


@pytest.mark.parametrize("kl_mode", ["once", "literal"])
def test_bayes_paper_objective_against_numpy(objective_batch, kl_mode):
    """The Bayes arm's objective (agent.loss = "paper") on a fixed batch: mean(A NLL) plus the
    KL once (or inside the advantage weight), minus the entropy bonus, against numpy."""
    obs, action, adv = objective_batch
    actor = TinyBayes()  # its moments written out in numpy: _tiny_actor.moments
    params = actor.init(None)
    params["layer"]["rho"] = jnp.full((3,), -5.0)  # variances where the jitter still matters
    cfg = config.load(None, ["agent.kind=bayes", "agent.loss=paper", f"agent.kl_mode={kl_mode}"])
    f = jax.jit(a2c.make_actor_objective(cfg, actor))
    # the moments the objective scores: the actor on each rollout step's batch
    parts = [moments(params, obs[t]) for t in range(obs.shape[0])]
    probs = np.concatenate([x[0] for x in parts])
    cov = np.concatenate([x[1] for x in parts])
    assert np.median(np.trace(cov, axis1=-2, axis2=-1)) > 1e-3  # as large as the jitter
    a, A = np.asarray(action).reshape(-1), np.asarray(adv, np.float64).reshape(-1)
    nll = _np_nll(probs, cov, a)
    ent = -np.sum(probs * np.log(np.maximum(probs, LOG_EPS)), -1).mean()
    kl = _np_kl(params)
    kappa, beta = 2e-4, 0.05
    for kl_coef, entropy_coef in ((0.0, 0.0), (kappa, 0.0), (0.0, beta), (kappa, beta)):
        loss, aux = f(params, obs, action, adv, (jnp.float32(kl_coef), jnp.float32(entropy_coef)))
        if kl_mode == "once":
            want = np.mean(nll * A) + kl_coef * kl
        else:
            want = np.mean((nll + kl_coef * kl) * A)
        want -= entropy_coef * ent  # a bonus: more entropy, lower loss
        np.testing.assert_allclose(float(loss), want, rtol=2e-4, atol=1e-5,
                                   err_msg=f"kl_coef {kl_coef}, entropy_coef {entropy_coef}")
        np.testing.assert_allclose(float(aux["entropy"]), ent, rtol=1e-4)
        np.testing.assert_allclose(float(aux["nll"]), nll.mean(), rtol=2e-4)
        np.testing.assert_allclose(float(aux["kl"]), kl, rtol=1e-4)
        np.testing.assert_allclose(float(aux["kl_term"]), kl_coef * kl, rtol=1e-4, atol=1e-9)
    # with no advantage the policy term vanishes: the entropy term alone, its sign included,
    # and the KL (once: added; literal: weighted by the advantages, so gone too)
    zero = jnp.zeros_like(adv)
    l_ent, _ = f(params, obs, action, zero, (jnp.float32(0.0), jnp.float32(beta)))
    np.testing.assert_allclose(float(l_ent), -beta * ent, rtol=1e-4)
    l_kl, _ = f(params, obs, action, zero, (jnp.float32(kappa), jnp.float32(0.0)))
    np.testing.assert_allclose(float(l_kl), kappa * kl if kl_mode == "once" else 0.0,
                               rtol=1e-4, atol=1e-9)


def test_det_objective_entropy_is_a_bonus(objective_batch):
    """The DET arm: mean(-A log pi) - beta H, the entropy term's sign against numpy (the
    stand-in actor's probabilities; tests/test_ablation_losses.py has the real network)."""
    obs, action, adv = objective_batch
    actor = TinyBayes()
    params = actor.init(None)
    f = jax.jit(a2c.make_actor_objective(config.load(None, ["agent.kind=det"]), actor))
    p = np.concatenate([moments(params, obs[t])[0] for t in range(obs.shape[0])])
    a, A = np.asarray(action).reshape(-1), np.asarray(adv, np.float64).reshape(-1)
    logp = np.log(np.maximum(p[np.arange(a.size), a], LOG_EPS))
    ent = -np.sum(p * np.log(np.maximum(p, LOG_EPS)), -1).mean()
    for beta in (0.0, 0.3):
        loss, aux = f(params, obs, action, adv, (jnp.float32(1.0), jnp.float32(beta)))
        np.testing.assert_allclose(float(loss), np.mean(-A * logp) - beta * ent, rtol=1e-5)
        assert float(aux["kl"]) == 0.0 and float(aux["kl_term"]) == 0.0
        np.testing.assert_allclose(float(aux["nll"]), -logp.mean(), rtol=1e-5)


# ------------------------------------------------------------------ the critic's bootstrap

LIMIT = 4  # steps of an episode of TruncEnv
W, B = 2.0, 0.5  # the critic: V(obs) = W * mean(obs) + B, so V(reset obs) = B


def obs_at(t):
    return jnp.full((32, 32, 1), t / LIMIT, jnp.float32)


@dataclasses.dataclass(frozen=True)
class TruncEnv(EnvContract):
    """The image shows t / LIMIT; an episode is cut (truncated) at its LIMIT-th step. The
    auto-reset observation is the zero image, the final one the all-ones image."""

    num_actions: int = 3
    observation_shape: tuple = (32, 32, 1)
    max_steps: int | None = LIMIT
    end: int = LIMIT  # the step of the episode's end
    terminal: bool = False  # the end is a termination (collision), not a truncation

    def reset(self, key, pose=None):
        return {"t": jnp.int32(0)}, obs_at(0)

    def step(self, state, action):
        t = state["t"] + 1
        done = t >= self.end
        reward = jnp.float32(1.0)
        info = {"pose": jnp.zeros(3), "collision": done & self.terminal, "final_obs": obs_at(t),
                "terminated": done & self.terminal, "truncated": done & (not self.terminal),
                "episode_return": reward, "reward_terms": {"r": reward}}
        return {"t": jnp.where(done, 0, t)}, jnp.where(done, obs_at(0), obs_at(t)), reward, \
            done, info


@dataclasses.dataclass(frozen=True)
class MeanNet:
    """Linear in the mean pixel: a softmax actor, or the critic W * mean + B."""

    out: int

    def init(self, key):
        return {"w": jnp.full((1, self.out), W), "b": jnp.full((self.out,), B)}

    def apply(self, params, obs, *, key=None, train=False):
        y = jnp.mean(obs, axis=(1, 2, 3))[:, None] @ params["w"] + params["b"]
        if self.out == 1:
            return y[:, 0], jnp.zeros(y.shape[0])
        p = jax.nn.softmax(y)
        return p, jnp.zeros(p.shape + p.shape[-1:])


@pytest.mark.parametrize("bootstrap", ["needed", "every_step"])
@pytest.mark.parametrize("terminal", [False, True], ids=["truncation", "termination"])
def test_next_value_is_the_critic_on_final_obs(bootstrap, terminal):
    """At every step the rollout reads (wherever the targets need it) V of the observation the
    step produced before the auto-reset, V(final_obs): at an episode's end V(all ones) =
    W + B, not V(reset image) = B. Four envs start at t = 0..3, so they end at different
    steps of the 4-step rollout."""
    env = TruncEnv(end=3 if terminal else LIMIT, terminal=terminal,
                   max_steps=None if terminal else LIMIT)
    cfg = config.load(None, ["agent.kind=det", "train.num_envs=4", "agent.rollout_steps=4"])
    actor, critic = MeanNet(3), MeanNet(1)
    roll = jax.jit(rollout.make_rollout(cfg, env, actor, critic, bootstrap))
    t0 = np.array([0, 1, 2, 0]) if terminal else np.arange(4)
    state = {"t": jnp.asarray(t0, jnp.int32)}
    obs = jax.vmap(obs_at)(jnp.asarray(t0))
    params = actor.init(None), critic.init(None)
    _, _, traj = roll(*params, state, obs, jax.random.PRNGKey(0))
    # by hand: after step k env n has t = (t0 + k) % end + 1, its final observation's value
    k = np.arange(4)[:, None]
    t_after = (t0[None] + k) % env.end + 1
    done = t_after == env.end
    v_final = W * t_after / LIMIT + B
    np.testing.assert_array_equal(np.asarray(traj.done), done)
    assert done[:-1].any()  # episodes end inside the rollout, not only at its last step
    got = np.asarray(traj.next_value)
    if bootstrap == "every_step" or terminal:  # no step limit: the critic at every step
        read = np.ones_like(done)
    else:  # the n-step targets read it at truncations and at the rollout's last step
        read = done.copy()
        read[-1] = True
    np.testing.assert_allclose(got[read], v_final[read], rtol=1e-6)
    assert not got[~read].any()
    assert np.all(np.abs(got[done] - B) > 0.5)  # V(reset image) would be B


# ------------------------------------------------------------ metres noise in the evaluator

MAX_DEPTH = 8.0
SIGMA_M = 0.4  # metres: sigma / max_depth = 0.05 normalised


def clean_image():
    """Left half 0.01 (0.08 m), right half 0.99 (7.92 m): where a clip would bite."""
    return jnp.concatenate([jnp.full((16, 8, 1), 0.01), jnp.full((16, 8, 1), 0.99)], axis=1)


@dataclasses.dataclass(frozen=True)
class DepthEnv(EnvContract):
    """A still image near both ends of the depth range; episodes of 4 steps."""

    num_actions: int = 3
    observation_shape: tuple = (16, 16, 1)
    max_depth: float = MAX_DEPTH

    def reset(self, key, pose=None):
        return jnp.int32(0), clean_image()

    def step(self, state, action):
        t = state + 1
        done = t >= 4
        return jnp.where(done, 0, t), clean_image(), jnp.float32(1.0), done, \
            {"collision": jnp.bool_(False)}


def flat_apply(params, obs, input_var=None):
    """Uniform probabilities; the chosen action's variance reports the known input variance."""
    b = obs.shape[0]
    p = jnp.full((b, 3), 1 / 3)
    var = jnp.zeros((b,)) if input_var is None else jnp.broadcast_to(input_var, (b,))
    return p, var[:, None, None] * jnp.eye(3)


def greedy(key, pm, pc):
    return jnp.argmax(pm, -1).astype(jnp.int32), jnp.zeros(pm.shape[:1], bool)


def test_metres_noise_through_the_evaluator_is_unclipped_zero_mean_and_rescaled():
    """eval.noise_space = "metres": N(0, sigma_m^2) on the raw depth, then / max_depth and no
    clip. On pixels at 0.01 and 0.99 (a clip would move the noise's mean by about +-0.016 and
    keep the images in [0, 1]) the applied noise has mean 0 and std sigma_m / max_depth."""
    settings = ev.EvalSettings(episodes=16, max_steps=4, seeds=(0,), gaussian_sigmas=(SIGMA_M,),
                               fgsm_epsilons=(), pgd_epsilons=(), noise_space="metres",
                               dither=False)
    model = ev.Model("det", flat_apply, None, greedy)
    evaluate = sweep.make_evaluator(DepthEnv(), model, settings)
    env_keys, group_keys = episode_keys(settings)
    out = evaluate(None, jnp.int32(PERTURBATIONS.index("gaussian")),
                   jnp.asarray([SIGMA_M], jnp.float32), env_keys, group_keys)
    frames = np.asarray(out.first_frame[0], np.float64)  # [16 envs, 16, 16, 1]
    noise = frames - np.asarray(clean_image(), np.float64)[None]
    sd = SIGMA_M / MAX_DEPTH
    for half in (noise[:, :, :8], noise[:, :, 8:]):  # near 0, near 1
        x = half.reshape(-1)
        assert abs(x.mean()) < 4 * sd / np.sqrt(x.size), x.mean()
        assert abs(x.std() - sd) < 4 * sd / np.sqrt(2 * x.size), x.std()
    assert frames.min() < -0.05 and frames.max() > 1.05  # not clipped to [0, 1]
    # every step's noise (noise_sq sums them): 4 steps of 256 pixels of variance sd^2
    per_pixel = np.asarray(out.noise_sq[0]) / (4 * 256)
    np.testing.assert_allclose(per_pixel.mean(), sd**2, rtol=4 * np.sqrt(2 / (16 * 4 * 256)))
    np.testing.assert_array_equal(np.asarray(out.length[0]), 4)


def test_propagated_input_variance_is_in_normalised_units():
    """eval.propagate_noise with metres: the actor gets (sigma_m / max_depth)^2 per pixel, the
    variance of the noise it sees, at Gaussian levels only (0 for the dither control)."""
    settings = ev.EvalSettings(episodes=2, max_steps=4, seeds=(0,), gaussian_sigmas=(SIGMA_M,),
                               fgsm_epsilons=(), pgd_epsilons=(), noise_space="metres",
                               propagate_noise=True)
    step = jax.jit(sweep.make_policy_step(ev.Model("det", flat_apply, None, greedy), settings,
                                          MAX_DEPTH))
    obs = jnp.stack([clean_image()] * 4)
    level = jnp.full((4,), SIGMA_M, jnp.float32)
    out = step(None, jax.random.PRNGKey(1), obs, level, jnp.int32(0))
    np.testing.assert_allclose(np.asarray(out.action_var), (SIGMA_M / MAX_DEPTH) ** 2,
                               rtol=1e-6)
    np.testing.assert_array_equal(np.asarray(out.clean_var), 0.0)
    noise = np.asarray(out.noise)
    assert np.allclose(noise, np.asarray(out.observed) - np.asarray(obs), atol=1e-7)
    assert not np.asarray(out.changed).any()  # the same (flat) probabilities: no change
    # the dither control: the clean image and outputs, the greedy action (0 here) replaced at
    # the level's rate by one of the two others, and `changed` says which
    n = 4000
    many = jnp.broadcast_to(clean_image(), (n, 16, 16, 1))
    dith = step(None, jax.random.PRNGKey(1), many, jnp.full((n,), 0.25),
                jnp.int32(PERTURBATIONS.index("dither")))
    np.testing.assert_array_equal(np.asarray(dith.action_var), 0.0)
    np.testing.assert_array_equal(np.asarray(dith.observed), np.asarray(many))
    np.testing.assert_array_equal(np.asarray(dith.noise), 0.0)
    act = np.asarray(dith.action)
    np.testing.assert_array_equal(np.asarray(dith.changed), act != 0)
    assert set(np.unique(act)) == {0, 1, 2}
    assert _within((act != 0).sum(), n, 0.25) and _within((act == 1).sum(), n, 0.125)


# ------------------------------------------------------------------ advantages, normalised


def test_standardise_and_the_default_estimator():
    x = np.array([[1.0, 4.0], [2.0, 9.0], [-3.0, 0.5]], np.float32)
    want = (x - x.mean()) / (x.std() + 1e-8)
    np.testing.assert_allclose(np.asarray(returns.standardise(jnp.asarray(x))), want, rtol=1e-5)
    # a constant batch: zeros, not NaN (the 1e-8 keeps the division finite)
    np.testing.assert_array_equal(np.asarray(returns.standardise(jnp.full((4,), 3.0))), 0.0)
    tiny = jnp.asarray([0.0, 2e-8])  # a spread of the order of eps: eps counts
    np.testing.assert_allclose(np.asarray(returns.standardise(tiny)), [-0.5, 0.5], rtol=1e-3)
    r = jnp.asarray(x)
    v = jnp.zeros_like(r)
    term = jnp.asarray([[False, True], [False, False], [True, False]])
    trunc = jnp.zeros_like(term)
    for got, want in zip(returns.advantages(r, v, r, term, trunc, 0.9),
                         returns.advantages(r, v, r, term, trunc, 0.9, mode="nstep"), strict=True):
        np.testing.assert_array_equal(np.asarray(got), np.asarray(want))


def test_gaussian_noise_per_sample_levels_and_clip():
    """Both noise functions take one level per sample; only the normalised one clips, and
    only when asked; the noise returned is what was applied."""
    from bac.rl import perturb

    obs = jnp.broadcast_to(clean_image(), (3, 16, 16, 1))
    key = jax.random.PRNGKey(4)
    sig_m = jnp.array([0.0, 0.4, 1.6])  # metres
    noisy, noise = perturb.gaussian_metres(key, obs, sig_m, MAX_DEPTH)
    assert noisy.dtype == obs.dtype
    np.testing.assert_allclose(np.asarray(noise), np.asarray(noisy - obs), atol=1e-7)
    sd = np.asarray(noise).reshape(3, -1).std(1)
    assert sd[0] == 0.0
    np.testing.assert_allclose(sd[1:], np.asarray(sig_m[1:]) / MAX_DEPTH, rtol=0.2)
    for clip in (True, False):
        noisy, noise = perturb.gaussian(key, obs, jnp.array([0.0, 0.05, 0.2]), clip)
        np.testing.assert_allclose(np.asarray(noise), np.asarray(noisy - obs), atol=1e-7)
        x = np.asarray(noisy)
        assert np.array_equal(x[0], np.asarray(obs[0]))
        assert (x.min() >= 0.0 and x.max() <= 1.0) == clip
    assert float(perturb.depth_to_obs(jnp.float32(6.0), 8.0)) == 0.75


def test_returns_keep_the_rewards_dtype():
    """G has the rewards' dtype (here bfloat16), the done flags cast to it, not to float32."""
    r = jnp.ones((3, 2), jnp.bfloat16)
    v = jnp.full((3, 2), 2.0, jnp.bfloat16)
    term = jnp.array([[False, True], [False, False], [True, False]])
    trunc = jnp.zeros((3, 2), bool)
    g = returns.nstep_returns(r, v, term, trunc, 0.5)
    assert g.dtype == jnp.bfloat16
    np.testing.assert_allclose(np.asarray(g, np.float32)[:, 0], [1.75, 1.5, 1.0])
    td = returns.td_targets(r, v, term, 0.5)
    assert td.dtype == jnp.bfloat16
    np.testing.assert_allclose(np.asarray(td, np.float32), [[2.0, 1.0], [2.0, 2.0], [1.0, 2.0]])


# ------------------------------------------------------ the policy step's branches, by hand

W_LIN = np.random.default_rng(7).normal(size=(16 * 16, 3)).astype(np.float32) * 0.5


def lin_apply(params, obs, input_var=None):
    """A linear softmax: the greedy action differs between images. The chosen action's
    variance reports the known input variance (0 when none is given)."""
    b = obs.shape[0]
    p = jax.nn.softmax(obs.reshape(b, -1) @ jnp.asarray(W_LIN), -1)
    var = jnp.zeros((b,)) if input_var is None else jnp.broadcast_to(input_var, (b,))
    return p, var[:, None, None] * jnp.eye(3)


def _np_greedy(images):
    return np.argmax(np.asarray(images, np.float64).reshape(len(images), -1) @ W_LIN, -1)


@pytest.mark.parametrize("clip", [True, False])
def test_policy_step_normalised_noise_greedy_rows_and_known_variance(clip):
    """The normalised Gaussian branch draws N(0, level^2) and clips only when eval.clip says so;
    the perturbed greedy action is each row's own argmax (int32); a corruption's image has no
    known variance (0), the Gaussian's is level^2."""
    sigma = 0.3
    settings = ev.EvalSettings(episodes=2, max_steps=4, seeds=(0,), gaussian_sigmas=(sigma,),
                               fgsm_epsilons=(), pgd_epsilons=(), noise_space="normalised",
                               clip=clip, propagate_noise=True, occlusion_levels=(0.25,))
    step = jax.jit(sweep.make_policy_step(ev.Model("bayes", lin_apply, None, greedy), settings))
    n = 64
    base = np.random.default_rng(3).uniform(0.3, 0.7, (n, 16, 16, 1)).astype(np.float32)
    base[:, :, :2] = 0.01  # columns near the ends, where a clip bites
    base[:, :, -2:] = 0.99
    obs = jnp.asarray(base)
    out = step(None, jax.random.PRNGKey(2), obs, jnp.full((n,), sigma), jnp.int32(0))
    seen = np.asarray(out.observed, np.float64)
    noise = seen - base
    # the applied noise's spread against numpy's draws through the same clip (or none)
    z = np.random.default_rng(0).normal(size=(50,) + base.shape) * sigma
    want = (np.clip(base + z, 0.0, 1.0) if clip else base + z) - base
    assert abs(noise.std() - want.std()) < 0.03 * want.std(), (noise.std(), want.std())
    if clip:
        assert seen.min() >= 0.0 and seen.max() <= 1.0
    else:
        assert seen.min() < -0.3 and seen.max() > 1.3  # N(0, 0.3^2) from 0.01 and 0.99
        assert abs(noise.std() - sigma) < 4 * sigma / np.sqrt(2 * noise.size)
    new_choice = np.asarray(out.new_choice)
    assert new_choice.dtype == np.int32
    np.testing.assert_array_equal(new_choice, _np_greedy(seen))
    assert len(set(new_choice.tolist())) > 1  # the rows differ: a flattened argmax would not
    np.testing.assert_array_equal(np.asarray(out.clean_greedy), _np_greedy(base))
    np.testing.assert_array_equal(np.asarray(out.changed), new_choice != _np_greedy(base))
    np.testing.assert_allclose(np.asarray(out.action_var), sigma**2, rtol=1e-6)
    occ = step(None, jax.random.PRNGKey(2), obs, jnp.full((n,), 0.25),
               jnp.int32(PERTURBATIONS.index("occlusion")))
    assert not np.array_equal(np.asarray(occ.observed), base)  # a perturbed image...
    np.testing.assert_array_equal(np.asarray(occ.action_var), 0.0)  # ...of no known variance


def test_policy_step_dither_follows_the_flip_matrix():
    """eval.dither_rule = "flip_matrix": the dithered action is drawn from the clean action's
    row of the matrix (here a cyclic permutation: a -> a + 1 always), not at the level's rate."""
    settings = ev.EvalSettings(episodes=2, max_steps=4, seeds=(0,), gaussian_sigmas=(0.1,),
                               fgsm_epsilons=(), pgd_epsilons=(), noise_space="normalised")
    step = jax.jit(sweep.make_policy_step(ev.Model("det", lin_apply, None, greedy), settings))
    base = np.random.default_rng(4).uniform(0.0, 1.0, (32, 16, 16, 1)).astype(np.float32)
    cycle = jnp.asarray(np.roll(np.eye(3), 1, axis=1), jnp.float32)  # row a: all mass on a + 1
    out = step(None, jax.random.PRNGKey(5), jnp.asarray(base), jnp.zeros((32,)),
               jnp.int32(PERTURBATIONS.index("dither")), cycle)
    clean = _np_greedy(base)
    assert len(set(clean.tolist())) > 1
    np.testing.assert_array_equal(np.asarray(out.action), (clean + 1) % 3)
    np.testing.assert_array_equal(np.asarray(out.changed), True)
