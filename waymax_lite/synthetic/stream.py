"""Batches of freshly generated scenarios for training (optionally in a pool)."""

from __future__ import annotations

import collections
import concurrent.futures as cf
import itertools
import multiprocessing as mp
from collections.abc import Iterator

from waymax_lite.synthetic import scenario, splits
from waymax_lite.synthetic.assemble import stack_flat, state_from_flat
from waymax_lite.synthetic.config import SyntheticConfig


def _worker(split, index, config):
    flat, info = scenario.generate_flat(split, index, config)
    info.network = None  # lane graphs stay in the worker
    return flat, info


def iterate_batches(
    split: str = "synthetic-train",
    batch_size: int = 32,
    start: int = 0,
    config: SyntheticConfig = SyntheticConfig(),
    num_workers: int = 0,
    prefetch: int = 2,
    num_batches: int | None = None,
) -> Iterator[tuple]:
    """Yields `(SimulatorState (B, ...), [ScenarioInfo])` for consecutive indices.

    Scenes `start, start+1, ...` of `split` (stops at the split's end or after
    `num_batches`). With `num_workers > 0` a persistent process pool generates
    `prefetch` batches ahead, so the start-up cost is paid once; the batches are
    identical to the serial ones. The last partial batch of a bounded split is
    dropped.
    """
    size = splits.get_split(split).size
    idx = itertools.count(start)
    if size is not None:
        idx = iter(range(start, size - (size - start) % batch_size))
    chunks = iter(lambda: list(itertools.islice(idx, batch_size)), [])
    if num_batches is not None:
        chunks = itertools.islice(chunks, num_batches)
    if num_workers <= 0:
        for chunk in chunks:
            res = [scenario.generate_flat(split, i, config) for i in chunk]
            yield _to_batch(res)
        return
    ctx = mp.get_context("spawn")
    with cf.ProcessPoolExecutor(num_workers, mp_context=ctx) as ex:
        pending = collections.deque()

        def submit():
            chunk = next(chunks, None)
            if chunk is not None:
                pending.append([ex.submit(_worker, split, i, config) for i in chunk])

        for _ in range(max(prefetch, 1)):
            submit()
        while pending:
            futs = pending.popleft()
            submit()
            yield _to_batch([f.result() for f in futs])


def _to_batch(res):
    flats = [r[0] for r in res]
    infos = [r[1] for r in res]
    return state_from_flat(stack_flat(flats)), infos
