"""Several training seeds in one program: ``train.seeds_loop`` "vmap" vs "map", side by side.

  python experiments/bench_seeds.py --seeds 5 --json experiments/results/benchmarks/cpu/seeds.json

For each kind, three trainers of ``--config`` (experiments/default.toml unless given): one seed,
and ``--seeds`` seeds with the seeds vmapped and mapped (``bac.program.seeds_loop``). Each is the
trainer's own chunk (``_bench.Bench``); after every trainer has compiled and run once, the
timed chunks go round them in turn, so a load that comes and goes touches all alike. The rate is
the env-steps of all seeds per second (best chunk); ``map_over_vmap`` > 1 means mapping is
faster, ``*_over_one_seed`` compares the total rate with a single seed's.
"""

from __future__ import annotations

import json
import sys

import jax
import numpy as np
from _bench import Bench, side_by_side_args  # noqa: E402  (repo root on sys.path)

from bac.base import config  # noqa: E402
from bac.base.errors import UserError  # noqa: E402


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    seeds = 5
    if "--seeds" in argv:  # this script's own option; the rest is bench_xla_flags' parser
        i = argv.index("--seeds")
        try:
            seeds = int(argv[i + 1])
        except (IndexError, ValueError):
            print("bench_seeds: --seeds needs an integer >= 2", file=sys.stderr)
            return 2
        argv = argv[:i] + argv[i + 2:]
    if seeds < 2:
        print("bench_seeds: --seeds needs an integer >= 2", file=sys.stderr)
        return 2
    parsed = side_by_side_args("bench_seeds", __doc__, argv)
    if parsed is None:
        return 2
    args, kinds = parsed
    settings = [("one_seed", 1, "vmap"), ("vmap", seeds, "vmap"), ("map", seeds, "map")]
    benches = {}
    try:
        for kind in kinds:
            for name, n, loop in settings:
                cfg = config.load(args.config, [*args.overrides, f"agent.kind={kind}",
                                                "log.mcap=false", f"train.seeds={n}",
                                                f"train.seeds_loop={loop}"])
                b = Bench(cfg, args.updates)
                b.time_chunk()
                benches[(kind, name)] = b
                print(f"{kind:>5} {name:>8}: compiled in {b.compile_s:.1f} s", flush=True)
    except UserError as e:
        print(f"bench_seeds: {e}", file=sys.stderr)
        return 2
    for _ in range(args.repeats - 1):
        for b in benches.values():
            b.time_chunk()
    out = {"config": str(args.config), "seeds": seeds, "updates_per_chunk": args.updates,
           "chunks_timed": args.repeats, "device": str(jax.devices()[0]), "kinds": {}}
    for kind in kinds:
        rows = {name: benches[(kind, name)].result() for name, _, _ in settings}
        rate = {name: r["env_steps_per_s"] for name, r in rows.items()}
        # the last chunk's actor loss of every seed: map and vmap train the same seeds
        last_loss = {name: np.asarray(benches[(kind, name)].metrics["actor_loss"])
                     for name in rate}
        out["kinds"][kind] = {
            "env_steps_per_s": rate,
            "compile_s": {name: r["compile_s"] for name, r in rows.items()},
            "map_over_vmap": round(rate["map"] / rate["vmap"], 3),
            "vmap_over_one_seed": round(rate["vmap"] / rate["one_seed"], 3),
            "map_over_one_seed": round(rate["map"] / rate["one_seed"], 3),
            "actor_loss_max_abs_diff_map_vs_vmap": float(
                np.max(np.abs(last_loss["map"] - last_loss["vmap"]))),
        }
        k = out["kinds"][kind]
        print(f"{kind}: env-steps/s one seed {rate['one_seed']:.0f}, {seeds} seeds vmapped "
              f"{rate['vmap']:.0f}, mapped {rate['map']:.0f}; map/vmap {k['map_over_vmap']:.2f}x"
              f" (actor losses differ by {k['actor_loss_max_abs_diff_map_vs_vmap']:.1e})",
              flush=True)
    if args.json is not None:
        args.json.write_text(json.dumps(out, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
