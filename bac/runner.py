"""The host loop of a training run: chunks of jitted updates, checkpoints, CSV/MCAP, progress.

``train(cfg, out_dir, resume=False, quiet=False)`` trains ``cfg.train.seeds`` seeds in one
program (``jax.vmap`` or ``lax.map`` over keys: ``seeds_loop``). With one seed the run
directory is ``out_dir``; with N seeds ``out_dir`` holds the resolved config and one
``seed-<s>/`` run directory per seed.
Host work (I/O) happens between chunks of ``log.every_updates`` updates, outside jit.
"""

from __future__ import annotations

import dataclasses
import signal
import sys
import time
import warnings
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from bac.base import config as config_mod
from bac.base import parallel
from bac.base.config import Config
from bac.base.errors import UserError
from bac.build import Components, build
from bac.io import rundir
from bac.io.progress import Progress
from bac.io.runlog import RunLog
from bac.rl import a2c


def seed_keys(cfg: Config) -> jax.Array:
    """Raw PRNG keys [S, 2], one per seed."""
    return jnp.stack([jax.random.PRNGKey(cfg.train.seed + i) for i in range(cfg.train.seeds)])


def seeds_loop(cfg: Config) -> str:
    """``"vmap"`` or ``"map"``: how one program runs the seeds (``train.seeds_loop``).

    vmap batches every op over the seeds, so each conv has per-seed weights, which XLA:CPU
    lowers to a grouped convolution: on 2 CPU cores five mapped seeds trained as fast (Bayes)
    or 1.13x faster (DET) than five vmapped ones on an idle box, and 1.26-1.34x faster under
    load (experiments/results/benchmarks/cpu/README.md). ``"auto"`` is "map" on CPU and "vmap"
    elsewhere; one seed is always vmapped (the program of a single run is unchanged).
    """
    mode = cfg.train.seeds_loop
    if cfg.train.seeds == 1:
        return "vmap"
    if mode == "auto":
        return "map" if jax.default_backend() == "cpu" else "vmap"
    return mode


def over_seeds(fn, loop: str):
    """``fn`` of one seed's pytree, applied over the leading seed axis by ``loop``."""
    if loop == "vmap":
        return jax.vmap(fn)
    return lambda tree: jax.lax.map(fn, tree)


# --------------------------------------------------------------------------------------------
# signals


class Stopped(Exception):  # noqa: N818 - it is an outcome, not a failure
    """A run stopped by SIGINT/SIGTERM after saving its checkpoint; ``signum`` says which.

    The CLI turns it into exit status 128 + signum (130 for SIGINT, 143 for SIGTERM).
    """

    def __init__(self, signum: int, run_dir: Path, update: int):
        super().__init__(f"stopped by signal {signum} at update {update}; checkpoint saved in "
                         f"{run_dir}")
        self.signum, self.run_dir, self.update = signum, run_dir, update


class StoppedCompiling(Stopped):
    """SIGINT/SIGTERM while the first chunk compiled: the run stopped at once, before any
    update; a fresh run's directory is removed again (a resumed run keeps its files).

    The compile itself cannot be interrupted (it runs in XLA); it is left running in a daemon
    thread, so the CLI ends the process with ``os._exit`` after printing its line.
    """

    def __init__(self, signum: int, run_dir: Path, update: int, resume: bool):
        Exception.__init__(self, f"stopped by signal {signum} while compiling, before update "
                           f"{update + 1}; " + (f"{run_dir} is as it was" if resume else
                                                f"nothing written ({run_dir} removed)"))
        self.signum, self.run_dir, self.update, self.resume = signum, run_dir, update, resume


def _compile_interruptibly(chunks, n: int, ts, stop, out: Path, done: int, resume: bool):
    """``chunks.compile(n, ts)`` in a thread, so the main thread keeps handling signals: a
    SIGINT/SIGTERM meanwhile raises StoppedCompiling at once (XLA does not return until a
    compile ends, which takes minutes on a loaded CPU)."""
    import threading

    errors: list[BaseException] = []

    def target():
        try:
            chunks.compile(n, ts)
        except BaseException as e:  # re-raised in the main thread
            errors.append(e)

    thread = threading.Thread(target=target, name="bac-compile", daemon=True)
    thread.start()
    while thread.is_alive():
        thread.join(0.1)
        if stop.signum is not None:
            raise StoppedCompiling(stop.signum, out, done, resume)
    if errors:
        raise errors[0]


class _StopFlag:
    """SIGINT/SIGTERM set a flag; the loop stops cleanly after the current chunk."""

    def __init__(self):
        self.signum = None
        self._old = {}

    def __enter__(self):
        for s in (signal.SIGINT, signal.SIGTERM):
            try:
                self._old[s] = signal.signal(s, self._handle)
            except ValueError:  # not the main thread
                pass
        return self

    def _handle(self, signum, frame):
        if self.signum is not None and signum == signal.SIGINT:
            raise KeyboardInterrupt  # second Ctrl-C: stop now
        self.signum = signum

    def __exit__(self, *exc):
        for s, h in self._old.items():
            signal.signal(s, h)
        return False


# --------------------------------------------------------------------------------------------
# the loop


def _walls(comp: Components, env_state, n_seeds: int) -> list[np.ndarray]:
    """Current walls [K, 5] of env 0 of each seed."""
    if comp.env.walls is not None:  # a fixed world: every state holds these walls
        return [np.asarray(comp.env.walls)] * n_seeds
    w = np.asarray(parallel.to_host(env_state.walls[:, 0]))  # env 0 only: no gather of every env
    return [w[i] for i in range(n_seeds)]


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
    prep = rundir.prepare(cfg, out, resume)
    cfg, found = prep.cfg, prep.found
    t = cfg.train
    # before anything asks JAX which process this is (that would start the backend)
    parallel.initialize_distributed(t.coordinator_address, t.num_processes, t.process_id)
    if found is None or found.step < cfg.num_updates:  # what runs is what config.toml records
        cfg = as_run(cfg, found.step if found is not None else 0, say=_say)
    if found is not None:
        if found.step >= cfg.num_updates:
            _say(f"{out}: run is finished ({found.step} of {cfg.num_updates} updates, "
                 f"{found.step * cfg.steps_per_update} env-steps); extend it with --resume {out} "
                 f"--set train.total_env_steps=N")
            return out
        for reason in found.skipped:
            _say(f"skipping unreadable checkpoint: {reason}")
    newest = "the newest intact checkpoint, " if found is not None and found.skipped else ""
    start = (f"training {cfg.num_updates} updates; run directory {out}" if found is None else
             f"resuming {out} from {newest}update {found.step} of {cfg.num_updates}")
    missing = [p for p in (out, *out.parents) if not p.exists()]  # what a fresh run creates
    mesh = parallel.make_mesh(t.devices, t.num_envs)
    comp = components or build(cfg)  # validates env overrides before anything is written
    dirs = rundir.seed_dirs(cfg, out)
    program = make_program(cfg, comp, mesh)
    ts, shardings = program.init_state(cfg), program.shardings
    meta = {"t0_ns": time.time_ns(), "config_toml": config_mod.to_toml(cfg),  # the one to_toml
            "devices": mesh.size}
    step = 0
    if resume:
        ts, old = rundir.load_all(cfg, dirs, ts, found)
        ts = jax.device_put(ts, shardings)
        meta["t0_ns"] = old.get("t0_ns", meta["t0_ns"])
        step = int(old["step"])
    if parallel.is_main_process():
        prep.write(cfg, dirs, meta["config_toml"], step)
    _say(start)  # after every input check: a bad input stays a one-line error
    chunks = program.chunks
    trip = Trip(cfg, comp, chunks, dirs, meta,
                quiet, resume, stop_after_updates, out, t_start)
    try:
        _run_loop(trip, ts)
    except StoppedCompiling:
        if not resume and parallel.is_main_process():
            _remove_fresh(out, missing)
        raise
    return out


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
        cfg = replace_train(cfg, total_env_steps=total)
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




def chunk_updates(remaining: int, every: int) -> int:
    """Updates per host chunk: the largest divisor of ``remaining`` not above ``every``.

    Every chunk then has the same length, so the chunk program compiles once (a shorter last
    chunk would compile a second program, which costs as much as the first).
    """
    every = max(1, min(every, remaining))
    return next(n for n in range(every, 0, -1) if remaining % n == 0)


class Chunks:
    """jit(over the seeds(run n updates)) over the device mesh, compiled once per chunk length.

    The state keeps its shardings (envs split over devices, the rest replicated); metrics and
    traces come back replicated, so every process can read them. ``compile(n, ts)`` compiles
    ahead of time (so the caller can time it; ``lower(n, ts)`` stops before the compile);
    ``__call__(n)`` returns the program. ``loop``:
    ``seeds_loop``'s "vmap" or "map".
    """

    def __init__(self, trainer, shardings, replicated, loop: str = "vmap"):
        self.trainer, self.shardings, self.replicated = trainer, shardings, replicated
        self.loop = loop
        self.cache: dict = {}

    def _jit(self, n: int):
        return jax.jit(
            over_seeds(lambda ts: self.trainer.run(ts, n), self.loop), donate_argnums=0,
            in_shardings=(self.shardings,),
            out_shardings=(self.shardings, self.replicated, self.replicated))

    def lower(self, n: int, ts):
        """The chunk of ``n`` updates traced and lowered for the state ``ts`` (not cached:
        ``compile`` caches what it compiles)."""
        return self._jit(n).lower(ts)

    def compile(self, n: int, ts) -> None:
        if n not in self.cache:
            self.cache[n] = self.lower(n, ts).compile()

    def __call__(self, n: int):
        if n not in self.cache:
            self.cache[n] = self._jit(n)
        return self.cache[n]


class Program(NamedTuple):
    """A run's training program before its state (``make_program``): the trainer, the device
    mesh, the train state's shardings over it, and the chunks of updates."""

    trainer: Any
    mesh: Any
    shardings: Any
    chunks: Chunks

    def init_program(self):
        """``jit(vmap(trainer.init))``: the seeds' keys (``seed_keys``) -> their fresh train
        state, laid out on the mesh (not run; a script can lower and time it)."""
        return jax.jit(jax.vmap(self.trainer.init), out_shardings=self.shardings)

    def init_state(self, cfg: Config):
        """Fresh train state of every seed, laid out on the mesh."""
        return self.init_program()(seed_keys(cfg))


def make_program(cfg: Config, comp: Components, mesh=None) -> Program:
    """The training program of ``cfg`` over ``comp`` (env and networks), as ``train`` runs it:
    the trainer, the mesh (default: ``train.devices`` devices for ``train.num_envs`` envs), the
    state's shardings and the chunks (``seeds_loop``). The benchmark scripts build theirs here."""
    trainer = a2c.make_train(cfg, comp.env, comp.actor, comp.critic)
    mesh = parallel.make_mesh(cfg.train.devices, cfg.train.num_envs) if mesh is None else mesh
    shardings = parallel.state_shardings(
        mesh, jax.eval_shape(jax.vmap(trainer.init), seed_keys(cfg)))
    chunks = Chunks(trainer, shardings, parallel.replicated(mesh), seeds_loop(cfg))
    return Program(trainer, mesh, shardings, chunks)


class Trip(NamedTuple):
    """What one training trip's host loop works with (built by ``train``)."""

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


def _run_loop(trip: Trip, ts):
    cfg, comp, chunks, dirs, meta = trip.cfg, trip.comp, trip.chunks, trip.dirs, trip.meta
    quiet, resume, stop_after, out, t_start = (trip.quiet, trip.resume, trip.stop_after,
                                               trip.out, trip.t_start)
    total = cfg.num_updates
    done = int(np.asarray(jax.device_get(ts.update))[0])
    end = total if stop_after is None else min(total, stop_after)
    n_seeds = cfg.train.seeds
    logs: list[RunLog] = []
    main = parallel.is_main_process()  # other processes compute but write nothing
    progress = Progress(total, done, cfg.steps_per_update * n_seeds, quiet, silent=not main)
    counts = ts.stats.get("nonfinite_updates") if isinstance(ts.stats, dict) else None
    nonfinite = ([0] * n_seeds if counts is None
                 else [int(c) for c in np.asarray(parallel.to_host(counts))])
    chunk = chunk_updates(total - done, cfg.log.every_updates)  # as_run made them equal
    reward = float("nan")
    try:
        with _StopFlag() as stop:
            logs = [None] * len(dirs) if main else []  # opened once metric names are known
            if done < end:
                with progress.compiling(chunk):
                    _compile_interruptibly(chunks, chunk, ts, stop, out, done, resume)
            while done < end and stop.signum is None:
                n = min(chunk, end - done)  # shorter only with stop_after_updates (tests)
                t = time.perf_counter()
                ts, metrics, trace = chunks(n)(ts)
                metrics, trace = jax.device_get((metrics, trace))
                rate = n * cfg.steps_per_update * n_seeds / (time.perf_counter() - t)
                if main and logs[0] is None:
                    logs = RunLog.open_all(cfg, dirs, metrics, comp.env, t0_ns=meta["t0_ns"],
                                           resume=resume, done=done)
                if "nonfinite_updates" in metrics:
                    nonfinite = _warn_nonfinite(metrics, nonfinite, logs if main else [],
                                                progress)
                walls = _walls(comp, ts.env_state, n_seeds)
                for i, lg in enumerate(logs if main else []):
                    lg.record(rundir.seed_slice(metrics, i), rundir.seed_slice(trace, i),
                              walls[i], rate / n_seeds)
                prev, done = done, done + n
                reward = float(np.mean(metrics["moving_average_reward"][:, -1]))
                progress.advance(n, rate, reward)
                if done == total or prev // cfg.train.checkpoint_every_updates != \
                        done // cfg.train.checkpoint_every_updates:
                    rundir.save_all(cfg, dirs, ts, meta)
                    for lg in logs:
                        lg.log(done, f"checkpoint at update {done}")
            if stop.signum is not None and done < total:
                rundir.save_all(cfg, dirs, ts, meta)
                for lg in logs:
                    if lg is not None:
                        lg.log(done, f"stopped by signal {stop.signum} at update {done}; "
                                     "checkpoint saved", "warning")
                progress.close()
                raise Stopped(stop.signum, out, done)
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
        progress.write(summary_line(cfg, done, time.perf_counter() - t_start, reward, out))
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


def replace_train(cfg: Config, **kw) -> Config:
    """``cfg`` with train fields replaced (helper for scripts)."""
    return dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, **kw))
