"""Closed-loop CarPLAN benchmark: the policy inside the 80-step scan, JSON out.

Scenes: `synthetic-val` (default capacities: 32 objects, 4,000 roadgraph points),
IDM sim agents, CarPLAN replanning every step (features -> plan -> select ->
controller -> bicycle), SDC metrics on. Reports compile time, scenario-steps/s and
plans/s (one plan per scenario-step) as the median of timed runs after a warm-up,
XLA's memory estimate and the process peak RSS, for each config and batch size.

  python bench/bench_closed_loop.py --configs cpu paper --batch 1 8 32
  python bench/bench_closed_loop.py --configs cpu --batch 1 32 --post-process

With `--post-process`, every (config, batch) is also run with the hybrid
post-processing (`postprocess.PostProcessConfig()`), and the row reports
`post_process_cost`: its rollout time over the plain policy's, same run. The
post-processing forecasts the other agents with the prediction head (as `carplan
eval` does with an export that carries one) when the config trains it.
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

from carplan_jax import config as _config  # noqa: E402
from carplan_jax import evaluation, policy  # noqa: E402
from carplan_jax.evaluation import postprocess  # noqa: E402
from waymax_lite import rollout, synthetic  # noqa: E402


def bench(cfg_name, batch, scenes, inputs, repeats, agents, post_process=None):
    cfg = _config.load_config(cfg_name)
    full = policy.init_train(jax.random.key(0), cfg)
    params = full["policy"]
    if post_process is not None and post_process.agent_forecast == "predicted":
        if full["predictor"]:  # the forecasts' cost is part of the post-processing's
            params = {"policy": full["policy"], "predictor": full["predictor"]}
    actor = evaluation.carplan_actor(cfg, replan_every=1, post_process=post_process)
    rcfg = rollout.RolloutConfig(agents=agents)
    fn = rollout.make_batched_rollout(actor, rcfg, params_in_axes=(None, 0))
    pick = [i % len(scenes) for i in range(batch)]
    states = jax.tree.map(lambda *x: np.stack(x), *[scenes[i] for i in pick])
    per = jax.tree.map(lambda *x: np.stack(x), *[inputs[cfg_name][i] for i in pick])
    keys = jax.random.split(jax.random.key(0), batch)
    start = time.perf_counter()
    compiled = fn.lower((params, per), states, keys).compile()
    compile_s = time.perf_counter() - start
    mem = compiled.memory_analysis()
    jax.block_until_ready(compiled((params, per), states, keys))
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(compiled((params, per), states, keys))
        times.append(time.perf_counter() - t0)
    med = statistics.median(times)
    steps = batch * rcfg.num_steps
    return {
        "config": cfg_name,
        "batch": batch,
        "agents": agents,
        "post_process": post_process is not None,
        "agent_forecast": None
        if post_process is None
        else ("predicted" if "predictor" in params else "constant_velocity"),
        "compile_s": round(compile_s, 2),
        "rollout_s_median": round(med, 3),
        "scenario_steps_per_s": round(steps / med, 1),
        "plans_per_s": round(steps / med, 1),
        "xla_temp_mb": round(getattr(mem, "temp_size_in_bytes", 0) / 2**20, 1),
    }


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--configs", nargs="+", default=["cpu", "paper"])
    p.add_argument("--batch", type=int, nargs="+", default=[1, 8, 32])
    p.add_argument("--repeats", type=int, default=2)
    p.add_argument("--agents", default="idm", choices=["idm", "log"])
    p.add_argument("--num-scenes", type=int, default=8)
    p.add_argument(
        "--post-process",
        action="store_true",
        help="also time the hybrid post-processing and report its cost ratio",
    )
    p.add_argument(
        "--pp-set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="a PostProcessConfig override, as in `carplan eval` (repeatable)",
    )
    p.add_argument(
        "--pp-variant",
        action="append",
        default=[],
        metavar="K=V,K=V",
        help="also time this PostProcessConfig (overrides comma-separated), "
        "e.g. the previous default top_n=6,speed_factors=[]",
    )
    args = p.parse_args(argv)
    pp_sets = [args.pp_set] + [v.split(",") for v in args.pp_variant]
    pp_configs = [
        (sets, _config.override(postprocess.PostProcessConfig(), sets))
        for sets in pp_sets
    ]
    syn = synthetic.SyntheticConfig()
    scenes = [
        synthetic.generate_scenario("synthetic-val", k, syn)[0]
        for k in range(args.num_scenes)
    ]
    edges = args.post_process
    inputs = {
        name: [
            evaluation.scenario_inputs(s, _config.load_config(name), road_edges=edges)
            for s in scenes
        ]
        for name in args.configs
    }
    results = []
    for name in args.configs:
        for b in args.batch:
            r = bench(name, b, scenes, inputs, args.repeats, args.agents)
            print(json.dumps(r), file=sys.stderr)
            results.append(r)
            for sets, pp_config in pp_configs if args.post_process else ():
                pp = bench(
                    name,
                    b,
                    scenes,
                    inputs,
                    args.repeats,
                    args.agents,
                    pp_config,
                )
                pp["pp_set"] = list(sets)
                pp["post_process_cost"] = round(
                    pp["rollout_s_median"] / r["rollout_s_median"], 2
                )
                print(json.dumps(pp), file=sys.stderr)
                results.append(pp)
    print(
        json.dumps(
            {
                "benchmark": "CarPLAN closed loop in the jitted waymax_lite rollout",
                "machine": {
                    "cpu_count": os.cpu_count(),
                    "platform": platform.platform(),
                    "backend": jax.default_backend(),
                },
                "versions": {"jax": jax.__version__},
                "peak_rss_mb": round(
                    resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1
                ),
                "results": results,
            },
            indent=2,
        )
    )


if __name__ == "__main__":
    main()
