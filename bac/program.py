"""A run's training program: jit(over the seeds(a chunk of updates)) over the device mesh.

``make_program(cfg, comp)`` is what ``bac.runner.train`` runs and what the benchmark scripts
time: the trainer (``bac.rl.a2c.make_train``), the mesh, the train state's shardings over it
and the ``Chunks`` of updates. The seeds run in one program (``seeds_loop``: ``jax.vmap`` or
``lax.map`` over their keys); equal chunks (``chunk_updates``) compile once.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from bac.base import parallel
from bac.base.config import Config
from bac.build import Components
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
