"""Throughput of the MJX environments per batch size, with both sensor paths side by side.

For each batch size B (vmapped envs) and each sensor path (``sensors="planar"``, the exact 2-D
column/beam test, and ``sensors="mjx"``, ``vmap(mjx.ray)`` per pixel and beam) it times, each as
a ``lax.scan`` of ``--steps`` steps inside one ``jit`` (compiled and run once before timing,
``block_until_ready`` after):

- env:     ``vmap(env.step)`` with random actions (physics + lidar + depth + rewards + autoreset)
- sensors: lidar + depth of the current states (no physics; the mjx path includes the
  kinematics it needs for the walls' geom poses, the 2.5-D path needs none)
- depth:   the depth camera alone
- physics: the model's bare ``mjx.step`` x substeps per control step (no sensors; path-free)

and prints env-steps/s (frames/s for the sensor columns) for both paths and their ratios
planar / mjx, measured in the same run. A fixed world's auto-reset draws from a pre-rendered
spawn table, so its env step renders one depth image; the maze renders two (the final and the
new episode's observation).

    python experiments/bench_env.py                       # CPU-sized defaults
    python experiments/bench_env.py --batches 1024,4096,16384 --steps 100   # on a GPU
    python experiments/bench_env.py --mapping        # include the occupancy map (envs.mapping)
    python experiments/bench_env.py --json out.json  # also write the numbers as JSON
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import _bench  # noqa: F401  (repo root on sys.path)
import jax
import jax.numpy as jnp
from _bench import best_time

import envs  # first: it imports mujoco.mjx without the missing-Warp notices
from envs._quiet_mjx import import_mjx

mjx = import_mjx()

PATHS = ("planar", "mjx")


def _parse_batches(text: str) -> list[int]:
    try:
        batches = [int(b) for b in text.split(",") if b.strip()]
    except ValueError:
        batches = []
    if not batches or any(b < 1 for b in batches):
        raise ValueError(f"--batches must be a comma-separated list of positive ints, got {text!r}")
    return batches




def _benchmarks(env: envs.Env, steps: int, physics: bool):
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
                # Unused (and removed by XLA) on the 2.5-D path.
                d = mjx.kinematics(env.mjx_model, env.mjx_data(qpos, jnp.zeros(3), walls))
                out = env._depth(d, qpos, walls).sum()
                return out + env._lidar(d, qpos, walls).sum() if with_lidar else out

            def body(qpos, _):
                out = jax.vmap(one)(qpos, states.walls)
                return qpos.at[:, 2].add(0.01), out.sum()
            return jax.lax.scan(body, states.qpos, None, length=steps)
        return run

    fns = {"env": run_env, "sensors": sensed(True), "depth": sensed(False)}
    if physics:
        fns["physics"] = run_physics
    return fns


def main(argv: list[str] | None = None) -> int:
    on_cpu = jax.default_backend() == "cpu"
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--world", default="circuit2", choices=envs.config.WORLDS)
    parser.add_argument("--batches", default="1,16,256" if on_cpu else "1,64,1024,4096,16384")
    parser.add_argument("--steps", type=int, default=20 if on_cpu else 100)
    parser.add_argument("--repeats", type=int, default=3, help="timed calls per number (best)")
    parser.add_argument("--substeps", type=int, default=None, help="env override")
    parser.add_argument("--mapping", action="store_true",
                        help="keep the occupancy map too (off: physics + depth + lidar only)")
    parser.add_argument("--json", default=None, metavar="PATH",
                        help="also write the results as JSON to PATH (not overwritten if it "
                             "exists)")
    args = parser.parse_args(argv)
    try:
        batches = _parse_batches(args.batches)
        if args.steps < 1:
            raise ValueError(f"--steps must be >= 1, got {args.steps}")
        if args.repeats < 1:
            raise ValueError(f"--repeats must be >= 1, got {args.repeats}")
        if args.json and Path(args.json).exists():
            raise ValueError(f"--json: {args.json} exists; not overwriting it")
        overrides = {"mapping": args.mapping}
        if args.substeps is not None:
            overrides["substeps"] = args.substeps
        env_of = {path: envs.make(args.world, sensors=path, **overrides) for path in PATHS}
    except ValueError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2

    env = env_of[PATHS[0]]
    device = jax.devices()[0]
    print(f"# {args.world}: {env.num_walls} walls, {env.mj_model.ngeom} geoms, "
          f"{env.config.substeps} substeps, {len(env.lidar_angles)} lidar beams, "
          f"{env.observation_shape[0]}x{env.observation_shape[1]} depth, "
          f"mapping {'on' if args.mapping else 'off'}; "
          f"device {device.device_kind} ({jax.default_backend()}); {args.steps} steps per timing, "
          f"best of {args.repeats}")
    print("| batch | env steps/s planar | mjx | ratio | sensors frames/s planar | mjx | ratio "
          "| depth frames/s planar | mjx | ratio | bare mjx.step env-steps/s "
          "| env(planar) / physics |")
    print("|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    fns = {path: _benchmarks(e, args.steps, physics=path == PATHS[0]) for path, e in env_of.items()}
    rows = []
    for batch in batches:
        keys = jax.random.split(jax.random.key(0), batch)
        states, _ = jax.jit(jax.vmap(env.reset))(keys)  # same states for both paths
        key = jax.random.key(1)
        rate = {path: {name: batch * args.steps / best_time(fn, states, key, repeats=args.repeats)
                       for name, fn in path_fns.items()} for path, path_fns in fns.items()}
        a, b = rate["planar"], rate["mjx"]
        row = {"batch": batch, "physics_env_steps_per_s": a["physics"]}
        for name in ("env", "sensors", "depth"):
            row[f"{name}_planar_per_s"], row[f"{name}_mjx_per_s"] = a[name], b[name]
            row[f"{name}_ratio_planar_over_mjx"] = a[name] / b[name]
        rows.append(row)
        print(f"| {batch} | {a['env']:,.0f} | {b['env']:,.0f} | {a['env'] / b['env']:.2f} "
              f"| {a['sensors']:,.0f} | {b['sensors']:,.0f} | {a['sensors'] / b['sensors']:.2f} "
              f"| {a['depth']:,.0f} | {b['depth']:,.0f} | {a['depth'] / b['depth']:.2f} "
              f"| {a['physics']:,.0f} | {a['env'] / a['physics']:.2f} |", flush=True)
    if args.json:
        Path(args.json).write_text(json.dumps({
            "world": args.world, "device": device.device_kind, "backend": jax.default_backend(),
            "steps": args.steps, "repeats": args.repeats, "substeps": env.config.substeps,
            "mapping": args.mapping,
            "rows": rows}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
