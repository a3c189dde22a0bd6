"""Scenes and samples: scenario sources and the scenario -> sample builder.

Sources: `synthetic-train` scenes generated on the fly (`generate_states`; the
benchmark splits are refused), scenario shards written with
`waymax_lite.io.write_shard` (`load_shard_states`), WOMD TFRecords
(`load_womd_states`). `SampleBuilder` turns scenarios into ready samples: the
reference lines on the host once per scenario, then the jitted
`features.build_features` / `features.build_targets` at the current step
(index 10).
"""

from __future__ import annotations

import glob as _glob
from collections.abc import Sequence
from typing import Any

import jax
import numpy as np

from carplan_jax.data.errors import DataError
from carplan_jax.data.schedule import BENCHMARK_SPLIT, TRAIN_SPLIT, stack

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


def tree_index(tree: Any, i: int | np.ndarray) -> Any:
    return jax.tree.map(lambda x: np.asarray(x)[i], tree)


def cpu_device():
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
        from carplan_jax.features import reference_lines as _ref  # noqa: PLC0415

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
            dev = cpu_device()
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
# `evaluation.dev_scenarios`, for closed-loop checkpoint selection).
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
    return [tree_index(batched, i) for i in range(n)]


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


_WORKER_BUILDERS: dict[Any, SampleBuilder] = {}


def worker_builder(feature_config: Any) -> SampleBuilder:
    """This process's `SampleBuilder` of `feature_config` (one fixed chunk shape).

    Shared by the store writer, the stream's feature cache and the validation
    table, so a process compiles the feature program once.
    """
    builder = _WORKER_BUILDERS.get(feature_config)
    if builder is None:
        builder = SampleBuilder(feature_config, fixed_chunk=True)
        _WORKER_BUILDERS[feature_config] = builder
    return builder
