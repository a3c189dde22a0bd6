"""Index schedules of the input pipeline: pure functions of `(seed, step)`.

A resumed run sees exactly the batches an uninterrupted run would have seen:
the scenario indices of a step, the epoch permutation of a finite source and
each host's slice of the global batch are functions of the seed and the step
only. Also the split constants and the batching helpers (`stack`, `pad_batch`).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import jax
import numpy as np

from carplan_jax.data.errors import DataError

# Indices below this value in the training split are the held-out validation set.
HOLDOUT_SIZE = 1 << 16
TRAIN_SPLIT = "synthetic-train"
BENCHMARK_SPLIT = "synthetic-val"


# ----------------------------------------------------------------------------
# Index schedules (pure functions of seed and step).


def global_indices(
    step: int,
    batch_size: int,
    *,
    seed: int,
    num_examples: int | None = None,
    shuffle: bool = True,
    offset: int = HOLDOUT_SIZE,
) -> np.ndarray:
    """Example indices of the global batch at `step`.

    Args:
      step: the training step (0-based).
      batch_size: global batch size B.
      seed: run seed; different seeds give disjoint or differently ordered streams.
      num_examples: size N of a finite source, or None for an endless stream of
        fresh synthetic scenes (indices are then `offset + seed * 2**40 + g`
        with `g = step * B + i`, so each scene is used once).
      shuffle: permute each epoch of a finite source (seeded by `(seed, epoch)`).
      offset: first index of an endless stream (indices below it are held out).

    Returns:
      Integer indices of shape [B].
    """
    g = np.int64(step) * batch_size + np.arange(batch_size, dtype=np.int64)
    if num_examples is None:
        return offset + np.int64(seed) * (1 << 40) + g
    if num_examples < 1:
        raise DataError("the data source is empty")
    epoch, pos = np.divmod(g, num_examples)
    if not shuffle:
        return pos
    out = np.empty_like(pos)
    for e in np.unique(epoch):
        perm = epoch_permutation(seed, int(e), num_examples)
        sel = epoch == e
        out[sel] = perm[pos[sel]]
    return out


def epoch_permutation(seed: int, epoch: int, num_examples: int) -> np.ndarray:
    """The seeded order of a finite source in `epoch` (shape [N])."""
    return np.random.default_rng([seed, epoch]).permutation(num_examples)


def host_slice(
    indices: np.ndarray,
    process_index: int | None = None,
    process_count: int | None = None,
) -> np.ndarray:
    """This process's contiguous share of the global batch indices.

    Args:
      indices: global batch indices [B]; B must divide by the process count.
      process_index: defaults to `jax.process_index()`.
      process_count: defaults to `jax.process_count()`.

    Returns:
      Indices [B / process_count].
    """
    pi = jax.process_index() if process_index is None else process_index
    pc = jax.process_count() if process_count is None else process_count
    if len(indices) % pc:
        raise DataError(
            f"global batch size {len(indices)} must be divisible by the number of "
            f"processes {pc}"
        )
    per = len(indices) // pc
    return indices[pi * per : (pi + 1) * per]


# ----------------------------------------------------------------------------
# Batching.


def stack(samples: Sequence[Any]) -> Any:
    """Stacks equally structured sample pytrees along a new leading axis."""
    if not samples:
        raise DataError("cannot stack an empty list of samples")
    return jax.tree.map(lambda *xs: np.stack([np.asarray(x) for x in xs]), *samples)


def pad_batch(samples: list[Any], batch_size: int) -> tuple[list[Any], np.ndarray]:
    """Pads a short list of samples by repeating the last one.

    Returns:
      `(samples, valid)` with `len(samples) == batch_size` and `valid` [B] bool.
    """
    n = len(samples)
    valid = np.arange(batch_size) < n
    return samples + [samples[-1]] * (batch_size - n), valid
