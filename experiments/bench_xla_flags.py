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

import json
import os
import subprocess
import sys

import jax
from _bench import REPO, measure_program, rel_diffs, side_by_side_args  # noqa: E402

from bac.base import config  # noqa: E402
from bac.base.errors import UserError  # noqa: E402

OPTION = "xla_cpu_use_fusion_emitters"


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


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    parsed = side_by_side_args("bench_xla_flags", __doc__, argv)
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
        print(json.dumps(measure_program(*cfgs[args.child], args.updates, args.repeats)))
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
        row["first_chunk_metrics_rel_diff"] = rel_diffs(runs["on"]["first_chunk_metrics"],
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
