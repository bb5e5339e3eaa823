"""The paper-scale reproduction in resumable stages (see experiments/results/paper/COMMANDS.md).

  python experiments/reproduce.py STAGE OUTDIR [--scale gpu|cpu] [--budget-s S] [--pack DIR]

Stages, in order (``all`` runs each unfinished one in turn; ``status`` only prints):
  train-bayes          paper loss, authors' actor layout, circuit 2, S seeds in one program
  train-bayes-authors  the same with the authors' loss (``agent.loss = "authors"``)
  train-det            the deterministic A2C baseline (the same stabilisers as Bayes)
  train-det-literal    the authors' literal DET (no entropy bonus, raw advantages)
  train-all            the training stages side by side, one process each (one GPU)
  eval                 eval-noise on every seed: Bayes vs DET, then the extra arms alone
  report               results/, learning curves, the card and the wall times, in OUTDIR/report

Every stage is idempotent and resumable: a training stage continues its run with the project's
own ``bac train --resume`` and stops cleanly (SIGTERM, checkpoint saved) when ``--budget-s`` is
spent, so one device call of a few minutes always makes progress; it writes
``OUTDIR/<stage>/progress.json`` and ``OUTDIR/progress.json`` says what to run next. With
``--pack DIR`` each stage packs what must come back from the device (configs, metrics, the latest
checkpoint of each seed, results) into ``DIR/<stage>.tar.gz``.
"""

from __future__ import annotations

import argparse
import json
import signal
import subprocess
import sys
import tarfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

TRAIN_STAGES = ("train-bayes", "train-bayes-authors", "train-det", "train-det-literal")
STAGES = (*TRAIN_STAGES, "eval", "report")

# The GPU scales train the recipe that passes the competence gate on the CPU
# (experiments/default.toml: entropy bonus annealed to 0, standardised advantages; see
# experiments/results/recipe-search/) with the paper's networks and env, both arms alike, plus the
# authors' literal DET (no entropy bonus, raw advantages) as a named extra arm. The posterior and
# the policy need updates, not only samples (issue 23), so a seed gets many updates of few envs:
# 5 seeds x 64 envs x 3000 updates of 16 steps (3.1M env-steps per seed). Sized for one 10-minute
# call of four arms side by side; the first call's measured rates (progress.json) say more.
STABILISERS = ["agent.entropy_coef=0.05", "agent.entropy_anneal=\"linear\"",
               "agent.normalize_advantages=true"]
# The paper's sweep, stated once (both GPU scales use it; the CPU default's levels differ).
PAPER_EVAL_LEVELS = ['eval.noise_space="metres"',
                     "eval.gaussian_sigmas=[0.0,1e-4,1e-3,0.1,0.3,0.5,1.0,2.0,4.0]",
                     "eval.fgsm_epsilons=[1e-4,1e-3,0.01,0.05,0.1,0.2]",
                     "eval.pgd_epsilons=[0.01,0.05,0.1,0.2]", "eval.pgd_steps=5"]
SCALES = {
    "gpu": {
        "seeds": 5, "num_envs": 64, "steps_per_seed": 3_072_000,  # 3000 updates of 64 x 16
        "checkpoint_every_updates": 250, "log_every_updates": 50, "budget_s": 480,
        "train_sets": ["agent.actor_microbatches=1"],
        "eval_sets": ["eval.episodes=100", "eval.max_steps=1000", "eval.seeds=5",
                      *PAPER_EVAL_LEVELS],
    },
    # What fits one 10-minute device call when the lease is short: 3 seeds, a third of the
    # updates, 50 episodes per level (the same eval levels as "gpu").
    "gpu-short": {
        "seeds": 3, "num_envs": 64, "steps_per_seed": 1_024_000,  # 1000 updates of 64 x 16
        "checkpoint_every_updates": 250, "log_every_updates": 50, "budget_s": 300,
        "train_sets": ["agent.actor_microbatches=1"],
        "eval_sets": ["eval.episodes=50", "eval.max_steps=1000", "eval.seeds=5",
                      *PAPER_EVAL_LEVELS],
    },
    # CPU: the same stages at toy size, to prove the stages, the resume and the report.
    "cpu": {
        "seeds": 2, "num_envs": 4, "steps_per_seed": 4 * 16 * 6,  # 6 updates
        "checkpoint_every_updates": 2, "log_every_updates": 2, "budget_s": 600,
        "train_sets": ["agent.actor_microbatches=1", "env.max_steps=60",
                       "agent.actor_channels=[4,4,4,4,4,4,4,8,8,8]", "log.mcap=false"],
        "eval_sets": ["eval.episodes=4", "eval.max_steps=40", "eval.seeds=1",
                      "eval.gaussian_sigmas=[0.0,0.5]", "eval.fgsm_epsilons=[0.1]",
                      "eval.pgd_epsilons=[0.1]", "eval.pgd_steps=2"],
    },
}

ARMS = {  # stage -> (config file, extra --set keys)
    "train-bayes": ("experiments/paper_bayes.toml", STABILISERS),
    "train-bayes-authors": ("experiments/paper_bayes.toml",
                            [*STABILISERS, 'agent.loss="authors"']),
    "train-det": ("experiments/paper_det.toml", STABILISERS),
    "train-det-literal": ("experiments/paper_det_literal.toml", []),
}

EVALS = {  # eval sub-run -> the eval-noise flags (run stages; "--set": extra eval keys)
    "eval-main": {"--bayes": "train-bayes", "--det": "train-det"},
    "eval-authors": {"--bayes": "train-bayes-authors"},
    "eval-literal": {"--det": "train-det-literal"},  # the authors' literal DET alone
    # the same agents with the authors' test-time override (the default follows the paper:
    # argmax only); Gaussian levels only, to keep the stage short
    "eval-override": {"--bayes": "train-bayes", "--det": "train-det",
                      "--set": ["eval.uncertainty_override=true", "eval.fgsm_epsilons=[]",
                                "eval.pgd_epsilons=[]"]},
}


def _python() -> list[str]:
    return [sys.executable]


def _env() -> dict:
    from bac.side_by_side import child_env

    return child_env(defaults={"PYTHONUNBUFFERED": "1"})


def _write_json(path: Path, obj: dict) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(obj, indent=2) + "\n")
    tmp.replace(path)


def _read_json(path: Path) -> dict:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return {}


def _set_aside(path: Path) -> Path:
    """Move an unusable partial directory out of the way (never delete what was written)."""
    for i in range(1, 1000):
        dest = path.with_name(f"{path.name}.partial-{i}")
        if not dest.exists():
            path.rename(dest)
            return dest
    raise RuntimeError(f"{path}: too many partial copies")


# --------------------------------------------------------------------------------------------
# training stages


def train_command(stage: str, run: Path, scale: dict) -> list[str]:
    """The ``bac train`` command of a stage: a fresh start, or ``--resume`` of its run."""
    base = [*_python(), "-m", "bac", "train", "--quiet"]
    if (run / "config.toml").is_file():  # a larger steps budget extends the run
        return [*base, "--resume", str(run), "--set",
                f"train.total_env_steps={scale['steps_per_seed']}"]
    cfg_file, extra = ARMS[stage]
    sets = [f"train.seeds={scale['seeds']}", f"train.num_envs={scale['num_envs']}",
            f"train.total_env_steps={scale['steps_per_seed']}",
            f"train.checkpoint_every_updates={scale['checkpoint_every_updates']}",
            f"log.every_updates={scale['log_every_updates']}", *scale["train_sets"], *extra]
    return [*base, "--config", str(REPO / cfg_file), "--out", str(run),
            *[a for s in sets for a in ("--set", s)]]


def train_progress(run: Path) -> dict:
    """Updates done (common checkpoint of every seed) and in total, from the run directory."""
    from bac.base import config as config_mod
    from bac.io import checkpoint, rundir

    if not (run / "config.toml").is_file():
        return {"updates_done": 0, "updates_total": None, "done": False}
    cfg = config_mod.load(run / "config.toml")
    steps = [set(checkpoint.list_steps(d / "checkpoints")) for d in rundir.seed_dirs(cfg, run)]
    common = set.intersection(*steps) if steps else set()
    done = max(common) if common else 0
    return {"updates_done": done, "updates_total": cfg.num_updates,
            "env_steps_per_seed_done": done * cfg.steps_per_update,
            "env_steps_per_seed_total": cfg.train.total_env_steps,
            "seeds": cfg.train.seeds, "num_envs": cfg.train.num_envs,
            "done": done >= cfg.num_updates}


def _finished(run: Path, scale: dict) -> bool:
    p = train_progress(run)
    return p["done"] and p["env_steps_per_seed_total"] >= scale["steps_per_seed"]


def _run_with_budget(cmd: list[str], budget_s: float, log: Path) -> tuple[int, float]:
    """Run ``cmd``; after ``budget_s`` send SIGTERM (the trainer saves and stops cleanly)."""
    t0 = time.monotonic()
    with open(log, "a") as f:
        f.write(f"\n$ {' '.join(cmd)}\n")
        f.flush()
        proc = subprocess.Popen(cmd, stdout=f, stderr=subprocess.STDOUT, env=_env(),
                                cwd=REPO)
        try:
            rc = proc.wait(timeout=max(budget_s, 1))
        except subprocess.TimeoutExpired:
            proc.send_signal(signal.SIGTERM)
            try:
                rc = proc.wait(timeout=300)  # finishes its chunk, then saves
            except subprocess.TimeoutExpired:
                proc.kill()
                rc = proc.wait()
    return rc, time.monotonic() - t0


def _start_train(stage: str, out: Path, scale: dict) -> list[str]:
    """The command of one training call (a partial run without checkpoint is set aside)."""
    run = out / stage
    if run.is_dir() and (run / "config.toml").is_file() and not train_progress(run)["updates_done"]:
        _set_aside(run)  # stopped before its first checkpoint: start again
    elif run.is_dir() and not (run / "config.toml").is_file() and any(run.iterdir()):
        _set_aside(run)
    run.parent.mkdir(parents=True, exist_ok=True)
    return train_command(stage, run, scale)


def train_stage(stage: str, out: Path, scale: dict, budget_s: float) -> dict:
    run = out / stage
    if _finished(run, scale):
        return _record(out, stage, train_progress(run), None)
    cmd = _start_train(stage, out, scale)
    rc, wall = _run_with_budget(cmd, budget_s, out / f"{stage}.log")
    return _record(out, stage, train_progress(run), {"cmd": cmd, "rc": rc, "wall_s": wall})


def train_all(out: Path, scale: dict, budget_s: float) -> list[dict]:
    """The three arms at once, one process each (their compiles overlap the others' GPU work)."""
    from bac import side_by_side

    todo = [s for s in TRAIN_STAGES if not _finished(out / s, scale)]
    cmds = {stage: _start_train(stage, out, scale) for stage in todo}
    share = f"{0.9 / max(len(todo), 1):.2f}"  # of the GPU's memory, each
    ran = side_by_side.run_all(
        cmds, {stage: out / f"{stage}.log" for stage in todo},
        env={"XLA_PYTHON_CLIENT_MEM_FRACTION": share, "PYTHONUNBUFFERED": "1"},
        deadline_s=budget_s, cwd=REPO)
    return [_record(out, stage, train_progress(out / stage),
                    {"cmd": cmds[stage], "rc": ran.status[stage], "wall_s": ran.wall_s[stage]})
            for stage in todo]


# --------------------------------------------------------------------------------------------
# eval and report


def eval_stage(out: Path, scale: dict, budget_s: float) -> dict:
    missing = [s for s in TRAIN_STAGES if not train_progress(out / s)["done"]]
    if missing:
        return _record(out, "eval", {"done": False, "waiting_for": missing}, None)
    calls = []
    for name, flags in EVALS.items():
        dest = out / "eval" / name
        if (dest / "results.md").is_file():
            continue
        if dest.exists():
            _set_aside(dest)  # an interrupted sweep: eval-noise refuses a non-empty --out
        cmd = [*_python(), "-m", "bac", "eval-noise", "--quiet", "--out", str(dest)]
        for flag, stage in flags.items():
            if flag != "--set":
                cmd += [flag, str(out / stage)]
        for s in [*scale["eval_sets"], *flags.get("--set", [])]:
            cmd += ["--set", s]
        dest.parent.mkdir(parents=True, exist_ok=True)
        rc, wall = _run_with_budget(cmd, budget_s, out / "eval.log")
        calls.append({"cmd": cmd, "rc": rc, "wall_s": wall})
    done = all((out / "eval" / n / "results.md").is_file() for n in EVALS)
    rec = {"done": done, "sweeps_done": [n for n in EVALS
                                         if (out / "eval" / n / "results.md").is_file()]}
    return _record(out, "eval", rec, {"calls": calls} if calls else None)


def report_stage(out: Path) -> dict:
    from bac.report import reproduction

    if not _read_json(out / "eval" / "progress.json").get("done"):
        return _record(out, "report", {"done": False, "waiting_for": ["eval"]}, None)
    t0 = time.monotonic()
    reproduction.write(out, out / "report", TRAIN_STAGES, EVALS)
    return _record(out, "report", {"done": True},
                   {"wall_s": time.monotonic() - t0, "rc": 0})


# --------------------------------------------------------------------------------------------
# bookkeeping


def _record(out: Path, stage: str, state: dict, call: dict | None) -> dict:
    """Update ``OUTDIR/<stage>/progress.json`` and the summary ``OUTDIR/progress.json``."""
    path = out / stage / "progress.json"
    prog = _read_json(path)
    calls = prog.get("calls", [])
    if call is not None:
        calls.append({"at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), **call})
    prog = {"stage": stage, **state, "calls": calls,
            "wall_s_total": round(sum(c.get("wall_s", 0.0) for c in calls), 1)}
    _write_json(path, prog)
    _summary(out)
    return prog


def _summary(out: Path) -> None:
    stages = {s: _read_json(out / s / "progress.json") for s in STAGES}
    nxt = next((s for s in STAGES if not stages[s].get("done")), None)
    _write_json(out / "progress.json", {
        "stages": {s: {k: v for k, v in p.items() if k != "calls"} for s, p in stages.items()},
        "next_stage": nxt,
        "next_command": None if nxt is None else
        f"bash experiments/reproduce.sh {nxt} {out}"})


def pack(out: Path, stage: str, dest: Path) -> Path:
    """What must come back from the device, in one archive: configs, metrics, progress, the
    latest checkpoint of each seed, logs and results (no MCAP: it can be regenerated)."""
    from bac.io import checkpoint

    dest.mkdir(parents=True, exist_ok=True)
    archive = dest / f"{stage}.tar.gz"
    root = out / stage
    with tarfile.open(archive, "w:gz") as tar:
        for name in ("progress.json", f"{stage}.log"):
            if (out / name).is_file():
                tar.add(out / name, arcname=name)
        if not root.is_dir():
            return archive
        for path in sorted(root.rglob("*")):
            if not path.is_file() or path.suffix == ".mcap" or ".partial-" in str(path):
                continue
            if path.parent.name == "checkpoints":
                steps = checkpoint.list_steps(path.parent)
                if not steps or f"{steps[-1]:08d}" not in path.name:
                    continue
            tar.add(path, arcname=str(path.relative_to(out)))
    return archive


def write_card(out: Path) -> None:
    """The card (``nvidia-smi`` name) and the JAX version and devices, once per call."""
    try:
        gpu = subprocess.run(["nvidia-smi", "--query-gpu=name,memory.total,driver_version",
                              "--format=csv,noheader"], capture_output=True, text=True,
                             timeout=30).stdout.strip() or "no GPU"
    except (OSError, subprocess.SubprocessError):
        gpu = "no GPU (nvidia-smi unavailable)"
    jax_line = subprocess.run([*_python(), "-c", "import jax; print(jax.__version__, "
                               "jax.devices())"], capture_output=True, text=True, env=_env(),
                              timeout=120).stdout.strip()
    with open(out / "card.txt", "a") as f:
        f.write(f"{time.strftime('%Y-%m-%dT%H:%M:%SZ', time.gmtime())} {gpu}; jax {jax_line}\n")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="reproduce", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("stage", choices=[*STAGES, "train-all", "all", "status"])
    p.add_argument("outdir", type=Path)
    p.add_argument("--scale", choices=sorted(SCALES), default="gpu")
    p.add_argument("--budget-s", type=float, default=None,
                   help="wall seconds this call may train or evaluate (default per scale)")
    p.add_argument("--pack", type=Path, default=None, metavar="DIR",
                   help="write DIR/<stage>.tar.gz with what must come back")
    args = p.parse_args(argv)
    scale = SCALES[args.scale]
    budget = args.budget_s if args.budget_s is not None else scale["budget_s"]
    out = args.outdir.resolve()
    out.mkdir(parents=True, exist_ok=True)
    t_end = time.monotonic() + budget
    stages = {"all": STAGES, "train-all": TRAIN_STAGES}.get(args.stage, (args.stage,))
    if args.stage == "status":
        _summary(out)
        print((out / "progress.json").read_text())
        return 0
    write_card(out)
    if args.stage == "train-all":
        train_all(out, scale, budget)
    else:
        for stage in stages:
            left = t_end - time.monotonic()
            if left <= 5:
                break
            if stage in TRAIN_STAGES:
                train_stage(stage, out, scale, left)
            elif stage == "eval":
                eval_stage(out, scale, left)
            else:
                report_stage(out)
    if args.pack is not None:
        for stage in stages:
            pack(out, stage, args.pack)
    print(json.dumps(_read_json(out / "progress.json"), indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
