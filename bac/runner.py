"""The host loop of a training run: chunks of jitted updates, checkpoints, CSV/MCAP, progress.

``train(cfg, out_dir, resume=False, quiet=False)`` trains ``cfg.train.seeds`` seeds in one
program (``bac.program``). With one seed the run directory is ``out_dir``; with N seeds
``out_dir`` holds the resolved config and one ``seed-<s>/`` run directory per seed.
Host work (I/O) happens between chunks of ``log.every_updates`` updates, outside jit; a
signal ends the loop between chunks (``bac.stopping``).
"""

from __future__ import annotations

import dataclasses
import sys
import time
import warnings
from pathlib import Path
from typing import NamedTuple

import jax
import numpy as np

from bac.base import config as config_mod
from bac.base import parallel
from bac.base.config import Config
from bac.base.errors import UserError
from bac.build import Components, build
from bac.io import rundir
from bac.io.progress import Progress
from bac.io.runlog import RunLog
from bac.program import Chunks, Program, chunk_updates, make_program
from bac.stopping import StopFlag, Stopped, StoppedCompiling, compile_interruptibly


def train(cfg: Config, out_dir: str | Path | None = None, *, resume: bool = False,
          quiet: bool = False, components: Components | None = None,
          stop_after_updates: int | None = None) -> Path:
    """Train (or resume) a run; returns the run directory (the parent when seeds > 1).

    With ``resume``, ``cfg`` may be None (the run's own config.toml) or that config with only
    ``train.total_env_steps`` (to extend the run) or ``log.*`` changed; training continues from
    the newest intact checkpoint (saying so when newer ones are unreadable). A finished run
    prints that it is finished and returns at once.

    Raises ``Stopped`` when SIGINT/SIGTERM ended the run early (after saving a checkpoint).
    ``components`` overrides the env and networks (tests); ``stop_after_updates`` ends the loop
    early after that many updates in total (tests of resume), as if interrupted.
    """
    t_start = time.perf_counter()
    if out_dir is None and cfg is None:
        raise UserError("train: a config or a run directory to resume is required")
    out = Path(out_dir) if out_dir is not None else rundir.default_out_dir(cfg)
    prep = rundir.prepare(cfg, out, resume)  # reads files only
    cfg, found = prep.cfg, prep.found  # found: the checkpoint a resume continues from
    t = cfg.train
    # before anything asks JAX which process this is (that would start the backend)
    parallel.initialize_distributed(t.coordinator_address, t.num_processes, t.process_id)
    if found is not None and found.step >= cfg.num_updates:
        _say(f"{out}: run is finished ({found.step} of {cfg.num_updates} updates, "
             f"{found.step * cfg.steps_per_update} env-steps); extend it with --resume {out} "
             f"--set train.total_env_steps=N")
        return out
    cfg = as_run(cfg, found.step if found is not None else 0, say=_say)  # config.toml's values
    for reason in found.skipped if found is not None else ():
        _say(f"skipping unreadable checkpoint: {reason}")
    missing = [p for p in (out, *out.parents) if not p.exists()]  # what a fresh run creates

    mesh = parallel.make_mesh(t.devices, t.num_envs)
    comp = components or build(cfg)  # validates env overrides before anything is written
    dirs = rundir.seed_dirs(cfg, out)
    program = make_program(cfg, comp, mesh)
    ts, meta, step = _first_state(cfg, program, dirs, found)
    if parallel.is_main_process():
        prep.write(cfg, dirs, meta["config_toml"], step)
    _say(_start_line(cfg, out, found))  # after every input check: a bad input stays one line

    trip = Trip(cfg=cfg, comp=comp, chunks=program.chunks, dirs=dirs, meta=meta, quiet=quiet,
                resume=resume, stop_after=stop_after_updates, out=out, t_start=t_start)
    try:
        _run_loop(trip, ts)
    except StoppedCompiling:
        if not resume and parallel.is_main_process():
            _remove_fresh(out, missing)
        raise
    return out


def _first_state(cfg: Config, program: Program, dirs: list[Path], found: rundir.Intact | None):
    """(train state, checkpoint meta, update) the loop starts from: every seed's fresh state,
    or the ``found`` checkpoint's, laid out on the mesh; the meta keeps a resumed run's t0."""
    ts = program.init_state(cfg)
    meta = {"t0_ns": time.time_ns(), "config_toml": config_mod.to_toml(cfg),  # the one to_toml
            "devices": program.mesh.size}
    if found is None:
        return ts, meta, 0
    ts, old = rundir.load_all(cfg, dirs, ts, found)
    meta["t0_ns"] = old.get("t0_ns", meta["t0_ns"])
    return jax.device_put(ts, program.shardings), meta, int(old["step"])


def _start_line(cfg: Config, out: Path, found: rundir.Intact | None) -> str:
    """The line a run starts with: a fresh run's size, or where a resume continues."""
    if found is None:
        return f"training {cfg.num_updates} updates; run directory {out}"
    newest = "the newest intact checkpoint, " if found.skipped else ""
    return f"resuming {out} from {newest}update {found.step} of {cfg.num_updates}"


def as_run(cfg: Config, done: int = 0, say=None) -> Config:
    """``cfg`` with the values the run will actually use, so config.toml records them:
    ``train.total_env_steps`` rounded up to whole updates, and ``log.every_updates`` lowered
    to the largest divisor of the ``num_updates - done`` remaining updates (``chunk_updates``).
    ``say(line)`` is told of each change."""
    total = cfg.num_updates * cfg.steps_per_update
    if total != cfg.train.total_env_steps:
        if say is not None:
            say(f"train.total_env_steps = {cfg.train.total_env_steps} runs as {total} "
                f"({cfg.num_updates} whole updates of {cfg.steps_per_update} env steps); "
                "config.toml records that")
        cfg = config_mod.with_train(cfg, total_env_steps=total)
    remaining = max(1, cfg.num_updates - done)
    chunk = chunk_updates(remaining, cfg.log.every_updates)
    if chunk != cfg.log.every_updates:
        if say is not None:
            say(f"log.every_updates = {cfg.log.every_updates} runs as {chunk}: the largest "
                f"divisor of the {remaining} remaining updates not above it (equal chunks "
                "compile once; config.toml records that)")
        cfg = dataclasses.replace(cfg, log=dataclasses.replace(cfg.log, every_updates=chunk))
    return cfg


def _remove_fresh(out: Path, missing: list[Path]) -> None:
    """Undo a fresh run stopped while compiling: remove what it wrote in ``out`` (new or empty
    when the run started, so everything in it is the run's) and the folders it created."""
    import shutil

    if out.is_dir():
        for p in out.iterdir():
            shutil.rmtree(p) if p.is_dir() and not p.is_symlink() else p.unlink()
    for p in missing:  # deepest first; only empty folders go
        try:
            p.rmdir()
        except OSError:
            break


def _say(line: str) -> None:
    """One line to stderr (process 0 only)."""
    if parallel.is_main_process():
        print(f"bac: {line}", file=sys.stderr, flush=True)


# --------------------------------------------------------------------------------------------
# the loop


class Trip(NamedTuple):
    """What one training trip (a fresh start or a resume) hands its host loop."""

    cfg: Config  # as run (``as_run``)
    comp: Components
    chunks: Chunks
    dirs: list[Path]  # one run directory per seed
    meta: dict  # t0_ns, config_toml, devices: saved with every checkpoint
    quiet: bool
    resume: bool
    stop_after: int | None  # end after this many updates in total (tests), else None
    out: Path
    t_start: float  # perf_counter() when train() began


def _walls(comp: Components, env_state, n_seeds: int) -> list[np.ndarray]:
    """Current walls [K, 5] of env 0 of each seed."""
    if comp.env.walls is not None:  # a fixed world: every state holds these walls
        return [np.asarray(comp.env.walls)] * n_seeds
    w = np.asarray(parallel.to_host(env_state.walls[:, 0]))  # env 0 only: no gather of every env
    return [w[i] for i in range(n_seeds)]


def _run_loop(trip: Trip, ts):
    cfg, dirs = trip.cfg, trip.dirs
    total = cfg.num_updates
    done = int(np.asarray(jax.device_get(ts.update))[0])
    end = total if trip.stop_after is None else min(total, trip.stop_after)
    n_seeds = cfg.train.seeds
    logs: list[RunLog] = []
    main = parallel.is_main_process()  # other processes compute but write nothing
    progress = Progress(total, done, cfg.steps_per_update * n_seeds, trip.quiet, silent=not main)
    counts = ts.stats.get("nonfinite_updates") if isinstance(ts.stats, dict) else None
    nonfinite = ([0] * n_seeds if counts is None
                 else [int(c) for c in np.asarray(parallel.to_host(counts))])
    chunk = chunk_updates(total - done, cfg.log.every_updates)  # as_run made them equal
    reward = float("nan")
    try:
        with StopFlag() as stop:
            logs = [None] * len(dirs) if main else []  # opened once metric names are known
            if done < end:
                with progress.compiling(chunk):
                    compile_interruptibly(trip.chunks, chunk, ts, stop, trip.out, done,
                                          trip.resume)
            while done < end and stop.signum is None:
                n = min(chunk, end - done)  # shorter only with stop_after_updates (tests)
                t = time.perf_counter()
                ts, metrics, trace = trip.chunks(n)(ts)
                metrics, trace = jax.device_get((metrics, trace))
                rate = n * cfg.steps_per_update * n_seeds / (time.perf_counter() - t)
                if main and logs[0] is None:
                    logs = RunLog.open_all(cfg, dirs, metrics, trip.comp.env,
                                           t0_ns=trip.meta["t0_ns"], resume=trip.resume,
                                           done=done)
                if "nonfinite_updates" in metrics:
                    nonfinite = _warn_nonfinite(metrics, nonfinite, logs if main else [],
                                                progress)
                walls = _walls(trip.comp, ts.env_state, n_seeds)
                for i, lg in enumerate(logs if main else []):
                    lg.record(rundir.seed_slice(metrics, i), rundir.seed_slice(trace, i),
                              walls[i], rate / n_seeds)
                prev, done = done, done + n
                reward = float(np.mean(metrics["moving_average_reward"][:, -1]))
                progress.advance(n, rate, reward)
                if done == total or prev // cfg.train.checkpoint_every_updates != \
                        done // cfg.train.checkpoint_every_updates:
                    rundir.save_all(cfg, dirs, ts, trip.meta)
                    for lg in logs:
                        lg.log(done, f"checkpoint at update {done}")
            if stop.signum is not None and done < total:
                rundir.save_all(cfg, dirs, ts, trip.meta)
                for lg in logs:
                    if lg is not None:
                        lg.log(done, f"stopped by signal {stop.signum} at update {done}; "
                                     "checkpoint saved", "warning")
                progress.close()
                raise Stopped(stop.signum, trip.out, done)
            elif done >= total:
                for lg in logs:
                    if lg is not None:
                        lg.log(done, f"finished: {done} updates")
    finally:
        progress.close()
        for lg in logs:
            if lg is not None:
                lg.close()
    if done >= total and stop.signum is not None:
        progress.write(f"signal {stop.signum} arrived during the last chunk; the run finished "
                       "anyway (nothing to resume)")
    if done >= total:
        progress.write(summary_line(cfg, done, time.perf_counter() - trip.t_start, reward,
                                    trip.out))
    return ts


def _warn_nonfinite(metrics, seen: list[int], logs, progress) -> list[int]:
    """Warn (stderr, progress line, each seed's MCAP /log) when a chunk skipped non-finite
    updates; ``seen`` is the cumulative count per seed before the chunk. Returns the new counts."""
    counts = np.asarray(metrics["nonfinite_updates"])  # [S, U], cumulative
    now = [int(c) for c in counts[:, -1]]
    for i, (before, after) in enumerate(zip(seen, now, strict=True)):
        if after > before:
            msg = (f"seed {i}: skipped {after - before} update(s) with a non-finite loss or "
                   f"gradient in updates up to {int(metrics['update'][i][-1])} "
                   f"({after} in total); parameters kept")
            warnings.warn(msg, RuntimeWarning, stacklevel=2)
            progress.write("warning: " + msg)
            if i < len(logs) and logs[i] is not None:
                logs[i].log(int(metrics["update"][i][-1]), msg, "warning")
    return now


def summary_line(cfg: Config, done: int, wall_s: float, reward: float, out: Path) -> str:
    """The line a finished run ends with: env-steps, wall time, final reward, where files are."""
    seeds = cfg.train.seeds
    steps = f"{done * cfg.steps_per_update} env-steps" + (f" x {seeds} seeds" if seeds > 1 else "")
    files = "config.toml, metrics.csv, checkpoints/" + (", train-*.mcap" if cfg.log.mcap else "")
    where = f"{out}/seed-*/" if seeds > 1 else f"{out}/"
    avg = " (mean over seeds)" if seeds > 1 else ""
    return (f"done: {done} updates, {steps} in {wall_s:.0f}s; final moving-average reward "
            f"{reward:.3f}{avg}; files in {where} ({files})")
