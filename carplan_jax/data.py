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

With `train.train_samples > 0` the synthetic training set is written ONCE to
on-disk shards of ready samples (`write_sample_store`, a pool of worker
processes, one directory per shard and one memory-mapped `.npy` per leaf) keyed
by the generator code, the synthetic config, the feature config and the window
settings, and later runs reuse it; every generated episode gives several samples
(`synthetic.generate_windows`: windows of 91 steps, `train.window_stride` steps
apart, each a WOMD-layout scenario with current index 10).

Each scenario becomes one sample at the current step (index 10): reference lines
are built on the host once per scenario, then `features.build_features` and
`features.build_targets` run on it. Samples are stacked into batches along a new
leading axis. With several hosts, each process builds only its slice of the
global batch (`jax.process_index()`), and `parallel.shard_batch` assembles the
global array.
A background thread prefetches a bounded number of batches and records how long
the producer and the consumer spent, so the input share of step time is measured.
"""

from __future__ import annotations

import collections
import dataclasses
import glob as _glob
import queue
import threading
import time
from collections.abc import Callable, Iterable, Iterator, Sequence
from typing import Any

import jax
import numpy as np

from carplan_jax import stream as _stream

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
        """Stops the producer thread (pending batches are dropped).

        A generator source is closed too once the thread has stopped, so that
        its `finally` (e.g. a stream's worker pool shutdown) runs now.
        """
        self._stop.set()
        self._thread.join(timeout=5.0)
        close = getattr(self._source, "close", None)
        if close is not None and not self._thread.is_alive():
            close()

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


# ----------------------------------------------------------------------------
# CarPLAN samples: scenarios -> (features, targets).


def _tree_index(tree: Any, i: int | np.ndarray) -> Any:
    return jax.tree.map(lambda x: np.asarray(x)[i], tree)


def _cpu_device():
    try:
        return jax.devices("cpu")[0]
    except RuntimeError:
        return None


class SampleBuilder:
    """Turns unbatched `SimulatorState`s into a stacked numpy `types.Batch`.

    Reference lines are built on the host (numpy) once per scenario; then the
    jittable `features.build_batch_item` runs vmapped over fixed-size chunks on
    the CPU device (one compilation per chunk size).
    """

    def __init__(self, feature_config: Any, chunk: int = 32, fixed_chunk: bool = False):
        from carplan_jax import features as _features  # noqa: PLC0415

        self.config = feature_config
        self.chunk = chunk
        self.fixed_chunk = fixed_chunk  # always pad to `chunk`: one compilation
        self._fn = jax.jit(
            jax.vmap(lambda s, r: _features.build_batch_item(s, r, feature_config))
        )

    def __call__(self, states: Sequence[Any]) -> Any:
        from carplan_jax import reference_lines as _ref  # noqa: PLC0415

        if not states:
            raise DataError("no scenarios to build samples from")
        parts = []
        for lo in range(0, len(states), self.chunk):
            chunk = list(states[lo : lo + self.chunk])
            n = len(chunk)
            refs = [_ref.build_reference_lines(s, self.config) for s in chunk]
            big = self.fixed_chunk or len(states) > self.chunk
            size = self.chunk if big else n
            chunk += [chunk[-1]] * (size - n)
            refs += [refs[-1]] * (size - n)
            st, rl = stack(chunk), stack(refs)
            dev = _cpu_device()
            if dev is not None:
                st, rl = jax.device_put((st, rl), dev)
            out = jax.device_get(self._fn(st, rl))
            parts.append(jax.tree.map(lambda x, n=n: np.asarray(x)[:n], out))
        return jax.tree.map(lambda *xs: np.concatenate(xs), *parts)


def _generate_one(args: tuple[str, int, Any]):
    """Worker: one synthetic scenario as flat numpy arrays (None if it failed)."""
    from waymax_lite import synthetic  # noqa: PLC0415

    split, index, cfg = args
    try:
        flat, _ = synthetic.generate_flat(split, index, cfg)
    except synthetic.GenerationError:
        return None
    return flat


# Splits training must never read (`synthetic-dev` only through
# `evaluate.dev_scenarios`, for closed-loop checkpoint selection).
NEVER_TRAIN_SPLITS = (BENCHMARK_SPLIT, "synthetic-test", "synthetic-dev")


def generate_states(
    indices: Sequence[int],
    synthetic_config: Any = None,
    split: str = TRAIN_SPLIT,
    num_workers: int = 0,
) -> list[Any]:
    """Synthetic scenarios `indices` of `split` as unbatched states.

    Scenes the generator rejects (`GenerationError`) are skipped, so the result
    may be shorter than `indices` (deterministically so).

    Raises:
      DataError: when asked for the benchmark split.
    """
    from waymax_lite import synthetic  # noqa: PLC0415

    if split in NEVER_TRAIN_SPLITS:
        kind = "benchmark split" if split == BENCHMARK_SPLIT else "held-out split"
        raise DataError(f"training data must never use the {kind} {split!r}")
    cfg = synthetic.SyntheticConfig() if synthetic_config is None else synthetic_config
    jobs = [(split, int(i), cfg) for i in indices]
    if num_workers > 0 and len(jobs) > 1:
        import concurrent.futures as cf  # noqa: PLC0415
        import multiprocessing as mp  # noqa: PLC0415

        ctx = mp.get_context("spawn")
        with cf.ProcessPoolExecutor(num_workers, mp_context=ctx) as ex:
            flats = list(ex.map(_generate_one, jobs, chunksize=8))
    else:
        flats = [_generate_one(j) for j in jobs]
    return [synthetic.state_from_flat(f) for f in flats if f is not None]


def _unstack_states(batched: Any) -> list[Any]:
    n = int(np.shape(batched.timestep)[0])
    return [_tree_index(batched, i) for i in range(n)]


def load_shard_states(pattern: str) -> list[Any]:
    """All scenarios of the shards matching `pattern` (sorted file order)."""
    from waymax_lite import io  # noqa: PLC0415

    states = []
    for path in expand_paths(pattern):
        try:
            batched, _ = io.read_shard(path)
        except (OSError, ValueError) as e:
            raise DataError(f"cannot read shard {path}: {e}") from e
        states.extend(_unstack_states(batched))
    return states


def leading_states(
    pattern: str, kind: str, n: int, dataset_config: Any = None
) -> list[Any]:
    """The first `n` scenarios of the sorted files of `pattern`, read lazily.

    Only the files that hold them are read: a validation set of `n` scenes
    from a glob of any size.
    """
    import itertools  # noqa: PLC0415

    from waymax_lite import io  # noqa: PLC0415
    from waymax_lite.config import DatasetConfig  # noqa: PLC0415

    paths = expand_paths(pattern)
    if kind == "shards":
        states: list[Any] = []
        for path in paths:
            if len(states) >= n:
                break
            states.extend(load_shard_states(path))
        return states[:n]
    cfg = DatasetConfig() if dataset_config is None else dataset_config
    try:
        return list(itertools.islice(io.load_womd(paths, cfg), n))
    except (OSError, ValueError) as e:
        raise DataError(f"cannot read WOMD data {pattern!r}: {e}") from e


def load_womd_states(pattern: str, dataset_config: Any = None) -> list[Any]:
    """All scenarios of the WOMD TFRecords matching `pattern`."""
    from waymax_lite import io  # noqa: PLC0415
    from waymax_lite.config import DatasetConfig  # noqa: PLC0415

    expand_paths(pattern)  # a clear error for a glob that matches nothing
    cfg = DatasetConfig() if dataset_config is None else dataset_config
    try:
        return list(io.load_womd(pattern.split(","), cfg))
    except (OSError, ValueError) as e:
        raise DataError(f"cannot read WOMD data {pattern!r}: {e}") from e


@dataclasses.dataclass
class SampleTable:
    """A finite set of ready samples: a `types.Batch` of numpy arrays `[N, ...]`."""

    samples: Any

    def __len__(self) -> int:
        return int(np.shape(jax.tree.leaves(self.samples)[0])[0])

    def take(self, indices: np.ndarray) -> Any:
        """The samples at `indices` stacked as a batch `[len(indices), ...]`."""
        return _tree_index(self.samples, np.asarray(indices))


def save_table(path: str, table: SampleTable) -> None:
    """Writes a sample table as one `.npz` (atomically)."""
    import os  # noqa: PLC0415

    flat = {
        jax.tree_util.keystr(kp): np.asarray(v)
        for kp, v in jax.tree_util.tree_leaves_with_path(table.samples)
    }
    tmp = f"{path}.tmp.npz"
    np.savez(tmp, **flat)
    os.replace(tmp, path)


def load_table(path: str, like: Any) -> SampleTable:
    """Reads `save_table` output into the structure of `like` (a sample batch)."""
    with np.load(path) as npz:
        leaves = [
            npz[jax.tree_util.keystr(kp)]
            for kp, _ in jax.tree_util.tree_leaves_with_path(like)
        ]
    return SampleTable(jax.tree.unflatten(jax.tree.structure(like), leaves))


# ----------------------------------------------------------------------------
# On-disk sample store: the synthetic training set, written once.

STORE_VERSION = 1
# Code whose change makes stored samples stale (hashed into the store key).
_FINGERPRINT_FILES = (
    "waymax_lite/synthetic/*.py",
    "carplan_jax/features.py",
    "carplan_jax/reference_lines.py",
)


def code_fingerprint() -> str:
    """A hash of the generator and feature code (part of every store key)."""
    import hashlib  # noqa: PLC0415
    import pathlib  # noqa: PLC0415

    root = pathlib.Path(__file__).resolve().parents[1]
    h = hashlib.sha256()
    for pattern in _FINGERPRINT_FILES:
        for path in sorted(root.glob(pattern)):
            h.update(path.name.encode())
            h.update(path.read_bytes())
    return h.hexdigest()[:16]


def _batch_from_paths(arrays: dict[str, Any]) -> Any:
    """A `types.Batch` from `{'.features.x': array, '.targets.y': array, ...}`."""
    from carplan_jax import types  # noqa: PLC0415

    parts: dict[str, dict[str, Any]] = {"features": {}, "targets": {}}
    for path, value in arrays.items():
        _, section, name = path.split(".", 2)
        parts[section][name] = value
    try:
        return types.Batch(
            features=types.Features(**parts["features"]),
            targets=types.Targets(**parts["targets"]),
        )
    except TypeError as e:
        raise DataError(
            f"stored samples do not match the current types.Batch fields: {e}"
        ) from e


class SampleStore:
    """Ready samples in on-disk shards, read with bounded memory.

    Layout: `root/key.json` (what the samples were made from), `root/shard-KKKKK/`
    with one `<leaf path>.npy` per `types.Batch` leaf `[n_k, ...]` and
    `meta.json` (`{"count": n_k}`), written atomically (temporary directory,
    then rename). Arrays are memory-mapped: `take` reads only the rows asked for.

    Attributes:
      root: the store directory.
      counts: samples per shard used (in shard order).
      limit: the number of samples exposed (the first `limit` of the shards).
    """

    OPEN_SHARDS = 64

    def __init__(self, root: str, counts: Sequence[int], limit: int):
        self.root = root
        self.counts = [int(c) for c in counts]
        self.limit = int(min(limit, sum(self.counts)))
        self._ends = np.cumsum(self.counts)
        # Memory maps hold a file descriptor each: keep the recent shards only.
        self._maps: collections.OrderedDict[int, dict[str, np.ndarray]] = (
            collections.OrderedDict()
        )

    def __len__(self) -> int:
        return self.limit

    def _shard(self, k: int) -> dict[str, np.ndarray]:
        import os  # noqa: PLC0415

        if k in self._maps:
            self._maps.move_to_end(k)
            return self._maps[k]
        d = _shard_dir(self.root, k)
        names = sorted(f for f in os.listdir(d) if f.endswith(".npy"))
        self._maps[k] = {
            n[: -len(".npy")]: np.load(os.path.join(d, n), mmap_mode="r") for n in names
        }
        while len(self._maps) > self.OPEN_SHARDS:
            self._maps.popitem(last=False)
        return self._maps[k]

    def take(self, indices: np.ndarray) -> Any:
        """Samples at `indices` (in `[0, len)`) as a numpy `types.Batch` `[n, ...]`."""
        idx = np.asarray(indices, np.int64).reshape(-1)
        if idx.size and (idx.min() < 0 or idx.max() >= self.limit):
            raise DataError(f"sample index out of range [0, {self.limit})")
        shard = np.searchsorted(self._ends, idx, side="right")
        local = idx - np.concatenate([[0], self._ends])[shard]
        out: dict[str, np.ndarray] = {}
        for k in np.unique(shard):
            sel = np.nonzero(shard == k)[0]
            for name, arr in self._shard(int(k)).items():
                if name not in out:
                    out[name] = np.empty((len(idx), *arr.shape[1:]), arr.dtype)
                out[name][sel] = arr[local[sel]]
        return _batch_from_paths(out)


def _shard_dir(root: str, k: int) -> str:
    import os  # noqa: PLC0415

    return os.path.join(root, f"shard-{k:05d}")


def _shard_count(root: str, k: int) -> int | None:
    import json  # noqa: PLC0415
    import os  # noqa: PLC0415

    meta = os.path.join(_shard_dir(root, k), "meta.json")
    if not os.path.exists(meta):
        return None
    with open(meta) as f:
        return int(json.load(f)["count"])


_WORKER_BUILDERS: dict[Any, SampleBuilder] = {}
_EPISODES_IN_LOCKSTEP = 16


def _write_shard(job: tuple) -> tuple[int, int]:
    """Worker: generates shard k's episodes, builds their samples, writes them."""
    from waymax_lite import synthetic  # noqa: PLC0415

    root, k, lo, hi, syn_cfg, feature_config, windows, stride = job
    cfg = synthetic.SyntheticConfig() if syn_cfg is None else syn_cfg
    builder = _WORKER_BUILDERS.get(feature_config)
    if builder is None:
        builder = SampleBuilder(feature_config, fixed_chunk=True)
        _WORKER_BUILDERS[feature_config] = builder
    flats = []
    # Episodes simulated in lockstep, a few at a time (the same windows as one
    # by one; a rejected episode gives none).
    for start in range(lo, hi, _EPISODES_IN_LOCKSTEP):
        batch = range(start, min(start + _EPISODES_IN_LOCKSTEP, hi))
        for res in synthetic.generate_windows_batch(
            TRAIN_SPLIT, batch, cfg, windows, stride
        ):
            flats.extend(f for f, _ in res)
    if not flats:
        raise DataError(f"shard {k}: the generator rejected every scene {lo}..{hi}")
    samples = builder([synthetic.state_from_flat(f) for f in flats])
    save_shard(root, k, samples, {"scenes": [lo, hi]})
    return k, len(flats)


def save_shard(root: str, k: int, samples: Any, meta: dict | None = None) -> int:
    """Writes shard `k` of a `SampleStore` at `root` atomically; returns its size."""
    import json  # noqa: PLC0415
    import os  # noqa: PLC0415
    import shutil  # noqa: PLC0415

    count = int(np.shape(jax.tree.leaves(samples)[0])[0])
    final = _shard_dir(root, k)
    tmp = f"{final}.tmp{os.getpid()}"
    shutil.rmtree(tmp, ignore_errors=True)
    os.makedirs(tmp)
    for kp, leaf in jax.tree_util.tree_leaves_with_path(samples):
        np.save(os.path.join(tmp, jax.tree_util.keystr(kp) + ".npy"), np.asarray(leaf))
    with open(os.path.join(tmp, "meta.json"), "w") as f:
        json.dump({"count": count, **(meta or {})}, f)
    shutil.rmtree(final, ignore_errors=True)
    os.replace(tmp, final)
    return count


def store_key(
    feature_config: Any,
    synthetic_config: Any = None,
    *,
    windows: int = 8,
    stride: int = 10,
    scenes_per_shard: int = 64,
    first_scene: int = HOLDOUT_SIZE,
) -> dict[str, Any]:
    """What a sample store is made from (its directory name is this key's hash).

    The sample count is not part of the key: a larger target extends the store.
    """
    return {
        "version": STORE_VERSION,
        "code": code_fingerprint(),
        "synthetic": repr(synthetic_config),
        "features": dataclasses.asdict(feature_config),
        "windows": int(windows),
        "stride": int(stride),
        "scenes_per_shard": int(scenes_per_shard),
        "first_scene": int(first_scene),
    }


def write_sample_store(
    cache_dir: str | None,
    num_samples: int,
    feature_config: Any,
    synthetic_config: Any = None,
    *,
    windows: int = 8,
    stride: int = 10,
    scenes_per_shard: int = 64,
    num_workers: int = 1,
    progress: bool = True,
    first_scene: int = HOLDOUT_SIZE,
) -> SampleStore:
    """Writes (or reuses, or extends) the synthetic training set on disk.

    Shard k holds every accepted window of the train-split episodes
    `[first_scene + k * scenes_per_shard, first_scene + (k + 1) * scenes_per_shard)`
    (never the held-out range below `HOLDOUT_SIZE`); shards already on disk are
    reused, so an interrupted write resumes and a later run with the same key
    starts at once. With `num_workers > 1` shards are written by that many
    processes in parallel.

    Args:
      cache_dir: root of the cache ('' or None: ~/.cache/carplan_jax).
      num_samples: distinct samples the store must hold (the first ones are used).
      feature_config: the model's `FeatureConfig`.
      synthetic_config: `waymax_lite.synthetic.SyntheticConfig` (None: default).
      windows, stride: `synthetic.generate_windows` settings per episode.
      scenes_per_shard: episodes per shard (at most `num_samples / windows`).
      num_workers: writer processes.
      progress: show a progress bar.
      first_scene: first train-split scene index.

    Returns:
      The `SampleStore` of the first `num_samples` samples.
    """
    import json  # noqa: PLC0415
    import os  # noqa: PLC0415

    if num_samples < 1:
        raise DataError("a sample store needs num_samples >= 1")
    # Small stores (tests, `tiny`) in small shards: no episode generated in vain.
    scenes_per_shard = max(1, min(scenes_per_shard, -(-num_samples // windows)))
    key = store_key(
        feature_config,
        synthetic_config,
        windows=windows,
        stride=stride,
        scenes_per_shard=scenes_per_shard,
        first_scene=first_scene,
    )
    path = _cache_path(cache_dir or "", "samples", key)[: -len(".npz")]
    os.makedirs(path, exist_ok=True)
    with open(os.path.join(path, "key.json"), "w") as f:
        json.dump(key, f, indent=1, default=str)
    bar = None
    while True:
        counts: list[int] = []
        while (c := _shard_count(path, len(counts))) is not None:
            counts.append(c)
        if sum(counts) >= num_samples:
            break
        per = np.mean(counts) if counts else scenes_per_shard * windows * 0.9
        need = int(np.ceil((num_samples - sum(counts)) / max(per, 1.0)))
        todo = [
            k
            for k in range(len(counts), len(counts) + need)
            if _shard_count(path, k) is None
        ] or [len(counts)]
        jobs = [
            (
                path,
                k,
                first_scene + k * scenes_per_shard,
                first_scene + (k + 1) * scenes_per_shard,
                synthetic_config,
                feature_config,
                windows,
                stride,
            )
            for k in todo
        ]
        if progress and bar is None:
            from tqdm.auto import tqdm  # noqa: PLC0415

            bar = tqdm(total=num_samples, initial=sum(counts), desc="samples")
        for _, n in _run_jobs(_write_shard, jobs, num_workers):
            if bar is not None:
                bar.update(n)
    if bar is not None:
        bar.close()
    used, total = [], 0
    for c in counts:
        if total >= num_samples:
            break
        used.append(c)
        total += c
    return SampleStore(path, used, num_samples)


def _run_jobs(fn: Callable, jobs: list, num_workers: int) -> Iterator[Any]:
    if num_workers <= 1 or len(jobs) <= 1:
        for job in jobs:
            yield fn(job)
        return
    import concurrent.futures as cf  # noqa: PLC0415
    import multiprocessing as mp  # noqa: PLC0415

    ctx = mp.get_context("spawn")
    with cf.ProcessPoolExecutor(min(num_workers, len(jobs)), mp_context=ctx) as ex:
        yield from ex.map(fn, jobs)


# ----------------------------------------------------------------------------
# Train / validation streams of a run.


def _cache_path(cache_dir: str, kind: str, key: dict[str, Any]) -> str:
    import hashlib  # noqa: PLC0415
    import json  # noqa: PLC0415
    import os  # noqa: PLC0415

    root = os.path.expanduser(cache_dir or "~/.cache/carplan_jax")
    os.makedirs(root, exist_ok=True)
    digest = hashlib.sha256(
        json.dumps(key, sort_keys=True, default=str).encode()
    ).hexdigest()[:16]
    return os.path.join(root, f"{kind}-{digest}.npz")


def _table(
    kind: str,
    key: dict[str, Any],
    load_states: Callable[[], list[Any]],
    builder: SampleBuilder,
    cache_dir: str | None,
) -> SampleTable:
    """Builds (or reads from the cache) the sample table of a finite source."""
    import os  # noqa: PLC0415

    path = None
    if cache_dir is not None:
        key = {**key, "features": dataclasses.asdict(builder.config)}
        path = _cache_path(cache_dir, kind, key)
    if path is not None and os.path.exists(path):
        try:
            return load_table(path, _structure_like(builder))
        except (OSError, KeyError, ValueError):
            pass  # unreadable cache: rebuild
    states = load_states()
    if not states:
        raise DataError(f"the {kind} data source holds no usable scenarios")
    table = SampleTable(builder(states))
    if path is not None:
        save_table(path, table)
    return table


def _structure_like(builder: SampleBuilder) -> Any:
    """A `types.Batch` with the field structure of one sample (for cache reads)."""
    from carplan_jax import features as _features  # noqa: PLC0415
    from carplan_jax import types  # noqa: PLC0415

    fc = builder.config
    return types.Batch(
        features=_features.dummy_features(fc), targets=_dummy_targets(fc)
    )


def _dummy_targets(fc: Any) -> Any:
    from carplan_jax import features as _features  # noqa: PLC0415

    return _features.dummy_targets(fc)


@dataclasses.dataclass
class RunData:
    """The train and validation streams of one run (built by `make_run_data`).

    Attributes:
      train_batches: `train_batches(start_step)` -> endless iterator of this
        host's batches for steps `start_step, start_step + 1, ...`.
      eval_batches: `eval_batches()` -> list of `(batch, valid [B])` covering the
        fixed held-out set (built once, then reused).
      num_train: size of a finite training set (None: endless fresh scenes).
    """

    train_batches: Callable[[int], Iterator[Any]]
    eval_batches: Callable[[], list[tuple[Any, np.ndarray]]]
    num_train: int | None


def make_run_data(
    train_config: Any,
    feature_config: Any,
    *,
    synthetic_config: Any = None,
    dataset_config: Any = None,
    cache_dir: str | None = "",
    process_index: int | None = None,
    process_count: int | None = None,
    progress: bool = False,
) -> RunData:
    """Builds the train/validation streams described by a `train.TrainConfig`.

    * `synthetic` with `train_samples > 0`: `train_samples` distinct samples
      (several windows per generated episode) written once to an on-disk
      `SampleStore` by `num_workers` processes and reused by later runs.
    * `synthetic` with `synthetic_pool > 0`: a fixed pool of train-split scenes
      `[HOLDOUT_SIZE, HOLDOUT_SIZE + pool)` is generated once (cached on disk as
      ready samples), then shuffled every epoch; with `synthetic_pool == 0`
      every step generates fresh scenes (slow: generation dominates).
      Validation: train-split scenes `[0, eval_size)`, never trained on.
    * `shards` / `womd`: the files of `data_path` (loaded once, cached as
      samples); validation from `eval_data_path`, or else the first `eval_size`
      scenes of `data_path`, which training then skips.

    Args:
      train_config: a `train.TrainConfig`.
      feature_config: the `FeatureConfig` of the model.
      synthetic_config: `waymax_lite.synthetic.SyntheticConfig` (default one).
      dataset_config: `waymax_lite.config.DatasetConfig` for WOMD (default one).
      cache_dir: where ready sample tables are cached ('' = ~/.cache/carplan_jax,
        None = no cache).
      process_index, process_count: this host's slice (default: jax's).
      progress: show a progress bar while a sample store is written.

    Returns:
      A `RunData`.
    """
    tc = train_config
    # One fixed chunk shape: the store writer (in-process) and the validation
    # table share a single compilation.
    builder = _WORKER_BUILDERS.get(feature_config)
    if builder is None:
        builder = SampleBuilder(feature_config, fixed_chunk=True)
        _WORKER_BUILDERS[feature_config] = builder
    workers = max(int(getattr(tc, "num_workers", 1)), 1)
    procs = workers if workers > 1 else 0
    eval_n = tc.eval_size
    ebs = max(min(tc.eval_batch_size, eval_n), 1)
    if eval_n:  # whole batches only
        eval_n = -(-eval_n // ebs) * ebs
    eval_table: SampleTable | None = None
    train_table: SampleTable | SampleStore | None = None
    stream_spec: _stream.StreamSpec | None = None
    syn_key = {"synthetic": repr(synthetic_config)}

    if tc.data_source == "synthetic":
        pool = int(getattr(tc, "synthetic_pool", 0))

        def eval_states():
            return generate_states(range(eval_n), synthetic_config, num_workers=procs)

        num_samples = int(getattr(tc, "train_samples", 0))
        if num_samples > 0:
            train_table = write_sample_store(
                cache_dir,
                num_samples,
                feature_config,
                synthetic_config,
                windows=int(getattr(tc, "windows_per_scene", 8)),
                stride=int(getattr(tc, "window_stride", 10)),
                scenes_per_shard=int(getattr(tc, "scenes_per_shard", 64)),
                num_workers=workers,
                progress=progress,
            )
        elif pool > 0:
            train_table = _table(
                "synthetic-train",
                {**syn_key, "lo": HOLDOUT_SIZE, "n": pool},
                lambda: generate_states(
                    range(HOLDOUT_SIZE, HOLDOUT_SIZE + pool),
                    synthetic_config,
                    num_workers=procs,
                ),
                builder,
                cache_dir,
            )
        eval_source = ("synthetic-holdout", {**syn_key, "n": eval_n}, eval_states)
    else:
        if not tc.data_path:
            raise DataError(
                f"train.data_source={tc.data_source!r} needs train.data_path "
                "(a glob of files)"
            )
        if tc.data_source == "shards":
            load = load_shard_states
        else:
            load = lambda p: load_womd_states(p, dataset_config)  # noqa: E731
        all_states: list[Any] | None = None

        def states_of_data_path():
            nonlocal all_states
            if all_states is None:
                all_states = load(tc.data_path)
            return all_states

        skip = 0 if tc.eval_data_path else eval_n
        key = {"path": tc.data_path, "files": _file_stamps(tc.data_path), "skip": skip}
        if tc.stream:
            stream_spec = _stream.StreamSpec(
                tuple(expand_paths(tc.data_path)),
                tc.data_source,
                seed=tc.seed,
                buffer=tc.shuffle_buffer,
                shuffle=tc.shuffle,
                skip=skip,
                check_crc=getattr(dataset_config, "check_crc", True),
            )
        else:
            train_table = _table(
                f"{tc.data_source}-train",
                key,
                lambda: states_of_data_path()[skip:],
                builder,
                cache_dir,
            )
        if tc.eval_data_path:
            ekey = {"path": tc.eval_data_path, "files": _file_stamps(tc.eval_data_path)}
            eval_source = (
                f"{tc.data_source}-val",
                {**ekey, "n": eval_n},
                lambda: leading_states(
                    tc.eval_data_path, tc.data_source, eval_n, dataset_config
                ),
            )
        else:
            eval_source = (
                f"{tc.data_source}-holdout",
                {**key, "n": eval_n},
                lambda: leading_states(
                    tc.data_path, tc.data_source, eval_n, dataset_config
                ),
            )

    store = None
    if stream_spec is not None and tc.feature_cache:
        store = _stream.feature_cache(
            stream_spec,
            feature_config,
            dataset_config=dataset_config,
            cache_dir=cache_dir,
            num_workers=workers,
            progress=progress,
        )

    def train_batches(start_step: int) -> Iterator[Any]:
        if stream_spec is not None:
            pi = jax.process_index() if process_index is None else process_index
            pc = jax.process_count() if process_count is None else process_count
            if tc.batch_size % pc:
                raise DataError(
                    f"global batch size {tc.batch_size} must be divisible by the "
                    f"number of processes {pc}"
                )
            yield from _stream.stream_batches(
                stream_spec,
                feature_config,
                tc.batch_size // pc,
                start_step,
                dataset_config=dataset_config,
                num_workers=workers,
                process_index=pi,
                process_count=pc,
                cache_dir=cache_dir,
                store=store,
            )
            return
        step = start_step
        n = None if train_table is None else len(train_table)
        while True:
            idx = global_indices(
                step, tc.batch_size, seed=tc.seed, num_examples=n, shuffle=tc.shuffle
            )
            idx = host_slice(idx, process_index, process_count)
            if train_table is not None:
                yield train_table.take(idx)
            else:
                states = generate_states(idx, synthetic_config, num_workers=procs)
                while len(states) < len(idx):  # replace rejected scenes
                    states += states[: len(idx) - len(states)]
                yield builder(states)
            step += 1

    def eval_batches() -> list[tuple[Any, np.ndarray]]:
        nonlocal eval_table
        if eval_n == 0:
            return []
        if eval_table is None:
            kind, key, load_eval = eval_source
            eval_table = _table(kind, key, load_eval, builder, cache_dir)
        n = len(eval_table)
        bs = ebs
        out = []
        for lo in range(0, n, bs):
            idx = np.arange(lo, min(lo + bs, n))
            valid = np.ones(bs, bool)
            if len(idx) < bs:  # pad by repeating the last scene (masked out)
                valid[len(idx) :] = False
                idx = np.concatenate([idx, np.full(bs - len(idx), idx[-1])])
            idx = host_slice(idx, process_index, process_count)
            valid = host_slice(valid, process_index, process_count)
            out.append((eval_table.take(idx), valid))
        return out

    return RunData(
        train_batches=train_batches,
        eval_batches=eval_batches,
        num_train=None if train_table is None else len(train_table),
    )


def _file_stamps(pattern: str) -> list[tuple[str, int, float]]:
    import os  # noqa: PLC0415

    out = []
    for p in expand_paths(pattern):
        st = os.stat(p)
        out.append((os.path.abspath(p), st.st_size, st.st_mtime))
    return out
