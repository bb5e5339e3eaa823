"""End-to-end training throughput (env-steps/s) of Bayes and DET A2C, side by side.

Times the same jitted chunk of updates the trainer runs (rollout of T steps over N vmapped envs,
returns, actor + critic Adam steps), after compilation, on whatever device JAX picks.

  python experiments/bench_train.py                  # GPU scale: paper configs, 4096 envs
  python experiments/bench_train.py --quick          # CPU: 16 envs, small actor, few updates
  python experiments/bench_train.py --num-envs 8192 --updates 20 --json out.json
  python experiments/bench_train.py --devices 1,2,4,8          # data-parallel scaling (GPUs)
  python experiments/bench_train.py --quick --simulate-cpu-devices 4 --devices 1,2,4  # CPU
  python experiments/bench_train.py --compute-dtypes float32,bfloat16   # agent.compute_dtype

Every configuration (kind x compute dtype x device count) is compiled and timed once, then the
remaining timed chunks go round the configurations in turn, so a load that comes and goes on a
shared machine touches all of them alike; ratios (Bayes/DET, bfloat16/float32) are of the best
chunks measured side by side. ``--json`` is rewritten after every measurement, so a run cut short
by a time cap keeps what it measured.

Goal on one H100: >= 300,000 env-steps/s for Bayes and Bayes/DET <= 2.0.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path


def _simulated_cpu_devices(argv: list[str]) -> None:
    """--simulate-cpu-devices N must take effect before JAX starts (XLA reads it once)."""
    if "--simulate-cpu-devices" in argv:
        n = argv[argv.index("--simulate-cpu-devices") + 1]
        os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "")
                                   + f" --xla_force_host_platform_device_count={n}")
        os.environ["JAX_PLATFORMS"] = "cpu"


_simulated_cpu_devices(sys.argv)

import jax  # noqa: E402
from _bench import REPO, Bench  # noqa: E402  (repo root on sys.path)

from bac.base import config  # noqa: E402


def make_cfg(args, kind: str, dtype: str | None = None) -> config.Config:
    base = args.config or str(REPO / "experiments" / f"paper_{kind}.toml")
    sets = [f"agent.kind={kind}", "log.mcap=false"] + list(args.set)
    if dtype is not None:
        sets.append(f"agent.compute_dtype={dtype}")
    if args.quick:
        sets += ["env.name=empty", "train.num_envs=16",
                 "agent.actor_channels=[4,4,4,4,4,4,4,8,8,8]"]
    if args.num_envs:
        sets.append(f"train.num_envs={args.num_envs}")
    return config.load(base, sets)


def _line(r: dict) -> str:
    return (f"{r['kind']:>5} {r['compute_dtype']:>8} on {r['devices']} device(s): "
            f"{r['env_steps_per_s']:>12,.0f} env-steps/s  (N={r['num_envs']}, "
            f"T={r['rollout_steps']}, chunk {r['chunk_s_best']:.3f}s best of "
            f"{r['chunks_timed']}, compile {r['compile_s']:.0f}s)")


def summarise(rows: list[dict], kinds: list[str], dtypes: list[str],
              device_counts: list[int]) -> dict:
    """The JSON results: rows, per-kind headline (first dtype, first device count), ratios."""
    d0 = device_counts[0]
    first = {(r["kind"], r["compute_dtype"]): r for r in rows if r["devices_arg"] == d0}
    results = {k: first[(k, dtypes[0])] for k in kinds if (k, dtypes[0]) in first}
    results["by_dtype"] = {f"{k}/{dt}": r for (k, dt), r in first.items()}
    ratios = {}
    for dt in dtypes:
        b, d = first.get(("bayes", dt)), first.get(("det", dt))
        if b and d:
            ratios[f"bayes_over_det_time/{dt}"] = round(
                d["env_steps_per_s"] / b["env_steps_per_s"], 3)
    for k in kinds:
        for dt in dtypes[1:]:
            a, b = first.get((k, dtypes[0])), first.get((k, dt))
            if a and b:  # > 1: the dtype is faster
                ratios[f"{k}_speedup/{dt}_vs_{dtypes[0]}"] = round(
                    b["env_steps_per_s"] / a["env_steps_per_s"], 3)
    results["ratios"] = ratios
    if f"bayes_over_det_time/{dtypes[0]}" in ratios:
        results["bayes_over_det_time_ratio"] = ratios[f"bayes_over_det_time/{dtypes[0]}"]
    if len(device_counts) > 1:
        results["scaling"] = rows
    return results


def print_summary(results: dict, rows: list[dict], kinds, dtypes, device_counts, platform):
    """Scaling efficiencies (several device counts), the ratios and the throughput target."""
    if len(device_counts) > 1:
        print("scaling (same N envs split over D devices; efficiency = rate / (D x rate on 1)):")
        for k in kinds:
            for dt in dtypes:
                sel = [r for r in rows if r["kind"] == k and r["compute_dtype"] == dt]
                base = next((r for r in sel if r["devices"] == 1), None)
                for r in sel:
                    if base is None:  # no 1-device row to compare with
                        print(f"  {k:>5} {dt:>8} D={r['devices']}: {r['env_steps_per_s']:>12,.0f}")
                        continue
                    eff = r["env_steps_per_s"] / (r["devices"] * base["env_steps_per_s"])
                    r["efficiency"] = round(eff, 3)
                    print(f"  {k:>5} {dt:>8} D={r['devices']}: {r['env_steps_per_s']:>12,.0f} "
                          f"env-steps/s  efficiency {eff:.2f}")
    for name, v in results["ratios"].items():
        what = ("Bayes/DET time per env-step" if name.startswith("bayes_over_det")
                else "speed-up (env-steps/s ratio)")
        print(f"{name}: {v:.2f}x  ({what})")
    for dt in dtypes:
        ratio = results["ratios"].get(f"bayes_over_det_time/{dt}")
        if ratio is None:
            continue
        print(f"Bayes/DET time per env-step ({dt}): {ratio:.2f}x  (target <= 2.0)")
        if platform == "gpu":
            rate = results["by_dtype"][f"bayes/{dt}"]["env_steps_per_s"]
            ok = rate >= 3e5 and ratio <= 2.0
            print(f"target ({dt}: >= 300k env-steps/s Bayes, ratio <= 2):",
                  "MET" if ok else "NOT MET")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="CPU-sized problem (16 envs, small actor)")
    p.add_argument("--config", help="base TOML (default experiments/paper_<kind>.toml)")
    p.add_argument("--num-envs", type=int, help="override train.num_envs")
    p.add_argument("--updates", type=int, help="updates per timed chunk (default 10; quick 3)")
    p.add_argument("--repeats", type=int, default=3, help="timed chunks (best is reported)")
    p.add_argument("--kinds", default="bayes,det", help="comma list of agent kinds")
    p.add_argument("--compute-dtypes", default="", metavar="LIST",
                   help="comma list of agent.compute_dtype values measured side by side, e.g. "
                   "float32,bfloat16 (default: the config's own)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="extra config override (repeatable)")
    p.add_argument("--json", help="also write the results to this JSON file")
    p.add_argument("--devices", default="0",
                   help="comma list of device counts to shard the envs over (0 = all)")
    p.add_argument("--simulate-cpu-devices", type=int, default=0, metavar="N",
                   help="run on N simulated CPU devices (scaling check without GPUs)")
    args = p.parse_args(argv)
    updates = args.updates or (3 if args.quick else 10)
    dev = jax.devices()[0]
    print(f"device: {dev.platform} {dev.device_kind}  jax {jax.__version__}", flush=True)
    device_counts = [int(d) for d in args.devices.split(",")]
    kinds = args.kinds.split(",")
    dtypes = [d for d in args.compute_dtypes.split(",") if d] or [None]
    benches = []
    rows: list[dict] = []

    def record() -> dict:
        rows[:] = [dict(b.result(), devices_arg=d) for b, d in benches]
        dts = list(dict.fromkeys(r["compute_dtype"] for r in rows))  # in the order measured
        results = summarise(rows, kinds, dts, device_counts)
        results["device"] = f"{dev.platform} {dev.device_kind}"
        if args.json:  # after every measurement: a run cut short keeps what it measured
            Path(args.json).write_text(json.dumps(results, indent=1))
        return results

    for kind in kinds:  # compile each configuration and time its first chunk
        for dt in dtypes:
            for d in device_counts:
                cfg = config.with_train(make_cfg(args, kind, dt), devices=d)
                b = Bench(cfg, updates)
                b.time_chunk()
                benches.append((b, d))
                print(_line(b.result()), flush=True)
                record()
    for _ in range(args.repeats - 1):  # the other chunks, round the configurations in turn
        for b, _d in benches:
            b.time_chunk()
        record()
    results = record()
    if args.repeats > 1:
        print(f"best of {args.repeats} chunks each, taken in turn:")
        for r in rows:
            print("  " + _line(r))
    dts = list(dict.fromkeys(r["compute_dtype"] for r in rows))
    print_summary(results, rows, kinds, dts, device_counts, dev.platform)
    return 0


if __name__ == "__main__":
    sys.exit(main())
