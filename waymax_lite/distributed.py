"""Several processes (`jax.distributed`): start-up from the environment, and an
exact all-gather of JSON-serialisable values (CPU collectives included)."""

from __future__ import annotations

import json
import os
from typing import Any

import jax
import numpy as np

__all__ = ["allgather_json", "maybe_initialize_distributed"]


def maybe_initialize_distributed() -> bool:
    """Calls `jax.distributed.initialize()` when multi-host env vars are set.

    Recognised: `JAX_COORDINATOR_ADDRESS` (+ `JAX_NUM_PROCESSES`,
    `JAX_PROCESS_ID`), or a cluster JAX auto-detects (SLURM with several tasks,
    Open MPI). Returns True if initialised (here or before, by the caller).
    """
    if jax.distributed.is_initialized():
        return True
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


def allgather_json(value: Any) -> list[Any]:
    """Every process's `value` (JSON-serialisable), in process order.

    Sent as bytes, so floats arrive bit for bit. One process: `[value]`.
    """
    if jax.process_count() == 1:
        return [value]
    from jax.experimental import multihost_utils  # noqa: PLC0415

    raw = np.frombuffer(json.dumps(value).encode(), np.uint8)
    sizes = multihost_utils.process_allgather(np.array([raw.size], np.int64))
    padded = np.zeros(int(np.max(sizes)), np.uint8)
    padded[: raw.size] = raw
    every = multihost_utils.process_allgather(padded)
    sizes = np.asarray(sizes).reshape(-1)
    return [
        json.loads(bytes(np.asarray(every[p])[: int(sizes[p])]).decode())
        for p in range(len(sizes))
    ]
