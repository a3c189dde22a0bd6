"""Simulator benchmark: 80-step closed-loop rollouts, JSON out.

Scene: the real 128-object WOMD tf.Example scene (20,000 roadgraph points) tiled to
B scenarios; IDM sim agents for every valid non-SDC object; a constant-velocity SDC.
Three workloads, each reported separately:

- `sim_only`: the simulation loop alone (no metrics);
- `sdc_metrics`: plus the per-step SDC metrics the AR/OR/CR/PR protocol needs
  (SDC overlap, SDC offroad against road edges pre-filtered near its log,
  LatentDriver and route progression);
- `waymax_metrics`: Waymax's own per-step workload, like for like: overlap,
  offroad and kinematic infeasibility for all 128 objects every step, offroad
  searched over every valid road-edge sample of the 20,000 roadgraph points (the
  same result as `metrics.offroad` on the full roadgraph), run with
  `compat="waymax"`.

Reports compile time, scenario-steps/s and object-steps/s (median of --repeats
timed runs after one warm-up), XLA's memory estimate and the process peak RSS.

  python bench/bench_sim.py --batch 1 8 --repeats 3 > bench_sim.json

Real Waymax on this kind of machine (2-core CPU, jax 0.10.2): about 65
scenario-steps/s at B=1 and 49 at B=8/32 simulation only; 4.28 scenario-steps/s at
B=1 with its per-step metrics (offroad 101 ms per step, IDM 26 ms).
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
WAYMAX_REFERENCE = {
    "sim_only_b1": 65.0,
    "sim_only_b32": 49.0,
    "waymax_metrics_b1": 4.28,
}
WORKLOADS = ("sim_only", "sdc_metrics", "waymax_metrics")


def _tile(state, batch):
    host = jax.tree.map(np.asarray, state)
    return jax.tree.map(lambda x: np.stack([x] * batch), host)


def _num_edges(state) -> int:
    rg = state.roadgraph_points
    edge = np.asarray(rg.valid) & np.isin(np.asarray(rg.types), (15, 16))
    return int(edge.sum())


def bench_one(state, batch, workload, agents, repeats, compat="latentdriver"):
    if workload == "waymax_metrics":
        # Static capacity of the edge set: every valid road edge of the scene.
        cap = -(-max(_num_edges(state), 1) // 256) * 256
        cfg = rollout.RolloutConfig(
            agents=agents, compat="waymax", object_metrics=True, object_edge_points=cap
        )
    else:
        cfg = rollout.RolloutConfig(
            agents=agents, compat=compat, compute_metrics=workload == "sdc_metrics"
        )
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
    warm = jax.block_until_ready(compiled(None, states, keys))
    if workload == "waymax_metrics":
        assert bool(np.asarray(warm.metrics.objects["edges_fit"]).all())
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(compiled(None, states, keys))
        times.append(time.perf_counter() - t0)
    median = statistics.median(times)
    steps = batch * cfg.num_steps
    num_objects = state.log_trajectory.num_objects
    return {
        "workload": workload,
        "batch": batch,
        "agents": agents,
        "compat": cfg.compat,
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
        "--workloads", nargs="+", choices=WORKLOADS, default=list(WORKLOADS)
    )
    parser.add_argument(
        "--compat",
        choices=["latentdriver", "waymax"],
        default="latentdriver",
        help="protocol of the sim_only / sdc_metrics runs (waymax_metrics: waymax)",
    )
    args = parser.parse_args(argv)
    state = next(io.load_womd(args.file))
    results = []
    for batch in args.batch:
        for workload in args.workloads:
            r = bench_one(
                state, batch, workload, args.agents, args.repeats, args.compat
            )
            print(json.dumps(r), file=sys.stderr)
            results.append(r)
    out = {
        "benchmark": "waymax_lite closed-loop rollout, 80 steps",
        "scene": pathlib.Path(args.file).name,
        "num_objects": int(state.log_trajectory.num_objects),
        "num_roadgraph_points": int(state.roadgraph_points.num_points),
        "num_road_edge_points": _num_edges(state),
        "load_average_1min": round(os.getloadavg()[0], 2),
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
