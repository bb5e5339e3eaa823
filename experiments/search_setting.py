"""Pick a small setting in which the noise question is answerable, by measuring.

Trains each candidate world (Bayes and DET, the CPU-sized actor of experiments/default.toml)
for a fixed env-step budget, side by side, and rolls the three constant actions in the same
world, so one table shows whether a learned policy beats "always do the same thing" and still
acts on its input (policy entropy, collision rate):

  python experiments/search_setting.py --out runs/search --steps 200000 --parallel 4

Each training run is the project's own ``python -m bac train`` (its metrics.csv is the record).
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

CANDIDATES = {  # name -> --set keys on top of experiments/default.toml
    "room3": ['env.name="empty"', "env.size=3.0", "env.max_steps=400"],
    "room4": ['env.name="empty"', "env.size=4.0", "env.max_steps=500"],
    "circuit2": ['env.name="circuit2"', "env.max_steps=500"],
    "maze": ['env.name="maze"', "env.max_steps=500"],
    # A2C's usual guards against a policy that saturates on the -100 collision advantage:
    "circuit2-ent": ['env.name="circuit2"', "env.max_steps=500", "agent.entropy_coef=0.01",
                     "agent.normalize_advantages=true"],
    "circuit2-ent-lr": ['env.name="circuit2"', "env.max_steps=500", "agent.entropy_coef=0.01",
                        "agent.normalize_advantages=true", "agent.learning_rate=1e-3"],
    "room4-ent": ['env.name="empty"', "env.size=4.0", "env.max_steps=500",
                  "agent.entropy_coef=0.01", "agent.normalize_advantages=true"],
}


def _env_vars() -> dict:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(REPO), env.get("PYTHONPATH")) if p)
    return env


def train_cmd(name: str, kind: str, steps: int, num_envs: int, out: Path) -> list[str]:
    sets = [*CANDIDATES[name], f'agent.kind="{kind}"', f"train.total_env_steps={steps}",
            f"train.num_envs={num_envs}", "log.mcap=false",
            f"train.checkpoint_every_updates={10**6}"]
    return [sys.executable, "-m", "bac", "train", "--quiet", "--config",
            str(REPO / "experiments/search_base.toml"), "--out", str(out / f"{name}-{kind}"),
            *[a for s in sets for a in ("--set", s)]]


def constant_baselines(name: str, envs_n: int = 64, seed: int = 123) -> dict:
    """Mean first-episode reward of each constant action over ``envs_n`` random starts."""
    import jax
    import jax.numpy as jnp

    from bac import build
    from bac.base import config as config_mod

    cfg = config_mod.load(REPO / "experiments/search_base.toml", CANDIDATES[name])
    env = build.build_env(cfg)
    max_steps = dict(cfg.env.overrides).get("max_steps", 200)
    keys = jax.random.split(jax.random.PRNGKey(seed), envs_n)
    out = {}
    for action in range(env.num_actions):
        @jax.jit
        def episode(key, a=action):
            state, _ = env.reset(key)

            def body(carry, _):
                state, total, alive = carry
                state, _, r, done, _ = env.step(state, jnp.int32(a))
                return (state, total + r * alive, alive * (1.0 - done)), None

            (_, total, _), _ = jax.lax.scan(body, (state, 0.0, 1.0), None, max_steps)
            return total

        out[str(action)] = float(jnp.mean(jax.vmap(episode)(keys)))
    return out


def last_row(path: Path) -> dict:
    with open(path) as f:
        rows = list(csv.DictReader(f))
    return {k: float(v) for k, v in rows[-1].items() if v not in ("", None)} if rows else {}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--candidates", default=",".join(CANDIDATES))
    p.add_argument("--kinds", default="bayes,det")
    p.add_argument("--steps", type=int, default=200_000)
    p.add_argument("--num-envs", type=int, default=16)
    p.add_argument("--parallel", type=int, default=4)
    args = p.parse_args()
    names = args.candidates.split(",")
    args.out.mkdir(parents=True, exist_ok=True)
    jobs = [(n, k) for n in names for k in args.kinds.split(",")]
    running, results, t0 = [], {}, time.monotonic()
    for n in names:  # first: cheap, and needed even if the trainings run out of time
        results[f"{n}-constant"] = constant_baselines(n)
        print(n, "constant", results[f"{n}-constant"], flush=True)
    while jobs or running:
        while jobs and len(running) < args.parallel:
            n, k = jobs.pop(0)
            log = open(args.out / f"{n}-{k}.log", "w")  # noqa: SIM115 - closed on exit
            running.append((n, k, log, time.monotonic(), subprocess.Popen(
                train_cmd(n, k, args.steps, args.num_envs, args.out), stdout=log,
                stderr=subprocess.STDOUT, env=_env_vars(), cwd=REPO)))
        for item in list(running):
            n, k, log, ts, proc = item
            if proc.poll() is not None:
                log.close()
                running.remove(item)
                metrics = args.out / f"{n}-{k}" / "metrics.csv"
                row = last_row(metrics) if metrics.is_file() else {}
                results[f"{n}-{k}"] = {"rc": proc.returncode, "wall_s": time.monotonic() - ts,
                                       **{m: row.get(m) for m in (
                                           "moving_average_reward", "entropy", "collision_rate",
                                           "episode_reward_mean", "steps_per_second")}}
                print(n, k, json.dumps(results[f"{n}-{k}"]), flush=True)
        time.sleep(1)
    results["wall_s"] = time.monotonic() - t0
    (args.out / "summary.json").write_text(json.dumps(results, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
