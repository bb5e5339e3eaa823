"""Which ingredient makes the Bayesian agent lose more reward under depth noise? Ablation arms on
the default recipe (experiments/default.toml), same training seeds, same evaluation.

  python experiments/ablation.py train  --out runs/abl --seeds 5 --parallel 2
  python experiments/ablation.py eval   --out runs/abl [--config experiments/ablation_eval.toml]
  python experiments/ablation.py report runs/abl          # ablation.csv, endpoint.csv, figure

``train`` trains every arm's seeds in one ``python -m bac train`` process (``train.seeds``),
``--parallel`` arms at a time; ``--reuse ARM=DIR`` takes an arm's already trained seeds instead.
``eval`` sweeps each arm alone with ``python -m bac eval-noise`` (its gate, episodes.csv and
mechanism.csv); the same eval seeds and episode keys for every arm, so arms are paired by
episode. ``report`` computes the pre-registered endpoint (``ENDPOINT_SIGMAS``): per training
seed, the mean reward drop over those sigmas; each arm against det by Welch's t over seeds,
Holm across the arms. Every stage skips what is already done, so a stopped run is continued
by calling it again.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from bac.side_by_side import Job, run_queue  # noqa: E402  (the repo root on sys.path)

BASE = REPO / "experiments/default.toml"
EVAL_CONFIG = REPO / "experiments/ablation_eval.toml"
# The pre-registered primary endpoint (experiments/results/ablation/README.md).
ENDPOINT_SIGMAS = (0.1, 0.3, 0.5, 1.0, 2.0, 4.0)
# From the committed metrics of experiments/results/cpu-5seeds (600 updates, 5 seeds per arm):
# DET's actor gradient is clipped at 0.5 on 85 % of its updates (80-91 % per seed); the Bayes
# actor's gradient norm has its 15th percentile at 35 (29-43 per seed), so a clip of 35 clips
# it about as often. The ratio of the median actor gradient norms, Bayes / DET, is 78
# (85.4 / 1.09), so an entropy coefficient of 0.05 x 78 = 3.9 gives the Bayes arm's entropy
# bonus the weight, relative to its main term, that 0.05 has in DET.
CLIP_MATCHED = 35.0
ENTROPY_MATCHED = 3.9
# arm -> (--set keys on BASE, what it isolates)
ARMS: dict[str, tuple[list[str], str]] = {
    "det": (["agent.kind=det"], "baseline"),
    "bayes": (["agent.kind=bayes"], "today's Bayes arm"),
    "bayes-rho": (["agent.kind=bayes", "agent.rho_learning_rate=1e-2"],
                  "a posterior that moves"),
    "bayes-pg": (["agent.kind=bayes", "agent.loss=pg"],
                 "the Bayesian network and KL, with DET's surrogate"),
    "det-nll": (["agent.kind=det", "agent.loss=nll"],
                "the surrogate alone, with no Bayesian part"),
    "bayes-clip": (["agent.kind=bayes", f"agent.actor_max_grad_norm={CLIP_MATCHED}"],
                   "the clipping (clip matched to DET's clip fraction)"),
    "bayes-ent": (["agent.kind=bayes", f"agent.entropy_coef={ENTROPY_MATCHED}"],
                  "the relative weight of the entropy bonus"),
    # added after the first 20-seed set (experiments/results/ablation/README.md): the paper
    # loss with its predictive covariance held constant in the gradient
    "bayes-nocov": (["agent.kind=bayes", "agent.nll_cov_gradient=false"],
                    "the gradient through the NLL's covariance (its advantage-weighted log det)"),
}
# The paper's networks (the authors' 32-128-channel batch-norm actor, their critic, the paper's
# env) with the default recipe's stabilisers (entropy bonus annealed, standardised advantages),
# 64 envs x 1000 updates per seed, with and without action repeat 4.
PAPER_BASE = {"bayes": REPO / "experiments/paper_bayes.toml",
              "det": REPO / "experiments/paper_det.toml"}
PAPER_UPDATES, PAPER_ENVS = 1000, 64
_PAPER_COMMON = ["agent.entropy_coef=0.05", "agent.entropy_anneal=linear",
                 "agent.normalize_advantages=true", "agent.actor_microbatches=1",
                 f"train.num_envs={PAPER_ENVS}",
                 f"train.total_env_steps={PAPER_UPDATES * PAPER_ENVS * 16}",
                 "train.checkpoint_every_updates=500", "log.every_updates=50",
                 "log.segment_updates=1000"]
PAPER_ARMS: dict[str, tuple[list[str], str]] = {}
for _ar, _tag in ((1, ""), (4, "-ar4")):
    _more = [*_PAPER_COMMON, f"env.action_repeat={_ar}"]
    PAPER_ARMS.update({
        f"paper-det{_tag}": (["agent.kind=det", *_more], "baseline, paper networks"),
        f"paper-bayes{_tag}": (["agent.kind=bayes", *_more], "the paper's Bayes arm"),
        f"paper-bayes-nocov{_tag}": (["agent.kind=bayes", "agent.nll_cov_gradient=false",
                                      *_more], "no gradient through the NLL's covariance"),
        f"paper-bayes-pg{_tag}": (["agent.kind=bayes", "agent.loss=pg", *_more],
                                  "the Bayesian network with DET's surrogate"),
    })
SUITES = {"default": ARMS, "paper": PAPER_ARMS}


def arm_sets(arm: str) -> list[str]:
    return {**ARMS, **PAPER_ARMS}[arm][0]


def kind_of(arm: str) -> str:
    return "det" if "agent.kind=det" in arm_sets(arm) else "bayes"


def base_of(arm: str) -> Path:
    return PAPER_BASE[kind_of(arm)] if arm in PAPER_ARMS else BASE


def _queue(jobs: list[Job], parallel: int) -> int:
    return run_queue(jobs, parallel, cwd=REPO, say=lambda line: print(line, flush=True),
                     env={"PYTHONUNBUFFERED": "1"},
                     env_defaults={"XLA_PYTHON_CLIENT_PREALLOCATE": "false"})  # runs share a GPU


def train_cmd(arm: str, seeds: int, first_seed: int, scale: float, out: Path) -> list[str]:
    keys = [*arm_sets(arm), f"train.seed={first_seed}", f"train.seeds={seeds}",
            "log.mcap=false"]
    if scale != 1.0:  # a toy rehearsal: fewer updates, same recipe otherwise
        paper = arm in PAPER_ARMS
        n = max(2, round((PAPER_UPDATES if paper else 600) * scale))
        envs = PAPER_ENVS if paper else 8
        keys += [f"train.total_env_steps={n * envs * 16}", f"train.checkpoint_every_updates={n}",
                 f"log.every_updates={max(1, n // 2)}", f"log.segment_updates={n}"]
        if paper:
            keys += ["env.max_steps=60", "agent.actor_channels=[4,4,4,4,4,4,4,8,8,8]"]
    return [sys.executable, "-m", "bac", "train", "--quiet", "--config", str(base_of(arm)),
            "--out", str(out), *[a for k in keys for a in ("--set", k)]]


def eval_cmd(arm: str, run: Path, out: Path, config: Path, sets: list[str]) -> list[str]:
    return [sys.executable, "-m", "bac", "eval-noise", "--quiet", "--config", str(config),
            f"--{kind_of(arm)}", str(run), "--out", str(out),
            *[a for k in sets for a in ("--set", k)]]


def _arms(text: str | None, suite: str = "default") -> list[str]:
    known = SUITES[suite]
    arms = list(known) if not text else text.split(",")
    bad = [a for a in arms if a not in known]
    if bad:
        raise SystemExit(f"ablation: unknown arm {bad[0]!r} of suite {suite} "
                         f"(known: {', '.join(known)})")
    return arms


def train_dir(out: Path, arm: str) -> Path:
    """The arm's training folder: out/train-<arm>, or where out/reuse.json points it."""
    reuse = out / "reuse.json"
    if reuse.is_file():
        got = json.loads(reuse.read_text()).get(arm)
        if got:
            return Path(got)
    return out / f"train-{arm}"


def cmd_train(args) -> int:
    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    reuse = {}
    for item in args.reuse:
        arm, _, path = item.partition("=")
        if arm not in ARMS or not Path(path).is_dir():
            raise SystemExit(f"ablation: --reuse {item}: expected ARM=DIR with a known arm "
                             "and an existing folder")
        reuse[arm] = str(Path(path).resolve())
    if reuse:
        (out / "reuse.json").write_text(json.dumps(reuse, indent=1) + "\n")
    jobs = [Job(f"train {arm}", train_cmd(arm, args.seeds, args.first_seed, args.updates_scale,
                                          out / f"train-{arm}"),
                out / f"train-{arm}.log", *[out / f"train-{arm}.done"] * 2)
            for arm in _arms(args.arms, args.suite) if arm not in reuse]
    return _queue(jobs, args.parallel)


def cmd_eval(args) -> int:
    out: Path = args.out
    jobs = []
    for arm in _arms(args.arms, args.suite):
        run = train_dir(out, arm)
        if not run.is_dir():
            print(f"ablation: {arm}: no training in {run}; skipped", file=sys.stderr)
            continue
        jobs.append(Job(f"eval {arm}", eval_cmd(arm, run, out / f"eval-{arm}", args.config,
                                                args.overrides),
                        out / f"eval-{arm}.log", *[out / f"eval-{arm}.done"] * 2))
    return _queue(jobs, args.parallel)


def _clip_of(run: Path) -> float:
    """The actor's clip of a trained arm (its config.toml)."""
    from bac.base import config as config_mod
    from bac.rl.a2c import actor_clip

    cfg_file = next(iter(sorted(run.glob("seed-*/config.toml"))), run / "config.toml")
    return actor_clip(config_mod.load(cfg_file))


def cmd_report(args) -> int:
    from bac.report import arms as arms_mod
    from bac.report.gate import GATE_DEFAULTS

    arms = SUITES[args.suite]
    rows = arms_mod.report(args.out, arms, lambda arm: train_dir(args.out, arm), ENDPOINT_SIGMAS,
                           _clip_of, {**GATE_DEFAULTS, "min_seed_share": 0.8},
                           baseline=next(iter(arms)))
    cols = ["arm", "seeds", "clean_reward", "clean_survival", "gate", "endpoint",
            "endpoint_ci95", f"diff_vs_{next(iter(arms))}", f"p_vs_{next(iter(arms))}",
            "holm_significant", "margin_median",
            "flip_rate_1m", "gaussian_drop_1m", "dither_drop_1m", "final_entropy",
            "clip_fraction", "sigma2_first", "sigma2_last"]
    print("\t".join(cols))
    for r in rows:
        print("\t".join(f"{r.get(c, ''):.4g}" if isinstance(r.get(c), float) else str(r.get(c, ''))
                        for c in cols))
    print(f"wrote {args.out / 'ablation.csv'}")
    return 0


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="stage", required=True)
    t = sub.add_parser("train", help="train every arm's seeds")
    t.add_argument("--out", type=Path, required=True)
    t.add_argument("--suite", choices=tuple(SUITES), default="default")
    t.add_argument("--seeds", type=int, default=5)
    t.add_argument("--first-seed", type=int, default=0)
    t.add_argument("--parallel", type=int, default=2)
    t.add_argument("--arms", default=None, help="comma-separated (default: all)")
    t.add_argument("--reuse", action="append", default=[], metavar="ARM=DIR",
                   help="an arm's seeds already trained with this recipe (repeatable)")
    t.add_argument("--updates-scale", type=float, default=1.0,
                   help="multiply the 600 updates (a toy rehearsal uses 0.01)")
    e = sub.add_parser("eval", help="sweep every trained arm")
    e.add_argument("--out", type=Path, required=True)
    e.add_argument("--suite", choices=tuple(SUITES), default="default")
    e.add_argument("--config", type=Path, default=EVAL_CONFIG)
    e.add_argument("--parallel", type=int, default=1)
    e.add_argument("--arms", default=None)
    e.add_argument("--set", action="append", default=[], dest="overrides", metavar="KEY=VALUE")
    r = sub.add_parser("report", help="the table, the endpoint and the figure")
    r.add_argument("out", type=Path)
    r.add_argument("--suite", choices=tuple(SUITES), default="default")
    args = p.parse_args(argv)
    return {"train": cmd_train, "eval": cmd_eval, "report": cmd_report}[args.stage](args)


if __name__ == "__main__":
    sys.exit(main())
