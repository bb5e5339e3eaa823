"""The rollout's transitions, the running episode statistics, env 0's trace and the actor
objective's batching, against values known by hand (issue 42's mutation check of
bac.rl.rollout and bac.rl.a2c.make_actor_objective)."""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from _tiny_actor import TinyBayes, moments

from bac.base import config
from bac.rl import a2c, rollout
from envs.contract import EnvContract

N, STEPS, END = 3, 5, 4  # envs, rollout steps, steps of an episode
VAR = jnp.array([0.1, 0.2, 0.3])  # the actor's per-action variance


class St(NamedTuple):
    t: jax.Array
    ret: jax.Array
    map_state: jax.Array


def img(t):
    return jnp.full((32, 32, 1), t / 10.0, jnp.float32)


@dataclasses.dataclass(frozen=True)
class StepEnv(EnvContract):
    """Episodes of END steps, the last a collision (a termination); reward t + action / 10 at
    step t; the image, lidar, map entropy and explored fraction show t; pose (t, action, 0);
    a mapper whose grid is filled with the env's t."""

    num_actions: int = 3
    observation_shape: tuple = (32, 32, 1)
    max_steps: int | None = None

    @property
    def mapper(self):
        class M:
            @staticmethod
            def grid(map_state):
                return map_state[..., None, None] * jnp.ones((2, 2))
        return M()

    def reset(self, key, pose=None):
        return St(jnp.int32(0), jnp.float32(0), jnp.float32(0)), img(0)

    def step(self, state, action):
        t = state.t + 1
        done = t >= END
        reward = (t + action / 10.0).astype(jnp.float32)
        ret = state.ret + reward
        info = {"pose": jnp.stack([t, action, 0]).astype(jnp.float32), "collision": done,
                "final_obs": img(t), "terminated": done, "truncated": jnp.bool_(False),
                "episode_return": ret, "reward_terms": {"r": reward},
                "lidar": jnp.full((4,), t, jnp.float32), "map_entropy": t / 10.0,
                "explored_fraction": t / 20.0}
        new = St(jnp.where(done, 0, t), jnp.where(done, 0.0, ret), t.astype(jnp.float32))
        return new, jnp.where(done, img(0), img(t)), reward, done, info


class NoMapEnv(StepEnv):
    mapper = None


@dataclasses.dataclass(frozen=True)
class Net:
    """Actor: most probability on action t % 3 (t = 10 x the mean pixel), covariance
    diag(VAR) (1 + t / 10). Critic: 2 * mean."""

    out: int

    def init(self, key):
        return {"w": jnp.float32(3.0)}

    def apply(self, params, obs, *, key=None, train=False):
        x = jnp.mean(obs, axis=(1, 2, 3))
        if self.out == 1:
            return 2.0 * x, jnp.zeros_like(x)
        t = jnp.round(10 * x).astype(jnp.int32)
        p = jax.nn.softmax(params["w"] * jax.nn.one_hot(t % 3, 3))
        return p, jax.vmap(jnp.diag)(VAR[None] * (1.0 + t[:, None] / 10.0))


def _rollout(*sets):
    cfg = config.load(None, ["agent.kind=det", f"train.num_envs={N}",
                             f"agent.rollout_steps={STEPS}", "agent.action_mode=greedy", *sets])
    env = StepEnv()
    actor, critic = Net(3), Net(1)
    roll = jax.jit(rollout.make_rollout(cfg, env, actor, critic))
    t0 = jnp.array([1, 2, 3], jnp.int32)
    state = St(t0, jnp.zeros(N), jnp.zeros(N))
    obs = jax.vmap(img)(t0)
    params = actor.init(None)
    env_state, last_obs, traj = roll(params, {}, state, obs, jax.random.PRNGKey(3))
    return env, params, actor, env_state, last_obs, traj, t0


@pytest.fixture(scope="module")
def rolled():
    return _rollout()  # one rollout (one compile) for the tests that read it


def test_transitions_record_what_happened(rolled):
    env, params, actor, env_state, last_obs, traj, t0 = rolled
    k = np.arange(STEPS)[:, None]
    t_before = (np.asarray(t0)[None] + k) % END  # t shown by the observation at step k
    t_after = t_before + 1
    a = np.asarray(traj.action)
    assert traj.action.dtype == jnp.int32
    np.testing.assert_array_equal(a, t_before % 3)  # agent.action_mode = greedy
    np.testing.assert_allclose(np.asarray(traj.obs)[:, :, 0, 0, 0], t_before / 10.0)
    np.testing.assert_allclose(np.asarray(traj.reward), t_after + a / 10.0, rtol=1e-6)
    assert traj.reward.dtype == jnp.float32
    done = t_after == END
    np.testing.assert_array_equal(np.asarray(traj.done), done)
    np.testing.assert_array_equal(np.asarray(traj.terminated), done)
    np.testing.assert_array_equal(np.asarray(traj.collision), done)
    assert not np.asarray(traj.truncated).any()
    np.testing.assert_allclose(np.asarray(traj.chosen_var),
                               np.asarray(VAR)[a] * (1 + t_before / 10), rtol=1e-6)
    assert not np.asarray(traj.overridden).any()
    np.testing.assert_allclose(np.asarray(traj.pose)[..., 1], a)
    np.testing.assert_allclose(np.asarray(traj.pose)[..., 0], t_after)
    np.testing.assert_allclose(np.asarray(traj.reward_terms["r"]), np.asarray(traj.reward))
    # the probabilities and covariance the actions were drawn from
    probs, cov = jax.vmap(lambda o: actor.apply(params, o))(traj.obs)
    np.testing.assert_allclose(np.asarray(traj.probs), np.asarray(probs), rtol=1e-6)
    np.testing.assert_allclose(np.asarray(traj.cov), np.asarray(cov), rtol=1e-6)
    # env 0's logged info, every step
    np.testing.assert_allclose(np.asarray(traj.env0["lidar"])[:, 0], t_after[:, 0])
    np.testing.assert_allclose(np.asarray(traj.env0["map_entropy"]), t_after[:, 0] / 10)
    np.testing.assert_allclose(np.asarray(traj.env0["explored_fraction"]), t_after[:, 0] / 20)
    assert set(traj.env0) == {"lidar", "map_entropy", "explored_fraction"}
    # the state and observation after the last step
    t_end = (np.asarray(t0) + STEPS) % END
    np.testing.assert_array_equal(np.asarray(env_state.t), t_end)
    np.testing.assert_allclose(np.asarray(last_obs)[:, 0, 0, 0], t_end / 10.0)
    # a critic that bootstraps every step (no step limit): 2 * mean(final_obs) = t_after / 5
    np.testing.assert_allclose(np.asarray(traj.next_value), t_after / 5.0, rtol=1e-6)


def test_trace_is_env_zeros_last_step_and_map(rolled):
    env, params, actor, env_state, _, traj, t0 = rolled
    tr = rollout.trace(env, traj, env_state)
    assert set(tr) == {"pose", "done", "depth", "action", "probs", "cov", "lidar",
                       "map_entropy", "explored_fraction", "map_grid"}
    # env 0 at the last step, whose image and action differ from step 1's, step 3's and env
    # 1's
    for field in (traj.obs[..., 0, 0, 0], traj.action):
        last = float(field[-1, 0])
        assert last not in {float(field[k, n]) for k, n in ((1, 0), (-2, 0), (-1, 1))}
    np.testing.assert_array_equal(np.asarray(tr["pose"]), np.asarray(traj.pose)[:, 0])
    np.testing.assert_array_equal(np.asarray(tr["done"]), np.asarray(traj.done)[:, 0])
    np.testing.assert_array_equal(np.asarray(tr["depth"]), np.asarray(traj.obs)[-1, 0])
    assert int(tr["action"]) == int(traj.action[-1, 0])
    np.testing.assert_array_equal(np.asarray(tr["probs"]), np.asarray(traj.probs)[-1, 0])
    np.testing.assert_array_equal(np.asarray(tr["cov"]), np.asarray(traj.cov)[-1, 0])
    np.testing.assert_array_equal(np.asarray(tr["lidar"]), np.asarray(traj.env0["lidar"])[-1])
    assert float(tr["explored_fraction"]) == float(traj.env0["explored_fraction"][-1])
    # env 0's map: the mapper's grid of its state after the rollout
    np.testing.assert_array_equal(np.asarray(tr["map_grid"]),
                                  np.full((2, 2), float(env_state.map_state[0])))
    assert "map_grid" not in rollout.trace(NoMapEnv(), traj, env_state)


def test_the_uncertainty_override_acts_in_the_rollout():
    """agent.uncertainty_override at threshold 0.15: a greedy action whose variance (VAR) is
    above it is replaced by the least uncertain action (0, variance 0.1), and flagged."""
    *_, traj, t0 = _rollout("agent.uncertainty_override=true", "agent.override_threshold=0.15")
    t_before = (np.asarray(t0)[None] + np.arange(STEPS)[:, None]) % END
    greedy = t_before % 3
    np.testing.assert_array_equal(np.asarray(traj.action), 0)
    np.testing.assert_array_equal(np.asarray(traj.overridden), greedy != 0)
    np.testing.assert_allclose(np.asarray(traj.chosen_var), 0.1 * (1 + t_before / 10),
                               rtol=1e-6)


def _traj(done, ret, reward):
    z = jnp.zeros_like(jnp.asarray(reward, jnp.float32))
    return rollout.Transition(
        obs=z, action=z, reward=jnp.asarray(reward, jnp.float32), terminated=z, truncated=z,
        next_value=z, chosen_var=z, overridden=z, done=jnp.asarray(done),
        episode_return=jnp.asarray(ret, jnp.float32), collision=z, reward_terms={}, probs=z,
        cov=z, pose=z, env0={})


def test_episode_stats_by_hand():
    s = rollout.init_stats()
    assert {k: float(v) for k, v in s.items()} == {
        "episodes": 0, "last_episode_reward": 0.0, "moving_average_reward": 0.0,
        "cumulative_reward": 0.0, "has_episode": 0.0, "nonfinite_updates": 0.0}
    assert s["episodes"].dtype == jnp.int32 and s["has_episode"].dtype == jnp.bool_
    reward = np.ones((2, 2), np.float32)
    # no episode ends: only the cumulative reward moves (sum / envs)
    s1 = rollout.episode_stats(s, _traj([[False, False], [False, False]], np.zeros((2, 2)),
                                        reward), 0.1, 2)
    assert float(s1["cumulative_reward"]) == 2.0 and not bool(s1["has_episode"])
    assert float(s1["moving_average_reward"]) == 0.0 and int(s1["episodes"]) == 0
    # the first episodes (returns 4 and 8): their mean starts the moving average
    s2 = rollout.episode_stats(s1, _traj([[True, False], [False, True]], [[4, 9], [9, 8]],
                                         reward), 0.1, 2)
    assert int(s2["episodes"]) == 2 and bool(s2["has_episode"])
    assert float(s2["last_episode_reward"]) == 6.0 and float(s2["moving_average_reward"]) == 6.0
    assert float(s2["cumulative_reward"]) == 4.0
    # then an exponential moving average: 0.9 * 6 + 0.1 * 10
    s3 = rollout.episode_stats(s2, _traj([[True, False], [False, False]], [[10, 0], [0, 0]],
                                         reward), 0.1, 2)
    assert float(s3["moving_average_reward"]) == pytest.approx(6.4)
    assert float(s3["last_episode_reward"]) == 10.0 and int(s3["episodes"]) == 3
    # no episode this time: the last reward and the average stay
    s4 = rollout.episode_stats(s3, _traj(np.zeros((2, 2), bool), np.full((2, 2), 99.0), reward),
                               0.1, 2)
    assert float(s4["last_episode_reward"]) == 10.0
    assert float(s4["moving_average_reward"]) == pytest.approx(6.4)


def test_chosen_variance_stats_and_step_limit():
    v = jnp.asarray(np.arange(20, dtype=np.float32).reshape(4, 5))
    got = {k: float(x) for k, x in rollout.chosen_variance_stats(v).items()}
    assert got == pytest.approx({"chosen_var_median": 9.5,
                                 "chosen_var_p90": np.quantile(np.arange(20), 0.9),
                                 "chosen_var_max": 19.0})
    assert rollout._step_limit(StepEnv(max_steps=7)) == 7
    assert rollout._step_limit(StepEnv(max_steps=np.int64(7))) == 7
    assert rollout._step_limit(StepEnv()) is None
    assert rollout._step_limit(object()) is None  # an env without the attribute
    cfg = config.load(None, ["agent.kind=det"])
    with pytest.raises(ValueError, match=r"bootstrap: must be one of \('needed', 'every_step'\)"):
        rollout.make_rollout(cfg, StepEnv(), Net(3), Net(1), bootstrap="never")


def _np_nll(p, cov, a, jitter=1e-3):
    y = np.eye(3)[a]
    s = cov + jitter * np.eye(3)
    r = (y - p)[..., None]
    return 0.5 * ((np.swapaxes(r, -1, -2) @ np.linalg.solve(s, r))[:, 0, 0]
                  + np.linalg.slogdet(s)[1])


@pytest.mark.parametrize("loss", ["authors", "pg"])
def test_bayes_objectives_score_each_step_as_a_batch(loss):
    """The actor's output depends on its batch (as with batch norm): the objective applies it
    to each rollout step's N observations, as the rollout did, here checked against numpy
    step by step, for the authors' and the pg losses, their logged terms included."""
    actor = TinyBayes()
    params = actor.init(None)
    k1, k2, k3 = jax.random.split(jax.random.PRNGKey(6), 3)
    obs = jax.random.uniform(k1, (2, 4, 32, 32, 1))
    obs = obs.at[1].multiply(3.0)  # the second step's batch has other statistics
    action = jax.random.randint(k2, (2, 4), 0, 3).astype(jnp.int32)
    adv = jax.random.normal(k3, (2, 4))
    cfg = config.load(None, ["agent.kind=bayes", f"agent.loss={loss}", "agent.kl_form=authors"])
    f = jax.jit(a2c.make_actor_objective(cfg, actor))
    kappa, beta = 0.01, 0.1
    got, aux = f(params, obs, action, adv, (jnp.float32(kappa), jnp.float32(beta)))
    parts = [moments(params, obs[t]) for t in range(2)]  # step by step
    p = np.concatenate([x[0] for x in parts])
    cov = np.concatenate([x[1] for x in parts])
    whole = moments(params, np.asarray(obs).reshape(8, 32, 32, 1))[0]  # one batch: not this
    assert np.abs(whole - p).max() > 1e-2
    a, A = np.asarray(action).reshape(-1), np.asarray(adv, np.float64).reshape(-1)
    logp = np.log(np.maximum(p[np.arange(8), a], 1e-8))
    ent = -np.sum(p * np.log(np.maximum(p, 1e-8)), -1).mean()
    w = np.asarray(params["layer"]["mean"])
    var = np.log1p(np.exp(np.asarray(params["layer"]["rho"], np.float64)))
    kl = np.sum(w**2) - np.mean(1 + np.log(var) - var)  # the authors' form, written out
    if loss == "pg":
        want = np.mean(-A * logp) + kappa * kl - beta * ent
        kl_term, nll = kappa * kl, -logp.mean()
    else:
        nll = _np_nll(p, cov, a).mean()
        want = nll + 0.5 * kappa * kl + np.mean(-A * logp) - beta * ent
        kl_term = 0.5 * kappa * kl
    np.testing.assert_allclose(float(got), want, rtol=1e-4)
    np.testing.assert_allclose(float(aux["entropy"]), ent, rtol=1e-4)
    np.testing.assert_allclose(float(aux["kl"]), kl, rtol=1e-5)
    np.testing.assert_allclose(float(aux["kl_term"]), kl_term, rtol=1e-5)
    np.testing.assert_allclose(float(aux["nll"]), nll, rtol=1e-4)


@pytest.mark.parametrize("loss", ["paper", "nll"])
def test_det_objectives_entropy_and_terms_without_advantage(loss):
    """With zero advantages the DET objectives are the entropy bonus alone, -beta H; no KL
    is logged (DET has none), and the logged NLL is the arm's own."""
    actor = TinyBayes()  # its probabilities only: a deterministic arm reads no covariance
    params = actor.init(None)
    obs = jax.random.uniform(jax.random.PRNGKey(8), (2, 4, 32, 32, 1))
    action = jnp.array([[0, 1, 2, 0], [2, 2, 1, 0]], jnp.int32)
    f = jax.jit(a2c.make_actor_objective(config.load(None, ["agent.kind=det",
                                                            f"agent.loss={loss}"]), actor))
    p = np.concatenate([moments(params, obs[t])[0] for t in range(2)])
    ent = -np.sum(p * np.log(np.maximum(p, 1e-8)), -1).mean()
    a = np.asarray(action).reshape(-1)
    beta = 0.3
    got, aux = f(params, obs, action, jnp.zeros((2, 4)), (jnp.float32(5.0), jnp.float32(beta)))
    np.testing.assert_allclose(float(got), -beta * ent, rtol=1e-5)
    assert set(aux) == {"nll", "kl", "kl_term", "entropy"}
    assert float(aux["kl"]) == 0.0 and float(aux["kl_term"]) == 0.0
    np.testing.assert_allclose(float(aux["entropy"]), ent, rtol=1e-5)
    if loss == "nll":
        y = np.eye(3)[a]
        want = np.mean(0.5 * (np.sum((y - p) ** 2, -1) / 1e-3 + 3 * np.log(1e-3)))
    else:
        want = -np.mean(np.log(p[np.arange(a.size), a]))
    np.testing.assert_allclose(float(aux["nll"]), want, rtol=1e-5)
