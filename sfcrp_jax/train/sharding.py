"""Data parallelism with ``jax.sharding``: a 1-D mesh with a 'batch' axis, params replicated.

The same code runs on one CPU, one GPU, all local GPUs, or many hosts (after
``maybe_initialize_distributed``): each process feeds its local slice of the global batch.
"""
from __future__ import annotations

import os
from typing import Callable, Optional, Sequence

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

BATCH_AXIS = "batch"

# Variables whose presence means a multi-process launch jax.distributed can auto-configure.
_MULTIHOST_VARS = ("JAX_COORDINATOR_ADDRESS", "COORDINATOR_ADDRESS")
_LAUNCHER_SIZE_VARS = ("SLURM_NTASKS", "OMPI_COMM_WORLD_SIZE", "JAX_NUM_PROCESSES")


def maybe_initialize_distributed() -> bool:
    """Call ``jax.distributed.initialize()`` when launched as several processes.

    Detected from the coordinator variables or a launcher world size > 1 (SLURM, Open MPI);
    jax reads the details itself. Returns True when it initialised.
    """
    multi = any(os.environ.get(v) for v in _MULTIHOST_VARS) or any(
        int(os.environ.get(v, "1") or 1) > 1 for v in _LAUNCHER_SIZE_VARS)
    if not multi or jax.distributed.is_initialized():
        return False
    jax.distributed.initialize()
    return True


def make_mesh(devices: Optional[Sequence[jax.Device]] = None) -> Mesh:
    """1-D mesh over ``devices`` (default: every device of every process) named 'batch'."""
    devs = np.asarray(list(devices) if devices is not None else jax.devices())
    return Mesh(devs, (BATCH_AXIS,))


def replicated(mesh: Mesh) -> NamedSharding:
    return NamedSharding(mesh, P())


def batch_sharded(mesh: Mesh) -> NamedSharding:
    return NamedSharding(mesh, P(BATCH_AXIS))


def check_batch_size(global_batch: int, mesh: Mesh) -> None:
    n = mesh.shape[BATCH_AXIS]
    if global_batch % n:
        raise ValueError(f"batch_size {global_batch} is not divisible by the {n} devices of the "
                         f"'{BATCH_AXIS}' mesh axis; choose a multiple of {n}")


def shard_batch(batch, mesh: Mesh):
    """Host-local numpy batch (leading axis = this process's share) -> global sharded arrays."""
    sharding = batch_sharded(mesh)
    return jax.tree.map(lambda x: jax.make_array_from_process_local_data(sharding, np.asarray(x)),
                        batch)


def replicate(tree, mesh: Mesh):
    """A fully replicated copy of a pytree (params, train state) on the mesh.

    Never aliases the input, so a jitted step that donates the copy leaves the caller's arrays
    alive."""
    return jax.device_put(tree, replicated(mesh), may_alias=False)


def jit_step(step: Callable, mesh: Mesh) -> Callable:
    """Jit ``step(state, batch) -> (state, metrics)``: state replicated and donated, batch
    sharded over 'batch', metrics replicated (the loss mean is reduced across devices)."""
    rep, bat = replicated(mesh), batch_sharded(mesh)
    return jax.jit(step, in_shardings=(rep, bat), out_shardings=(rep, rep), donate_argnums=0)
