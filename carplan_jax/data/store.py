"""Ready samples on disk: sample tables and the on-disk sample store.

The synthetic training set is written ONCE to shards of ready samples
(`write_sample_store`: a pool of worker processes, one directory per shard and
one memory-mapped `.npy` per leaf), keyed by the generator and feature code,
the synthetic config, the feature config and the window settings; later runs
reuse it. Every generated episode gives several samples
(`synthetic.generate_windows`: windows of 91 steps, `stride` steps apart, each a
WOMD-layout scenario with current index 10). Finite sources are cached as one
`SampleTable` file (`save_table` / `load_table`).
"""

from __future__ import annotations

import collections
import dataclasses
import pathlib
from collections.abc import Callable, Iterator, Sequence
from typing import Any

import jax
import numpy as np

from carplan_jax import paths
from carplan_jax.data.errors import DataError
from carplan_jax.data.schedule import HOLDOUT_SIZE, TRAIN_SPLIT
from carplan_jax.data.sources import tree_index, worker_builder


@dataclasses.dataclass
class SampleTable:
    """A finite set of ready samples: a `types.Batch` of numpy arrays `[N, ...]`."""

    samples: Any

    def __len__(self) -> int:
        return int(np.shape(jax.tree.leaves(self.samples)[0])[0])

    def take(self, indices: np.ndarray) -> Any:
        """The samples at `indices` stacked as a batch `[len(indices), ...]`."""
        return tree_index(self.samples, np.asarray(indices))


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
FINGERPRINT_FILES = (
    "waymax_lite/synthetic/*.py",
    "carplan_jax/features/*.py",
)


def fingerprint_paths() -> list[pathlib.Path]:
    """The source files `code_fingerprint` hashes (`FINGERPRINT_FILES`)."""
    return [
        p for pattern in FINGERPRINT_FILES for p in sorted(paths.ROOT.glob(pattern))
    ]


def code_fingerprint() -> str:
    """A hash of the generator and feature code (part of every store key)."""
    import hashlib  # noqa: PLC0415

    h = hashlib.sha256()
    for path in fingerprint_paths():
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


def shard_count(root: str, k: int) -> int | None:
    import json  # noqa: PLC0415
    import os  # noqa: PLC0415

    meta = os.path.join(_shard_dir(root, k), "meta.json")
    if not os.path.exists(meta):
        return None
    with open(meta) as f:
        return int(json.load(f)["count"])


_EPISODES_IN_LOCKSTEP = 16


def _write_shard(job: tuple) -> tuple[int, int]:
    """Worker: generates shard k's episodes, builds their samples, writes them."""
    from waymax_lite import synthetic  # noqa: PLC0415

    root, k, lo, hi, syn_cfg, feature_config, windows, stride = job
    cfg = synthetic.SyntheticConfig() if syn_cfg is None else syn_cfg
    builder = worker_builder(feature_config)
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
    path = cache_path(cache_dir or "", "samples", key)[: -len(".npz")]
    os.makedirs(path, exist_ok=True)
    with open(os.path.join(path, "key.json"), "w") as f:
        json.dump(key, f, indent=1, default=str)
    bar = None
    while True:
        counts: list[int] = []
        while (c := shard_count(path, len(counts))) is not None:
            counts.append(c)
        if sum(counts) >= num_samples:
            break
        per = np.mean(counts) if counts else scenes_per_shard * windows * 0.9
        need = int(np.ceil((num_samples - sum(counts)) / max(per, 1.0)))
        todo = [
            k
            for k in range(len(counts), len(counts) + need)
            if shard_count(path, k) is None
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
        for _, n in run_jobs(_write_shard, jobs, num_workers):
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


def run_jobs(fn: Callable, jobs: list, num_workers: int) -> Iterator[Any]:
    if num_workers <= 1 or len(jobs) <= 1:
        for job in jobs:
            yield fn(job)
        return
    import concurrent.futures as cf  # noqa: PLC0415
    import multiprocessing as mp  # noqa: PLC0415

    ctx = mp.get_context("spawn")
    with cf.ProcessPoolExecutor(min(num_workers, len(jobs)), mp_context=ctx) as ex:
        yield from ex.map(fn, jobs)


def cache_path(cache_dir: str, kind: str, key: dict[str, Any]) -> str:
    import hashlib  # noqa: PLC0415
    import json  # noqa: PLC0415
    import os  # noqa: PLC0415

    root = os.path.expanduser(cache_dir or "~/.cache/carplan_jax")
    os.makedirs(root, exist_ok=True)
    digest = hashlib.sha256(
        json.dumps(key, sort_keys=True, default=str).encode()
    ).hexdigest()[:16]
    return os.path.join(root, f"{kind}-{digest}.npz")
