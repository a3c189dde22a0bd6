"""Devices and hosts: `jax.distributed` start-up, the 1-D data mesh, shardings,
and assembling each host's slice of a batch into global arrays.

Data parallelism only: the batch is split on its leading axis over the mesh axis
`'data'` (all devices of all hosts) and everything else is replicated; no pmap.
"""

from __future__ import annotations

from typing import Any

import jax
import numpy as np
from jax.sharding import NamedSharding
from jax.sharding import PartitionSpec as P

from waymax_lite.distributed import maybe_initialize_distributed

__all__ = [
    "batch_sharding",
    "gather_hosts",
    "local_data",
    "make_mesh",
    "maybe_initialize_distributed",
    "replicated",
    "shard_batch",
]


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


def local_data(tree: Any) -> Any:
    """Host numpy copies: the whole value where this process holds it (fully
    addressable or replicated arrays), else this process's rows, in order."""

    def get(x):
        if not isinstance(x, jax.Array):
            return np.asarray(x)
        if x.is_fully_addressable or x.is_fully_replicated:
            return np.asarray(x)
        shards = sorted(x.addressable_shards, key=lambda s: s.index[0].start or 0)
        return np.concatenate([np.asarray(s.data) for s in shards], axis=0)

    return jax.tree.map(get, tree)


def gather_hosts(x: np.ndarray) -> np.ndarray:
    """Every process's `x` concatenated along axis 0 in process order (the
    global batch from the host slices); `x` itself with one process."""
    if jax.process_count() == 1:
        return np.asarray(x)
    from jax.experimental import multihost_utils  # noqa: PLC0415

    return np.asarray(multihost_utils.process_allgather(np.asarray(x), tiled=True))


def shard_batch(local_batch: Any, mesh: jax.sharding.Mesh) -> Any:
    """Assembles this host's slice of the global batch into global sharded arrays."""
    sharding = batch_sharding(mesh)
    pc = jax.process_count()

    def put(x):
        x = np.asarray(x)
        global_shape = (x.shape[0] * pc, *x.shape[1:])
        return jax.make_array_from_process_local_data(sharding, x, global_shape)

    return jax.tree.map(put, local_batch)
