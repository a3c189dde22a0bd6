"""Where a closed-loop rollout's time goes: XLA op time by the code that emitted it.

Compiles the batched CarPLAN rollout of `bench_closed_loop.py` (features, plan,
select, controller, bicycle, IDM agents) for `--batch` `synthetic-val` scenes,
traces one call with `jax.profiler` and sums the executed ops' time by their
`op_name` metadata, shortened to the model module or the feature / simulator
function (`CarPlanNet/encoder/map_points`, `sort`, `nearest_road_edge/reduce`,
...). Prints one JSON object with the groups and the single costliest ops:

    python bench/profile_closed_loop.py --config cpu --batch 16 --top 20
    python bench/profile_closed_loop.py --config cpu --post-process   # hybrid selection

With `--post-process` the actor runs the hybrid post-processing at its defaults
with constant-velocity forecasts of the other agents (as the ablation's
post-processed evaluations).
"""

from __future__ import annotations

import argparse
import collections
import glob
import gzip
import json
import os
import re
import sys
import tempfile
import time

import jax
import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import bench_closed_loop as closed_loop  # noqa: E402
from profile_train_step import _op_names  # noqa: E402

# Transformation / control-flow scopes that say nothing about whose op it is.
_SCOPES = ("while", "body", "vmap", "jvp", "cond", "branch", "closed_call", "jit(")


def _group(op_name: str, depth: int) -> str:
    path = re.sub(r"^jit\([^)]*\)/", "", op_name).split("/")
    kept = [p for p in path if not p.startswith(_SCOPES)]
    return "/".join(kept[:depth]) or "(control flow)"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default="cpu")
    ap.add_argument("--batch", type=int, default=16)
    ap.add_argument("--agents", default="idm", choices=["idm", "log"])
    ap.add_argument("--depth", type=int, default=3, help="op_name parts per group")
    ap.add_argument("--top", type=int, default=20)
    ap.add_argument("--post-process", action="store_true")
    args = ap.parse_args(argv)
    cfg = closed_loop._config.load_config(args.config)
    syn = closed_loop.synthetic.SyntheticConfig()
    n = min(args.batch, 16)
    scenes = [
        closed_loop.synthetic.generate_scenario("synthetic-val", k, syn)[0]
        for k in range(n)
    ]
    edges = args.post_process
    inputs = [
        closed_loop.evaluation.scenario_inputs(s, cfg, road_edges=edges) for s in scenes
    ]
    params = closed_loop.policy.init_train(jax.random.key(0), cfg)["policy"]
    pp = closed_loop.postprocess.PostProcessConfig() if edges else None
    actor = closed_loop.evaluation.carplan_actor(cfg, replan_every=1, post_process=pp)
    fn = closed_loop.rollout.make_batched_rollout(
        actor,
        closed_loop.rollout.RolloutConfig(agents=args.agents),
        params_in_axes=(None, 0),
    )
    pick = [i % n for i in range(args.batch)]
    states = jax.tree.map(lambda *x: np.stack(x), *[scenes[i] for i in pick])
    per = jax.tree.map(lambda *x: np.stack(x), *[inputs[i] for i in pick])
    keys = jax.random.split(jax.random.key(0), args.batch)
    call = ((params, per), states, keys)
    compiled = fn.lower(*call).compile()
    jax.block_until_ready(compiled(*call))
    t0 = time.perf_counter()
    jax.block_until_ready(compiled(*call))
    rollout_s = time.perf_counter() - t0
    hlo = compiled.as_text()
    names = _op_names(hlo)
    shapes = dict(re.findall(r"^\s*%?([\w.\-]+) = ([^ ]+) ", hlo, re.M))
    with tempfile.TemporaryDirectory() as d:
        with jax.profiler.trace(d, create_perfetto_trace=True):
            jax.block_until_ready(compiled(*call))
        path = glob.glob(f"{d}/**/perfetto_trace.json.gz", recursive=True)[0]
        events = json.load(gzip.open(path))
    events = events["traceEvents"] if isinstance(events, dict) else events
    by_group, by_op = collections.Counter(), collections.Counter()
    for e in events:
        if e.get("ph") == "X" and e.get("name") in names:
            ms = e.get("dur", 0) / 1e3
            by_group[_group(names[e["name"]], args.depth)] += ms
            by_op[e["name"]] += ms
    total = sum(by_group.values())
    out = {
        "config": args.config,
        "batch": args.batch,
        "agents": args.agents,
        "post_process": args.post_process,
        "rollout_s": round(rollout_s, 3),
        "traced_op_ms": round(total, 1),
        "groups": [
            {"code": k, "ms": round(v, 1), "share": round(v / total, 3)}
            for k, v in by_group.most_common(args.top)
        ],
        "top_ops": [
            {
                "op": k,
                "ms": round(v, 1),
                "share": round(v / total, 3),
                "shape": shapes.get(k, ""),
                "code": re.sub(r"^jit\([^)]*\)/", "", names[k]),
            }
            for k, v in by_op.most_common(args.top)
        ],
        "jax": jax.__version__,
        "cpu_count": os.cpu_count(),
        "load_average": os.getloadavg(),
    }
    print(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
