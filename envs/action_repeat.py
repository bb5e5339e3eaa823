"""Action repeat: one ``env.step`` that holds its action for ``action_repeat`` control steps.

``ControlStep`` is what one 0.1 s control step leaves (``Env._control_step``); ``repeat`` folds
k of them into one. The steps after a collision or after the episode's last one (max_steps)
are not taken: the state stays and they add nothing, so a step never runs past the episode.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp


class ControlStep(NamedTuple):
    """What one control step (or ``action_repeat`` of them) leaves: the base's joints, the
    last physics ``mjx.Data`` (None where nothing reads it), the lidar [beams] m, the collision,
    the turn history, the map state and entropy, the map metrics, the reward terms and their sum."""

    qpos: jax.Array
    qvel: jax.Array
    d: Any
    lidar: jax.Array
    collision: jax.Array
    history: jax.Array
    map_state: Any
    entropy: jax.Array
    map_metrics: dict
    terms: dict
    reward: jax.Array


def repeat(control_step, state, action, key, repeats: int,
           max_steps: int) -> tuple[ControlStep, jax.Array]:
    """``repeats`` control steps from ``state`` (an ``EnvState``) as one ``ControlStep``, and
    the episode's control steps after them. ``control_step(qpos, qvel, walls, history,
    map_state, entropy, action, key)`` takes one step. Rewards, reward terms and map_info_gain
    are summed; lidar and the other map metrics are the last step's; ``d`` is None (the
    caller rebuilds the Data where it reads it)."""
    walls = state.walls
    # zeros shaped like one step's outputs (eval_shape traces, it runs nothing)
    zeros = jax.tree.map(lambda x: jnp.zeros(x.shape, x.dtype), jax.eval_shape(
        control_step, state.qpos, state.qvel, walls, state.turn_history, state.map_state,
        state.map_entropy, action, key))
    # the collision accumulates from False; d is rebuilt by the caller where it is read
    acc0 = ControlStep(state.qpos, state.qvel, None, zeros.lidar, jnp.bool_(False),
                       state.turn_history, state.map_state, state.map_entropy,
                       zeros.map_metrics, zeros.terms, zeros.reward)

    def body(carry, key):
        live, t, acc = carry

        def kept(new, old):  # a step not taken leaves the old value
            return jax.tree.map(lambda n, o: jnp.where(live, n, o), new, old)

        def added(new, old):  # ... and adds nothing
            return jax.tree.map(lambda n, o: o + jnp.where(live, n, 0), new, old)

        new = control_step(acc.qpos, acc.qvel, walls, acc.history, acc.map_state,
                           acc.entropy, action, key)
        metrics = {k: (added if k == "map_info_gain" else kept)(v, acc.map_metrics[k])
                   for k, v in new.map_metrics.items()}
        acc = ControlStep(
            *kept((new.qpos, new.qvel), (acc.qpos, acc.qvel)), None,
            kept(new.lidar, acc.lidar), acc.collision | (live & new.collision),
            *kept((new.history, new.map_state, new.entropy),
                  (acc.history, acc.map_state, acc.entropy)),
            metrics, added(new.terms, acc.terms), added(new.reward, acc.reward))
        t = t + live.astype(t.dtype)
        return (live & ~new.collision & (t < max_steps), t, acc), None

    keys = jax.random.split(key, repeats)
    (_, t, acc), _ = jax.lax.scan(body, (jnp.bool_(True), state.t, acc0), keys)
    return acc, t
