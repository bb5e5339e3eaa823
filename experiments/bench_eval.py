"""Wall time of the full noise sweep (`python -m bac eval-noise`) at the paper's scale.

Builds two run directories with random-init actors of the paper configs (authors' 10-conv layout,
circuit 2; no training needed: the sweep's cost does not depend on the weights, except through
episode lengths), then runs the real CLI on them and prints its timing.json (compile and run
seconds per model and perturbation). Pass trained runs with --bayes/--det to time those instead.

  python experiments/bench_eval.py                       # full sweep: 200 episodes, 1000 steps
  python experiments/bench_eval.py --quick               # CPU smoke test: tiny actor and sweep
  python experiments/bench_eval.py --set eval.episodes=100 --out /tmp/bench-eval

Goal on one H100: the whole sweep (2 models, every level) <= 5 minutes.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

from _bench import REPO  # noqa: E402  (repo root on sys.path)

QUICK = ["eval.episodes=4", "eval.seeds=2", "eval.max_steps=20", "eval.gaussian_sigmas=[0.0,0.5]",
         "eval.fgsm_epsilons=[0.2]", "eval.pgd_epsilons=[0.2]", "eval.pgd_steps=2"]


def make_run(root: Path, kind: str, quick: bool) -> Path:
    """A run directory (config.toml + step-0 checkpoint) with a random-init actor."""
    import jax

    from bac import build
    from bac.base import config
    from bac.io import checkpoint

    sets = [f"agent.kind={kind}", "train.seeds=1"]
    if quick:
        sets += ["agent.actor_channels=[4,4,4,4,8,8,8,8,8,8]", "env.name=empty"]
    base = None if quick else REPO / "experiments" / f"paper_{kind}.toml"
    cfg = config.load(base, sets)
    d = root / f"bench-{kind}"
    d.mkdir(parents=True, exist_ok=True)
    (d / "config.toml").write_text(config.to_toml(cfg))
    actor, _ = build.build_networks(cfg)
    params = actor.init(jax.random.PRNGKey(0))
    checkpoint.save(d / "checkpoints", 0, {"actor_params": params}, {"kind": kind})
    return d


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="tiny actor and sweep (CPU smoke test)")
    p.add_argument("--bayes", help="trained Bayes run directory (default: random init)")
    p.add_argument("--det", help="trained DET run directory (default: random init)")
    p.add_argument("--out", help="output directory (default: a temporary one)")
    p.add_argument("--set", action="append", default=[], dest="overrides", metavar="KEY=VALUE")
    args = p.parse_args()

    from bac import cli

    tmp = Path(tempfile.mkdtemp(prefix="bench-eval-"))
    out = Path(args.out) if args.out else tmp / "eval"
    bayes = args.bayes or str(make_run(tmp, "bayes", args.quick))
    det = args.det or str(make_run(tmp, "det", args.quick))
    sets = [*(QUICK if args.quick else []), *args.overrides]
    argv = ["eval-noise", "--bayes", bayes, "--det", det, "--out", str(out)]
    for s in sets:
        argv += ["--set", s]
    rc = cli.main(argv)
    if rc == 0:
        print(json.dumps(json.loads((out / "timing.json").read_text()), indent=2))
        print(f"outputs in {out}")
    return rc


if __name__ == "__main__":
    sys.exit(main())
