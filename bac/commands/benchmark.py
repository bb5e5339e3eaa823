"""``python -m bac benchmark``: uncertainty methods side by side under depth-sensor corruptions.

Loads a multi-seed Bayes run and a multi-seed DET run, builds every method of
``benchmark.methods`` (``bac.eval.methods``), sweeps each through ``evaluate_model`` on the same
episodes and noise keys (each training seed through the method's one compilation; the ensemble
is one model of all DET seeds), times each method's compiled forward pass side by side, and
writes benchmark.csv, benchmark.md, one figure per perturbation, config.toml and timing.json.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time

import jax
import numpy as np

from bac.base.config import describe_fields
from bac.base.config import load as config_load
from bac.base.errors import UserError
from bac.commands import flags
from bac.eval.harness import (
    eval_env,
    on_cpu,
    open_output,
    output_dir,
    run_sweeps,
)
from bac.io.rundir import packaged_config, removed_if_left_empty

DEFAULT_CONFIG = packaged_config("benchmark.toml")
# Sweep order on a CPU, slowest first (K forward passes; then the moments; the one-model
# ensemble has a fifth of the others' parameter sets to sweep).
SLOWEST_FIRST = ("bayes-sampling", "mc-dropout", "bayes-moments", "det", "det-augmented",
                 "ensemble")
# Which run each method needs (the CLI flag naming it; bac.eval.methods.NEEDS).
NEEDS = {"det": "det", "ensemble": "det", "bayes-moments": "bayes", "bayes-sampling": "bayes",
         "mc-dropout": "dropout", "det-augmented": "augmented"}
RUN_FLAGS = ("bayes", "det", "dropout", "augmented")
EPILOG = """\
examples:
  python -m bac benchmark --bayes runs/c5/train-bayes --det runs/c5/train-det --out runs/bench
  python -m bac benchmark --bayes runs/b --det runs/d --out runs/bench-small \\
      --set eval.episodes=10 --set 'benchmark.methods=["det","ensemble"]'

  python -m bac benchmark --dropout runs/mcd --augmented runs/aug --out runs/bench-aug \\
      --set 'benchmark.methods=["mc-dropout","det-augmented"]'

--bayes / --det / --dropout / --augmented: run directories, each a train.seeds > 1 run (its
seed-<s>/ directories) or several runs; the ensemble uses every DET seed together; mc-dropout
reads --dropout (a DET run trained with agent.dropout > 0), det-augmented --augmented (one
trained with agent.train_noise_sigma_max > 0). Action rules: eval.uncertainty_override with
eval.override_quantile = q, or eval.fallback_quantile = q, each at the q-quantile of every
method's own clean chosen-action variance (one q per run; experiments/benchmark_competent.py
sweeps q). The methods run the same episodes
(same starts, same noise keys per level). --out must be new or empty (nothing is overwritten);
outputs there: benchmark.csv, benchmark.md, drop_<perturbation>.png, config.toml (the [eval]
and [benchmark] sections used), run-<flag>-<i>.toml (each run's own config) and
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
    flags.add_runs(p, "the Bayesian run: a train.seeds > 1 run or several runs",
                   "the deterministic run (same forms; >= 2 seeds for the ensemble)")
    p.add_argument("--dropout", metavar="RUN_DIR", nargs="+", help="mc-dropout: a DET run "
                   "trained with agent.dropout > 0 (same forms)")
    p.add_argument("--augmented", metavar="RUN_DIR", nargs="+", help="det-augmented: a DET run "
                   "trained with agent.train_noise_sigma_max > 0 (same forms)")
    flags.add_out(p, "output directory, new or empty (default runs/benchmark-<timestamp>)")
    p.add_argument("--config", metavar="FILE", default=None,
                   help="TOML config with [eval] and [benchmark] sections (default: the "
                   "packaged benchmark.toml, i.e. experiments/benchmark.toml)")
    flags.add_set(p, "override an [eval] or [benchmark] key, VALUE parsed as TOML "
                  "(repeatable)")
    flags.add_quiet(p)
    flags.add_verbose(p)
    p.set_defaults(func=run)
    return p


def stated_levels(bench, settings) -> dict[str, float]:
    """{perturbation: the table's level} for every perturbation the sweep evaluates; a
    UserError when a stated level is not among that perturbation's evaluated levels."""
    from bac.report.benchmark import KINDS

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
    for flag in RUN_FLAGS:
        need = [m for m in methods if NEEDS[m] == flag]
        if need and flag not in given:
            raise UserError(f"--{flag}: required by benchmark.methods {', '.join(need)}")
    stated_levels(cfg.benchmark, settings)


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
    from bac.eval import methods, uses
    from bac.eval.levels import evaluate_model
    from bac.eval.settings import settings_from

    say = flags.logger("benchmark")
    try:
        cfg = config_mod.load(DEFAULT_CONFIG if args.config is None else args.config,
                              list(args.overrides))
        settings = dataclasses.replace(settings_from(cfg.eval), dither=False)
        given = {k: getattr(args, k) for k in RUN_FLAGS if getattr(args, k, None)}
        out = output_dir(args.out, "benchmark")
        _check(cfg, settings, given)
        stated = stated_levels(cfg.benchmark, settings)
        with removed_if_left_empty(out):
            agents = methods.load_runs(given)
            built = {m: methods.build(m, agents.get("bayes", []), agents.get("det", []),
                                      cfg.benchmark.samples, settings.uncertainty_override,
                                      agents.get("dropout", []), agents.get("augmented", []))
                     for m in cfg.benchmark.methods}
    except UserError as e:
        return flags.error(e)
    env = eval_env([a for runs in agents.values() for a in runs], say)
    built, thresholds = uses.apply_rule(env, built, settings, say)  # override / fallback at q
    timing = open_output(out, cfg, agents, sections=("eval", "benchmark"), command="benchmark")
    if thresholds:
        timing["rule_thresholds"] = thresholds
    t_all = time.perf_counter()

    def sweep(name, on_event):
        model, seeds = built[name]
        timing[name] = {}
        t0 = time.perf_counter()
        res = evaluate_model(env, model, settings, on_event=on_event, timing=timing[name],
                             seed_params=seeds)
        timing[name]["total_s"] = time.perf_counter() - t0
        say(f"{name}: {timing[name]['total_s']:.1f}s ({len(seeds)} parameter set(s))")
        return res

    try:
        # CPU: two sweeps share the cores; the slowest start first, so the two threads end
        # close together
        swept = run_sweeps({m: (lambda ev, m=m: sweep(m, ev)) for m in built},
                           programs=len(built), workers=2 if on_cpu() else 1,
                           ticker="benchmark: compiling the sweeps (one program per method)…",
                           on_event=lambda ev: say(ev.message),
                           start_order=sorted(built, key=SLOWEST_FIRST.index))
    except UserError as e:
        return flags.error(e)
    results = [r for rs in swept.values() for r in rs]
    t0 = time.perf_counter()
    cost = time_methods(built, _observations(env, cfg.benchmark.cost_batch),
                        cfg.benchmark.cost_repeats)
    timing["cost"] = cost
    timing["cost_s"] = time.perf_counter() - t0
    timing["total_s"] = time.perf_counter() - t_all
    _write(out, cfg, settings, built, agents, results, cost, stated, timing, say)
    return 0


def _write(out, cfg, settings, built, agents, results, cost, stated, timing, say) -> None:
    """benchmark.csv, benchmark.md, the figures and timing.json; the winners said last."""
    from bac.eval import methods, uses
    from bac.report import benchmark as table

    rows = table.benchmark_rows(results, list(built), cost)
    table.write_csv(rows, out / "benchmark.csv")
    runs_note = "Runs: " + "; ".join(
        f"{flag} = " + ", ".join(str(a.run_dir) for a in runs) for flag, runs in agents.items())
    notes = [runs_note + f". {settings.episodes} episodes per level and training seed (at most "
             f"{settings.max_steps} steps each); bayes-sampling K = {cfg.benchmark.samples}; "
             f"cost batch {cfg.benchmark.cost_batch} observations, median of "
             f"{cfg.benchmark.cost_repeats} calls; total {timing['total_s']:.0f}s on "
             f"{timing['device']}.", methods.SUMMARY,
             uses.note(settings, timing.get("rule_thresholds", {}))]
    won = table.write_markdown(rows, stated, list(built), out / "benchmark.md", notes)
    if not table.write_figures(rows, list(built), out):
        say("matplotlib missing (install the 'plot' extra): figures skipped")
    (out / "timing.json").write_text(json.dumps(timing, indent=2) + "\n")
    for line in won:
        say(line.removeprefix("- "))
    say(f"wrote {out}")
