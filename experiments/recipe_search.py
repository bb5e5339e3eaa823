"""Search a training recipe that passes the competence gate, for both arms, by measurement.

Each recipe is a list of ``--set`` keys on top of experiments/recipe_base.toml (default.toml
until 2026-12-19; ``envs8-wide-ar4`` on it is today's default.toml). Every (recipe, arm)
trains ``--seeds`` seeds in one ``python -m bac train`` process (``train.seeds``), then
the gate (``bac.report.gate``) plays clean episodes of every seed under the greedy and the sampled
rule, and the fixed actions in the same episodes:

  python experiments/recipe_search.py run --out runs/recipes --seeds 5 --parallel 2
  python experiments/recipe_search.py gate RUN_DIR --json FILE     # one trained run
  python experiments/recipe_search.py table runs/recipes            # summary.csv / summary.md

``--updates-scale`` multiplies every recipe's updates (a toy-scale rehearsal uses 0.01).
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from bac.side_by_side import Job, run_queue  # noqa: E402  (the repo root on sys.path)

BASE = REPO / "experiments/recipe_base.toml"  # the default.toml the recipes were defined on
ANNEAL = ["agent.entropy_anneal=linear"]
WIDE = "agent.actor_channels=[8,8,8,8,8,8,8,16,16,16]"  # twice the narrow actor's channels
WIDE16 = "agent.actor_channels=[16,16,16,16,16,16,16,32,32,32]"
# name -> (--set keys, updates); steps per update = num_envs x rollout_steps (16 x 16 unless set)
RECIPES: dict[str, tuple[list[str], int]] = {
    "default": ([], 640),
    "long": ([], 2000),
    "long-anneal": (ANNEAL, 2000),
    "envs8-anneal": (["train.num_envs=8", *ANNEAL], 4000),
    "envs8-anneal-rho": (["train.num_envs=8", *ANNEAL, "agent.rho_learning_rate=1e-2"], 4000),
    "long-anneal-lr3e-4": ([*ANNEAL, "agent.learning_rate=3e-4"], 2000),
    "long-anneal-ent02": ([*ANNEAL, "agent.entropy_coef=0.02"], 2000),
    "envs8-t8-anneal": (["train.num_envs=8", "agent.rollout_steps=8", *ANNEAL], 8000),
    # CPU screen (issue 23): a larger entropy bonus, annealed, so that the policy keeps turning
    # while the critic learns where the walls are (at 0.05 the entropy fell to 0.45 by update 100)
    "envs8-ent15": (["train.num_envs=8", "agent.entropy_coef=0.15", *ANNEAL], 1500),
    "envs8-t8-ent15": (["train.num_envs=8", "agent.rollout_steps=8", "agent.entropy_coef=0.15",
                        *ANNEAL], 3000),
    # width: twice the default actor's channels (a 4-channel conv stack may be what keeps the
    # policy from seeing where the walls are)
    "envs8-wide": (["train.num_envs=8", WIDE, *ANNEAL], 800),
    # the same with more updates (1500 on CPU: the 800-update screen had one of 3 Bayes seeds
    # passing parts 2-4), and on a GPU wider still or with the larger bonus
    "envs8-wide-long": (["train.num_envs=8", WIDE, *ANNEAL], 1500),
    "envs8-wide-3k": (["train.num_envs=8", WIDE, *ANNEAL], 3000),
    "envs8-wide16": (["train.num_envs=8", WIDE16, *ANNEAL], 3000),
    "envs8-wide-ent15": (["train.num_envs=8", WIDE, "agent.entropy_coef=0.15", *ANNEAL], 3000),
    # GPU: every DET seed of envs8-wide-long had its policy entropy below 0.3 by update 188 and
    # went forward in 96-98 % of steps; a slower actor (lr 3e-4), or 8x the envs per update
    # (less noisy gradients at the same number of updates; nearly free on a GPU)
    # CPU: the same actor learning rate cut on the CPU budget of envs8-wide-long (at 1e-3 the
    # sampled policy's moving-average reward peaked near update 200-400 and then fell)
    "envs8-wide-lr3e-4": (["train.num_envs=8", WIDE, "agent.learning_rate=3e-4", *ANNEAL], 1500),
    "envs8-wide-lr3e-4-3k": (["train.num_envs=8", WIDE, "agent.learning_rate=3e-4", *ANNEAL], 3000),
    "envs64-wide-3k": (["train.num_envs=64", WIDE, *ANNEAL], 3000),
    # action repeat (env.action_repeat): each decision holds its action for 4 control steps
    # (0.4 s), so one turn decision turns 6.9 degrees instead of 1.7 and the discount's horizon
    # spans 4x the time; at 1 a wall 1 m ahead is 100 decisions away, and one step's turn
    # barely changes where the robot goes, so the advantage of turning is buried in noise
    "envs8-wide-ar4": (["train.num_envs=8", WIDE, "env.action_repeat=4", *ANNEAL], 600),
    "envs8-wide-ar4-1k": (["train.num_envs=8", WIDE, "env.action_repeat=4", *ANNEAL], 1000),
    "envs8-wide-ar4-2k": (["train.num_envs=8", WIDE, "env.action_repeat=4", *ANNEAL], 2000),
    "envs32-wide-ar4-2k": (["train.num_envs=32", WIDE, "env.action_repeat=4", *ANNEAL], 2000),
    "envs8-wide-ar8": (["train.num_envs=8", WIDE, "env.action_repeat=8", *ANNEAL], 1000),
    # what the H200 lease of 2026-12-19 ran as envs8-wide-3k and envs8-wide16: the recipes then
    # sat on default.toml, which had action repeat 4 already (results/gpu-h200-recipes/)
    "envs8-wide-ar4-3k": (["train.num_envs=8", WIDE, "env.action_repeat=4", *ANNEAL], 3000),
    "envs8-wide16-ar4": (["train.num_envs=8", WIDE16, "env.action_repeat=4", *ANNEAL], 3000),
}
ARMS = ("bayes", "det")


def steps_per_update(sets: list[str]) -> int:
    vals = dict(s.split("=", 1) for s in sets)
    return int(vals.get("train.num_envs", 16)) * int(vals.get("agent.rollout_steps", 16))


def train_cmd(recipe: str, arm: str, seeds: int, scale: float, out: Path,
              first_seed: int = 0) -> list[str]:
    sets, updates = RECIPES[recipe]
    n = max(2, round(updates * scale))
    total = n * steps_per_update(sets)
    keys = [*sets, f"agent.kind={arm}", f"train.total_env_steps={total}",
            f"train.seed={first_seed}", f"train.seeds={seeds}", "log.mcap=false",
            f"train.checkpoint_every_updates={n}",
            f"log.every_updates={max(1, min(100, n // 2))}", f"log.segment_updates={n}"]
    return [sys.executable, "-m", "bac", "train", "--quiet", "--config", str(BASE),
            "--out", str(out), *[a for k in keys for a in ("--set", k)]]


def gate_cmd(run: Path, episodes: int, max_steps: int, out: Path) -> list[str]:
    return [sys.executable, str(Path(__file__).resolve()), "gate", str(run), "--json", str(out),
            "--episodes", str(episodes), "--max-steps", str(max_steps)]


# --------------------------------------------------------------------------------------------
# gate of one trained run (all its seeds)


def evaluate_run(run: Path, episodes: int, max_steps: int) -> dict:
    import jax
    import jax.numpy as jnp

    import bac
    from bac.report import gate

    seed_dirs = sorted(run.glob("seed-*"), key=lambda d: int(d.name[5:])) or [run]
    agents = [bac.load(d) for d in seed_dirs]
    env = agents[0].make_env()
    actor = agents[0].actor

    def apply(params, obs):
        return actor.apply(params, obs, train=False)

    greedy = jax.jit(lambda params, obs: jnp.argmax(apply(params, obs)[0], axis=-1))
    rows = []
    rollout = gate.make_gate_rollout(env, apply, max_steps)
    for d, agent in zip(seed_dirs, agents, strict=True):
        row = {"seed_dir": d.name}
        for rule in gate.RULES:
            eps = gate.gate_episodes(env, apply, agent.actor_params, episodes=episodes,
                                     max_steps=max_steps, rule=rule, rollout=rollout)
            swap = gate.image_swap_change(greedy, agent.actor_params, eps.snapshots)
            r = gate.gate_row(eps, swap)
            row.update({f"{rule}_{k}": v for k, v in r.items()})
            if rule == "greedy":
                row.update(gate.passes(r))
        rows.append(row)
    fixed = {}

    def const(a, obs):  # the fixed action a (traced: one compile for all)
        p = jax.nn.one_hot(jnp.full(obs.shape[:1], a), env.num_actions)
        return p, jnp.zeros(p.shape + (env.num_actions,))

    const_rollout = gate.make_gate_rollout(env, const, max_steps)
    for a in range(env.num_actions):
        eps = gate.gate_episodes(env, const, jnp.int32(a), episodes=episodes,
                                 max_steps=max_steps, rollout=const_rollout)
        fixed[a] = {"reward": float(eps.episode_return.mean()),
                    "survival": float(eps.survived.mean())}
    best = max(fixed.values(), key=lambda f: f["reward"])
    beats = gate.beats_fixed([r["greedy_reward"] for r in rows], best["reward"])
    return {"run": str(run), "seeds": rows, "fixed": fixed, "best_fixed": best,
            "beats_fixed_greedy": beats}


# --------------------------------------------------------------------------------------------
# the summary table


def _mean(xs):
    xs = [x for x in xs if x is not None]
    return sum(xs) / len(xs) if xs else float("nan")


def summary_rows(root: Path) -> list[dict]:
    rows = []
    for f in sorted(root.glob("*.gate.json")):
        g = json.loads(f.read_text())
        name = f.name.removesuffix(".gate.json")
        recipe, arm = name.rsplit("-", 1)
        seeds = g["seeds"]
        passed = [s["uses_eyes"] and s["not_forward_clone"] and s["not_collapsed"]
                  for s in seeds]
        timing = root / f"{name}.time.json"
        wall = json.loads(timing.read_text())["train_s"] if timing.is_file() else None
        rows.append({
            "recipe": recipe, "arm": arm, "seeds": len(seeds),
            "greedy_reward": _mean([s["greedy_reward"] for s in seeds]),
            "greedy_survival": _mean([s["greedy_survival"] for s in seeds]),
            "sample_reward": _mean([s["sample_reward"] for s in seeds]),
            "sample_survival": _mean([s["sample_survival"] for s in seeds]),
            "swap_change": _mean([s["greedy_image_swap_change"] for s in seeds]),
            "forward_clone": _mean([s["greedy_forward_clone_rate"] for s in seeds]),
            "max_share": _mean([s["greedy_max_action_share"] for s in seeds]),
            "seeds_pass_2_4": sum(passed),
            "beats_fixed_p": g["beats_fixed_greedy"]["p"],
            "best_fixed": g["best_fixed"]["reward"], "train_s": wall})
    return rows


def write_table(root: Path) -> str:
    rows = summary_rows(root)
    if not rows:
        return "no gate results yet\n"
    with open(root / "summary.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    cols = list(rows[0])
    lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    for r in rows:
        lines.append("| " + " | ".join(f"{v:.3g}" if isinstance(v, float) else str(v)
                                       for v in r.values()) + " |")
    text = "\n".join(lines) + "\n"
    (root / "summary.md").write_text(text)
    return text


# --------------------------------------------------------------------------------------------


def run_search(args) -> int:
    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    # agent.rho_learning_rate is a Bayes-only key: the DET arm of such a recipe is its base's
    jobs = [(r, a) for r in args.recipes.split(",") for a in args.arms.split(",")
            if not (a == "det" and any("rho_learning_rate" in k for k in RECIPES.get(r, [[]])[0]))]
    for r, _ in jobs:
        if r not in RECIPES:
            print(f"recipe_search: unknown recipe {r!r} (known: {', '.join(RECIPES)})",
                  file=sys.stderr)
            return 2
    queue = []
    for r, a in jobs:
        name, run = f"{r}-{a}", out / f"{r}-{a}"
        script = (" ".join(map(_q, train_cmd(r, a, args.seeds, args.updates_scale, run,
                                              args.first_seed)))
                  + f" && echo {{\\\"train_s\\\": $SECONDS}} > {_q(str(out / name))}"
                  ".time.json && "
                  + " ".join(map(_q, gate_cmd(run, args.episodes, args.max_steps,
                                              out / f"{name}.gate.json"))))
        queue.append(Job(name, ["bash", "-c", script], out / f"{name}.log",
                         skip=out / f"{name}.gate.json"))
    run_queue(queue, args.parallel, cwd=REPO, say=lambda line: print(line, flush=True),
              env_defaults={"XLA_PYTHON_CLIENT_PREALLOCATE": "false"},  # runs share a GPU
              on_done=lambda job, rc: print(write_table(out), flush=True))
    print(write_table(out))
    return 0


def _q(s: str) -> str:
    import shlex

    return shlex.quote(s)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = p.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("run")
    r.add_argument("--out", type=Path, required=True)
    r.add_argument("--recipes", default=",".join(RECIPES))
    r.add_argument("--arms", default=",".join(ARMS))
    r.add_argument("--seeds", type=int, default=5)
    r.add_argument("--first-seed", type=int, default=0, help="train.seed: seeds first-seed, ...")
    r.add_argument("--parallel", type=int, default=2)
    r.add_argument("--updates-scale", type=float, default=1.0)
    r.add_argument("--episodes", type=int, default=50)
    r.add_argument("--max-steps", type=int, default=500)
    g = sub.add_parser("gate")
    g.add_argument("run", type=Path)
    g.add_argument("--json", type=Path, required=True)
    g.add_argument("--episodes", type=int, default=50)
    g.add_argument("--max-steps", type=int, default=500)
    t = sub.add_parser("table")
    t.add_argument("root", type=Path)
    args = p.parse_args(argv)
    if args.cmd == "run":
        return run_search(args)
    if args.cmd == "gate":
        res = evaluate_run(args.run, args.episodes, args.max_steps)
        args.json.write_text(json.dumps(res, indent=1) + "\n")
        return 0
    print(write_table(args.root))
    return 0


if __name__ == "__main__":
    sys.exit(main())
