"""Issue 38's training paths (bac.rl.augment): MC-dropout in the rollout and the update, and
noise-augmented training images, against independent references: the rollout as it was before
the issue (copied below) for the bitwise "off" case, the masks' Bernoulli statistics, a loss
written out by hand for the update's gradient, and the noise's moments and a KS test for the
per-episode sigma."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import stats as sps

from bac.base import config
from bac.build import build_networks
from bac.core import gaussian
from bac.rl import a2c, augment, networks, policy, rollout
from envs.contract import EnvContract

MAX_DEPTH = 8.0
NARROW = ["agent.actor_channels=[4,4,4,4,4,4,4,8,8,8]", "agent.actor_batch_norm=false",
          "agent.critic_channels=[4,4,4]", "agent.critic_hidden=[8]"]


def _image():
    """Left half 0.01 (0.08 m), right half 0.99 (7.92 m): where a clip would bite."""
    return jnp.concatenate([jnp.full((32, 16, 1), 0.01), jnp.full((32, 16, 1), 0.99)], axis=1)


@dataclasses.dataclass(frozen=True)
class DepthEnv(EnvContract):
    """The same depth image at every step; episodes of ``length`` steps (truncated), no step
    limit declared (so the rollout reads V(final_obs) at every step)."""

    num_actions: int = 3
    observation_shape: tuple = (32, 32, 1)
    max_depth: float = MAX_DEPTH
    length: int = 4

    def reset(self, key, pose=None):
        return {"t": jnp.int32(0)}, _image()

    def step(self, state, action):
        t = state["t"] + 1
        done = t >= self.length
        reward = jnp.where(action == 0, 1.0, 0.0).astype(jnp.float32)
        info = {"pose": jnp.zeros(3), "collision": jnp.bool_(False), "final_obs": _image(),
                "terminated": jnp.bool_(False), "truncated": done, "episode_return": reward,
                "reward_terms": {"r": reward}}
        return {"t": jnp.where(done, 0, t)}, _image(), reward, done, info


def _cfg(*sets):
    return config.load(None, ["agent.kind=det", "train.num_envs=4", "agent.rollout_steps=4",
                              "train.total_env_steps=1_000_000", *NARROW, *sets])


# ------------------------------------------------------------------- dropout off: bitwise


def _rollout_before_issue_38(cfg, env, actor, critic, bootstrap="needed"):
    """bac.rl.rollout.make_rollout as it was before issue 38, for an env without a step
    limit (V(final_obs) at every step): the actor on the clean image, no masks."""
    a = cfg.agent
    step_envs = jax.vmap(env.step)

    def one_step(carry, key):
        actor_params, critic_params, env_state, obs = carry
        probs, cov = actor.apply(actor_params, obs)
        action, overridden = policy.select_action(
            key, probs, cov, mode=a.action_mode, uncertainty_override=a.uncertainty_override,
            threshold=a.override_threshold)
        action = action.astype(jnp.int32)
        env_state, next_obs, reward, done, info = step_envs(env_state, action)
        next_value = critic.apply(critic_params, info["final_obs"])[0]
        tr = rollout.Transition(
            obs=obs, action=action, reward=reward.astype(jnp.float32),
            terminated=info["terminated"], truncated=info["truncated"],
            next_value=jax.lax.stop_gradient(next_value),
            chosen_var=policy.chosen_variance(cov, action), overridden=overridden, done=done,
            episode_return=info["episode_return"], collision=info["collision"],
            reward_terms=info["reward_terms"], probs=probs, cov=cov, pose=info["pose"], env0={})
        return (actor_params, critic_params, env_state, next_obs), tr

    def run(actor_params, critic_params, env_state, obs, key, noise_sigma=None):
        keys = jax.random.split(key, a.rollout_steps)
        carry = (actor_params, critic_params, env_state, obs)
        (_, _, env_state, obs), traj = jax.lax.scan(one_step, carry, keys)
        return env_state, obs, traj

    return run


def _two_updates(cfg, env):
    actor, critic = build_networks(cfg)
    trainer = a2c.make_train(cfg, env, actor, critic)
    ts = jax.jit(trainer.init)(jax.random.PRNGKey(0))
    update = jax.jit(trainer.update)
    ts, m1, _ = update(ts)
    ts, m2, _ = update(ts)
    return ts, (m1, m2)


def _bitwise(a, b):
    la, lb = jax.tree.leaves(a), jax.tree.leaves(b)
    assert jax.tree.structure(a) == jax.tree.structure(b)
    return all(np.array_equal(np.asarray(x), np.asarray(y)) for x, y in zip(la, lb, strict=True))


@pytest.mark.heavy
def test_dropout_off_trains_bitwise_as_before_the_issue(monkeypatch):
    """agent.dropout = 0 (and no noise): two updates give bitwise the parameters, optimiser
    states and metrics of the trainer whose rollout is the pre-issue-38 code; the actor is the
    layout as it was (its declared 0.2 rates, never applied); no noise sigma is carried."""
    env = DepthEnv()
    cfg = _cfg()
    actor, _ = build_networks(cfg)
    old_actor = networks.make_actor("det", "authors", channels=[4] * 7 + [8] * 3,
                                    batch_norm=False, mean_std=cfg.agent.actor_init_std,
                                    rho_init=cfg.agent.actor_rho_init, softmax="taylor")
    assert actor.config == old_actor.config
    assert [s.dropout for s in actor.config.convs] == [0, 0, 0.2, 0, 0.2, 0, 0.2, 0, 0.2, 0]
    new_ts, new_m = _two_updates(cfg, env)
    assert "noise_sigma" not in new_ts.stats
    monkeypatch.setattr(rollout, "make_rollout", _rollout_before_issue_38)
    old_ts, old_m = _two_updates(cfg, env)
    assert _bitwise(new_ts, old_ts)
    assert _bitwise(new_m, old_m)


def test_a_dropout_trained_actor_in_eval_mode_is_the_plain_network():
    """The rate only acts with train=True: in eval mode an actor built with dropout 0.3 gives
    bitwise the outputs of the one without, on the same parameters."""
    plain = networks.make_actor("det", "authors", channels=[4] * 7 + [8] * 3, batch_norm=False)
    dropped = networks.make_actor("det", "authors", channels=[4] * 7 + [8] * 3,
                                  batch_norm=False, dropout=0.3)
    assert [s.dropout for s in dropped.config.convs] == [0, 0, 0.3, 0, 0.3, 0, 0.3, 0, 0.3, 0]
    params = jax.tree.map(lambda x: jnp.asarray(
        0.3 * np.random.default_rng(0).normal(size=x.shape), x.dtype),
        jax.eval_shape(plain.init, jax.random.PRNGKey(0)))
    obs = jax.random.uniform(jax.random.PRNGKey(1), (8, 32, 32, 1))
    assert _bitwise(plain.apply(params, obs), dropped.apply(params, obs))
    masked = dropped.apply(params, obs, key=jax.random.PRNGKey(2), train=True)
    assert not np.allclose(np.asarray(masked[0]), np.asarray(plain.apply(params, obs)[0]))


# -------------------------------------------------------------------- dropout on: masks


@pytest.mark.parametrize("rate", [0.1, 0.4])
def test_masks_keep_at_one_minus_p_and_preserve_the_mean(monkeypatch, rate):
    """Each of the authors' four dropout positions: the kept share within 4 SE of 1 - p, every
    kept unit scaled by exactly 1 / (1 - p), dropped ones 0, and the mean activation kept
    (within 4 SE of the Bernoulli thinning of that layer's input)."""
    calls = []
    original = gaussian.dropout

    def recording(key, m, v, r):
        out = original(key, m, v, r)
        calls.append((np.asarray(m, np.float64), np.asarray(out[0], np.float64), r))
        return out

    monkeypatch.setattr(gaussian, "dropout", recording)
    actor = networks.make_actor("det", "authors", channels=[16] * 7 + [32] * 3,
                                batch_norm=False, dropout=rate)
    params = jax.tree.map(lambda x: jnp.asarray(
        0.3 * np.random.default_rng(1).normal(size=x.shape), x.dtype),
        jax.eval_shape(actor.init, jax.random.PRNGKey(0)))
    obs = jax.random.uniform(jax.random.PRNGKey(3), (256, 32, 32, 1))
    actor.apply(params, obs, key=jax.random.PRNGKey(4), train=True)
    assert len(calls) == 4 and all(r == rate for *_, r in calls)
    for x, y, _ in calls:
        live = np.abs(x) > 1e-6
        ratio = y[live] / x[live]
        kept = np.isclose(ratio, 1.0 / (1.0 - rate), rtol=1e-5)
        assert np.all(kept | (y[live] == 0.0))
        n = kept.size
        assert abs(kept.mean() - (1 - rate)) <= 4 * np.sqrt(rate * (1 - rate) / n), kept.mean()
        # E[y] = x; Var[y] = x^2 p / (1 - p) per unit, independent units
        se = np.sqrt(np.sum(x**2) * rate / (1 - rate)) / x.size
        assert abs(y.mean() - x.mean()) <= 4 * se, (y.mean(), x.mean(), se)
    # the masks differ between positions and from one key to another
    again = []
    monkeypatch.setattr(gaussian, "dropout", lambda k, m, v, r: again.append(k) or original(
        k, m, v, r))
    actor.apply(params, obs, key=jax.random.PRNGKey(5), train=True)
    assert len({tuple(np.asarray(k)) for k in again}) == 4


@pytest.fixture(scope="module")
def dropout_rollout():
    cfg = _cfg("agent.dropout=0.3", "train.num_envs=8")
    env = DepthEnv()
    actor, critic = build_networks(cfg)
    rng = np.random.default_rng(2)
    params = jax.tree.map(lambda x: jnp.asarray(0.3 * rng.normal(size=x.shape), x.dtype),
                          jax.eval_shape(actor.init, jax.random.PRNGKey(0)))
    c_params = critic.init(jax.random.PRNGKey(1))
    state, obs = jax.vmap(env.reset)(jax.random.split(jax.random.PRNGKey(2), 8))
    roll = jax.jit(rollout.make_rollout(cfg, env, actor, critic))
    _, _, traj = roll(params, c_params, state, obs, jax.random.PRNGKey(3))
    return cfg, actor, params, traj


def test_rollout_acts_on_masked_probabilities_and_the_update_scores_the_same(dropout_rollout):
    """Each step's action probabilities are the masked network's, from the step's own key
    (stored with the transition); the update's moments of the stored input are the same;
    without the masks they differ, and the masks differ from step to step (the same image at
    every step gives different probabilities)."""
    cfg, actor, params, traj = dropout_rollout
    inp = traj.actor_in
    assert inp is not None and inp.key is not None and inp.sigma is None
    for t in range(cfg.agent.rollout_steps):
        by_hand = actor.apply(params, inp.obs[t], key=inp.key[t], train=True)[0]
        np.testing.assert_allclose(np.asarray(traj.probs[t]), np.asarray(by_hand), rtol=1e-5,
                                   atol=1e-7)
    scored, _ = jax.jit(a2c.actor_moments, static_argnums=0)(actor, params, inp)
    np.testing.assert_allclose(np.asarray(scored), np.asarray(traj.probs), rtol=1e-5, atol=1e-7)
    plain, _ = jax.jit(a2c.actor_moments, static_argnums=0)(actor, params, traj.obs)
    assert np.abs(np.asarray(plain) - np.asarray(traj.probs)).max() > 1e-3
    assert np.abs(np.asarray(traj.probs[0]) - np.asarray(traj.probs[1])).max() > 1e-3
    np.testing.assert_array_equal(np.asarray(inp.obs), np.asarray(traj.obs))  # no noise


@pytest.mark.heavy
def test_update_gradient_is_that_of_the_masked_networks_the_actions_came_from(dropout_rollout):
    """The actor's gradient (also split in two microbatches of steps) equals jax.grad of
    -mean(A log p(a)) written out here over each step's masked network (same keys)."""
    cfg, actor, params, traj = dropout_rollout
    adv = jax.random.normal(jax.random.PRNGKey(9), traj.action.shape)
    coefs = (jnp.float32(0.0), jnp.float32(0.0))

    def by_hand(p):
        total = 0.0
        for t in range(cfg.agent.rollout_steps):
            probs = actor.apply(p, traj.actor_in.obs[t], key=traj.actor_in.key[t], train=True)[0]
            chosen = jnp.take_along_axis(probs, traj.action[t][:, None], axis=-1)[:, 0]
            total = total + jnp.sum(-adv[t] * jnp.log(jnp.maximum(chosen, 1e-8)))
        return total / adv.size

    want = jax.jit(jax.grad(by_hand))(params)  # one program, not op-by-op dispatch
    for m in (1, 2):
        c = dataclasses.replace(cfg, agent=dataclasses.replace(cfg.agent, actor_microbatches=m))
        (_, _), got = jax.jit(a2c.make_actor_grads(c, actor))(params, traj.actor_in,
                                                              traj.action, adv, coefs)
        for g, w in zip(jax.tree.leaves(got), jax.tree.leaves(want), strict=True):
            np.testing.assert_allclose(np.asarray(g), np.asarray(w), rtol=2e-4,
                                       atol=1e-5 * float(np.abs(np.asarray(w)).max()) + 1e-9)


# ---------------------------------------------------------------- noise-augmented images


class ConstNet:
    """An actor / critic that ignores its input (the noise tests need no network)."""

    def __init__(self, out):
        self.out = out

    def init(self, key):
        return {"b": jnp.zeros(self.out)}

    def apply(self, params, obs, *, key=None, train=False):
        b = jnp.broadcast_to(params["b"], (obs.shape[0], self.out))
        if self.out == 1:
            return b[:, 0], jnp.zeros(obs.shape[0])
        p = jax.nn.softmax(b)
        return p, jnp.zeros(p.shape + p.shape[-1:])


SIGMA_MAX = 1.0


@pytest.fixture(scope="module")
def noisy_rollout():
    n, steps = 64, 24
    cfg = _cfg(f"agent.train_noise_sigma_max={SIGMA_MAX}", f"train.num_envs={n}",
               f"agent.rollout_steps={steps}")
    env = DepthEnv(length=4)
    t0 = jnp.asarray(np.arange(n) % 4, jnp.int32)  # episodes end at different steps
    state = {"t": t0}
    obs = jnp.broadcast_to(_image(), (n, 32, 32, 1))
    sigma0 = augment.draw_sigma(jax.random.PRNGKey(5), n, SIGMA_MAX)
    roll = jax.jit(rollout.make_rollout(cfg, env, ConstNet(3), ConstNet(1)))
    params = ({"b": jnp.zeros(3)}, {"b": jnp.zeros(1)})
    _, _, traj = roll(*params, state, obs, jax.random.PRNGKey(6), sigma0)
    again = roll(*params, state, obs, jax.random.PRNGKey(6), sigma0)[2]
    other = roll(*params, state, obs, jax.random.PRNGKey(7), sigma0)[2]
    return np.asarray(sigma0), traj, again, other


def test_noise_sigma_is_constant_within_an_episode_and_redrawn_at_its_start(noisy_rollout):
    sigma0, traj, again, other = noisy_rollout
    sig, nxt = np.asarray(traj.actor_in.sigma), np.asarray(traj.actor_in.next_sigma)
    done = np.asarray(traj.done)
    np.testing.assert_array_equal(sig[0], sigma0)
    np.testing.assert_array_equal(sig[1:], nxt[:-1])  # the carry: next step's sigma
    np.testing.assert_array_equal(nxt[~done], sig[~done])  # no episode end: kept exactly
    assert np.all(nxt[done] != sig[done])  # a new episode: a fresh draw
    assert done.sum() > 300  # many episodes to test below
    # explicit keys: the same key gives the same images, another key other ones
    np.testing.assert_array_equal(np.asarray(again.actor_in.obs), np.asarray(traj.actor_in.obs))
    assert not np.array_equal(np.asarray(other.actor_in.obs), np.asarray(traj.actor_in.obs))


def test_episode_sigmas_are_uniform_on_zero_to_sigma_max(noisy_rollout):
    """Every episode's sigma (the first ones and every redraw): a KS test against U[0, 1 m]
    and its mean and variance within 4 SE of 1/2 and 1/12."""
    sigma0, traj, _, _ = noisy_rollout
    done = np.asarray(traj.done)
    s = np.concatenate([sigma0, np.asarray(traj.actor_in.next_sigma)[done]]) / SIGMA_MAX
    n = s.size
    assert s.min() >= 0.0 and s.max() <= 1.0
    assert sps.kstest(s, "uniform").pvalue > 1e-3
    assert abs(s.mean() - 0.5) <= 4 * np.sqrt(1 / 12 / n)
    # Var of the sample variance of U[0, 1]: (mu4 - sigma^4) / n, mu4 = 1/80
    assert abs(s.var() - 1 / 12) <= 4 * np.sqrt((1 / 80 - 1 / 144) / n)


def test_training_images_carry_zero_mean_unclipped_noise_of_the_episode_sigma(noisy_rollout):
    """The actor's image minus the clean one, in metres (x max_depth), divided by the step's
    sigma, is N(0, 1): mean and variance within 4 SE over every pixel; per step the pixels'
    std is within 5 SE of sigma; images leave [0, 1] (no clip); the critic's images are the
    clean ones."""
    _, traj, _, _ = noisy_rollout
    clean = np.asarray(traj.obs, np.float64)
    np.testing.assert_array_equal(clean, np.broadcast_to(np.asarray(_image()), clean.shape))
    noisy = np.asarray(traj.actor_in.obs, np.float64)
    sig = np.asarray(traj.actor_in.sigma, np.float64)
    noise_m = (noisy - clean) * MAX_DEPTH
    live = sig > 0.05
    z = noise_m[live] / sig[live][:, None, None, None]
    n = z.size
    assert abs(z.mean()) <= 4 / np.sqrt(n)
    assert abs(z.var() - 1.0) <= 4 * np.sqrt(2 / n)
    per_step = noise_m[live].reshape(live.sum(), -1).std(axis=1) / sig[live]
    assert np.all(np.abs(per_step - 1.0) <= 5 / np.sqrt(2 * 1024)), per_step.min()
    assert noisy.max() > 1.0 and noisy.min() < 0.0


def test_update_carries_each_envs_sigma_until_its_episode_ends():
    """Through a2c: the first sigmas are drawn at init in [0, max]; an update whose rollout
    ends no episode (episodes of 100 steps, 4-step rollouts) keeps them exactly; one where
    every step ends an episode redraws all."""
    for length, kept in ((100, True), (1, False)):
        cfg = _cfg("agent.train_noise_sigma_max=0.5", "train.num_envs=16")
        trainer = a2c.make_train(cfg, DepthEnv(length=length), ConstNet(3), ConstNet(1))
        ts = jax.jit(trainer.init)(jax.random.PRNGKey(0))
        s0 = np.asarray(ts.stats["noise_sigma"])
        assert s0.shape == (16,) and s0.min() >= 0 and s0.max() <= 0.5 and np.unique(s0).size == 16
        ts1, _, _ = jax.jit(trainer.update)(ts)
        s1 = np.asarray(ts1.stats["noise_sigma"])
        assert np.array_equal(s1, s0) == kept
        if not kept:
            assert np.all(s1 != s0) and s1.min() >= 0 and s1.max() <= 0.5


def test_bad_training_options_are_one_line_errors():
    for sets, needle in ((["agent.dropout=0.95"], "agent.dropout: must be <= 0.9"),
                         (["agent.dropout=-0.1"], "agent.dropout: must be >= 0"),
                         (["agent.train_noise_sigma_max=-1"], "agent.train_noise_sigma_max"),
                         (['agent.dropout="a"'], "agent.dropout: expected a number")):
        with pytest.raises(ValueError, match=needle):
            config.load(None, sets)

    @dataclasses.dataclass(frozen=True)
    class Flat(DepthEnv):
        max_depth: float | None = None

    with pytest.raises(ValueError, match="agent.train_noise_sigma_max: the env has no max_depth"):
        augment.check(_cfg("agent.train_noise_sigma_max=1"), Flat())


def test_new_keys_at_their_defaults_leave_the_config_hash_unchanged():
    """A run recorded before issue 38 keeps its hash (and so its resume check): the hash is
    that of the TOML without the new keys' lines; setting one changes it."""
    import hashlib

    cfg = config.load(None, ["agent.kind=det", "train.seeds=3"])
    neutral = dataclasses.replace(cfg, train=dataclasses.replace(
        cfg.train, **{k: getattr(config.TrainConfig, k) for k in config.PLACEMENT_KEYS}))
    text = config.to_toml(neutral, config.RUN_SECTIONS)
    old = "".join(ln for ln in text.splitlines(keepends=True)
                  if not ln.startswith(("dropout = ", "train_noise_sigma_max = ",
                                        "fallback_quantile = ")))
    assert config.config_hash(cfg) == hashlib.sha256(old.encode()).hexdigest()[:16]
    for key in ("agent.dropout=0.1", "agent.train_noise_sigma_max=1.0",
                "eval.fallback_quantile=0.9"):
        assert config.config_hash(config.load(None, ["agent.kind=det", "train.seeds=3", key])) \
            != config.config_hash(cfg)
