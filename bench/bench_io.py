"""Reader benchmark: host parse time of one real WOMD record, JSON out.

Times `io.load_womd_example_bytes` (tf.Example) and `io.load_scenario_bytes`
(Scenario proto) on the real records in ../shared/data/womd: min and median of
--repeats calls after one warm-up. These figures used to be assertions in the
reader tests (0.25 s and 0.4 s budgets); they live here so that a busy machine
cannot fail the test suite.

  python bench/bench_io.py --repeats 5
"""

from __future__ import annotations

import argparse
import json
import pathlib
import platform
import statistics
import sys
import time

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from waymax_lite import io  # noqa: E402

WOMD = ROOT.parent / "shared" / "data" / "womd"
FILES = {
    "example": (WOMD / "motion_data_one_example.tfrecord", io.load_womd_example_bytes),
    "scenario": (WOMD / "motion_data_one_scenario.tfrecord", io.load_scenario_bytes),
}
# The budgets the tests used to assert (seconds, min over 3 calls).
BUDGET = {"example": 0.25, "scenario": 0.4}


def time_parse(path: pathlib.Path, fn, repeats: int) -> dict:
    raw = next(io.read_tfrecord(path))
    fn(raw)  # warm-up
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn(raw)
        times.append(time.perf_counter() - t0)
    return {"min_s": min(times), "median_s": statistics.median(times)}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args(argv)
    out = {"machine": platform.processor() or platform.machine(), "results": {}}
    for name, (path, fn) in FILES.items():
        if not path.exists():
            out["results"][name] = {"skipped": f"{path} not found"}
            continue
        res = time_parse(path, fn, args.repeats)
        res["budget_s"] = BUDGET[name]
        res["within_budget"] = res["min_s"] < BUDGET[name]
        out["results"][name] = res
    print(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
