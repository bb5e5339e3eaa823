"""The host loop of a training run: chunks of jitted updates, checkpoints, CSV/MCAP, progress.

``train(cfg, out_dir, resume=False, quiet=False)`` trains ``cfg.train.seeds`` seeds in one
program (``jax.vmap`` over keys). With one seed the run directory is ``out_dir``; with N seeds
``out_dir`` holds the resolved config and one ``seed-<s>/`` run directory per seed.
Host work (I/O) happens between chunks of ``log.every_updates`` updates, outside jit.
"""

from __future__ import annotations

import dataclasses
import signal
import time
import warnings
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from bac import a2c, checkpoint, parallel
from bac import config as config_mod
from bac.config import Config
from bac.errors import UserError
from bac.progress import Progress
from bac.runlog import RunLog, truncate_csv


class Components(NamedTuple):
    env: Any
    actor: Any
    critic: Any


def build_env(cfg: Config):
    """The environment a config names (``envs.make(name, **overrides)``)."""
    import envs

    try:
        return envs.make(cfg.env.name, **config_mod.env_overrides(cfg))
    except (TypeError, ValueError) as e:
        msg = str(e).splitlines()[0] if str(e) else type(e).__name__
        raise UserError(msg if msg.startswith("env") else f"env: {msg}") from None


def build_networks(cfg: Config):
    """(actor, critic) networks for ``cfg.agent``."""
    from bac import networks

    a = cfg.agent
    opts = {"batch_norm": a.actor_batch_norm, "mean_std": a.actor_init_std,
            "rho_init": a.actor_rho_init, "softmax": a.softmax_moments}
    if a.actor_channels:
        opts["channels"] = a.actor_channels
    try:
        actor = networks.make_actor(kind=a.kind, layout=a.actor_layout, **opts)
        critic = networks.make_critic(kind=a.critic_kind)
    except (TypeError, ValueError) as e:
        raise UserError(f"agent: {str(e).splitlines()[0]}") from None
    return actor, critic


def build(cfg: Config) -> Components:
    return Components(build_env(cfg), *build_networks(cfg))


def seed_dirs(cfg: Config, out: Path) -> list[Path]:
    if cfg.train.seeds == 1:
        return [out]
    return [out / f"seed-{cfg.train.seed + i}" for i in range(cfg.train.seeds)]


def seed_keys(cfg: Config) -> jax.Array:
    """Raw PRNG keys [S, 2], one per seed."""
    return jnp.stack([jax.random.PRNGKey(cfg.train.seed + i) for i in range(cfg.train.seeds)])


def default_out_dir(cfg: Config, root: str | Path = "runs") -> Path:
    stamp = time.strftime("%Y%m%d-%H%M%S")
    return Path(root) / f"{cfg.agent.kind}-{cfg.env.name}-{stamp}"


# --------------------------------------------------------------------------------------------
# run directory checks (before anything is written)


def check_fresh_out(out: Path) -> None:
    if out.exists() and not out.is_dir():
        raise UserError(f"--out {out}: exists and is not a directory")
    if out.is_dir() and any(out.iterdir()):
        raise UserError(f"--out {out}: directory exists and is not empty "
                        "(use --resume to continue it, or pick another --out)")


def resume_config(run_dir: Path) -> Config:
    """The resolved config a run directory was started with."""
    if not run_dir.is_dir():
        raise UserError(f"--resume {run_dir}: no such run directory")
    path = run_dir / "config.toml"
    if not path.is_file():
        raise UserError(f"--resume {run_dir}: not a run directory (no config.toml)")
    cfg = config_mod.load(path)
    for d in seed_dirs(cfg, run_dir):
        if not checkpoint.list_steps(d / "checkpoints"):
            raise UserError(f"--resume {run_dir}: no checkpoint in {d / 'checkpoints'}")
    return cfg


# --------------------------------------------------------------------------------------------
# state <-> per-seed checkpoints


def _seed_slice(tree, i: int):
    return jax.tree.map(lambda x: x[i], tree)


def _seed_hash(cfg: Config, i: int) -> str:
    """Config hash of seed ``i``'s run directory (its own config.toml)."""
    if cfg.train.seeds == 1:
        return config_mod.config_hash(cfg)
    return config_mod.config_hash(config_mod.with_seed(cfg, cfg.train.seed + i))


def save_all(cfg: Config, dirs: list[Path], ts, meta: dict) -> None:
    host = parallel.to_host(ts)  # every process joins the gather; only process 0 writes
    if not parallel.is_main_process():
        return
    step = int(np.asarray(host.update)[0])
    for i, d in enumerate(dirs):
        m = {**meta, "seed": cfg.train.seed + i, "config_hash": _seed_hash(cfg, i)}
        checkpoint.save(d / "checkpoints", step, _seed_slice(host, i)._asdict(), m,
                        keep=cfg.train.keep_checkpoints)


def load_all(cfg: Config, dirs: list[Path], template):
    """Latest common checkpoint of every seed, stacked like ``template``; returns (ts, meta)."""
    steps = [set(checkpoint.list_steps(d / "checkpoints")) for d in dirs]
    common = sorted(set.intersection(*steps))
    if not common:
        raise UserError("--resume: the seed directories share no checkpoint step")
    step = common[-1]
    trees, metas = [], []
    for i, d in enumerate(dirs):
        tree, meta = checkpoint.load(d / "checkpoints", _seed_slice(template, i)._asdict(), step)
        if meta.get("config_hash") != _seed_hash(cfg, i):
            raise UserError(f"--resume: {d / 'checkpoints'} was written with another config "
                            f"(hash {meta.get('config_hash')}, config.toml {_seed_hash(cfg, i)})")
        trees.append(a2c.TrainState(**tree))
        metas.append(meta)
    ts = jax.tree.map(lambda *xs: jnp.stack(xs), *trees)
    return ts, metas[0]


# --------------------------------------------------------------------------------------------
# signals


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
    walls = getattr(env_state, "walls", None)
    if walls is None:
        return [np.asarray(comp.env.walls)] * n_seeds
    w = np.asarray(parallel.to_host(walls[:, 0]))  # env 0 only: no gather of every env
    return [w[i] for i in range(n_seeds)]


def train(cfg: Config, out_dir: str | Path | None = None, *, resume: bool = False,
          quiet: bool = False, components: Components | None = None,
          stop_after_updates: int | None = None) -> Path:
    """Train (or resume) a run; returns the run directory (the parent when seeds > 1).

    ``components`` overrides the env and networks (tests); ``stop_after_updates`` ends the loop
    early after that many updates in total (tests of resume), as if interrupted.
    """
    out = Path(out_dir) if out_dir is not None else default_out_dir(cfg)
    if resume:
        cfg = resume_config(out)
    else:
        check_fresh_out(out)
    t = cfg.train
    parallel.initialize_distributed(t.coordinator_address, t.num_processes, t.process_id)
    mesh = parallel.make_mesh(t.devices, t.num_envs)
    comp = components or build(cfg)  # validates env overrides before anything is written
    dirs = seed_dirs(cfg, out)
    trainer = a2c.make_train(cfg, comp.env, comp.actor, comp.critic)
    ts, shardings = init_state(cfg, trainer, mesh)
    meta = {"t0_ns": time.time_ns(), "config_toml": config_mod.to_toml(cfg),
            "devices": mesh.size}
    if resume:
        ts, old = load_all(cfg, dirs, ts)
        ts = jax.device_put(ts, shardings)
        meta["t0_ns"] = old.get("t0_ns", meta["t0_ns"])
        if parallel.is_main_process():
            for d in dirs:
                truncate_csv(d / "metrics.csv", int(old["step"]))
    elif parallel.is_main_process():
        _write_configs(cfg, out, dirs)
    runner = Chunks(trainer, shardings, parallel.replicated(mesh))
    _run_loop(cfg, comp, runner, ts, dirs, meta, quiet, resume, stop_after_updates)
    return out


def _write_configs(cfg: Config, out: Path, dirs: list[Path]) -> None:
    out.mkdir(parents=True, exist_ok=True)
    (out / "config.toml").write_text(config_mod.to_toml(cfg))
    if cfg.train.seeds > 1:
        for i, d in enumerate(dirs):
            d.mkdir(parents=True, exist_ok=True)
            (d / "config.toml").write_text(
                config_mod.to_toml(config_mod.with_seed(cfg, cfg.train.seed + i)))


def init_state(cfg: Config, trainer, mesh):
    """Fresh train state of every seed, laid out on ``mesh``; returns (state, shardings)."""
    keys = seed_keys(cfg)
    shardings = parallel.state_shardings(mesh, jax.eval_shape(jax.vmap(trainer.init), keys))
    return jax.jit(jax.vmap(trainer.init), out_shardings=shardings)(keys), shardings


class Chunks:
    """jit(vmap(run n updates)) over the device mesh, compiled once per chunk length.

    The state keeps its shardings (envs split over devices, the rest replicated); metrics and
    traces come back replicated, so every process can read them.
    """

    def __init__(self, trainer, shardings, replicated):
        self.trainer, self.shardings, self.replicated = trainer, shardings, replicated
        self.cache: dict = {}

    def __call__(self, n: int):
        if n not in self.cache:
            self.cache[n] = jax.jit(
                jax.vmap(lambda ts: self.trainer.run(ts, n)), donate_argnums=0,
                in_shardings=(self.shardings,),
                out_shardings=(self.shardings, self.replicated, self.replicated))
        return self.cache[n]


def _run_loop(cfg, comp, chunks, ts, dirs, meta, quiet, resume, stop_after):
    total = cfg.num_updates
    done = int(np.asarray(jax.device_get(ts.update))[0])
    end = total if stop_after is None else min(total, stop_after)
    n_seeds = cfg.train.seeds
    logs: list[RunLog] = []
    main = parallel.is_main_process()  # other processes compute but write nothing
    progress = Progress(total, done, cfg.steps_per_update * n_seeds, quiet or not main)
    counts = ts.stats.get("nonfinite_updates") if isinstance(ts.stats, dict) else None
    nonfinite = ([0] * n_seeds if counts is None
                 else [int(c) for c in np.asarray(parallel.to_host(counts))])
    try:
        with _StopFlag() as stop:
            logs = [None] * len(dirs) if main else []  # opened once metric names are known
            while done < end and stop.signum is None:
                n = min(cfg.log.every_updates, end - done)
                t = time.perf_counter()
                ts, metrics, trace = chunks(n)(ts)
                metrics, trace = jax.device_get((metrics, trace))
                rate = n * cfg.steps_per_update * n_seeds / (time.perf_counter() - t)
                if main and logs[0] is None:
                    logs = _open_logs(cfg, dirs, metrics, meta, resume, done,
                                      getattr(comp.env, "control_dt", 0.1),
                                      getattr(getattr(comp.env, "mapper", None), "geometry", None))
                if "nonfinite_updates" in metrics:
                    nonfinite = _warn_nonfinite(metrics, nonfinite, logs if main else [],
                                                progress)
                walls = _walls(comp, ts.env_state, n_seeds)
                for i, lg in enumerate(logs if main else []):
                    lg.record(_seed_slice(metrics, i), _seed_slice(trace, i), walls[i],
                              rate / n_seeds)
                prev, done = done, done + n
                progress.advance(n, rate, float(np.mean(metrics["moving_average_reward"][:, -1])))
                if done == total or prev // cfg.train.checkpoint_every_updates != \
                        done // cfg.train.checkpoint_every_updates:
                    save_all(cfg, dirs, ts, meta)
                    for lg in logs:
                        lg.log(done, f"checkpoint at update {done}")
            if stop.signum is not None and done < total:
                save_all(cfg, dirs, ts, meta)
                for lg in logs:
                    if lg is not None:
                        lg.log(done, f"stopped by signal {stop.signum} at update {done}; "
                                     "checkpoint saved", "warning")
                progress.write(f"stopped at update {done}/{total}; resume with --resume")
            elif done >= total:
                for lg in logs:
                    if lg is not None:
                        lg.log(done, f"finished: {done} updates")
    finally:
        progress.close()
        for lg in logs:
            if lg is not None:
                lg.close()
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


def _open_logs(cfg, dirs, metrics, meta, resume, done, dt_s, map_geometry=None) -> list[RunLog]:
    logs = []
    for d in dirs:
        lg = RunLog(d, list(metrics), steps_per_update=cfg.steps_per_update,
                    rollout_steps=cfg.agent.rollout_steps, t0_ns=meta["t0_ns"], mcap=cfg.log.mcap,
                    trajectory_points=cfg.log.trajectory_points,
                    segment_updates=cfg.log.segment_updates, dt_s=dt_s,
                    map_geometry=map_geometry, image_every=cfg.log.image_every_updates)
        lg.log(done, ("resumed" if resume else "started") + f" at update {done}: "
               f"{cfg.agent.kind} on {cfg.env.name}, {cfg.train.num_envs} envs")
        logs.append(lg)
    return logs


def replace_train(cfg: Config, **kw) -> Config:
    """``cfg`` with train fields replaced (helper for scripts)."""
    return dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, **kw))
