"""Host-side input pipeline: (features, targets) batches for training and validation.

Sources:
  * `synthetic`: freshly generated scenes of the `synthetic-train` split (the
    benchmark split `synthetic-val` is never touched). Scenario indices are a pure
    function of `(seed, step)`, so a resumed run sees exactly the batches an
    uninterrupted run would have seen. A fixed range of train-split indices is
    reserved as the held-out validation set and never used for training.
  * `shards`: scenarios saved with `waymax_lite.io.write_shard` (any split).
  * `womd`: WOMD TFRecord files read with `waymax_lite.io.load_womd`.

For finite sources (shards, WOMD) the scenes are loaded once, then every epoch is
a seeded permutation (again a pure function of `(seed, step)`).

Each scenario becomes one sample at the current step (index 10): reference lines
are built on the host once per scenario, then `features.build_features` and
`features.build_targets` run on it. Samples are stacked into batches along a new
leading axis. With several hosts, each process builds only its slice of the
global batch (`jax.process_index()`), and `train.py` assembles the global array.
A background thread prefetches a bounded number of batches and records how long
the producer and the consumer spent, so the input share of step time is measured.
"""

from __future__ import annotations

import dataclasses
import glob as _glob
import queue
import threading
import time
from collections.abc import Callable, Iterable, Iterator, Sequence
from typing import Any

import jax
import numpy as np

# Indices below this value in the training split are the held-out validation set.
HOLDOUT_SIZE = 1 << 16
TRAIN_SPLIT = "synthetic-train"
BENCHMARK_SPLIT = "synthetic-val"


class DataError(ValueError):
    """A data source is unreadable, empty or inconsistent with the config."""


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


# ----------------------------------------------------------------------------
# Prefetching.


@dataclasses.dataclass
class InputStats:
    """Timing of the input pipeline (seconds, accumulated).

    Attributes:
      produce_s: producer time spent building batches (on the background thread).
      wait_s: consumer time blocked waiting for a batch (this is what slows
        training down; it is ~0 when the producer keeps up).
      batches: number of batches handed out.
    """

    produce_s: float = 0.0
    wait_s: float = 0.0
    batches: int = 0


class Prefetcher(Iterator[Any]):
    """Runs an iterator on a background thread with a bounded queue.

    Exceptions raised by the producer are re-raised by `__next__` in the
    consumer. `transform` (e.g. a `device_put`) runs on the producer thread too.
    Close it (or use it as a context manager) to stop the thread early.
    """

    _DONE = object()

    def __init__(
        self,
        source: Iterable[Any],
        size: int = 2,
        transform: Callable[[Any], Any] | None = None,
    ):
        if size < 1:
            raise ValueError(f"prefetch size must be >= 1, got {size}")
        self.stats = InputStats()
        self._queue: queue.Queue[Any] = queue.Queue(maxsize=size)
        self._stop = threading.Event()
        self._source = iter(source)
        self._transform = transform
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _put(self, item: Any) -> bool:
        while not self._stop.is_set():
            try:
                self._queue.put(item, timeout=0.1)
                return True
            except queue.Full:
                continue
        return False

    def _run(self) -> None:
        try:
            while not self._stop.is_set():
                t0 = time.perf_counter()
                try:
                    item = next(self._source)
                except StopIteration:
                    break
                if self._transform is not None:
                    item = self._transform(item)
                self.stats.produce_s += time.perf_counter() - t0
                if not self._put(item):
                    return
        except BaseException as e:  # re-raised in the consumer
            self._put(_Failure(e))
            return
        self._put(self._DONE)

    def __next__(self) -> Any:
        t0 = time.perf_counter()
        item = self._queue.get()
        self.stats.wait_s += time.perf_counter() - t0
        if item is self._DONE:
            self._queue.put(self._DONE)
            raise StopIteration
        if isinstance(item, _Failure):
            raise item.error
        self.stats.batches += 1
        return item

    def close(self) -> None:
        """Stops the producer thread (pending batches are dropped)."""
        self._stop.set()
        self._thread.join(timeout=5.0)

    def __enter__(self) -> Prefetcher:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


@dataclasses.dataclass
class _Failure:
    error: BaseException


# ----------------------------------------------------------------------------
# Source helpers.


def expand_paths(pattern: str) -> list[str]:
    """Sorted files matching a glob (or comma-separated globs).

    Raises:
      DataError: when nothing matches, naming the pattern.
    """
    paths: list[str] = []
    for part in (p.strip() for p in pattern.split(",")):
        if part:
            paths.extend(sorted(_glob.glob(part)))
    if not paths:
        raise DataError(f"no readable data files match {pattern!r}")
    return paths
