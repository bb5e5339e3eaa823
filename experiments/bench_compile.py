"""Compile seconds of the training and evaluation programs, as the code builds them.

  python experiments/bench_compile.py --config experiments/default.toml --kinds bayes,det \
      --json runs/bench/compile.json

Each program is compiled ahead of time (``jit(...).lower(...).compile()``) with the persistent
cache off: one rank-4 draw, the env step (16 envs), the trainer's ``init`` and its chunk of
``log.every_updates`` updates (as ``bac train`` compiles them, vmapped over one seed), and the
evaluation sweep of the packaged eval_noise.toml (one model).

The committed ``experiments/results/benchmarks/cpu/compile.json`` measured two levers (flat
draws, the substeps as a ``fori_loop``) against the code they replaced, which this script then
patched back in; that comparison is in git history with the replaced code.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
from _bench import REPO, lower_sweep  # noqa: E402  (repo root on sys.path)

from bac import build, program  # noqa: E402
from bac.base import config, draws  # noqa: E402
from bac.base.errors import UserError  # noqa: E402
from bac.rl import a2c  # noqa: E402

jax.config.update("jax_enable_compilation_cache", False)


def _compile_s(fn, *args) -> float:
    t0 = time.perf_counter()
    jax.jit(fn).lower(*args).compile()
    return time.perf_counter() - t0


def programs(cfg: config.Config, eval_cfg: config.Config) -> dict:
    """name -> () -> compile seconds, each built from scratch."""
    def draw():
        return _compile_s(lambda k: draws.normal(k, (16, 32, 32, 1)), jax.random.PRNGKey(0))

    def env_step():
        env = build.build(cfg).env
        state, _ = jax.vmap(env.reset)(jax.random.split(jax.random.PRNGKey(0), 16))
        return _compile_s(jax.vmap(env.step), state, jnp.zeros(16, jnp.int32))

    def trainer_parts():
        comp = build.build(cfg)
        trainer = a2c.make_train(cfg, comp.env, comp.actor, comp.critic)
        keys = program.seed_keys(cfg)
        init_s = _compile_s(jax.vmap(trainer.init), keys)
        ts = jax.eval_shape(jax.vmap(trainer.init), keys)
        n = cfg.log.every_updates
        chunk_s = _compile_s(jax.vmap(lambda s: trainer.run(s, n)), ts)
        return init_s, chunk_s

    def sweep():
        lowered = lower_sweep(cfg, eval_cfg)
        t0 = time.perf_counter()
        lowered.compile()
        return time.perf_counter() - t0

    return {"draw_16x32x32x1": draw, "env_step_16_envs": env_step, "trainer": trainer_parts,
            "eval_sweep": sweep}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--config", default=str(REPO / "experiments/default.toml"))
    p.add_argument("--kinds", default="bayes,det")
    p.add_argument("--parts", default="draw_16x32x32x1,env_step_16_envs,trainer,eval_sweep")
    p.add_argument("--set", action="append", default=[], dest="overrides")
    p.add_argument("--json", type=Path)
    args = p.parse_args()
    known = {"draw_16x32x32x1", "env_step_16_envs", "trainer", "eval_sweep"}
    bad = [x for x in args.parts.split(",") if x not in known]
    if bad or args.json is not None and args.json.exists():
        print(f"bench_compile: unknown part(s) {bad}" if bad else
              f"bench_compile: {args.json} exists; not overwritten", file=sys.stderr)
        return 2
    eval_toml = REPO / "bac/configs/eval_noise.toml"
    result = {"device": str(jax.devices()[0]), "config": args.config, "jax": jax.__version__,
              "note": "compile seconds of each program, persistent cache off"}
    for kind in args.kinds.split(","):
        try:
            cfg = config.load(args.config, [f"agent.kind={kind}", *args.overrides])
            eval_cfg = config.load(str(eval_toml), [f"agent.kind={kind}", *args.overrides])
        except UserError as err:
            print(f"bench_compile: {err}", file=sys.stderr)
            return 2
        rows = {}
        for name, fn in programs(cfg, eval_cfg).items():
            if name not in args.parts.split(","):
                continue
            out = fn()
            if name == "trainer":
                row = {"init_s": out[0], "chunk_s": out[1], "total_s": out[0] + out[1]}
            else:
                row = {"s": out}
            rows[name] = row
            print(f"{kind:5s} {name:18s} " + "  ".join(
                f"{k} {v:.2f}" for k, v in row.items()), flush=True)
        result[kind] = rows
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(result, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
