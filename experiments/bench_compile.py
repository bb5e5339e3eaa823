"""Compile seconds of the training and evaluation programs, old path vs new path, side by side.

  python experiments/bench_compile.py --config experiments/default.toml --kinds bayes,det \
      --json experiments/results/benchmarks/cpu/compile.json

Two compile-time levers are measured against the code they replaced, in one process, each
program compiled ahead of time (``jit(...).lower(...).compile()``) with the persistent cache off:

- draws: rank >= 2 random draws as one flat draw reshaped (``bac.base.draws``) against
  ``jax.random``'s own shaped draw (the old path: bac.base.draws patched back to jax.random);
- substeps: the env's physics substeps as a ``fori_loop`` (one ``mjx.step`` in the program)
  against the unrolled Python loop.

"old" is both levers off, "new" both on (the code as it is). Programs: one rank-4 draw, the
env step (16 envs), the trainer's ``init`` and its chunk of ``log.every_updates`` updates (as
``bac train`` compiles them, vmapped over one seed), and the evaluation sweep of the packaged
eval_noise.toml (one model). Old and new alternate, so a load change hits both alike.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from contextlib import contextmanager
from pathlib import Path

import jax
import jax.numpy as jnp

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from bac import build, runner  # noqa: E402
from bac.base import config, draws  # noqa: E402
from bac.base.errors import UserError  # noqa: E402
from bac.eval import settings as eval_settings  # noqa: E402
from bac.eval.levels import episode_keys  # noqa: E402
from bac.eval.sweep import Model, make_evaluator  # noqa: E402
from bac.rl import a2c, policy  # noqa: E402
from envs import env as env_module  # noqa: E402
from envs import robot  # noqa: E402

jax.config.update("jax_enable_compilation_cache", False)


def _unrolled_physics(self, qpos, qvel, walls, v, omega):
    """The env's physics as it was: the substeps unrolled in Python."""
    from mujoco import mjx

    d = self.mjx_data(qpos, qvel, walls)
    for _ in range(self.config.substeps):
        ctrl = robot.joint_velocity_targets(d.qpos[2], v, omega)
        d = mjx.step(self.mjx_model, d.replace(ctrl=ctrl))
    return d.qpos, d.qvel, d


@contextmanager
def old_path(on: bool):
    """Inside: jax.random's shaped draws and the unrolled substeps (when ``on``)."""
    saved = (draws.normal, draws.uniform, draws.bernoulli, env_module.Env._physics)
    if on:
        draws.normal = lambda key, shape, dtype=jnp.float32: jax.random.normal(key, shape, dtype)
        draws.uniform = (lambda key, shape, dtype=jnp.float32, minval=0.0, maxval=1.0:
                         jax.random.uniform(key, shape, dtype, minval, maxval))
        draws.bernoulli = lambda key, p, shape: jax.random.bernoulli(key, p, shape)
        env_module.Env._physics = _unrolled_physics
    try:
        yield
    finally:
        draws.normal, draws.uniform, draws.bernoulli, env_module.Env._physics = saved


def _compile_s(fn, *args) -> float:
    t0 = time.perf_counter()
    jax.jit(fn).lower(*args).compile()
    return time.perf_counter() - t0


def lower_sweep(cfg: config.Config, eval_cfg: config.Config):
    """The evaluation sweep of one greedy model of ``cfg`` under ``eval_cfg``, lowered (the
    program ``eval-noise`` compiles per model)."""
    comp = build.build(cfg)
    params = jax.eval_shape(comp.actor.init, jax.random.PRNGKey(0))
    st = eval_settings.settings_from(eval_cfg.eval)

    def select(key, pm, pc):
        return policy.select_action(key, pm, pc, mode="greedy")

    model = Model("m", lambda p, o, input_var=None: comp.actor.apply(p, o, train=False),
                  params, select)
    env_keys, group_keys = episode_keys(st)
    c = st.batch_levels
    levels = jnp.zeros(c * env_keys.shape[0], jnp.float32)
    return make_evaluator(comp.env, model, st).lower(
        params, jnp.int32(0), levels, jnp.tile(env_keys, (c, 1, 1)), jnp.tile(group_keys, (c, 1)))


def programs(cfg: config.Config, eval_cfg: config.Config) -> dict:
    """name -> () -> compile seconds, each built from scratch (so old/new trace anew)."""
    def draw():
        return _compile_s(lambda k: draws.normal(k, (16, 32, 32, 1)), jax.random.PRNGKey(0))

    def env_step():
        env = build.build(cfg).env
        state, _ = jax.vmap(env.reset)(jax.random.split(jax.random.PRNGKey(0), 16))
        return _compile_s(jax.vmap(env.step), state, jnp.zeros(16, jnp.int32))

    def trainer_parts():
        comp = build.build(cfg)
        trainer = a2c.make_train(cfg, comp.env, comp.actor, comp.critic)
        keys = runner.seed_keys(cfg)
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
              "note": "compile seconds, old path (shaped draws, unrolled substeps) vs new"}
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
            row = {}
            for path in ("old", "new"):
                with old_path(path == "old"):
                    out = fn()
                if name == "trainer":
                    row[f"init_{path}_s"], row[f"chunk_{path}_s"] = out
                else:
                    row[f"{path}_s"] = out
            if name == "trainer":
                for part in ("init", "chunk"):
                    row[f"{part}_ratio"] = row[f"{part}_old_s"] / row[f"{part}_new_s"]
                row["total_old_s"] = row["init_old_s"] + row["chunk_old_s"]
                row["total_new_s"] = row["init_new_s"] + row["chunk_new_s"]
                row["ratio"] = row["total_old_s"] / row["total_new_s"]
            else:
                row["ratio"] = row["old_s"] / row["new_s"]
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
