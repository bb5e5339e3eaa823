"""``python -m bac eval-noise``: Bayes vs DET under Gaussian and adversarial observation noise.

Trains both models with the default training config (or loads ``--bayes`` / ``--det`` run
directories), sweeps them (``bac.eval.levels``), and writes the report (``bac.report.results``).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from bac import side_by_side
from bac.base.config import describe_fields
from bac.base.config import load as config_load
from bac.base.errors import UserError
from bac.commands import flags
from bac.eval.harness import (  # expand_run_dirs / load_model: re-exported (tests, scripts)
    eval_env,
    expand_run_dirs,
    load_model,
    on_cpu,
    open_output,
    output_dir,
    run_sweeps,
)
from bac.eval.levels import clean_variance_quantile, evaluate_constant, evaluate_model
from bac.eval.settings import MODELS, PERTURBATIONS, settings_from
from bac.eval.sweep import Model
from bac.io.rundir import packaged_config, removed_if_left_empty
from bac.report import gate
from bac.report.mechanism import write_mechanism_csv
from bac.report.results import (
    write_csv,
    write_episodes_csv,
    write_figures,
    write_gate_csv,
    write_markdown,
    write_mcap,
)
from bac.report.verdict import (
    compare_models,
    fmt2,
    gate_checks,
    gate_thresholds,
    sanity_checks,
    summarise,
)

# Shipped in the package (bac/configs/; experiments/ links to them): found from any folder.
DEFAULT_CONFIG = packaged_config("eval_noise.toml")
DEFAULT_TRAIN_CONFIG = packaged_config("default.toml")
EPILOG = """\
examples:
  python -m bac eval-noise                                   # trains bayes + det first
  python -m bac eval-noise --bayes runs/bayes --det runs/det --out runs/eval
  python -m bac eval-noise --bayes runs/b1 runs/b2 --det runs/det-3seeds   # seeds as the unit
  python -m bac eval-noise --bayes runs/bayes --det runs/det \\
      --set eval.episodes=50 --set eval.pgd_epsilons=[0.01,0.1]

--set keys of the [eval] section steer the sweep; with no run directories the other sections
(and --train-config) configure the two training runs (see `python -m bac train --help`).
--out must be new or empty (nothing is overwritten); outputs there: results.md (its first
line is the verdict), results.csv, episodes.csv, gate.csv, mechanism.csv (margins, flip
matrices), fig3_moving_average.png, fig3_cumulative.png, robustness_vs_level.png,
uncertainty_vs_level.png, eval-000.mcap, timing.json, config.toml (the [eval] settings) and
run-bayes.toml / run-det.toml (each evaluated run's own resolved config, with its directory,
checkpoint step and config hash; run-bayes-<i>.toml, i = 0, 1, ..., when several training
seeds are evaluated).

eval-000.mcap replays one recorded episode per model x perturbation x level in real time; open
it in Foxglove with experiments/foxglove_eval_layout.json.

eval keys (eval.key = value in the packaged eval_noise.toml  [allowed values]  meaning):
"""


def add_parser(subparsers) -> argparse.ArgumentParser:
    """Register `eval-noise` on the CLI's subparsers; dispatches to run(args)."""
    p = subparsers.add_parser(
        "eval-noise",
        help="Bayes vs DET under Gaussian and adversarial observation noise",
        description="Evaluate a Bayesian and a deterministic agent under test-time Gaussian "
        "noise, FGSM and PGD on the depth image; writes a table, figures and an MCAP.",
        epilog=EPILOG + describe_fields(("eval",), config_load(DEFAULT_CONFIG)),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--config", metavar="FILE", default=None,
                   help="TOML config with an [eval] section (default: the packaged "
                   "eval_noise.toml, i.e. experiments/eval_noise.toml)")
    flags.add_runs(p, "run directory of the Bayesian agent: one run, a run with train.seeds > 1 "
                   "(its seed-<s>/ directories), or several runs",
                   "run directory of the deterministic agent (same forms as --bayes)")
    flags.add_out(p, "output directory, new or empty (default runs/eval-noise-<timestamp>)")
    flags.add_set(p)
    p.add_argument("--train-config", metavar="FILE", default=None,
                   help="config used to train both agents when no run directory is given "
                   "(default: the packaged default.toml, i.e. experiments/default.toml, with "
                   "the non-eval --set keys)")
    flags.add_quiet(p)
    flags.add_verbose(p)
    p.set_defaults(func=run)
    return p


def _load_config(args):
    from bac.base import config as config_mod

    path = DEFAULT_CONFIG if args.config is None else args.config
    return config_mod.load(path, list(args.overrides))


def _train_both(args, out: Path, say) -> dict[str, Path]:
    """Train bayes and det with the default training config (train.seeds seeds each, as
    configured); returns their run dirs (the parent of the seed-<s>/ dirs when seeds > 1)."""
    from bac import build
    from bac.base import config as config_mod
    from bac.runner import train

    path = DEFAULT_TRAIN_CONFIG if args.train_config is None else args.train_config
    sets = [s for s in args.overrides if not s.strip().startswith("eval.")]
    # train.seeds from the config / --set: every seed directory is then evaluated
    cfgs = {kind: config_mod.load(path, [*sets, f"agent.kind={kind}"]) for kind in MODELS}
    for cfg in cfgs.values():
        build.check_env(cfg)  # a bad [env] is one line before anything is trained
    if on_cpu() and not any(c.train.num_processes for c in cfgs.values()):
        dirs = {kind: out / f"train-{kind}" for kind in cfgs}
        say(f"no run directories given: training {' and '.join(cfgs)} side by side on the CPU "
            f"({cfgs['bayes'].train.total_env_steps} env steps each; one process each, output "
            f"in {side_by_side.log_path(dirs['bayes']).name} / "
            f"{side_by_side.log_path(dirs['det']).name})")
        return side_by_side.train_all(cfgs, dirs, say)
    runs = {}
    for kind, cfg in cfgs.items():
        say(f"no run directories given: training {kind} ({cfg.train.total_env_steps} env steps)")
        runs[kind] = Path(train(cfg, out / f"train-{kind}", quiet=args.quiet))
    return runs


def sweep_eta(settings, n_runs: int):
    """The overall ETA of every sweep call of ``n_runs`` training seeds (all models), each
    call weighted by its forward / backward passes per step (as ``batch_levels`` weighs them)."""
    from bac.io.progress import WorkEta

    calls = {p: n_runs * -(-len(settings.levels(p)) // settings.batch_levels)
             for p in PERTURBATIONS}
    return WorkEta(calls, {"fgsm": 2.0, "pgd": settings.pgd_steps + 2.0})


def _load(args, cfg, settings, say):
    """(output folder, run directories, {model: [(Model, agent) per training seed]}): --bayes /
    --det, or both trained first (into the output folder) when neither is given; a stopped
    training returns its RunsStopped in the third place."""
    given = {k: getattr(args, k) for k in MODELS if getattr(args, k) is not None}
    dirs = {k: expand_run_dirs(k, v) for k, v in given.items()}
    out = output_dir(args.out, "eval-noise")
    with removed_if_left_empty(out):
        if not dirs:
            out.mkdir(parents=True, exist_ok=True)
            try:
                trained = _train_both(args, out, say)
            except side_by_side.RunsStopped as e:
                stopped = e  # raised below, outside: the stopped runs' folder stays
            else:
                stopped = None
                dirs = {k: expand_run_dirs(k, [str(d)]) for k, d in trained.items()}
            if stopped is not None:
                return out, dirs, stopped
        loaded = {k: [load_model(k, d, settings.uncertainty_override,
                                 settings.uncertainty_moments, settings.mc_samples) for d in ds]
                  for k, ds in dirs.items()}
    return out, dirs, loaded


def _override_thresholds(env, settings, loaded, say) -> dict[str, float]:
    """eval.override_quantile > 0: each model's threshold from its clean start states (the
    models in ``loaded`` are rebuilt with it); {} otherwise."""
    thresholds = {}
    if settings.uncertainty_override and settings.override_quantile > 0:
        for name, runs in loaded.items():
            thresholds[name] = clean_variance_quantile(
                env, runs[0][0], [m.params for m, _ in runs], settings.override_quantile)
            say(f"{name}: override threshold {thresholds[name]:.4g} = the "
                f"{settings.override_quantile:g} quantile of the clean start states' variance")
            loaded[name] = [(Model.from_agent(name, agent, True, settings.uncertainty_moments,
                                              settings.mc_samples, thresholds[name]), agent)
                            for _, agent in runs]
    return thresholds


def run(args) -> int:
    """eval-noise entry point; returns the exit status (2 with a one-line error on bad input)."""
    say = flags.logger("eval-noise")
    try:
        cfg = _load_config(args)
        settings = settings_from(cfg.eval)
        if settings.fallback_quantile > 0:  # bac.eval.uses: the benchmark's action rule
            raise UserError("eval.fallback_quantile: applied by `bac benchmark` only; leave "
                            "it at 0 for eval-noise")
        out, dirs, loaded = _load(args, cfg, settings, say)
    except UserError as e:
        return flags.error(e)
    if isinstance(loaded, side_by_side.RunsStopped):
        print(f"bac: {'error: ' if loaded.status == 2 else ''}{loaded}", file=sys.stderr)
        return loaded.status
    env = eval_env([agent for runs in loaded.values() for _, agent in runs], say)
    thresholds = _override_thresholds(env, settings, loaded, say)
    timing = open_output(out, cfg, {name: [agent for _, agent in runs]
                                    for name, runs in loaded.items()})
    if thresholds:
        timing["override_thresholds"] = thresholds
    t_all = time.perf_counter()
    eta = sweep_eta(settings, sum(len(runs) for runs in loaded.values()))

    def on_event(ev) -> None:
        if ev.kind == "compiled":
            say(ev.message)
            eta.start()
        else:  # one sweep call done: the overall ETA
            say(f"{ev.message}; sweeps {eta.tick(ev.perturbation)}")

    def sweep(name, on_event):
        runs = loaded[name]
        t0 = time.perf_counter()
        timing[name] = {}
        params = [m.params for m, _ in runs]
        res = evaluate_model(env, runs[0][0], settings, on_event=on_event, timing=timing[name],
                             seed_params=params)
        t_gate = time.perf_counter()
        clean = sorted((r for r in res if r.perturbation == "gaussian" and r.level == 0.0),
                       key=lambda r: r.train_seed)
        rows = gate.seed_rows(env, runs[0][0], params, clean, episodes=settings.episodes,
                              max_steps=settings.max_steps)
        timing[name]["gate_s"] = time.perf_counter() - t_gate
        timing[name]["total_s"] = time.perf_counter() - t0
        say(f"{name}: {timing[name]['total_s']:.1f}s ({len(runs)} training seed(s))")
        return res, rows

    def constant_sweep(_on_event):
        t0 = time.perf_counter()
        res = evaluate_constant(env, settings)
        timing["constant_s"] = time.perf_counter() - t0
        return res

    jobs = {name: (lambda ev, name=name: sweep(name, ev)) for name in loaded}
    try:
        # on a CPU the sweeps run side by side in threads (1.25x less wall time for the two
        # agents and the constant baseline on 2 cores, same numbers); a GPU takes them in turn
        done = run_sweeps({**jobs, "constant": constant_sweep}, programs=len(loaded),
                          ticker="eval-noise: compiling the sweeps (one program per model)…",
                          workers=len(jobs) + 1 if on_cpu() else 1, on_event=on_event)
    except UserError as e:
        return flags.error(e)
    constant, fixed = done.pop("constant")
    swept = list(done.values())
    results = [r for rs, _ in swept for r in rs]
    gate_rows = [row for _, rows in swept for row in rows]
    timing["total_s"] = time.perf_counter() - t_all
    _write(out, settings, env, results, constant, fixed, gate_rows, thresholds, dirs, timing, say)
    return 0


def _write(out, settings, env, results, constant, fixed, gate_rows, thresholds, dirs, timing,
           say) -> None:
    """results.csv / gate.csv / episodes.csv / mechanism.csv / results.md, the figures, the
    MCAP and timing.json; the verdict sentence said last."""
    best_action = int(np.argmax([np.mean(r.episode_return) for r in fixed]))
    rows = summarise([*results, constant])
    comparisons = compare_models(results)
    checks = sanity_checks(rows, [*results, constant]) + gate_checks(
        gate_rows, gate_thresholds(settings))
    write_csv(rows, out / "results.csv")
    write_gate_csv(gate_rows, out / "gate.csv")
    write_episodes_csv([*results, constant], out / "episodes.csv")
    write_mechanism_csv(results, out / "mechanism.csv")
    fixed_means = ", ".join(f"action {i}: {fmt2(float(np.mean(r.episode_return)))}"
                            for i, r in enumerate(fixed))
    notes = [f"constant = fixed action {best_action} (mean reward of each fixed action: "
             f"{fixed_means}).",
             *([f"Override thresholds (the {settings.override_quantile:g} quantile of each "
                f"model's clean start-state variance): "
                + ", ".join(f"{k} {v:.4g}" for k, v in thresholds.items()) + "."]
               if thresholds else []),
             "Runs: " + "; ".join(f"{k} = " + ", ".join(str(d) for d in ds)
                                  for k, ds in dirs.items())
             + f". Sweep time {timing['total_s']:.1f}s on {timing['device']}."]
    sentence = write_markdown(rows, comparisons, settings, out / "results.md", checks, notes,
                              gate_rows=gate_rows)
    figs = write_figures(rows, results, settings, out)
    if not figs:
        say("matplotlib missing (install the 'plot' extra): figures skipped")
    write_mcap(rows, results, sentence, out, dt_s=float(getattr(env, "control_dt", 0.1)))
    (out / "timing.json").write_text(json.dumps(timing, indent=2) + "\n")
    say(sentence)
    say(f"wrote {out}")
