"""Throughput of the MJX environments: full env step vs bare physics vs sensors, per batch size.

For each batch size B (vmapped envs) it times, each as a ``lax.scan`` of ``--steps`` steps inside
one ``jit`` (compiled and run once before timing, ``block_until_ready`` after):

- env:     ``vmap(env.step)`` with random actions (physics + lidar + depth + rewards + autoreset)
- physics: the same model's bare ``mjx.step`` x substeps per control step (no sensors)
- sensors: lidar + depth of the current states (no physics)
- depth:   the depth camera alone

and prints env-steps/s (frames/s for the sensor columns) and the ratios env / physics and
env / sensors (1.0 = that part is all the env costs). A fixed world's auto-reset draws from a
pre-rendered spawn table, so its env step renders one depth image; the maze renders two (the
final and the new episode's observation).

    python experiments/bench_env.py                       # CPU-sized defaults
    python experiments/bench_env.py --batches 1024,4096,16384 --steps 100   # on a GPU
    python experiments/bench_env.py --mapping        # include the occupancy map (envs.mapping)
"""

from __future__ import annotations

import argparse
import sys
import time

import jax
import jax.numpy as jnp

import envs  # first: it imports mujoco.mjx without the missing-Warp notices
from envs._quiet_mjx import import_mjx

mjx = import_mjx()


def _parse_batches(text: str) -> list[int]:
    try:
        batches = [int(b) for b in text.split(",") if b.strip()]
    except ValueError:
        batches = []
    if not batches or any(b < 1 for b in batches):
        raise ValueError(f"--batches must be a comma-separated list of positive ints, got {text!r}")
    return batches


def _timed(fn, *args) -> float:
    """Seconds for one call of the jitted ``fn`` after a compile-and-run warm-up."""
    jax.block_until_ready(fn(*args))
    t0 = time.perf_counter()
    jax.block_until_ready(fn(*args))
    return time.perf_counter() - t0


def _benchmarks(env: envs.Env, steps: int):
    """Jitted (states, key) -> result functions, each running ``steps`` batched steps."""

    @jax.jit
    def run_env(states, key):
        def body(s, k):
            actions = jax.random.randint(k, (s.t.shape[0],), 0, env.num_actions)
            s, obs, reward, done, _ = jax.vmap(env.step)(s, actions)
            return s, reward.sum() + obs.sum()  # use obs, or XLA drops the rendering
        return jax.lax.scan(body, states, jax.random.split(key, steps))

    @jax.jit
    def run_physics(states, key):
        def one(qpos, qvel, walls):
            d = env.mjx_data(qpos, qvel, walls)
            for _ in range(env.config.substeps):
                d = mjx.step(env.mjx_model, d.replace(ctrl=jnp.array([0.1, 0.0, 0.3])))
            return d.qpos, d.qvel

        def body(carry, _):
            qpos, qvel = jax.vmap(one)(*carry, states.walls)
            return (qpos, qvel), qpos[:, 0].sum()
        return jax.lax.scan(body, (states.qpos, states.qvel), None, length=steps)

    def sensed(with_lidar: bool):
        @jax.jit
        def run(states, key):
            def one(qpos, walls):
                d = mjx.kinematics(env.mjx_model, env.mjx_data(qpos, jnp.zeros(3), walls))
                out = env._depth(d, qpos).sum()
                return out + env._lidar(d, qpos).sum() if with_lidar else out

            def body(qpos, _):
                out = jax.vmap(one)(qpos, states.walls)
                return qpos.at[:, 2].add(0.01), out.sum()
            return jax.lax.scan(body, states.qpos, None, length=steps)
        return run

    return {"env": run_env, "physics": run_physics, "sensors": sensed(True),
            "depth": sensed(False)}


def main(argv: list[str] | None = None) -> int:
    on_cpu = jax.default_backend() == "cpu"
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--world", default="circuit2", choices=envs.env.WORLDS)
    parser.add_argument("--batches", default="1,16,256" if on_cpu else "1,64,1024,4096,16384")
    parser.add_argument("--steps", type=int, default=20 if on_cpu else 100)
    parser.add_argument("--substeps", type=int, default=None, help="env override")
    parser.add_argument("--mapping", action="store_true",
                        help="keep the occupancy map too (off: physics + depth + lidar only)")
    args = parser.parse_args(argv)
    try:
        batches = _parse_batches(args.batches)
        if args.steps < 1:
            raise ValueError(f"--steps must be >= 1, got {args.steps}")
        overrides = {"mapping": args.mapping}
        if args.substeps is not None:
            overrides["substeps"] = args.substeps
        env = envs.make(args.world, **overrides)
    except ValueError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2

    device = jax.devices()[0]
    print(f"# {args.world}: {env.num_walls} walls, {env.mj_model.ngeom} geoms, "
          f"{env.config.substeps} substeps, {len(env.lidar_angles)} lidar beams, "
          f"{env.observation_shape[0]}x{env.observation_shape[1]} depth, "
          f"mapping {'on' if args.mapping else 'off'}; "
          f"device {device.device_kind} ({jax.default_backend()}); {args.steps} steps per timing")
    print("| batch | env steps/s | bare mjx.step env-steps/s | sensors frames/s | depth frames/s "
          "| env / physics | env / sensors |")
    print("|---:|---:|---:|---:|---:|---:|---:|")
    fns = _benchmarks(env, args.steps)
    for batch in batches:
        keys = jax.random.split(jax.random.key(0), batch)
        states, _ = jax.jit(jax.vmap(env.reset))(keys)
        key = jax.random.key(1)
        rate = {name: batch * args.steps / _timed(fn, states, key) for name, fn in fns.items()}
        print(f"| {batch} | {rate['env']:,.0f} | {rate['physics']:,.0f} | {rate['sensors']:,.0f} "
              f"| {rate['depth']:,.0f} | {rate['env'] / rate['physics']:.2f} "
              f"| {rate['env'] / rate['sensors']:.2f} |", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
