"""The input of one training run: train batches and the validation table.

`make_run_data` assembles, from a `TrainConfig`, the source (synthetic store or
stream, shards, WOMD), the per-step index schedule, the host slice of each
global batch, the background prefetcher and the held-out validation set.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Iterator
from typing import Any

import jax
import numpy as np

from carplan_jax.data import stream as _stream
from carplan_jax.data.errors import DataError
from carplan_jax.data.schedule import HOLDOUT_SIZE, global_indices, host_slice
from carplan_jax.data.sources import (
    SampleBuilder,
    expand_paths,
    generate_states,
    leading_states,
    load_shard_states,
    load_womd_states,
    worker_builder,
)
from carplan_jax.data.store import (
    SampleStore,
    SampleTable,
    cache_path,
    load_table,
    save_table,
    write_sample_store,
)

# ----------------------------------------------------------------------------
# Train / validation streams of a run.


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
        path = cache_path(cache_dir, kind, key)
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
    builder = worker_builder(feature_config)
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
