"""The sweep's per-episode plumbing: what it records of each env's first episode, where
evaluation episodes start, and the noise keys of each level.

``EpisodeStats`` is the evaluator's accumulator (``bac.eval.sweep.make_evaluator``);
``Recording`` holds env 0's first episode of each group for the replay MCAP.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING, Any, NamedTuple

import jax
import jax.numpy as jnp

from bac.eval.settings import EVAL_SPAWN_SALT, MAP_COLUMNS

if TYPE_CHECKING:  # the annotation only: importing envs starts MuJoCo
    from envs.contract import EnvContract


class EpisodeStats(NamedTuple):
    """Per-env statistics of the first episode (leading dims [G, M]).

    explored_fraction / map_accuracy: the env's info values at the end of the first episode
    (its done step, else the last step before max_steps), each in [0, 1]; None (an empty
    pytree node) when the env has no map, i.e. its info lacks them.
    """

    episode_return: jax.Array  # sum of rewards of the first episode
    length: jax.Array  # steps of the first episode (int32)
    collided: jax.Array  # bool, the first episode ended in a collision
    truncated: jax.Array  # bool, ended by the env's own max_steps or cut by the evaluator's
    action_var_sum: jax.Array  # sum over its steps of the chosen action's variance
    override_count: jax.Array  # steps at which the uncertainty override fired (int32)
    signal_sq: jax.Array  # sum over its steps of sum(clean obs^2)
    noise_sq: jax.Array  # sum over its steps of sum(noise^2)
    first_frame: jax.Array  # [G, M, H, W, C] the perturbed observation at step 0
    change_count: jax.Array  # steps whose greedy action differs from the clean one (int32)
    prob_shift_sum: jax.Array  # sum over its steps of the clean-vs-perturbed TV distance
    action_counts: jax.Array  # [G, M, A] steps of its first episode spent on each action
    var_steps: jax.Array  # [G, M, max_steps] chosen-action variance per step (NaN: unscored)
    clean_var_steps: jax.Array  # [G, M, max_steps] the same on the clean image
    ent_steps: jax.Array  # [G, M, max_steps] entropy of the mean probabilities per step (NaN)
    clean_ent_steps: jax.Array  # [G, M, max_steps] the same on the clean image
    margin_steps: jax.Array  # [G, M, max_steps] clean p_max - p_second per step (NaN: unscored)
    gap_steps: jax.Array  # [G, M, max_steps] clean log p_max - log p_second per step (NaN)
    change_steps: jax.Array  # [G, M, max_steps] 1 where the greedy action changed, 0, NaN
    flip_counts: jax.Array  # [G, M, A, A] scored steps with clean greedy a and new choice b
    explored_fraction: jax.Array | None = None
    map_accuracy: jax.Array | None = None
    recording: Any = None  # a Recording of env 0 of each group ([G, ...]), None: no poses


class Recording(NamedTuple):
    """Env 0's first episode of each group, step by step (leading dim G; steps past the
    episode's end, length[:, 0], hold the auto-reset episode and are not replayed).

    pose: [G, T, 3] (x m, y m, yaw rad) before each step; frame: [G, T, H, W] uint8, the
    perturbed observation the policy saw (normalised depth x 255, clipped); action: [G, T];
    reward: [G, T]; walls: [G, K, 5] the episode's walls (0 x 5 for a wall-less env).
    """

    pose: jax.Array
    frame: jax.Array
    action: jax.Array
    reward: jax.Array
    walls: jax.Array


def recording0(state: Any, obs: jax.Array, t_max: int) -> Recording | None:
    """An empty Recording for env 0 of every group, or None when the env has no pose."""
    qpos = getattr(state, "qpos", None)
    if qpos is None or qpos.shape[-1:] != (3,):
        return None
    g = obs.shape[0]
    walls = getattr(state, "walls", None)
    walls = jnp.zeros((g, 0, 5), jnp.float32) if walls is None else walls[:, 0]
    return Recording(jnp.zeros((g, t_max, 3), jnp.float32),
                     jnp.zeros((g, t_max, *obs.shape[2:4]), jnp.uint8),
                     jnp.zeros((g, t_max), jnp.int32), jnp.zeros((g, t_max), jnp.float32),
                     walls)


def record_step(rec: Recording, t, state, out, reward) -> Recording:
    """rec with step t of env 0 of each group: pose before the step, observed frame, action."""
    frame = jnp.round(jnp.clip(out.observed[:, 0, ..., 0], 0.0, 1.0) * 255).astype(jnp.uint8)
    return rec._replace(pose=rec.pose.at[:, t].set(state.qpos[:, 0]),
                        frame=rec.frame.at[:, t].set(frame),
                        action=rec.action.at[:, t].set(out.action[:, 0]))


def sum_sq(x: jax.Array) -> jax.Array:
    """Sum of squares over the image dims of x [G, M, H, W, C] -> [G, M]."""
    return jnp.sum(jnp.square(x), axis=tuple(range(2, x.ndim)))


def vmap2(fn: Callable) -> Callable:
    """fn mapped over the two leading dims [G, M] of every argument, as one vmap over the G*M
    flattened rows: vmap batches fn's jaxpr once instead of twice (for the env step, seconds of
    tracing on a CPU); the reshapes are free and each row is computed as before."""
    def mapped(*args):
        g, m = jax.tree.leaves(args)[0].shape[:2]
        flat = jax.tree.map(lambda x: x.reshape((g * m, *x.shape[2:])), args)
        return jax.tree.map(lambda y: y.reshape((g, m, *y.shape[1:])), jax.vmap(fn)(*flat))

    return mapped


def has_map(env_step: Callable, state: Any, shape: tuple[int, ...]) -> bool:
    """Whether the env's step info holds the map metrics (static: traced shapes only)."""
    info = jax.eval_shape(env_step, state, jnp.zeros(shape, jnp.int32))[-1]
    return all(c in info for c in MAP_COLUMNS)


def end_value(acc: jax.Array | None, info: dict, name: str, alive: jax.Array):
    """info[name] where the first episode is still running (so its last value sticks)."""
    return None if acc is None else jnp.where(alive, info[name], acc)


def eval_spawn_poses(env: EnvContract) -> jax.Array | None:
    """Start poses [N, 3] of the evaluation spawn table, or None when the env draws no table.

    Fixed worlds with spawn = "random" start training episodes from a table of spawn_table
    poses drawn with jax.random.key(0) (envs/env.py). Evaluation draws its own table of the
    same size from a key of a different family (EVAL_SPAWN_SALT), so no evaluation episode
    starts where a training episode could have. Other worlds (the maze: walls and spawns from
    the reset key) already differ through the salted evaluation keys.
    """
    n = int(env.spawn_table)
    if n < 1:
        return None
    keys = jax.random.split(jax.random.fold_in(jax.random.key(0), EVAL_SPAWN_SALT), n)
    return jax.jit(jax.vmap(env.spawn))(keys)


def make_eval_reset(env: EnvContract) -> Callable:
    """reset(key) -> (state, obs) of one env for evaluation: the env's reset, started from a
    pose of eval_spawn_poses(env) (chosen by the key) when the env has such a table."""
    poses = eval_spawn_poses(env)
    if poses is None:
        return env.reset

    def reset(key):
        k_pose, k_env = jax.random.split(key)
        pose = poses[jax.random.randint(k_pose, (), 0, poses.shape[0])]
        return env.reset(k_env, pose=pose)

    return reset


def level_keys(group_keys: jax.Array, run_keys: jax.Array, kind: jax.Array,
               levels: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Noise keys of each group made distinct per (perturbation kind, level): group_keys [G],
    run_keys [G, M], levels [G] float32. Without this every level would scale ONE standard
    normal draw, so the levels of a sweep would be one random event, not several."""
    tag = jax.lax.bitcast_convert_type(levels.astype(jnp.float32), jnp.uint32)
    tag = tag ^ (kind.astype(jnp.uint32) * jnp.uint32(0x9E3779B1))

    def fold(key, t):
        return jax.random.fold_in(key, t)

    groups = jax.vmap(fold)(group_keys, tag)
    runs = jax.vmap(lambda keys, t: jax.vmap(fold, in_axes=(0, None))(keys, t))(run_keys, tag)
    return groups, runs
