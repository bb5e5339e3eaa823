"""End-to-end training throughput (env-steps/s) of Bayes and DET A2C, side by side.

Times the same jitted chunk of updates the trainer runs (rollout of T steps over N vmapped envs,
returns, actor + critic Adam steps), after compilation, on whatever device JAX picks.

  python experiments/bench_train.py                  # GPU scale: paper configs, 4096 envs
  python experiments/bench_train.py --quick          # CPU: 16 envs, small actor, few updates
  python experiments/bench_train.py --num-envs 8192 --updates 20 --json out.json
  python experiments/bench_train.py --devices 1,2,4,8          # data-parallel scaling (GPUs)
  python experiments/bench_train.py --quick --simulate-cpu-devices 4 --devices 1,2,4  # CPU

Goal on one H100: >= 300,000 env-steps/s for Bayes and Bayes/DET <= 2.0.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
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
import numpy as np  # noqa: E402
from _repo_path import REPO  # noqa: E402  (repo root on sys.path)

from bac import build, config, parallel, runner  # noqa: E402
from bac.rl import a2c  # noqa: E402


def bench_one(cfg: config.Config, updates: int, repeats: int) -> dict:
    """Compile + time ``repeats`` chunks of ``updates`` updates; returns timings."""
    comp = build.build(cfg)
    trainer = a2c.make_train(cfg, comp.env, comp.actor, comp.critic)
    # The trainer's own sharded chunk: envs split over train.devices devices (0 = all).
    mesh = parallel.make_mesh(cfg.train.devices, cfg.train.num_envs)
    ts, shardings = runner.init_state(cfg, trainer, mesh)
    chunks = runner.Chunks(trainer, shardings, parallel.replicated(mesh))

    def chunk(ts):
        ts, metrics, _ = chunks(updates)(ts)
        return ts, metrics

    t = time.perf_counter()
    ts, m = chunk(ts)
    jax.block_until_ready(m)
    compile_s = time.perf_counter() - t
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        ts, m = chunk(ts)
        jax.block_until_ready(m)
        times.append(time.perf_counter() - t)
    steps = updates * cfg.steps_per_update * cfg.train.seeds
    best = min(times)
    return {"kind": cfg.agent.kind, "num_envs": cfg.train.num_envs, "devices": mesh.size,
            "rollout_steps": cfg.agent.rollout_steps, "updates_per_chunk": updates,
            "compile_s": round(compile_s, 2), "chunk_s_best": round(best, 4),
            "chunk_s_median": round(float(np.median(times)), 4),
            "env_steps_per_s": round(steps / best, 1),
            "reward_per_step": float(np.asarray(m["reward_per_step"]).mean())}


def make_cfg(args, kind: str) -> config.Config:
    base = args.config or str(REPO / "experiments" / f"paper_{kind}.toml")
    sets = [f"agent.kind={kind}", "log.mcap=false"] + list(args.set)
    if args.quick:
        sets += ["env.name=empty", "train.num_envs=16",
                 "agent.actor_channels=[4,4,4,4,4,4,4,8,8,8]"]
    if args.num_envs:
        sets.append(f"train.num_envs={args.num_envs}")
    return config.load(base, sets)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="CPU-sized problem (16 envs, small actor)")
    p.add_argument("--config", help="base TOML (default experiments/paper_<kind>.toml)")
    p.add_argument("--num-envs", type=int, help="override train.num_envs")
    p.add_argument("--updates", type=int, help="updates per timed chunk (default 10; quick 3)")
    p.add_argument("--repeats", type=int, default=3, help="timed chunks (best is reported)")
    p.add_argument("--kinds", default="bayes,det", help="comma list of agent kinds")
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
    results, scaling = {}, []
    for kind in args.kinds.split(","):
        for d in device_counts:
            cfg = make_cfg(args, kind)
            cfg = runner.replace_train(cfg, devices=d)
            r = bench_one(cfg, updates, args.repeats)
            if d == device_counts[0]:
                results[kind] = r
            scaling.append(r)
            print(f"{kind:>5} on {r['devices']} device(s): {r['env_steps_per_s']:>12,.0f} "
                  f"env-steps/s  (N={r['num_envs']}, T={r['rollout_steps']}, chunk "
                  f"{r['chunk_s_best']:.3f}s, compile {r['compile_s']:.0f}s)", flush=True)
    if len(device_counts) > 1:
        print("scaling (same N envs split over D devices; efficiency = rate / (D x rate on 1)):")
        for kind in args.kinds.split(","):
            rows = [r for r in scaling if r["kind"] == kind]
            base = next((r for r in rows if r["devices"] == 1), None)
            for r in rows:
                if base is None:  # no 1-device row to compare with
                    print(f"  {kind:>5} D={r['devices']}: {r['env_steps_per_s']:>12,.0f}")
                    continue
                eff = r["env_steps_per_s"] / (r["devices"] * base["env_steps_per_s"])
                r["efficiency"] = round(eff, 3)
                print(f"  {kind:>5} D={r['devices']}: {r['env_steps_per_s']:>12,.0f} env-steps/s"
                      f"  efficiency {eff:.2f}")
        results["scaling"] = scaling
    if "bayes" in results and "det" in results:
        ratio = results["det"]["env_steps_per_s"] / results["bayes"]["env_steps_per_s"]
        results["bayes_over_det_time_ratio"] = round(ratio, 3)
        print(f"Bayes/DET time per env-step: {ratio:.2f}x  (target <= 2.0)")
        if dev.platform == "gpu":
            ok = results["bayes"]["env_steps_per_s"] >= 3e5 and ratio <= 2.0
            print("target (>= 300k env-steps/s Bayes, ratio <= 2):", "MET" if ok else "NOT MET")
    results["device"] = f"{dev.platform} {dev.device_kind}"
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
