"""The rollout of the A2C step: T steps of N vmapped envs under the current policy (``lax.scan``),
and what one rollout tells of the episodes (running statistics, env 0's trace for the logs).

Shapes: N = train.num_envs, T = agent.rollout_steps, obs [N, 32, 32, 1], A = 3 actions. The env
is any ``envs.contract.EnvContract``.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from bac.base.config import Config
from bac.rl import augment, policy

if TYPE_CHECKING:  # the annotation only: importing envs starts MuJoCo
    from envs.contract import EnvContract


def init_stats() -> dict:
    f = jnp.float32
    return {"episodes": jnp.int32(0), "last_episode_reward": f(0.0),
            "moving_average_reward": f(0.0), "cumulative_reward": f(0.0),
            "has_episode": jnp.bool_(False), "nonfinite_updates": jnp.int32(0)}


class Transition(NamedTuple):
    """One env step of all N envs (scan output, stacked to [T, N, ...])."""

    obs: jax.Array
    action: jax.Array
    reward: jax.Array
    terminated: jax.Array
    truncated: jax.Array
    next_value: jax.Array  # V(final_obs), no gradient, where the targets read it (make_rollout)
    chosen_var: jax.Array
    overridden: jax.Array
    done: jax.Array
    episode_return: jax.Array
    collision: jax.Array
    reward_terms: dict
    probs: jax.Array  # [N, 3]
    cov: jax.Array  # [N, 3, 3]
    pose: jax.Array  # [N, 3]
    env0: dict  # env 0's lidar [n_beams] (m) and map_entropy / explored_fraction when mapped
    actor_in: augment.ActorInput | None = None  # what the actor ran on (None: obs, unmasked)


def _critic_mean(critic, params, obs):
    return critic.apply(params, obs)[0]


BOOTSTRAP_MODES = ("needed", "every_step")


def _step_limit(env: EnvContract) -> int | None:
    """The env's episode step limit (the contract's ``max_steps``), None if it has none."""
    limit = getattr(env, "max_steps", None)
    return int(limit) if isinstance(limit, int | np.integer) else None


def _per_env(mask, x):
    """[N] bool -> broadcastable against x [N, ...]."""
    return mask.reshape(mask.shape + (1,) * (x.ndim - 1))


def make_rollout(cfg: Config, env: EnvContract, actor, critic, bootstrap: str = "needed"):
    """rollout(actor_params, critic_params, env_state, obs, key, noise_sigma=None) ->
    (env_state, obs, Transition).

    With MC-dropout or noise augmentation on (``bac.rl.augment``; noise_sigma [N]: each env's
    episode sigma) the actor runs on ``Transition.actor_in``, which the update scores.

    ``Transition.next_value`` [T, N] holds V(final_obs) wherever the critic targets read it
    (``bac.rl.returns``). The n-step return (``agent.advantage = "nstep"``) reads it only at the
    last step and where an episode was truncated (termination multiplies it by 0; a step that
    continues reads G_{t+1}); and an env truncates at most once in T steps when its step limit
    is at least T. Then the rollout keeps each env's truncated final observation in its carry
    and runs the critic twice on N observations after the scan (those, and the last step's)
    instead of once per step; the other entries are 0. The targets are the same as with
    ``bootstrap="every_step"`` (the critic on every step's final observations: the reference
    the tests compare with), which is also what the one-step TD target needs and what an env
    without a known step limit (``env.max_steps``), or one shorter than T, gets.
    """
    a = cfg.agent
    if bootstrap not in BOOTSTRAP_MODES:
        raise ValueError(f"bootstrap: must be one of {BOOTSTRAP_MODES}, got {bootstrap!r}")
    step_envs = jax.vmap(env.step)
    limit = _step_limit(env)
    after_scan = (bootstrap == "needed" and a.advantage == "nstep" and limit is not None
                  and limit >= a.rollout_steps)
    augmented = augment.make_step_input(cfg, env)  # None: the clean image, no masks

    def one_step(carry, key):
        actor_params, critic_params, env_state, obs, kept, sigma = carry
        inp = None if augmented is None else augmented[0](key, obs, sigma)
        probs, cov = (actor.apply(actor_params, obs) if inp is None
                      else augment.apply(actor, actor_params, inp))
        action, overridden = policy.select_action(
            key, probs, cov, mode=a.action_mode, uncertainty_override=a.uncertainty_override,
            threshold=a.override_threshold)
        action = action.astype(jnp.int32)
        env_state, next_obs, reward, done, info = step_envs(env_state, action)
        final_obs = info["final_obs"]
        if augmented is not None:
            inp, sigma = augmented[1](key, inp, done)
        if after_scan:  # this env's truncated observation (at most one per rollout), and the last
            next_value = jnp.zeros(action.shape, jnp.float32)
            kept = (jnp.where(_per_env(info["truncated"], final_obs), final_obs, kept[0]),
                    final_obs)
        else:
            next_value = _critic_mean(critic, critic_params, final_obs)
        chosen_var = policy.chosen_variance(cov, action)
        tr = Transition(obs=obs, action=action, reward=reward.astype(jnp.float32),
                        terminated=info["terminated"], truncated=info["truncated"],
                        next_value=jax.lax.stop_gradient(next_value), chosen_var=chosen_var,
                        overridden=overridden, done=done, episode_return=info["episode_return"],
                        collision=info["collision"], reward_terms=info["reward_terms"],
                        probs=probs, cov=cov, pose=info["pose"], env0=_env0_info(info),
                        actor_in=inp)
        return (actor_params, critic_params, env_state, next_obs, kept, sigma), tr

    def rollout(actor_params, critic_params, env_state, obs, key, noise_sigma=None):
        keys = jax.random.split(key, a.rollout_steps)
        kept = (jnp.zeros_like(obs), jnp.zeros_like(obs)) if after_scan else ()
        carry = (actor_params, critic_params, env_state, obs, kept, noise_sigma)
        (_, _, env_state, obs, kept, _), traj = jax.lax.scan(one_step, carry, keys)
        if after_scan:
            truncated_obs, last_obs = kept
            v_trunc = _critic_mean(critic, critic_params, truncated_obs)
            v_last = _critic_mean(critic, critic_params, last_obs)
            next_value = jnp.where(traj.truncated, v_trunc[None], 0.0).astype(v_trunc.dtype)
            next_value = next_value.at[-1].set(v_last)  # truncated or not: V(final_obs_{T-1})
            traj = traj._replace(next_value=jax.lax.stop_gradient(next_value))
        return env_state, obs, traj

    return rollout


def chosen_variance_stats(chosen_var) -> dict:
    """Distribution of the chosen action's predicted variance over a rollout [T, N]."""
    v = chosen_var.reshape(-1)
    return {"chosen_var_median": jnp.median(v), "chosen_var_p90": jnp.quantile(v, 0.9),
            "chosen_var_max": jnp.max(v)}


def episode_stats(stats: dict, traj: Transition, ema: float, num_envs: int):
    """Fold the episodes that ended in this rollout into the running statistics."""
    done = traj.done.astype(jnp.float32)
    n_done = jnp.sum(done)
    mean_ret = jnp.sum(traj.episode_return * done) / jnp.maximum(n_done, 1.0)
    has = n_done > 0
    last = jnp.where(has, mean_ret, stats["last_episode_reward"])
    first = has & ~stats["has_episode"]
    ma = jnp.where(first, mean_ret,
                   jnp.where(has, (1 - ema) * stats["moving_average_reward"] + ema * mean_ret,
                             stats["moving_average_reward"]))
    return {"episodes": stats["episodes"] + n_done.astype(jnp.int32),
            "last_episode_reward": last, "moving_average_reward": ma,
            "cumulative_reward": stats["cumulative_reward"] + jnp.sum(traj.reward) / num_envs,
            "has_episode": stats["has_episode"] | has}


def _env0_info(info: dict) -> dict:
    """The step info of env 0 that the host logs (lidar; map metrics when the env maps)."""
    keys = ("lidar", "map_entropy", "explored_fraction")
    return {k: info[k][0] for k in keys if k in info}


def trace(env: EnvContract, traj: Transition, env_state) -> dict:
    """What the host logs of env 0: poses and dones of every step, last frame, lidar, map
    metrics and policy, and its map after the rollout when the env has a mapper."""
    trace = {"pose": traj.pose[:, 0], "done": traj.done[:, 0], "depth": traj.obs[-1, 0],
             "action": traj.action[-1, 0], "probs": traj.probs[-1, 0], "cov": traj.cov[-1, 0],
             **{k: v[-1] for k, v in traj.env0.items()}}
    if env.mapper is not None:
        trace["map_grid"] = env.mapper.grid(env_state.map_state)[0]
    return trace
