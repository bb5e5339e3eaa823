"""Training: the pure train function (vmap over seeds) and end-to-end learning on CPU."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import bac
from bac.base import config
from bac.rl import a2c
from envs.contract import EnvContract

# ------------------------------------------------------------------------------ a tiny fake env


@dataclasses.dataclass(frozen=True)
class CoinEnv(EnvContract):
    """1-D toy with the envs API: action 0 pays +1, others -0.1; episodes end after 5 steps
    (truncation) or when a coin flip with p=0.05 says so (termination)."""

    num_actions: int = 3
    observation_shape: tuple = (32, 32, 1)
    walls: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros((1, 5), np.float32))

    def _obs(self, t):
        return jnp.full((32, 32, 1), t / 5.0, jnp.float32)

    def reset(self, key, pose=None):
        return {"t": jnp.int32(0), "ret": jnp.float32(0), "key": key}, self._obs(0)

    def step(self, state, action):
        key, k = jax.random.split(state["key"])
        reward = jnp.where(action == 0, 1.0, -0.1).astype(jnp.float32)
        t = state["t"] + 1
        terminated = jax.random.uniform(k) < 0.05
        truncated = (t >= 5) & ~terminated
        done = terminated | truncated
        ret = state["ret"] + reward
        info = {"pose": jnp.stack([t * 0.1, 0.0, 0.0]).astype(jnp.float32),
                "collision": terminated, "final_obs": self._obs(t), "terminated": terminated,
                "truncated": truncated, "episode_return": ret, "reward_terms": {"r": reward}}
        new = {"t": jnp.where(done, 0, t), "ret": jnp.where(done, 0.0, ret), "key": key}
        return new, jnp.where(done, self._obs(0), self._obs(t)), reward, done, info


@dataclasses.dataclass(frozen=True)
class LinearNet:
    """Linear actor/critic on the mean pixel, with the bac.rl.networks Network API."""

    out: int

    def init(self, key):
        return {"w": 0.01 * jax.random.normal(key, (1, self.out)), "b": jnp.zeros(self.out)}

    def apply(self, params, obs, *, key=None, train=False):
        x = jnp.mean(obs, axis=(1, 2, 3))[:, None]
        y = x @ params["w"] + params["b"]
        if self.out == 1:
            return y[:, 0], jnp.zeros(y.shape[0])
        p = jax.nn.softmax(y)
        return p, jnp.zeros(p.shape + p.shape[-1:])


@pytest.fixture(scope="module")
def toy():
    cfg = config.load(None, ["agent.kind=det", "train.num_envs=4", "agent.rollout_steps=5",
                             "train.total_env_steps=400", "agent.learning_rate=0.05"])
    trainer = a2c.make_train(cfg, CoinEnv(), LinearNet(3), LinearNet(1))
    return cfg, jax.jit(trainer.train), jax.jit(jax.vmap(trainer.train))


def test_train_is_pure_and_vmaps_over_seeds(toy):
    cfg, train, vtrain = toy
    keys = jnp.stack([jax.random.PRNGKey(s) for s in (3, 4)])
    ts_v, m_v = vtrain(keys)
    per_seed = [jax.tree.leaves(jax.tree.map(lambda x, i=i: x[i], ts_v.actor_params))
                for i in (0, 1)]
    for i in range(2):
        ts_i, _ = train(keys[i])
        for a, b in zip(jax.tree.leaves(ts_i.actor_params), per_seed[i], strict=True):
            np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-6)
    a0, a1 = per_seed
    assert any(not np.array_equal(x, y) for x, y in zip(a0, a1, strict=True))
    assert m_v["update"].shape == (2, cfg.num_updates)
    assert int(ts_v.update[0]) == cfg.num_updates


def test_seeds_mapped_one_after_another_match_the_vmapped_seeds(toy):
    """train.seeds_loop = "map" (lax.map over the seeds, CPU's default) trains each seed to
    the same parameters and metrics as jax.vmap, and as that seed trained alone."""
    from bac import program

    cfg, train, vtrain = toy
    keys = jnp.stack([jax.random.PRNGKey(s) for s in (3, 4)])
    trainer = a2c.make_train(cfg, CoinEnv(), LinearNet(3), LinearNet(1))
    ts_m, m_m = jax.jit(program.over_seeds(trainer.train, "map"))(keys)
    ts_v, m_v = vtrain(keys)
    for a, b in zip(jax.tree.leaves((ts_m, m_m)), jax.tree.leaves((ts_v, m_v)), strict=True):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-6)
    ts_1, _ = train(keys[1])
    for a, b in zip(jax.tree.leaves(ts_1.actor_params), jax.tree.leaves(ts_m.actor_params),
                    strict=True):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b)[1], rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize(("seeds", "loop", "want"), [
    (1, "auto", "vmap"), (1, "map", "vmap"), (3, "auto", "map"), (3, "vmap", "vmap"),
    (3, "map", "map")])
def test_seeds_loop_resolves_per_backend(seeds, loop, want):
    """auto is map on CPU (the suite's backend) once there are several seeds; one seed always
    keeps the vmapped program of a single run."""
    from bac import program

    assert jax.default_backend() == "cpu"
    cfg = config.load(None, [f"train.seeds={seeds}", f"train.seeds_loop={loop}"])
    assert program.seeds_loop(cfg) == want


def test_seeds_loop_rejects_an_unknown_value():
    with pytest.raises(ValueError, match="seeds_loop"):
        config.load(None, ["train.seeds_loop=scan"])


def test_toy_learns_the_paying_action(toy):
    _, train, _ = toy
    ts, metrics = train(jax.random.PRNGKey(0))
    obs = jnp.full((1, 32, 32, 1), 0.4)
    p, _ = LinearNet(3).apply(ts.actor_params, obs)
    assert float(p[0, 0]) > 0.6, p  # action 0 (+1) dominates after 20 updates
    assert float(metrics["reward_per_step"][-1]) > float(metrics["reward_per_step"][0])


# ------------------------------------------------------------------------------ end to end


def _episode_rewards(env, policy, key, num_envs=32, steps=30):
    """Total reward per env over ``steps`` steps from fresh resets: [num_envs]."""
    k_reset, k_run = jax.random.split(key)
    state, obs = jax.vmap(env.reset)(jax.random.split(k_reset, num_envs))

    def body(carry, k):
        state, obs = carry
        action = policy(k, obs)
        state, obs, reward, _, _ = jax.vmap(env.step)(state, action)
        return (state, obs), reward

    _, rewards = jax.lax.scan(body, (state, obs), jax.random.split(k_run, steps))
    return rewards.sum(0)


@pytest.mark.slow
def test_trained_policy_beats_random_on_held_out_seeds(short_run):
    """Margin: the greedy trained policy earns at least 0.3 reward/step more than a
    uniform-random policy (random ~ +0.27/step: 1/3 forward at +1, 2/3 turns at -0.1)."""
    run = short_run
    agent = bac.load(run)
    env = agent.make_env()
    steps = 30

    def greedy(k, obs):
        return agent.act(k, obs, mode="greedy")[0]

    def uniform(k, obs):
        return jax.random.randint(k, (obs.shape[0],), 0, 3)

    run_greedy = jax.jit(lambda k: _episode_rewards(env, greedy, k, steps=steps))
    run_uniform = jax.jit(lambda k: _episode_rewards(env, uniform, k, steps=steps))
    per_step_trained, per_step_random = [], []
    for seed in (1001, 1002):  # held out: training used seed 0
        key = jax.random.PRNGKey(seed)
        per_step_trained.append(float(np.mean(run_greedy(key))) / steps)
        per_step_random.append(float(np.mean(run_uniform(key))) / steps)
    trained, random_ = float(np.mean(per_step_trained)), float(np.mean(per_step_random))
    assert trained > random_ + 0.3, (trained, random_)


def test_run_directory_contents(short_run):
    run = short_run
    assert (run / "config.toml").is_file()
    cols = (run / "metrics.csv").read_text().splitlines()[0].split(",")
    for c in ("env_steps", "update", "episode_reward_mean", "moving_average_reward",
              "cumulative_reward", "actor_loss", "critic_loss", "nll", "kl", "action_variance",
              "steps_per_second", "reward_forward"):
        assert c in cols or (c == "reward_forward" and any(x.startswith("reward_") for x in cols))
    if config.load(run / "config.toml").agent.kind == "bayes":  # the posterior's movement
        assert {"sigma2_conv1_median", "sigma2_fc_p10", "sigma2_fc_p90",
                "rho_step_abs_mean"} <= set(cols)
    rows = (run / "metrics.csv").read_text().splitlines()[1:]
    assert len(rows) == config.load(run / "config.toml").num_updates
    agent = bac.load(run)
    obs = jnp.full((5, 32, 32, 1), 0.5, jnp.float32)
    action, probs, cov = agent.act(jax.random.PRNGKey(0), obs)
    assert action.shape == (5,) and probs.shape == (5, 3) and cov.shape == (5, 3, 3)
    np.testing.assert_allclose(np.asarray(probs).sum(-1), 1.0, atol=1e-5)


@pytest.mark.slow
def test_seeds_write_one_run_dir_each_and_resume_in_process(tmp_path):
    """train.seeds = 2 with the toy env: one run dir per seed; stopping after 10 updates and
    resuming gives the same final parameters as an uninterrupted run."""
    from bac import build, runner

    sets = ["agent.kind=det", "train.num_envs=4", "agent.rollout_steps=5",
            "train.total_env_steps=400", "train.seeds=2", "train.seed=7",
            "train.checkpoint_every_updates=5", "log.every_updates=5", "log.segment_updates=10"]
    cfg = config.load(None, sets)
    comp = build.Components(CoinEnv(), LinearNet(3), LinearNet(1))
    full = runner.train(cfg, tmp_path / "full", components=comp, quiet=True)
    part = runner.train(cfg, tmp_path / "part", components=comp, quiet=True,
                        stop_after_updates=10)
    runner.train(cfg, part, resume=True, components=comp, quiet=True)
    for seed in (7, 8):
        for run in (full, part):
            d = run / f"seed-{seed}"
            assert (d / "config.toml").is_file() and (d / "metrics.csv").is_file()
            assert config.load(d / "config.toml").train.seed == seed
            assert sorted(d.glob("train-*.mcap"))
        a = np.load(full / f"seed-{seed}" / "checkpoints" / "ckpt-00000020.npz")
        b = np.load(part / f"seed-{seed}" / "checkpoints" / "ckpt-00000020.npz")
        assert set(a.files) == set(b.files)
        for k in a.files:
            assert np.array_equal(a[k], b[k]), k
    s7 = np.load(full / "seed-7" / "checkpoints" / "ckpt-00000020.npz")
    s8 = np.load(full / "seed-8" / "checkpoints" / "ckpt-00000020.npz")
    assert not np.array_equal(s7["['actor_params']['w']"], s8["['actor_params']['w']"])


def test_actor_microbatches_average_to_the_full_batch_gradient():
    """M equal microbatches of whole rollout steps give the full-batch gradient (mean loss)."""
    cfg1 = config.load(None, ["agent.kind=det", "train.num_envs=5", "agent.rollout_steps=4"])
    cfg2 = config.load(None, ["agent.kind=det", "train.num_envs=5", "agent.rollout_steps=4",
                              "agent.actor_microbatches=4"])
    net = LinearNet(3)
    params = net.init(jax.random.PRNGKey(0))
    obs = jax.random.uniform(jax.random.PRNGKey(1), (4, 5, 32, 32, 1))
    action = jax.random.randint(jax.random.PRNGKey(2), (4, 5), 0, 3)
    adv = jax.random.normal(jax.random.PRNGKey(3), (4, 5))
    coef = (jnp.float32(0.0), jnp.float32(0.0))
    (l1, _), g1 = a2c.make_actor_grads(cfg1, net)(params, obs, action, adv, coef)
    (l2, _), g2 = a2c.make_actor_grads(cfg2, net)(params, obs, action, adv, coef)
    assert float(l1) == pytest.approx(float(l2), rel=1e-5)
    for a, b in zip(jax.tree.leaves(g1), jax.tree.leaves(g2), strict=True):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-7)
    with pytest.raises(ValueError, match="actor_microbatches"):
        config.load(None, ["train.num_envs=4", "agent.rollout_steps=5",
                           "agent.actor_microbatches=2"])


@dataclasses.dataclass(frozen=True)
class LimitedCoinEnv(CoinEnv):
    """CoinEnv that states its step limit (5), the contract's ``max_steps``."""

    max_steps: int = 5


def test_bootstrap_values_after_the_scan_equal_every_step():
    """The n-step targets read V(final_obs) only at the last step and at truncations: the
    rollout that computes just those (after the scan) gives the same targets as computing it
    at every step, hence the same updates: metrics and parameters after 3 updates agree to
    float32 tolerance (and so do the bootstrap values of a 4th rollout where they are read)."""
    from bac.rl import rollout as rollout_mod

    cfg = config.load(None, ["agent.kind=det", "train.num_envs=6", "agent.rollout_steps=5",
                             "train.total_env_steps=90", "agent.learning_rate=0.05"])
    env, actor, critic = LimitedCoinEnv(), LinearNet(3), LinearNet(1)
    trainer = a2c.make_train(cfg, env, actor, critic)

    @jax.jit
    def both(key):
        ts0, out = trainer.init(key), {}
        for mode in ("needed", "every_step"):
            update = a2c.make_update(cfg, env, actor, critic, trainer.actor_tx,
                                     trainer.critic_tx, bootstrap=mode)
            ts, metrics = jax.lax.scan(lambda ts, _, u=update: u(ts)[:2], ts0, None, length=3)
            out[mode] = (ts.actor_params, ts.critic_params, metrics)
        roll = rollout_mod.make_rollout(cfg, env, actor, critic)  # a 4th rollout, "needed"
        return out, roll(ts.actor_params, ts.critic_params, ts.env_state, ts.obs, ts.key)[2]

    out, traj = both(jax.random.PRNGKey(5))
    (pa_a, pc_a, m_a), (pa_b, pc_b, m_b) = out["needed"], out["every_step"]
    truncated = np.asarray(traj.truncated)
    assert truncated[:-1].any() and not truncated[:-1].all()  # truncations mid-rollout
    read = truncated.copy()
    read[-1] = True
    assert np.asarray(traj.next_value)[read].all()  # computed where read (V != 0 a.s.) ...
    assert not np.asarray(traj.next_value)[~read].any()  # ... and not computed elsewhere
    for k in m_b:
        np.testing.assert_allclose(np.asarray(m_a[k]), np.asarray(m_b[k]), rtol=1e-5,
                                   atol=1e-6, err_msg=k)
    for a, b in zip(jax.tree.leaves((pa_a, pc_a)), jax.tree.leaves((pa_b, pc_b)), strict=True):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-7)
