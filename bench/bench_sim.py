"""Simulator benchmark: 80-step closed-loop rollouts, JSON out.

Workload (the issue's): the real 128-object WOMD tf.Example scene (20,000 roadgraph
points) tiled to B scenarios; IDM sim agents for every valid non-SDC object; a
constant-velocity SDC; with and without the per-step SDC metrics (overlap, offroad,
LatentDriver and route progression). Reports compile time, scenario-steps/s and
object-steps/s (median of --repeats timed runs after one warm-up), XLA's memory
estimate of the compiled program and the process peak RSS.

  python bench/bench_sim.py --batch 1 8 32 128 --repeats 3 > bench_sim.json

Waymax on this kind of machine (ARCHITECTURE.md, jax 0.10.2, 2-core CPU): about
65 scenario-steps/s at B=1 and 49 at B=8/32 simulation only, about 4 scenario-steps/s
with its per-step metrics (B=1).
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import platform
import resource
import statistics
import sys
import time

import jax
import numpy as np

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from waymax_lite import io, rollout, runner  # noqa: E402

DEFAULT_FILE = (
    ROOT.parent / "shared" / "data" / "womd" / "motion_data_one_example.tfrecord"
)
WAYMAX_REFERENCE = {"sim_only_b1": 65.0, "sim_only_b32": 49.0, "with_metrics_b1": 4.0}


def _tile(state, batch):
    host = jax.tree.map(np.asarray, state)
    return jax.tree.map(lambda x: np.stack([x] * batch), host)


def bench_one(state, batch, metrics_on, agents, repeats):
    cfg = rollout.RolloutConfig(agents=agents, compute_metrics=metrics_on)
    fn = rollout.make_batched_rollout(
        runner.builtin_sdc_actor("constant_velocity"), cfg
    )
    states = jax.device_put(_tile(state, batch))
    keys = jax.random.split(jax.random.key(0), batch)
    start = time.perf_counter()
    lowered = fn.lower(None, states, keys)
    compiled = lowered.compile()
    compile_s = time.perf_counter() - start
    mem = compiled.memory_analysis()
    jax.block_until_ready(compiled(None, states, keys))  # warm-up
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(compiled(None, states, keys))
        times.append(time.perf_counter() - t0)
    median = statistics.median(times)
    steps = batch * cfg.num_steps
    num_objects = state.log_trajectory.num_objects
    return {
        "batch": batch,
        "agents": agents,
        "metrics": metrics_on,
        "compile_s": round(compile_s, 3),
        "rollout_s_median": round(median, 4),
        "rollout_s_all": [round(t, 4) for t in times],
        "scenario_steps_per_s": round(steps / median, 1),
        "object_steps_per_s": round(steps * num_objects / median, 1),
        "xla_temp_mb": round(getattr(mem, "temp_size_in_bytes", 0) / 2**20, 1),
        "xla_args_mb": round(getattr(mem, "argument_size_in_bytes", 0) / 2**20, 1),
    }


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--file", default=str(DEFAULT_FILE))
    parser.add_argument("--batch", type=int, nargs="+", default=[1, 8, 32, 128])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--agents", choices=["idm", "log"], default="idm")
    parser.add_argument(
        "--no-sim-only", action="store_true", help="skip metrics-off runs"
    )
    args = parser.parse_args(argv)
    state = next(io.load_womd(args.file))
    results = []
    for batch in args.batch:
        for metrics_on in [True] if args.no_sim_only else [False, True]:
            r = bench_one(state, batch, metrics_on, args.agents, args.repeats)
            print(json.dumps(r), file=sys.stderr)
            results.append(r)
    out = {
        "benchmark": "waymax_lite closed-loop rollout, 80 steps",
        "scene": pathlib.Path(args.file).name,
        "num_objects": int(state.log_trajectory.num_objects),
        "num_roadgraph_points": int(state.roadgraph_points.num_points),
        "machine": {
            "cpu_count": os.cpu_count(),
            "platform": platform.platform(),
            "backend": jax.default_backend(),
            "devices": [str(d) for d in jax.devices()],
        },
        "versions": {"jax": jax.__version__, "python": platform.python_version()},
        "peak_rss_mb": round(
            resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1
        ),
        "waymax_reference_scenario_steps_per_s": WAYMAX_REFERENCE,
        "results": results,
    }
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
