"""XLA:CPU's fusion emitters on vs off: compile seconds and training speed, side by side.

  python experiments/bench_xla_flags.py --json experiments/results/benchmarks/cpu/xla_flags.json

bac turns ``xla_cpu_use_fusion_emitters`` off by default (``bac/base/xla_flags.py``). This
measures that choice on ``experiments/default.toml`` (both kinds unless ``--kinds``), with the
persistent cache off. Each (kind, setting) runs in its own process with ``XLA_FLAGS`` naming
the option (XLA reads the variable once per process), in the order off, on for the first kind
and on, off for the next, so a load change or a first-process effect touches both alike:

- compile: the trainer's ``init``, its chunk of ``--updates`` updates (as ``bac train`` runs it)
  and the evaluation sweep of the packaged eval_noise.toml, each compiled ahead of time (XLA's
  compile; the tracing and lowering before it are reported apart, ``*_trace_lower_s``);
- speed: ``--repeats`` chunks after one untimed chunk; the best gives env-steps/s;
- agreement: the first chunk's metrics under both settings (max relative difference per
  metric, relative to max(|value|, 1e-3) so that a mean near 0 does not read as a change),
  since the two code generators may round differently.

Ratios are off / on: for seconds (< 1: off compiles faster) and for env-steps/s (> 1: off
trains faster).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import jax
import numpy as np
from _repo_path import REPO  # noqa: E402  (repo root on sys.path)
from bench_compile import lower_sweep  # noqa: E402  (experiments/, beside this script)

from bac import build, runner  # noqa: E402
from bac.base import config, parallel  # noqa: E402
from bac.base.errors import UserError  # noqa: E402
from bac.rl import a2c  # noqa: E402

OPTION = "xla_cpu_use_fusion_emitters"


def _timed(fn):
    t0 = time.perf_counter()
    out = fn()
    return out, round(time.perf_counter() - t0, 2)


def child(cfg, eval_cfg, updates: int, repeats: int) -> dict:
    """One process's measurements under the XLA_FLAGS it was started with."""
    comp = build.build(cfg)
    trainer = a2c.make_train(cfg, comp.env, comp.actor, comp.critic)
    mesh = parallel.make_mesh(cfg.train.devices, cfg.train.num_envs)
    keys = runner.seed_keys(cfg)
    shardings = parallel.state_shardings(mesh, jax.eval_shape(jax.vmap(trainer.init), keys))
    init_low, lower_init = _timed(
        lambda: jax.jit(jax.vmap(trainer.init), out_shardings=shardings).lower(keys))
    init, row_init = _timed(init_low.compile)
    ts = init(keys)
    chunks = runner.Chunks(trainer, shardings, parallel.replicated(mesh),
                           runner.seeds_loop(cfg))
    chunk_low, lower_chunk = _timed(lambda: chunks._jit(updates).lower(ts))
    chunk, row_chunk = _timed(chunk_low.compile)
    sweep_low, lower_sweep_s = _timed(lambda: lower_sweep(cfg, eval_cfg))
    _, row_sweep = _timed(sweep_low.compile)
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


def _run_child(argv: list[str], kind: str, setting: str) -> dict:
    env = dict(os.environ, XLA_FLAGS=" ".join(
        [f for f in os.environ.get("XLA_FLAGS", "").split() if OPTION not in f]
        + [f"--{OPTION}={'true' if setting == 'on' else 'false'}"]))
    proc = subprocess.run([sys.executable, __file__, *argv, "--child", kind], env=env,
                          capture_output=True, text=True)
    if proc.returncode != 0:
        raise SystemExit(f"bench_xla_flags: the {kind}/{setting} process failed:\n"
                         + proc.stderr[-3000:])
    return json.loads(proc.stdout.strip().splitlines()[-1])


def _rel_diffs(a: dict, b: dict) -> dict:
    out = {}
    for k in a:
        x, y = np.asarray(a[k], np.float64), np.asarray(b[k], np.float64)
        out[k] = float(np.max(np.abs(x - y) / np.maximum(np.abs(x), 1e-3)))
    return dict(sorted(out.items(), key=lambda kv: -kv[1]))


def parse_args(prog: str, doc: str, argv: list[str]):
    """(args, kinds) of a side-by-side benchmark's command line (this script's and
    bench_physics.py's), or None after a one-line error on stderr. ``--child`` is the internal
    flag of one measured process (its first comma field is the kind)."""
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


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    parsed = parse_args("bench_xla_flags", __doc__, argv)
    if parsed is None:
        return 2
    args, kinds = parsed
    cfgs = {}
    for kind in kinds:
        try:
            cfgs[kind] = (config.load(args.config, [f"agent.kind={kind}", "log.mcap=false",
                                                    *args.overrides]),
                          config.load(str(REPO / "bac/configs/eval_noise.toml"),
                                      [f"agent.kind={kind}", *args.overrides]))
        except UserError as err:
            print(f"bench_xla_flags: {err}", file=sys.stderr)
            return 2
    if args.child:
        jax.config.update("jax_enable_compilation_cache", False)
        print(json.dumps(child(*cfgs[args.child], args.updates, args.repeats)))
        return 0
    result = {"device": str(jax.devices()[0]), "config": args.config, "jax": jax.__version__,
              "option": OPTION, "updates": args.updates, "repeats": args.repeats}
    for i, kind in enumerate(kinds):
        runs = {}
        for setting in ("off", "on") if i % 2 == 0 else ("on", "off"):
            runs[setting] = _run_child(argv, kind, setting)
        row = {s: {k: v for k, v in r.items() if k != "first_chunk_metrics"}
               for s, r in runs.items()}
        for key in ("init_compile_s", "chunk_compile_s", "train_compile_s",
                    "eval_sweep_compile_s", "env_steps_per_s"):
            row[f"{key}_ratio_off_over_on"] = round(runs["off"][key] / runs["on"][key], 3)
        row["first_chunk_metrics_rel_diff"] = _rel_diffs(runs["on"]["first_chunk_metrics"],
                                                         runs["off"]["first_chunk_metrics"])
        result[kind] = row
        print(f"{kind}: " + json.dumps({k: v for k, v in row.items()
                                         if k != "first_chunk_metrics_rel_diff"}), flush=True)
        if args.json is not None:
            args.json.parent.mkdir(parents=True, exist_ok=True)
            args.json.write_text(json.dumps(result, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
