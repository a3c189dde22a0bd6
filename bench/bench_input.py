"""Input-pipeline benchmark: `data.Prefetcher` waiting and producer time, JSON out.

A producer that sleeps `--delay` seconds per batch, consumed as fast as possible
(the consumer then waits about `delay` per batch) and with a consumer that works
`--work` seconds per batch (the prefetcher hides the producer: waits near 0).
This used to be a timing assertion in tests/carplan_jax/test_data.py.

  python bench/bench_input.py --batches 10 --delay 0.05 --work 0.1
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys
import time

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from carplan_jax import data  # noqa: E402


def run(batches: int, delay: float, work: float, size: int) -> dict:
    def slow():
        for i in range(batches):
            time.sleep(delay)
            yield i

    t0 = time.perf_counter()
    with data.Prefetcher(slow(), size=size) as it:
        for _ in it:
            time.sleep(work)
    wall = time.perf_counter() - t0
    return {
        "batches": it.stats.batches,
        "producer_s": it.stats.produce_s,
        "consumer_wait_s": it.stats.wait_s,
        "wall_s": wall,
        "expected_producer_s": batches * delay,
    }


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--batches", type=int, default=10)
    p.add_argument("--delay", type=float, default=0.05)
    p.add_argument("--work", type=float, default=0.1)
    p.add_argument("--size", type=int, default=2)
    a = p.parse_args(argv)
    out = {
        "fast_consumer": run(a.batches, a.delay, 0.0, a.size),
        "slow_consumer": run(a.batches, a.delay, a.work, a.size),
    }
    print(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
