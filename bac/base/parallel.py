"""Data-parallel training over a device mesh (``jax.sharding``), one host or several.

The train state is one pytree with a leading seed axis ``S`` (``jax.vmap`` over seeds). Its
environment part (``env_state`` and ``obs``) carries the env axis ``N`` right after it; every
other leaf (parameters, optimiser state, key, counters, statistics) is small and replicated.
Sharding the env axis over a 1-D mesh named ``"envs"`` and jitting the unchanged train step
with those shardings lets XLA's SPMD partitioner do the rest: each device steps its N/D envs,
and the means over the batch in the losses (and the authors' batch-norm statistics) become
all-reduces. Gradients are therefore averaged across devices by construction, and the result
equals single-device training with the same N envs and keys up to float reassociation.

Multi-host: ``initialize_distributed`` wraps ``jax.distributed.initialize`` (coordinator
address, process count and id from the config or the environment); afterwards ``jax.devices()``
lists every process's devices and the same mesh spans hosts. No communication code of our own.
"""

from __future__ import annotations

import os
from typing import Any

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from bac.base.errors import UserError

AXIS = "envs"
# Fields of the train state whose leaves are laid out [S, N, ...].
ENV_FIELDS = ("env_state", "obs")


def initialize_distributed(coordinator_address: str = "", num_processes: int = 0,
                           process_id: int = -1) -> bool:
    """Join a multi-host job; returns True when one was joined.

    Empty / 0 / -1 fall back to ``BAC_COORDINATOR_ADDRESS``, ``BAC_NUM_PROCESSES`` and
    ``BAC_PROCESS_ID``. With no coordinator at all this is a single-process run and nothing
    happens (JAX's own cluster auto-detection, e.g. SLURM, can still be used by calling
    ``jax.distributed.initialize()`` before bac).
    """
    address = coordinator_address or os.environ.get("BAC_COORDINATOR_ADDRESS", "")
    if not address:
        return False
    count = num_processes or int(os.environ.get("BAC_NUM_PROCESSES", "0"))
    pid = process_id if process_id >= 0 else int(os.environ.get("BAC_PROCESS_ID", "-1"))
    if count < 1 or not 0 <= pid < count:
        raise UserError(f"train.coordinator_address is set but train.num_processes ({count}) "
                        f"and train.process_id ({pid}) are not a valid pair")
    jax.distributed.initialize(coordinator_address=address, num_processes=count,
                               process_id=pid)
    return True


def make_mesh(devices: int = 0, num_envs: int | None = None) -> Mesh:
    """A 1-D mesh over the first ``devices`` devices (0 = all, across every process).

    Raises UserError when more devices are asked for than exist, or when ``num_envs`` does not
    split evenly over them (every device must hold the same number of envs).
    """
    available = jax.devices()
    n = len(available) if devices == 0 else devices
    if n > len(available):
        raise UserError(f"train.devices = {devices}, but only {len(available)} "
                        f"{available[0].platform} device(s) are visible")
    if num_envs is not None and num_envs % n:
        raise UserError(f"train.num_envs = {num_envs} does not split evenly over {n} devices; "
                        f"use a multiple of {n} or set train.devices")
    return Mesh(np.asarray(available[:n]), (AXIS,))


def state_shardings(mesh: Mesh, state: Any) -> Any:
    """NamedShardings for a train state (a NamedTuple with ``ENV_FIELDS``), leaf by leaf."""
    env = NamedSharding(mesh, PartitionSpec(None, AXIS))
    rep = NamedSharding(mesh, PartitionSpec())
    fields = {name: jax.tree.map(lambda _, s=(env if name in ENV_FIELDS else rep): s, value)
              for name, value in state._asdict().items()}
    return type(state)(**fields)


def replicated(mesh: Mesh) -> NamedSharding:
    return NamedSharding(mesh, PartitionSpec())


def is_main_process() -> bool:
    """Only process 0 writes run directories, logs and checkpoints."""
    return jax.process_index() == 0


def to_host(tree: Any) -> Any:
    """Numpy copy of a (possibly multi-host sharded) pytree, on every process."""
    if jax.process_count() == 1:
        return jax.device_get(tree)
    from jax.experimental import multihost_utils

    return multihost_utils.process_allgather(tree, tiled=True)
