"""``python -m bac benchmark``: uncertainty methods side by side under depth-sensor corruptions.

Loads a multi-seed Bayes run and a multi-seed DET run, builds every method of
``benchmark.methods`` (``bac.eval.methods``), sweeps each through ``evaluate_model`` on the same
episodes and noise keys (each training seed through the method's one compilation; the ensemble
is one model of all DET seeds), times each method's compiled forward pass side by side, and
writes benchmark.csv, benchmark.md, one figure per perturbation, config.toml and timing.json.
"""

from __future__ import annotations

import argparse
import concurrent.futures
import dataclasses
import json
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path

import jax
import numpy as np

from bac.base.config import describe_fields
from bac.base.config import load as config_load
from bac.base.errors import UserError
from bac.io.progress import QUIET_HELP
from bac.io.rundir import packaged_config, removed_if_left_empty

DEFAULT_CONFIG = packaged_config("benchmark.toml")
# Sweep order on a CPU, slowest first (K forward passes; then the moments; the one-model
# ensemble has a fifth of the others' parameter sets to sweep).
SLOWEST_FIRST = ("bayes-sampling", "bayes-moments", "det", "ensemble")
# Which run each method needs.
NEEDS = {"det": "det", "ensemble": "det", "bayes-moments": "bayes", "bayes-sampling": "bayes"}
EPILOG = """\
examples:
  python -m bac benchmark --bayes runs/c5/train-bayes --det runs/c5/train-det --out runs/bench
  python -m bac benchmark --bayes runs/b --det runs/d --out runs/bench-small \\
      --set eval.episodes=10 --set 'benchmark.methods=["det","ensemble"]'

--bayes / --det: run directories, each a train.seeds > 1 run (its seed-<s>/ directories) or
several runs; the ensemble uses every DET seed together. The methods run the same episodes
(same starts, same noise keys per level). --out must be new or empty (nothing is overwritten);
outputs there: benchmark.csv, benchmark.md, drop_<perturbation>.png, config.toml (the [eval]
and [benchmark] sections used), run-<bayes|det>-<i>.toml (each run's own config) and
timing.json. The dither control is not run (eval.dither is ignored).

keys (section.key = value in the packaged benchmark.toml  [allowed values]  meaning):
"""


def add_parser(subparsers) -> argparse.ArgumentParser:
    """Register `benchmark` on the CLI's subparsers; dispatches to run(args)."""
    p = subparsers.add_parser(
        "benchmark", help="uncertainty methods under depth-sensor corruptions, one table",
        description="Evaluate DET, the Bayes actor by moments and by weight samples, and the "
        "ensemble of DET seeds on the same episodes under Gaussian noise, dropped pixels, "
        "range noise, row blur, occlusion and FGSM; writes one table and a figure per "
        "perturbation.",
        epilog=EPILOG + describe_fields(("eval", "benchmark"), config_load(DEFAULT_CONFIG)),
        formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--bayes", metavar="RUN_DIR", nargs="+",
                   help="the Bayesian run: a train.seeds > 1 run or several runs")
    p.add_argument("--det", metavar="RUN_DIR", nargs="+",
                   help="the deterministic run (same forms; >= 2 seeds for the ensemble)")
    p.add_argument("--out", metavar="DIR", help="output directory, new or empty (default "
                   "runs/benchmark-<timestamp>)")
    p.add_argument("--config", metavar="FILE", default=None,
                   help="TOML config with [eval] and [benchmark] sections (default: the "
                   "packaged benchmark.toml, i.e. experiments/benchmark.toml)")
    p.add_argument("--set", metavar="KEY=VALUE", action="append", default=[], dest="overrides",
                   help="override an [eval] or [benchmark] key, VALUE parsed as TOML "
                   "(repeatable)")
    p.add_argument("--quiet", action="store_true", help=QUIET_HELP)
    p.set_defaults(func=run)
    return p


def _log() -> Callable[[str], None]:
    def say(msg: str) -> None:
        print(f"benchmark: {msg}", file=sys.stderr, flush=True)

    return say


def stated_levels(bench, settings) -> dict[str, float]:
    """{perturbation: the table's level} for every perturbation the sweep evaluates; a
    UserError when a stated level is not among that perturbation's evaluated levels."""
    from bac.eval.bench_report import KINDS

    out = {}
    for kind in KINDS:
        levels = [lv for lv in settings.levels(kind) if not (kind == "gaussian" and lv == 0.0)]
        if not levels:
            continue
        want = float(getattr(bench, f"{kind}_level"))
        if want not in levels:
            key = "gaussian_sigmas" if kind == "gaussian" else (
                f"{kind}_epsilons" if kind in ("fgsm", "pgd") else f"{kind}_levels")
            raise UserError(f"benchmark.{kind}_level: {want:g} is not among eval.{key} "
                            f"{[float(x) for x in levels]}")
        out[kind] = want
    return out


def _check(cfg, settings, given: dict) -> None:
    """The inputs that would only fail later, checked before anything loads or compiles."""
    if settings.propagate_noise:
        raise UserError("eval.propagate_noise: not supported by the benchmark (sampled weights "
                        "and ensemble members take the image as exact); set it to false")
    if settings.uncertainty_moments != "mean_field":
        raise UserError("eval.uncertainty_moments: the benchmark's methods fix their own "
                        "moments (bayes-moments: mean_field; bayes-sampling: samples); leave "
                        "it at mean_field")
    methods = cfg.benchmark.methods
    if not methods:
        raise UserError("benchmark.methods: name at least one method")
    for flag in ("bayes", "det"):
        need = [m for m in methods if NEEDS[m] == flag]
        if need and flag not in given:
            raise UserError(f"--{flag}: required by benchmark.methods {', '.join(need)}")
    stated_levels(cfg.benchmark, settings)


def _load(given: dict) -> dict[str, list]:
    """{flag: [agent per training seed]} (each checked for its actor kind)."""
    from bac.eval.cli import expand_run_dirs, load_model

    return {flag: [load_model(flag, d)[1] for d in expand_run_dirs(flag, paths)]
            for flag, paths in given.items()}


def time_methods(built: dict, obs, repeats: int) -> dict[str, dict]:
    """{method: {"call_s", "per_obs_s", "vs_det"}}: the median of ``repeats`` timed calls of each
    method's compiled apply on the same observations obs [B, ...], after a warm-up call; the
    methods take turns call by call, so a change in the machine's load hits all alike."""
    fns = {m: jax.jit(model.apply) for m, (model, _) in built.items()}
    params = {m: seeds[0] for m, (_, seeds) in built.items()}
    for m, f in fns.items():
        jax.block_until_ready(f(params[m], obs))  # compile + warm-up
    times: dict[str, list[float]] = {m: [] for m in fns}
    for _ in range(repeats):
        for m, f in fns.items():
            t0 = time.perf_counter()
            jax.block_until_ready(f(params[m], obs))
            times[m].append(time.perf_counter() - t0)
    med = {m: float(np.median(t)) for m, t in times.items()}
    base = med.get("det")
    return {m: {"call_s": t, "per_obs_s": t / obs.shape[0],
                "vs_det": None if base is None else t / base} for m, t in med.items()}


def _observations(env, n: int):
    """[n, H, W, C] observations of n evaluation starts (the cost timing's batch)."""
    from bac.eval.sweep import make_eval_reset

    keys = jax.random.split(jax.random.PRNGKey(0), n)
    return jax.jit(jax.vmap(make_eval_reset(env)))(keys)[1]


def run(args) -> int:
    """benchmark entry point; returns the exit status (2 with a one-line error on bad input)."""
    from bac.base import config as config_mod
    from bac.eval import bench_report, methods
    from bac.eval.levels import evaluate_model
    from bac.eval.report import write_eval_record
    from bac.eval.settings import settings_from
    from bac.io import rundir
    from bac.io.progress import start_ticker

    say = _log()
    try:
        cfg = config_mod.load(DEFAULT_CONFIG if args.config is None else args.config,
                              list(args.overrides))
        settings = dataclasses.replace(settings_from(cfg.eval), dither=False)
        given = {k: getattr(args, k) for k in ("bayes", "det") if getattr(args, k)}
        out = Path(args.out) if args.out else Path("runs") / time.strftime(
            "benchmark-%Y%m%d-%H%M%S")
        rundir.check_fresh_out(out, "pick another --out; nothing is overwritten")
        _check(cfg, settings, given)
        stated = stated_levels(cfg.benchmark, settings)
        with removed_if_left_empty(out):
            agents = _load(given)
            built = {m: methods.build(m, agents.get("bayes", []), agents.get("det", []),
                                      cfg.benchmark.samples) for m in cfg.benchmark.methods}
    except UserError as e:
        print(f"bac: error: {e}", file=sys.stderr)
        return 2
    everyone = [a for runs in agents.values() for a in runs]
    if len({(a.config.env.name, a.config.env.overrides) for a in everyone}) != 1:
        say("warning: the runs were trained in different envs; evaluating in the first one's")
    env = everyone[0].make_env()
    out.mkdir(parents=True, exist_ok=True)  # only now: a failed input check leaves no folder
    write_eval_record(out, cfg, agents, sections=("eval", "benchmark"), command="benchmark")
    timing = {"backend": jax.default_backend(), "device": str(jax.devices()[0])}
    t_all = time.perf_counter()
    compiled, left = threading.Event(), [len(built)]

    def progress(msg: str) -> None:
        say(msg)
        if " compiled in " in msg:
            left[0] -= 1
            if left[0] <= 0:
                compiled.set()

    def sweep(name):
        model, seeds = built[name]
        timing[name] = {}
        t0 = time.perf_counter()
        res = evaluate_model(env, model, settings, progress=progress, timing=timing[name],
                             seed_params=seeds)
        timing[name]["total_s"] = time.perf_counter() - t0
        say(f"{name}: {timing[name]['total_s']:.1f}s ({len(seeds)} parameter set(s))")
        return res

    start_ticker("benchmark: compiling the sweeps (one program per method)…", compiled)
    workers = 2 if jax.default_backend() == "cpu" else 1  # CPU: two sweeps share the cores
    try:
        with concurrent.futures.ThreadPoolExecutor(workers) as pool:
            # the slowest sweeps start first, so the two threads end close together
            futures = {m: pool.submit(sweep, m) for m in sorted(built, key=SLOWEST_FIRST.index)}
            swept = [futures[m].result() for m in built]
    except UserError as e:
        print(f"bac: error: {e}", file=sys.stderr)
        return 2
    finally:
        compiled.set()
    results = [r for rs in swept for r in rs]
    t0 = time.perf_counter()
    cost = time_methods(built, _observations(env, cfg.benchmark.cost_batch),
                        cfg.benchmark.cost_repeats)
    timing["cost"] = cost
    timing["cost_s"] = time.perf_counter() - t0
    timing["total_s"] = time.perf_counter() - t_all
    rows = bench_report.benchmark_rows(results, list(built), cost)
    bench_report.write_csv(rows, out / "benchmark.csv")
    runs_note = "Runs: " + "; ".join(
        f"{flag} = " + ", ".join(str(a.run_dir) for a in runs) for flag, runs in agents.items())
    notes = [runs_note + f". {settings.episodes} episodes per level and training seed (at most "
             f"{settings.max_steps} steps each); bayes-sampling K = {cfg.benchmark.samples}; "
             f"cost batch {cfg.benchmark.cost_batch} observations, median of "
             f"{cfg.benchmark.cost_repeats} calls; total {timing['total_s']:.0f}s on "
             f"{timing['device']}.", methods.SUMMARY]
    won = bench_report.write_markdown(rows, stated, list(built), out / "benchmark.md", notes)
    if not bench_report.write_figures(rows, list(built), out):
        say("matplotlib missing (install the 'plot' extra): figures skipped")
    (out / "timing.json").write_text(json.dumps(timing, indent=2) + "\n")
    for line in won:
        say(line.removeprefix("- "))
    say(f"wrote {out}")
    return 0
