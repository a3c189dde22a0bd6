"""Devices and hosts: `jax.distributed` start-up, the 1-D data mesh, shardings,
and assembling each host's slice of a batch into global arrays.

Data parallelism only: the batch is split on its leading axis over the mesh axis
`'data'` (all devices of all hosts) and everything else is replicated; no pmap.
"""

from __future__ import annotations

import os
from typing import Any

import jax
import numpy as np
from jax.sharding import NamedSharding
from jax.sharding import PartitionSpec as P

__all__ = [
    "batch_sharding",
    "make_mesh",
    "maybe_initialize_distributed",
    "replicated",
    "shard_batch",
]


def maybe_initialize_distributed() -> bool:
    """Calls `jax.distributed.initialize()` when multi-host env vars are set.

    Recognised: `JAX_COORDINATOR_ADDRESS` (+ `JAX_NUM_PROCESSES`,
    `JAX_PROCESS_ID`), or a cluster JAX auto-detects (SLURM with several tasks,
    Open MPI). Returns True if initialised.
    """
    env = os.environ
    if env.get("JAX_COORDINATOR_ADDRESS"):
        jax.distributed.initialize(
            coordinator_address=env["JAX_COORDINATOR_ADDRESS"],
            num_processes=int(env["JAX_NUM_PROCESSES"]),
            process_id=int(env["JAX_PROCESS_ID"]),
        )
        return True
    if (
        int(env.get("SLURM_NTASKS", "1")) > 1
        or int(env.get("OMPI_COMM_WORLD_SIZE", "1")) > 1
    ):
        jax.distributed.initialize()
        return True
    return False


def make_mesh(num_devices: int | None = None) -> jax.sharding.Mesh:
    """A 1-D `('data',)` mesh over all (or the first `num_devices`) devices."""
    n = jax.device_count() if num_devices is None else num_devices
    # Auto axes: XLA propagates the batch sharding (no sharding-in-types rules
    # for the model code to satisfy).
    return jax.make_mesh(
        (n,),
        ("data",),
        axis_types=(jax.sharding.AxisType.Auto,),
        devices=jax.devices()[:n],
    )


def batch_sharding(mesh: jax.sharding.Mesh) -> NamedSharding:
    """Leading (batch) axis split over `'data'`; the rest replicated."""
    return NamedSharding(mesh, P("data"))


def replicated(mesh: jax.sharding.Mesh) -> NamedSharding:
    """Fully replicated over the mesh."""
    return NamedSharding(mesh, P())


def shard_batch(local_batch: Any, mesh: jax.sharding.Mesh) -> Any:
    """Assembles this host's slice of the global batch into global sharded arrays."""
    sharding = batch_sharding(mesh)
    pc = jax.process_count()

    def put(x):
        x = np.asarray(x)
        global_shape = (x.shape[0] * pc, *x.shape[1:])
        return jax.make_array_from_process_local_data(sharding, x, global_shape)

    return jax.tree.map(put, local_batch)
