"""What the measuring scripts of ``experiments/`` share, in one place (import it before any
project import: it puts the repository root on ``sys.path``, so ``python experiments/X.py``
runs from a plain checkout, PYTHONPATH unset, project not installed).

- ``REPO``: the repository root as a ``Path``;
- ``best_time`` / ``timed``: the timing rules (best of n after a warm-up; one timed call);
- ``side_by_side_args``: the command line of the side-by-side benchmarks (``bench_xla_flags``,
  ``bench_physics``, ``bench_seeds``);
- ``lower_sweep`` and ``measure_program``: the programs they compile, as ``bac`` builds them;
- ``Bench``: one configuration's training chunk, timed in turn with others (``bench_train``,
  ``bench_seeds``);
- ``spawn_observations``: the evaluation's start observations (``check_uncertainty``,
  ``entropy_check``);
- ``rel_diffs``: how far two runs' metrics are apart.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))


def best_time(fn, *args, repeats: int = 1) -> float:
    """Best wall seconds over ``repeats`` calls of the jitted ``fn`` after a compile-and-run
    warm-up (the best, not the mean: on a shared machine other loads only ever add time)."""
    import jax

    jax.block_until_ready(fn(*args))
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        best = min(best, time.perf_counter() - t0)
    return best


def timed(fn):
    """(fn(), its wall seconds rounded to 0.01)."""
    t0 = time.perf_counter()
    out = fn()
    return out, round(time.perf_counter() - t0, 2)


def rel_diffs(a: dict, b: dict) -> dict:
    """Per key of ``a``: max |a - b| / max(|a|, 1e-3) (a mean near 0 does not read as a
    change), largest first."""
    import numpy as np

    out = {}
    for k in a:
        x, y = np.asarray(a[k], np.float64), np.asarray(b[k], np.float64)
        out[k] = float(np.max(np.abs(x - y) / np.maximum(np.abs(x), 1e-3)))
    return dict(sorted(out.items(), key=lambda kv: -kv[1]))


def side_by_side_args(prog: str, doc: str, argv: list[str]):
    """(args, kinds) of a side-by-side benchmark's command line, or None after a one-line
    error on stderr. ``--child`` is the internal flag of one measured process (its first comma
    field is the kind)."""
    p = argparse.ArgumentParser(prog=prog, description=doc.split("\n\n")[0])
    p.add_argument("--config", default=str(REPO / "experiments/default.toml"))
    p.add_argument("--kinds", default="bayes,det")
    p.add_argument("--updates", type=int, default=4, help="updates per compiled chunk")
    p.add_argument("--repeats", type=int, default=3, help="timed chunks per setting")
    p.add_argument("--set", action="append", default=[], dest="overrides")
    p.add_argument("--json", type=Path)
    p.add_argument("--child", help=argparse.SUPPRESS)  # internal: "kind" or "kind,variant"
    args = p.parse_args(argv)
    kinds = [args.child.split(",")[0]] if args.child else args.kinds.split(",")
    bad = [k for k in kinds if k not in ("bayes", "det")]
    if bad or args.updates < 1 or args.repeats < 1:
        print(f"{prog}: unknown kind(s) {bad}" if bad else
              f"{prog}: --updates and --repeats must be >= 1", file=sys.stderr)
        return None
    if not args.child and args.json is not None and args.json.exists():
        print(f"{prog}: {args.json} exists; not overwritten", file=sys.stderr)
        return None
    return args, kinds


def lower_sweep(cfg, eval_cfg):
    """The evaluation sweep of one greedy model of ``cfg`` under ``eval_cfg``, lowered (the
    program ``eval-noise`` compiles per model: ``bac.eval.levels.lower_sweep``)."""
    import jax

    from bac import build
    from bac.eval import levels
    from bac.eval import settings as eval_settings
    from bac.eval.sweep import Model
    from bac.rl import policy

    comp = build.build(cfg)
    params = jax.eval_shape(comp.actor.init, jax.random.PRNGKey(0))

    def select(key, pm, pc):
        return policy.select_action(key, pm, pc, mode="greedy")

    model = Model("m", lambda p, o, input_var=None: comp.actor.apply(p, o, train=False),
                  params, select)
    return levels.lower_sweep(comp.env, model, eval_settings.settings_from(eval_cfg.eval))


def measure_program(cfg, eval_cfg, updates: int, repeats: int) -> dict:
    """One process's measurements of ``cfg``'s programs (as ``bac train`` and ``eval-noise``
    build them), under the XLA_FLAGS it was started with: the trainer's ``init`` and chunk of
    ``updates`` updates and the eval sweep, each traced and lowered, then compiled (seconds of
    each), and env-steps/s of the best of ``repeats`` chunks after an untimed one, with the
    first chunk's metrics."""
    import os

    import jax
    import numpy as np

    from bac import build
    from bac.program import make_program, seed_keys

    program = make_program(cfg, build.build(cfg))
    keys = seed_keys(cfg)
    init_low, lower_init = timed(lambda: program.init_program().lower(keys))
    init, row_init = timed(init_low.compile)
    ts = init(keys)
    chunk_low, lower_chunk = timed(lambda: program.chunks.lower(updates, ts))
    chunk, row_chunk = timed(chunk_low.compile)
    sweep_low, lower_sweep_s = timed(lambda: lower_sweep(cfg, eval_cfg))
    _, row_sweep = timed(sweep_low.compile)
    times, first = [], None
    for i in range(repeats + 1):  # the first chunk is not timed (first-run costs)
        t0 = time.perf_counter()
        ts, metrics, _ = chunk(ts)
        jax.block_until_ready(metrics)
        if i == 0:
            first = {k: np.asarray(v).tolist() for k, v in metrics.items()}
        else:
            times.append(time.perf_counter() - t0)
    steps = updates * cfg.steps_per_update * cfg.train.seeds
    return {"xla_flags": os.environ.get("XLA_FLAGS", ""), "init_compile_s": row_init,
            "chunk_compile_s": row_chunk, "train_compile_s": round(row_init + row_chunk, 2),
            "eval_sweep_compile_s": row_sweep,
            # tracing and lowering (Python), before XLA's compile above
            "train_trace_lower_s": round(lower_init + lower_chunk, 2),
            "eval_sweep_trace_lower_s": lower_sweep_s,
            "env_steps_per_s": round(steps / min(times), 1), "first_chunk_metrics": first}


class Bench:
    """One configuration's compiled training chunk and state, as ``bac train`` builds them
    (``bac.program.make_program``): ``time_chunk()`` runs and times a chunk, ``result()`` is
    the row of the best chunk. Each script times several in turn, so a load that comes and
    goes on a shared machine touches all alike."""

    def __init__(self, cfg, updates: int):
        import jax

        self.cfg, self.updates = cfg, updates
        self.chunk, self.ts, self.mesh = _prepare(cfg, updates)
        t = time.perf_counter()
        self.ts, m = self.chunk(self.ts)
        jax.block_until_ready(m)
        self.compile_s = time.perf_counter() - t
        self.times, self.metrics = [], m

    def time_chunk(self) -> None:
        import jax

        t = time.perf_counter()
        self.ts, self.metrics = self.chunk(self.ts)
        jax.block_until_ready(self.metrics)
        self.times.append(time.perf_counter() - t)

    def result(self) -> dict:
        import numpy as np

        cfg, times = self.cfg, self.times
        steps = self.updates * cfg.steps_per_update * cfg.train.seeds
        best = min(times)
        return {"kind": cfg.agent.kind, "compute_dtype": cfg.agent.compute_dtype,
                "conv_fusion": cfg.agent.conv_fusion, "num_envs": cfg.train.num_envs,
                "devices": self.mesh.size, "rollout_steps": cfg.agent.rollout_steps,
                "updates_per_chunk": self.updates, "chunks_timed": len(times),
                "compile_s": round(self.compile_s, 2), "chunk_s_best": round(best, 4),
                "chunk_s_median": round(float(np.median(times)), 4),
                "env_steps_per_s": round(steps / best, 1),
                "reward_per_step": float(np.asarray(self.metrics["reward_per_step"]).mean())}


def _prepare(cfg, updates: int):
    """(chunk(ts) -> (ts, metrics), initial state, mesh) of the trainer's own sharded chunk."""
    from bac import build
    from bac.program import make_program

    # The trainer's own sharded chunk: envs split over train.devices devices (0 = all).
    program = make_program(cfg, build.build(cfg))
    ts, mesh, chunks = program.init_state(cfg), program.mesh, program.chunks

    def chunk(ts):
        ts, metrics, _ = chunks(updates)(ts)
        return ts, metrics

    return chunk, ts, mesh


def spawn_observations(env, batch: int, seed: int = 0):
    """obs [batch, 32, 32, 1]: the evaluation's starts (its spawn table), one env per key."""
    import jax

    from bac.eval.sweep import make_eval_reset

    keys = jax.random.split(jax.random.PRNGKey(seed), batch)
    return jax.jit(jax.vmap(make_eval_reset(env)))(keys)[1]
