"""Mapping's share of env step time: vmapped env.step with mapping on vs off, same run.

    python experiments/bench_mapping.py                    # GPU scale: 4096 and 16384 envs
    python experiments/bench_mapping.py --quick            # CPU smoke run (small batch)
    python experiments/bench_mapping.py --num-envs 4096 --cell-sizes 0.05,0.1 --world circuit2

For every batch size and cell size it times, after compiling, ``--steps`` env steps as one
``lax.scan`` of ``vmap(env.step)`` with random actions, once with ``mapping=False`` and once with
mapping at that cell size, and also the bare map update (``vmap(mapping.update)`` plus metrics on
fixed scans) to isolate it. Overhead = (t_on - t_off) / t_off. Prints a markdown table and
optionally writes it (--out). Device and JAX backend are printed with the numbers.
"""

from __future__ import annotations

import argparse
import json
import sys

import _repo_path  # noqa: F401  (repo root on sys.path)
import jax
import jax.numpy as jnp
import numpy as np
from _timing import best_time

import envs


def bench_env(world: str, num_envs: int, steps: int, repeats: int, **overrides) -> float:
    """Seconds per vmapped env step (batch ``num_envs``) for envs.make(world, **overrides)."""
    env = envs.make(world, **overrides)
    keys = jax.random.split(jax.random.PRNGKey(0), num_envs)
    state, _ = jax.jit(jax.vmap(env.reset))(keys)
    step = jax.vmap(env.step)

    @jax.jit
    def rollout(state, key):
        def body(state, k):
            action = jax.random.randint(k, (num_envs,), 0, env.num_actions)
            state, _, reward, _, _ = step(state, action)
            return state, reward.sum()

        state, rewards = jax.lax.scan(body, state, jax.random.split(key, steps))
        return state, rewards.sum()

    return best_time(rollout, state, jax.random.PRNGKey(1), repeats=repeats) / steps


def bench_update(world: str, num_envs: int, steps: int, repeats: int, cell_size: float) -> float:
    """Seconds per vmapped mapper update (odometry + scan + metrics) alone, on fixed scans."""
    env = envs.make(world, mapping=True, map_cell_size=cell_size)
    mapper = env.mapper
    n = num_envs
    rng = np.random.default_rng(0)
    poses = jnp.asarray(np.c_[rng.uniform(-1, 1, (n, 2)), rng.uniform(-3, 3, n)], jnp.float32)
    ranges = jnp.asarray(rng.uniform(0.5, env.lidar_max_range, (n, len(env.lidar_angles))),
                         jnp.float32)
    walls = jnp.asarray(env.walls if env.walls is not None else np.zeros((env.num_walls, 5)))
    keys = jax.random.split(jax.random.PRNGKey(0), n)
    state = jax.jit(jax.vmap(lambda k, p: mapper.init(k, walls, p)))(keys, poses)

    @jax.jit
    def run(state, key):
        def body(state, k):
            ks = jax.random.split(k, n)
            state, entropy, m = jax.vmap(mapper.update)(ks, state, poses + 0.01, ranges)
            return state, entropy.sum() + m["map_accuracy"].sum()

        return jax.lax.scan(body, state, jax.random.split(key, steps))

    return best_time(run, state, jax.random.PRNGKey(1), repeats=repeats) / steps


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--world", default="circuit2", choices=("circuit2", "empty", "maze"))
    p.add_argument("--num-envs", default="4096,16384", help="comma-separated batch sizes")
    p.add_argument("--cell-sizes", default="0.05,0.1", help="comma-separated cell sizes, metres")
    p.add_argument("--steps", type=int, default=50, help="env steps per timed rollout")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--quick", action="store_true",
                   help="CPU smoke run: 64 envs, 10 steps, 1 repeat")
    p.add_argument("--out", default=None, help="also write the results as JSON here")
    args = p.parse_args(argv)
    if args.quick:
        args.num_envs, args.cell_sizes, args.steps, args.repeats = "64", "0.05,0.1", 10, 1
    try:
        batches = [int(v) for v in args.num_envs.split(",")]
        cells = [float(v) for v in args.cell_sizes.split(",")]
    except ValueError:
        print("error: --num-envs and --cell-sizes must be comma-separated numbers", file=sys.stderr)
        return 2

    dev = jax.devices()[0]
    print(f"device: {dev.device_kind} ({jax.default_backend()}), world {args.world}, "
          f"{args.steps} steps/rollout, best of {args.repeats}")
    rows = []
    for n in batches:
        t_off = bench_env(args.world, n, args.steps, args.repeats, mapping=False)
        for c in cells:
            t_on = bench_env(args.world, n, args.steps, args.repeats, mapping=True,
                             map_cell_size=c)
            t_map = bench_update(args.world, n, args.steps, args.repeats, c)
            rows.append({"num_envs": n, "cell_size": c, "step_off_ms": 1e3 * t_off,
                         "step_on_ms": 1e3 * t_on, "update_only_ms": 1e3 * t_map,
                         "overhead_pct": 100 * (t_on - t_off) / t_off,
                         "env_steps_per_s_off": n / t_off, "env_steps_per_s_on": n / t_on})
            r = rows[-1]
            print(f"  n={n} cell={c}: off {r['step_off_ms']:.2f} ms, on {r['step_on_ms']:.2f} ms,"
                  f" update alone {r['update_only_ms']:.2f} ms", flush=True)

    print("\n| envs | cell (m) | step off (ms) | step on (ms) | map update alone (ms) | overhead |"
          " env-steps/s off | on |")
    print("|---:|---:|---:|---:|---:|---:|---:|---:|")
    for r in rows:
        print(f"| {r['num_envs']} | {r['cell_size']} | {r['step_off_ms']:.2f} | "
              f"{r['step_on_ms']:.2f} | {r['update_only_ms']:.2f} | {r['overhead_pct']:.0f}% | "
              f"{r['env_steps_per_s_off']:,.0f} | {r['env_steps_per_s_on']:,.0f} |")
    if args.out:
        with open(args.out, "w") as f:
            json.dump({"device": dev.device_kind, "backend": jax.default_backend(),
                       "world": args.world, "rows": rows}, f, indent=2)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
