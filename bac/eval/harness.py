"""The evaluation engine under ``eval-noise`` and ``benchmark``: run directories and models in,
the output folder opened, the sweeps run side by side, their compile events by callback.

A command is then: read its config, ``expand_run_dirs`` / ``load_model``,
``output_dir``, ``eval_env``, ``open_output``, ``run_sweeps`` over ``evaluate_model`` jobs, and
write its own report.
"""

from __future__ import annotations

import concurrent.futures
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any, TypeVar

import jax

from bac.base.errors import UserError
from bac.eval.levels import SweepEvent
from bac.eval.record import write_eval_record
from bac.eval.sweep import Model

T = TypeVar("T")


def on_cpu() -> bool:
    """Train and sweep the models side by side: on a CPU one of them leaves a core idle much of
    the time (bac.side_by_side); a GPU runs one program at a time best."""
    return jax.default_backend() == "cpu"


# ------------------------------------------------------------------------- run directories


def _check_run_dir(flag: str, path: str) -> Path:
    d = Path(path)
    if not d.exists():
        raise UserError(f"--{flag} {path}: no such run directory")
    if not d.is_dir():
        raise UserError(f"--{flag} {path}: not a directory")
    if not any(d.iterdir()):
        raise UserError(f"--{flag} {path}: run directory is empty")
    return d


def _seed_number(d: Path) -> int:
    try:
        return int(d.name.removeprefix("seed-"))
    except ValueError:
        return 1 << 30


def expand_run_dirs(flag: str, paths: Sequence[str] | str) -> list[Path]:
    """The training-seed run directories behind --bayes / --det: each path is a run (it has
    checkpoints/) or a train.seeds > 1 run (its seed-<s>/ directories, in seed order; see
    bac.io.rundir.seed_dirs). Every path is checked; duplicates are an error."""
    paths = [paths] if isinstance(paths, str | Path) else list(paths)
    out: list[Path] = []
    for path in paths:
        d = _check_run_dir(flag, str(path))
        seeds = sorted((c for c in d.glob("seed-*") if c.is_dir()), key=_seed_number)
        out += seeds if seeds and not (d / "checkpoints").is_dir() else [d]
    resolved = [p.resolve() for p in out]
    if len(set(resolved)) != len(resolved):
        raise UserError(f"--{flag}: the same run directory is given twice")
    return out


def load_model(flag: str, run_dir: Path, override: bool = False, moments: str = "mean_field",
               mc_samples: int = 32) -> tuple[Model, Any]:
    """(Model, agent) from a run directory; the actor must be of kind `flag` (bayes / det).
    override: eval.uncertainty_override (the authors' least-uncertain-action rule); moments,
    mc_samples: eval.uncertainty_moments / eval.mc_samples (``bac.eval.moments``): the
    covariance every uncertainty number reads. Attacks differentiate the actor's own moments."""
    from bac.agent import load

    try:
        agent = load(run_dir)
    except UserError as e:
        raise UserError(f"--{flag} {run_dir}: {e}") from None
    kind = agent.config.agent.kind
    if kind != flag:
        raise UserError(f"--{flag} {run_dir}: holds a {kind!r} actor, expected {flag!r}")
    return Model.from_agent(flag, agent, override, moments, mc_samples), agent


# ------------------------------------------------------------------------- the output


def output_dir(arg: str | None, command: str) -> Path:
    """--out, or ``runs/<command>-<timestamp>``; checked to be new or empty."""
    from bac.io import rundir

    out = Path(arg) if arg else Path("runs") / time.strftime(f"{command}-%Y%m%d-%H%M%S")
    rundir.check_fresh_out(out, "pick another --out; nothing is overwritten")
    return out


def eval_env(agents: Sequence[Any], say: Callable[[str], None]):
    """The env every model is evaluated in: the first agent's (a warning when the runs were
    trained in different envs)."""
    if len({(a.config.env.name, a.config.env.overrides) for a in agents}) != 1:
        say("warning: the runs were trained in different envs; evaluating in the first one's")
    return agents[0].make_env()


def open_output(out: Path, cfg, agents: Mapping[str, Sequence[Any]], **record) -> dict:
    """Create ``out`` (only now: a failed input check leaves no folder), write the evaluation
    record (``bac.eval.record.write_eval_record``; ``record``: its sections / command) and
    return the timing dict the sweeps fill (backend and device filled in)."""
    out.mkdir(parents=True, exist_ok=True)
    write_eval_record(out, cfg, dict(agents), **record)
    return {"backend": jax.default_backend(), "device": str(jax.devices()[0])}


# ------------------------------------------------------------------------- the sweeps


def run_sweeps(jobs: Mapping[str, Callable[[Callable[[SweepEvent], None]], T]], *,
               programs: int, ticker: str, workers: int,
               on_event: Callable[[SweepEvent], None],
               start_order: Sequence[str] | None = None) -> dict[str, T]:
    """Run ``jobs`` ({name: job(on_event) -> result}) in a pool of ``workers`` threads,
    submitted in ``start_order`` (default: the jobs' order); returns {name: result} in the
    jobs' order. Each job passes the callback it gets to ``evaluate_model(on_event=...)``:
    every event goes to ``on_event``, and ``ticker`` is said every few seconds until
    ``programs`` "compiled" events have come (or the jobs end). A job's exception is raised."""
    from bac.io.progress import start_ticker

    compiled = threading.Event()
    left = [programs]
    lock = threading.Lock()

    def event(ev: SweepEvent) -> None:
        on_event(ev)
        if ev.kind == "compiled":
            with lock:
                left[0] -= 1
                if left[0] <= 0:
                    compiled.set()

    start_ticker(ticker, compiled)
    try:
        with concurrent.futures.ThreadPoolExecutor(workers) as pool:
            futures = {name: pool.submit(jobs[name], event)
                       for name in (start_order or list(jobs))}
            return {name: futures[name].result() for name in jobs}
    finally:
        compiled.set()  # stops the ticker
