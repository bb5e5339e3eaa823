"""Steps/s of the Gymnasium adapter (envs.gym) against the functional env it wraps.

Side by side in one run, for each batch size N: the functional env as one jitted
``vmap(env.step)`` per Python call (what a host loop over the functional API costs), the same
inside a ``lax.scan`` of ``--steps`` steps (what training runs), and the adapter's ``step``
(the same jitted step plus NumPy conversion, action checks and the autoreset bookkeeping).
Each is compiled and warmed up first; times are best-of-``--repeats``.

    python experiments/bench_gym.py                  # CPU-sized defaults
    python experiments/bench_gym.py --batches 1,64,1024 --steps 200
    python experiments/bench_gym.py --no-mapping     # a cheaper env step: overhead shows more
"""

from __future__ import annotations

import argparse
import time

import _bench  # noqa: F401  (repo root on sys.path)
import jax
import jax.numpy as jnp
import numpy as np

import envs
from envs import gym as egym


def _best(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return min(times)


def bench(name: str, n: int, steps: int, repeats: int, overrides: dict) -> dict:
    env = envs.make(name, **overrides)
    keys = jax.random.split(jax.random.PRNGKey(0), n)
    state, _ = jax.jit(jax.vmap(env.reset))(keys)
    step = jax.jit(jax.vmap(env.step))
    actions = jnp.asarray(np.random.default_rng(0).integers(0, 3, (steps, n)), jnp.int32)

    def loop():
        s = state
        for t in range(steps):
            s, obs, *_ = step(s, actions[t])
        obs.block_until_ready()

    @jax.jit
    def scan(s):
        def body(s, a):
            s, obs, r, d, _ = jax.vmap(env.step)(s, a)
            return s, r
        return jax.lax.scan(body, s, actions)

    gym_env = egym.make(name, num_envs=n, **overrides)
    gym_env.reset(seed=0)
    acts = np.asarray(actions) if n > 1 else np.asarray(actions)[:, 0]

    def adapter():
        for t in range(steps):
            gym_env.step(acts[t])

    loop(), jax.block_until_ready(scan(state)), adapter()  # compile + warm up
    out = {"loop": _best(loop, repeats),
           "scan": _best(lambda: jax.block_until_ready(scan(state)), repeats),
           "adapter": _best(adapter, repeats)}
    return {k: n * steps / v for k, v in out.items()}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--env", default="circuit2")
    p.add_argument("--batches", default="1,16")
    p.add_argument("--steps", type=int, default=100)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--no-mapping", action="store_true",
                   help="env mapping=False (a cheaper step: the adapter's overhead shows more)")
    args = p.parse_args()
    overrides = {"mapping": False} if args.no_mapping else {}
    print(f"{args.env} {overrides or ''}, {args.steps} steps, best of {args.repeats}, backend "
          f"{jax.default_backend()}: env-steps/s")
    print(f"{'N':>6} {'functional scan':>16} {'functional loop':>16} {'gym adapter':>12} "
          f"{'adapter/loop':>13}")
    for n in (int(b) for b in args.batches.split(",")):
        r = bench(args.env, n, args.steps, args.repeats, overrides)
        print(f"{n:>6} {r['scan']:>16.0f} {r['loop']:>16.0f} {r['adapter']:>12.0f} "
              f"{r['adapter'] / r['loop']:>13.2f}")


if __name__ == "__main__":
    main()
