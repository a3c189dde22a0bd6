"""Streaming training input over a glob of any size (WOMD TFRecords or our shards).

The order is a pure function of `(seed, files, record counts, buffer, process
index / count)`:

* epoch `e`: the files are permuted from `(seed, e)`; process `p` of `P` reads
  `files[p::P]` of that order (disjoint subsets, union = all files);
* the records of those files, read file after file, pass a shuffle buffer of
  `buffer` entries seeded from `(seed, e, p)`.

That order is computed on record *references* `(file, record)` only. A resume at
sample `k` therefore skips whole epochs by their length and replays the
references of the current epoch without reading a byte, and the batches after a
resume equal those of an uninterrupted run (`stream_batches(start_step=s)`).

Reading, decoding and feature building run in `num_workers` spawned processes
(`num_workers == 1`: in the caller's thread), one batch per job, with at most
`ahead` jobs in flight. Memory is bounded by the buffer's references plus `ahead`
batches, independent of the size of the glob; the only per-file state is a record
count (cached on disk, keyed by path, size and mtime).

`feature_cache` builds the samples of every file once into an on-disk
`store.SampleStore` (one memory-mapped shard per input file, keyed by the files,
the feature and dataset configs and the decoder / feature code); a stream given
that store reads ready samples in the same order instead of decoding.
"""

from __future__ import annotations

import collections
import dataclasses
import hashlib
import json
import os
from collections.abc import Iterator, Sequence
from typing import Any

import numpy as np

from carplan_jax import paths
from carplan_jax.data import sources as _sources
from carplan_jax.data import store as _store

__all__ = [
    "StreamSpec",
    "epoch_files",
    "feature_cache",
    "epoch_refs",
    "file_sizes",
    "read_states",
    "stream_batches",
    "stream_refs",
]

KINDS = ("womd", "shards")


@dataclasses.dataclass(frozen=True)
class StreamSpec:
    """What a stream reads and how it orders it.

    Attributes:
      paths: the files, sorted (`sources.expand_paths` of the glob).
      kind: 'womd' (TFRecord of tf.Example or Scenario) or 'shards'.
      seed: the order's seed (the run's `train.seed`).
      buffer: shuffle-buffer size in records (0 or 1: file order, no shuffle).
      shuffle: permute files and shuffle records (False: sorted file order).
      skip: records held out at the start of the sorted glob (the validation
        scenes when no separate validation glob is given).
      check_crc: verify TFRecord checksums.
    """

    paths: tuple[str, ...]
    kind: str = "womd"
    seed: int = 0
    buffer: int = 1024
    shuffle: bool = True
    skip: int = 0
    check_crc: bool = True

    def __post_init__(self):
        if self.kind not in KINDS:
            raise ValueError(
                f"StreamSpec.kind must be one of {KINDS}, got {self.kind!r}"
            )
        if not self.paths:
            raise ValueError("StreamSpec.paths is empty")


def _count_records(path: str, kind: str, check_crc: bool) -> int:
    from waymax_lite import io  # noqa: PLC0415

    if kind == "shards":
        return io.shard_size(path)
    return len(io.record_offsets(path, check_crc=check_crc))


def _stamps(paths: Sequence[str]) -> list[tuple[str, int, int]]:
    """`(absolute path, size, mtime ns)` per file: what cache entries are keyed by."""
    out = []
    for p in paths:
        st = os.stat(p)
        out.append((os.path.abspath(p), st.st_size, st.st_mtime_ns))
    return out


def file_sizes(spec: StreamSpec, cache_dir: str | None = "") -> list[int]:
    """Records per file of `spec.paths` (a header scan; cached on disk).

    Args:
      cache_dir: '' = ~/.cache/carplan_jax, None = no cache. Entries are keyed by
        absolute path, size and mtime, so a rewritten file is counted again.
    """
    stamps = _stamps(spec.paths)
    cache = None
    known: dict[str, int] = {}
    if cache_dir is not None:
        root = os.path.expanduser(cache_dir or "~/.cache/carplan_jax")
        os.makedirs(root, exist_ok=True)
        digest = hashlib.sha256(
            json.dumps([spec.kind, spec.check_crc, stamps]).encode()
        ).hexdigest()[:16]
        cache = os.path.join(root, f"stream-index-{digest}.json")
        if os.path.exists(cache):
            with open(cache) as f:
                known = json.load(f)
    sizes = []
    for (abspath, size, mtime), p in zip(stamps, spec.paths, strict=True):
        key = f"{abspath}|{size}|{mtime}"
        if key not in known:
            known[key] = _count_records(p, spec.kind, spec.check_crc)
        sizes.append(int(known[key]))
    if cache is not None:
        tmp = f"{cache}.tmp{os.getpid()}"
        with open(tmp, "w") as f:
            json.dump(known, f)
        os.replace(tmp, cache)
    return sizes


def _first_records(sizes: Sequence[int], skip: int) -> list[int]:
    """Per file, the first record the stream may use (the first `skip` are held out)."""
    first, left = [], int(skip)
    for n in sizes:
        k = min(n, left)
        first.append(k)
        left -= k
    return first


def epoch_files(
    num_files: int,
    seed: int,
    epoch: int,
    process_index: int = 0,
    process_count: int = 1,
    shuffle: bool = True,
) -> np.ndarray:
    """The file ids process `process_index` reads in `epoch`, in reading order."""
    order = np.arange(num_files)
    if shuffle:
        order = np.random.default_rng([seed, epoch, 0x5EED]).permutation(num_files)
    return order[process_index::process_count]


def epoch_refs(
    sizes: Sequence[int],
    first: Sequence[int],
    spec: StreamSpec,
    epoch: int,
    process_index: int = 0,
    process_count: int = 1,
) -> Iterator[tuple[int, int]]:
    """`(file, record)` references of one epoch of one process, in emission order."""
    files = epoch_files(
        len(sizes), spec.seed, epoch, process_index, process_count, spec.shuffle
    )

    def sequential():
        for f in files:
            for r in range(first[f], sizes[f]):
                yield int(f), r

    size = spec.buffer if spec.shuffle else 0
    if size <= 1:
        yield from sequential()
        return
    rng = np.random.default_rng([spec.seed, epoch, process_index, 0xB0FF])
    buf: list[tuple[int, int]] = []
    # Draws in blocks: one numpy call per `size` records, not one per record.
    draws = iter(())
    for ref in sequential():
        if len(buf) < size:
            buf.append(ref)
            continue
        j = next(draws, None)
        if j is None:
            draws = iter(rng.integers(0, size, size).tolist())
            j = next(draws)
        yield buf[j]
        buf[j] = ref
    for j in rng.permutation(len(buf)).tolist():
        yield buf[j]


def _epoch_length(sizes, first, spec, epoch, process_index, process_count) -> int:
    files = epoch_files(
        len(sizes), spec.seed, epoch, process_index, process_count, spec.shuffle
    )
    return int(sum(sizes[f] - first[f] for f in files))


def stream_refs(
    sizes: Sequence[int],
    spec: StreamSpec,
    start: int = 0,
    process_index: int = 0,
    process_count: int = 1,
) -> Iterator[tuple[int, int]]:
    """Endless references of one process from its `start`-th sample on.

    Whole epochs before `start` are skipped by their length (no replay); the
    epoch holding `start` replays references only.

    Raises:
      ValueError: more processes than files, or no records left to train on.
    """
    if process_count > len(sizes):
        raise ValueError(
            f"{process_count} processes but only {len(sizes)} files: every process "
            "needs at least one file of its own"
        )
    first = _first_records(sizes, spec.skip)
    if sum(sizes) - sum(first) <= 0:
        raise ValueError(
            f"no training records: {sum(sizes)} in {len(sizes)} files, "
            f"{spec.skip} held out"
        )
    args = (process_index, process_count)
    empty = 0  # consecutive epochs without a record for this process

    def length(epoch: int) -> int:
        nonlocal empty
        n = _epoch_length(sizes, first, spec, epoch, *args)
        empty = empty + 1 if n == 0 else 0
        if empty > (1000 if spec.shuffle else 1):
            raise ValueError(
                f"process {process_index} of {process_count} gets no records: its "
                "files are empty or held out"
            )
        return n

    epoch, left = 0, int(start)
    while left >= (n := length(epoch)):
        left -= n
        epoch += 1
    while True:
        for i, ref in enumerate(epoch_refs(sizes, first, spec, epoch, *args)):
            if i >= left:
                yield ref
        left = 0
        epoch += 1
        length(epoch)


class _Reader:
    """Reads scenarios by reference, with small per-file caches (one per worker)."""

    def __init__(self, spec: StreamSpec, dataset_config: Any = None):
        from waymax_lite.config import DatasetConfig  # noqa: PLC0415

        self.spec = spec
        self.dataset_config = (
            DatasetConfig() if dataset_config is None else dataset_config
        )
        self._offsets: collections.OrderedDict[int, list[int]] = (
            collections.OrderedDict()
        )
        self._shards: collections.OrderedDict[int, list[Any]] = (
            collections.OrderedDict()
        )

    @staticmethod
    def _lru(cache: collections.OrderedDict, key: int, make, keep: int):
        if key in cache:
            cache.move_to_end(key)
            return cache[key]
        value = cache[key] = make()
        while len(cache) > keep:
            cache.popitem(last=False)
        return value

    def state(self, file: int, record: int) -> Any:
        from waymax_lite import io  # noqa: PLC0415

        path = self.spec.paths[file]
        if self.spec.kind == "shards":
            states = self._lru(
                self._shards, file, lambda: _sources.load_shard_states(path), keep=2
            )
            return states[record]
        offsets = self._lru(
            self._offsets,
            file,
            lambda: io.record_offsets(path, check_crc=self.spec.check_crc),
            keep=64,
        )
        raw = io.read_record_at(path, offsets[record], record, self.spec.check_crc)
        return io.load_womd_bytes(raw, self.dataset_config, path=path, record=record)


def read_states(
    spec: StreamSpec, refs: Sequence[tuple[int, int]], dataset_config: Any = None
) -> list[Any]:
    """The scenarios `refs` (`(file, record)` pairs) as unbatched states."""
    reader = _Reader(spec, dataset_config)
    return [reader.state(f, r) for f, r in refs]


# Per worker process: the reader and the sample builder (one compilation each).
_WORKER: dict[str, Any] = {}


def _worker_init(
    spec: StreamSpec, feature_config: Any, dataset_config: Any, batch_size: int
) -> None:

    _WORKER["reader"] = _Reader(spec, dataset_config)
    _WORKER["builder"] = _sources.SampleBuilder(
        feature_config, chunk=batch_size, fixed_chunk=True
    )


def _worker_batch(refs: list[tuple[int, int]]) -> Any:
    reader, builder = _WORKER["reader"], _WORKER["builder"]
    return builder([reader.state(f, r) for f, r in refs])


# Code whose change makes cached WOMD / shard samples stale.
_DECODER_FILES = ("waymax_lite/io/*.py",)


def _cache_job(job: tuple) -> tuple[int, int]:
    """Worker: every record of file `k` -> samples -> shard `k` of the store."""
    import jax  # noqa: PLC0415

    root, spec, k, count, feature_config, dataset_config = job
    reader = _Reader(spec, dataset_config)
    builder = _sources.worker_builder(feature_config)
    parts = []  # chunk by chunk: a few decoded scenarios in memory at a time
    for lo in range(0, count, builder.chunk):
        hi = min(lo + builder.chunk, count)
        parts.append(builder([reader.state(k, r) for r in range(lo, hi)]))
    samples = jax.tree.map(lambda *xs: np.concatenate(xs), *parts)
    _store.save_shard(root, k, samples, {"file": spec.paths[k]})
    return k, count


def feature_cache(
    spec: StreamSpec,
    feature_config: Any,
    *,
    dataset_config: Any = None,
    cache_dir: str | None = "",
    num_workers: int = 1,
    progress: bool = False,
) -> Any:
    """The samples of every record of `spec.paths` in an on-disk store, built once.

    Shard `k` holds file `k`'s records in file order, so sample `(k, r)` is
    `store.take([offset[k] + r])`. Missing shards are built by `num_workers`
    processes, one file per job; an interrupted build resumes shard by shard.

    Returns:
      A `store.SampleStore` over all records (held-out ones included).
    """
    import glob as _glob  # noqa: PLC0415
    import pathlib  # noqa: PLC0415

    sizes = file_sizes(spec, cache_dir)
    h = hashlib.sha256()
    root_dir = paths.ROOT
    for pattern in _DECODER_FILES:
        for path in sorted(_glob.glob(str(root_dir / pattern))):
            h.update(pathlib.Path(path).read_bytes())
    stamps = _stamps(spec.paths)
    key = {
        "kind": spec.kind,
        "files": stamps,
        "features": repr(feature_config),
        "dataset": repr(dataset_config),
        "code": _store.code_fingerprint() + h.hexdigest()[:16],
    }
    digest = hashlib.sha256(json.dumps(key, default=str).encode()).hexdigest()[:16]
    base = os.path.expanduser(cache_dir or "~/.cache/carplan_jax")
    root = os.path.join(base, f"stream-samples-{digest}")
    os.makedirs(root, exist_ok=True)
    with open(os.path.join(root, "key.json"), "w") as f:
        json.dump(key, f, default=str)
    jobs = [
        (root, spec, k, n, feature_config, dataset_config)
        for k, n in enumerate(sizes)
        if n and _store.shard_count(root, k) != n
    ]
    if jobs:
        from tqdm.auto import tqdm  # noqa: PLC0415

        bar = tqdm(
            total=sum(j[3] for j in jobs),
            desc="feature cache",
            unit="rec",
            disable=not progress,
        )
        for _, n in _store.run_jobs(_cache_job, jobs, num_workers):
            bar.update(n)
        bar.close()
    return _store.SampleStore(root, sizes, sum(sizes))


def stream_batches(
    spec: StreamSpec,
    feature_config: Any,
    batch_size: int,
    start_step: int = 0,
    *,
    dataset_config: Any = None,
    num_workers: int = 1,
    ahead: int | None = None,
    process_index: int = 0,
    process_count: int = 1,
    cache_dir: str | None = "",
    store: Any = None,
) -> Iterator[Any]:
    """Endless batches of ready samples of this process, from step `start_step`.

    Args:
      spec: the files and the order.
      feature_config: the model's `FeatureConfig`.
      batch_size: this process's batch (the global batch / process count).
      start_step: the first step; the batch of step `s` is the same whatever
        `start_step` the stream started from.
      dataset_config: WOMD capacities (`waymax_lite.config.DatasetConfig`).
      num_workers: decoding / feature processes (1: in the caller's thread).
      ahead: jobs (batches) in flight (default `2 * num_workers`).
      process_index, process_count: this process's share of the files.
      cache_dir: where record counts are cached ('' default, None = off).
      store: a `feature_cache` of `spec`: ready samples are read from it (in
        this process, no workers) in the same order.

    Yields:
      `types.Batch` of numpy arrays `[batch_size, ...]`.
    """
    sizes = file_sizes(spec, cache_dir)
    refs = stream_refs(
        sizes, spec, start_step * batch_size, process_index, process_count
    )

    def jobs() -> Iterator[list[tuple[int, int]]]:
        while True:
            yield [next(refs) for _ in range(batch_size)]

    if store is not None:
        offsets = np.concatenate([[0], np.cumsum(sizes)[:-1]]).astype(np.int64)
        for job in jobs():
            yield store.take(np.asarray([offsets[f] + r for f, r in job]))
        return

    if num_workers <= 1:
        _worker_init(spec, feature_config, dataset_config, batch_size)
        for job in jobs():
            yield _worker_batch(job)
        return
    import concurrent.futures as cf  # noqa: PLC0415
    import multiprocessing as mp  # noqa: PLC0415

    ahead = max(int(ahead or 2 * num_workers), 1)
    ex = cf.ProcessPoolExecutor(
        num_workers,
        mp_context=mp.get_context("spawn"),
        initializer=_worker_init,
        initargs=(spec, feature_config, dataset_config, batch_size),
    )
    pending: collections.deque[cf.Future] = collections.deque()
    try:
        source = jobs()
        while True:
            while len(pending) < ahead:
                pending.append(ex.submit(_worker_batch, next(source)))
            yield pending.popleft().result()
    finally:
        for fut in pending:
            fut.cancel()
        ex.shutdown(wait=False, cancel_futures=True)
