"""Mapping's share of the env step: mapping off, full-grid update, window update, same run.

    python experiments/bench_mapping.py                    # GPU scale: 4096 envs
    python experiments/bench_mapping.py --quick            # CPU smoke run (64 envs)
    python experiments/bench_mapping.py --num-envs 64,256 --cell-sizes 0.05,0.1 --map-range 4

For every batch size it builds the env with ``mapping=False`` once, and for every cell size the
env with ``map_update="full"`` (every cell recomputed and the metrics recounted each step: the
old path) and with ``map_update="window"`` (only the cells the scan can reach, metrics by
increments). Each is a jitted ``lax.scan`` of ``--steps`` steps of ``vmap(env.step)`` with
random actions; after compiling, the three are timed in turn, ``--repeats`` rounds, best of
each (turns, so a load on a shared machine hits all three alike). Mapping cost = (t_map -
t_off) / t_off, printed as a ratio of the env step without mapping, with the full / window
speed-up of the mapping part. Rows print (and --out is rewritten) as soon as a cell size is
done, so a time cap keeps what finished. Device and backend are printed with the numbers.
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import _bench  # noqa: F401  (repo root on sys.path)
import jax

import envs
from envs.config import resolve_config

VARIANTS = ("off", "full", "window")


def rollout_fn(env, num_envs: int, steps: int):
    """(jitted rollout(state, key) -> (state, reward sum), initial batched state)."""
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

    return rollout, state


def time_side_by_side(fns: dict, repeats: int) -> tuple[dict, dict]:
    """(best seconds per call, seconds of the compiling first call) of each (fn, state),
    timed in turns after the warm-up."""
    key = jax.random.PRNGKey(1)
    first = {}
    for name, (fn, state) in fns.items():
        t0 = time.perf_counter()
        jax.block_until_ready(fn(state, key))
        first[name] = time.perf_counter() - t0
    best = dict.fromkeys(fns, float("inf"))
    for _ in range(repeats):
        for name, (fn, state) in fns.items():
            t0 = time.perf_counter()
            jax.block_until_ready(fn(state, key))
            best[name] = min(best[name], time.perf_counter() - t0)
    return best, first


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--world", default="circuit2", choices=("circuit2", "empty", "maze"))
    p.add_argument("--num-envs", default="4096", help="comma-separated batch sizes")
    p.add_argument("--cell-sizes", default="0.05,0.1", help="comma-separated cell sizes, metres")
    p.add_argument("--map-range", type=float, default=0.0,
                   help="env.map_range in metres (0: the lidar's max range)")
    p.add_argument("--steps", type=int, default=50, help="env steps per timed rollout")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--quick", action="store_true",
                   help="CPU smoke run: 64 envs, 10 steps, 2 rounds")
    p.add_argument("--out", default=None, help="also write the results as JSON here")
    args = p.parse_args(argv)
    if args.quick:
        args.num_envs, args.steps, args.repeats = "64", 10, 2
    try:
        batches = [int(v) for v in args.num_envs.split(",")]
        cells = [float(v) for v in args.cell_sizes.split(",")]
        for c in cells:  # check every setting before building anything
            resolve_config(args.world, map_cell_size=c, map_range=args.map_range)
        base = envs.make(args.world, mapping=False)
    except ValueError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2

    dev = jax.devices()[0]
    print(f"device: {dev.device_kind} ({jax.default_backend()}), world {args.world}, map_range "
          f"{args.map_range or base.lidar_max_range} m, {args.steps} steps/rollout, best of "
          f"{args.repeats} rounds", flush=True)
    rows, t_start = [], time.perf_counter()
    for n in batches:
        off = rollout_fn(base, n, args.steps)
        for c in cells:
            fns = {"off": off}
            for mode in ("full", "window"):
                env = envs.make(args.world, map_cell_size=c, map_range=args.map_range,
                                map_update=mode)
                fns[mode] = rollout_fn(env, n, args.steps)
            cfg = env.mapper.config
            best, first = time_side_by_side(fns, args.repeats)
            t = {k: v / args.steps for k, v in best.items()}
            full, window = (t[k] - t["off"] for k in ("full", "window"))
            rows.append({"num_envs": n, "cell_size": c, "grid": list(cfg.shape),
                         "window": list(cfg.window_shape), "map_range": cfg.max_range,
                         **{f"step_{k}_ms": 1e3 * v for k, v in t.items()},
                         **{f"compile_{k}_s": v for k, v in first.items()},
                         "full_ratio": full / t["off"], "window_ratio": window / t["off"],
                         "speedup": full / window if window > 0 else float("inf")})
            r = rows[-1]
            print(f"  n={n} cell={c} grid {cfg.shape} window {cfg.window_shape}: off "
                  f"{r['step_off_ms']:.2f} ms, full {r['step_full_ms']:.2f} ms, window "
                  f"{r['step_window_ms']:.2f} ms; first calls (compile) full "
                  f"{first['full']:.1f} s, window {first['window']:.1f} s "
                  f"({time.perf_counter() - t_start:.0f} s so far)",
                  flush=True)
            if args.out:
                with open(args.out, "w") as f:
                    json.dump({"device": dev.device_kind, "backend": jax.default_backend(),
                               "world": args.world, "steps": args.steps,
                               "repeats": args.repeats, "rows": rows}, f, indent=2)

    print("\n| envs | cell (m) | grid | window | step off (ms) | full (ms) | window (ms) |"
          " mapping / step, full | window | full / window |")
    print("|---:|---:|---|---|---:|---:|---:|---:|---:|---:|")
    for r in rows:
        print(f"| {r['num_envs']} | {r['cell_size']} | {r['grid'][0]}x{r['grid'][1]} | "
              f"{r['window'][0]}x{r['window'][1]} | {r['step_off_ms']:.2f} | "
              f"{r['step_full_ms']:.2f} | {r['step_window_ms']:.2f} | {100 * r['full_ratio']:.0f}%"
              f" | {100 * r['window_ratio']:.0f}% | {r['speedup']:.2f}x |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
