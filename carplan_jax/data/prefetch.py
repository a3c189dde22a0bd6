"""A background thread that prefetches batches and times the producer and consumer.

`InputStats` records how long the producer built and the consumer waited, so
the input share of step time is measured, not guessed.
"""

from __future__ import annotations

import dataclasses
import queue
import threading
import time
from collections.abc import Callable, Iterable, Iterator
from typing import Any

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
