"""env.physics "mjx" vs "kinematic": compile seconds and training speed, side by side.

  python experiments/bench_physics.py --json experiments/results/benchmarks/cpu/physics.json

``env.physics = "kinematic"`` replaces ``mjx.step`` by the base's free-space motion in closed
form (``envs/config.py``; tested against MuJoCo's CPU ``mj_step`` and against the mjx physics
over whole episodes in ``tests/test_envs.py``). This measures what it changes on
``experiments/default.toml`` (both kinds unless ``--kinds``), persistent cache off, with the
measurements of ``bench_xla_flags.child`` (the trainer's ``init`` and chunk compiled as
``bac train`` compiles them, the eval sweep of eval_noise.toml, env-steps/s of the best of
``--repeats`` chunks, and the first chunk's metrics). One process per (kind, physics), in the
order mjx, kinematic for the first kind and kinematic, mjx for the next, so a load change or a
first-process effect touches both alike. Ratios are kinematic / mjx.
"""

from __future__ import annotations

import json
import subprocess
import sys

import jax
from _bench import REPO, measure_program, rel_diffs, side_by_side_args  # noqa: E402

from bac.base import config  # noqa: E402
from bac.base.errors import UserError  # noqa: E402

PHYSICS = ("mjx", "kinematic")


def _run_child(argv: list[str], kind: str, physics: str) -> dict:
    proc = subprocess.run([sys.executable, __file__, *argv, "--child", f"{kind},{physics}"],
                          capture_output=True, text=True)
    if proc.returncode != 0:
        raise SystemExit(f"bench_physics: the {kind}/{physics} process failed:\n"
                         + proc.stderr[-3000:])
    return json.loads(proc.stdout.strip().splitlines()[-1])


def _configs(path: str, kind: str, physics: str, overrides: list[str]):
    sets = [f"agent.kind={kind}", f"env.physics={physics}", *overrides]
    return (config.load(path, [*sets, "log.mcap=false"]),
            config.load(str(REPO / "bac/configs/eval_noise.toml"), sets))


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    parsed = side_by_side_args("bench_physics", __doc__, argv)
    if parsed is None:
        return 2
    args, kinds = parsed
    try:
        for kind in kinds:
            _configs(args.config, kind, "kinematic", args.overrides)
    except UserError as err:
        print(f"bench_physics: {err}", file=sys.stderr)
        return 2
    if args.child:
        kind, physics = args.child.split(",")
        jax.config.update("jax_enable_compilation_cache", False)
        cfg, eval_cfg = _configs(args.config, kind, physics, args.overrides)
        print(json.dumps(measure_program(cfg, eval_cfg, args.updates, args.repeats)))
        return 0
    result = {"device": str(jax.devices()[0]), "config": args.config, "jax": jax.__version__,
              "updates": args.updates, "repeats": args.repeats}
    for i, kind in enumerate(kinds):
        runs = {}
        for physics in PHYSICS if i % 2 == 0 else PHYSICS[::-1]:
            runs[physics] = _run_child(argv, kind, physics)
            print(f"{kind} {physics}: " + json.dumps(
                {k: v for k, v in runs[physics].items() if k != "first_chunk_metrics"}),
                flush=True)
        m, k = runs["mjx"], runs["kinematic"]
        result[kind] = {
            "mjx": m, "kinematic": k,
            "ratios_kinematic_over_mjx": {
                name: round(k[name] / m[name], 3)
                for name in ("init_compile_s", "chunk_compile_s", "train_compile_s",
                             "eval_sweep_compile_s", "train_trace_lower_s",
                             "eval_sweep_trace_lower_s", "env_steps_per_s")},
            "first_chunk_max_rel_diff": rel_diffs(m["first_chunk_metrics"],
                                                   k["first_chunk_metrics"]),
        }
        print(f"{kind}: kinematic / mjx = {result[kind]['ratios_kinematic_over_mjx']}",
              flush=True)
        if args.json is not None:
            args.json.write_text(json.dumps(result, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
