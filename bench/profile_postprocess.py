"""Where the hybrid post-processing's time goes, one batched plan step at t = 10.

Times (median of `--repeats` after a warm-up, each stage jitted and vmapped over
`--batch` scenes on its own):
  * `plan_s`: features + network (`policy.plan`), the plain policy's plan step;
  * `plan_and_select_s`: the same plus `postprocess.select_plan` as
    `evaluation.carplan_actor` runs it (snapped proposals, speed proposals,
    simulation, rule scoring);
  * `simulate_s`: `postprocess.simulate_plan` of the scored candidates alone;
  * `score_s`: `postprocess.score_rollouts` of those rollouts alone.
Prints one JSON object. Whole-rollout cost ratios are `bench_closed_loop.py`'s.

Usage: python bench/profile_postprocess.py [--checkpoint checkpoints/carplan_cpu]
       [--batch 32] [--repeats 5]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import time

import jax
import jax.numpy as jnp
import numpy as np

from carplan_jax import evaluation, features, policy
from carplan_jax.evaluation import postprocess
from waymax_lite import controller, synthetic


def _timed(fn, *args, repeats):
    compiled = jax.jit(jax.vmap(fn)).lower(*args).compile()
    out = jax.block_until_ready(compiled(*args))
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        jax.block_until_ready(compiled(*args))
        times.append(time.perf_counter() - start)
    return statistics.median(times), out


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--checkpoint", default="checkpoints/carplan_cpu")
    ap.add_argument("--batch", type=int, default=32)
    ap.add_argument("--num-scenes", type=int, default=8)
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args(argv)

    params, cfg = evaluation.load_checkpoint(args.checkpoint)
    pp = postprocess.PostProcessConfig()
    ctrl = controller.ControllerConfig()
    syn = synthetic.SyntheticConfig()
    scenes = [
        synthetic.generate_scenario("synthetic-dev", k, syn)[0]
        for k in range(args.num_scenes)
    ]
    inputs = [evaluation.scenario_inputs(s, cfg, road_edges=True) for s in scenes]
    pick = [i % len(scenes) for i in range(args.batch)]

    def batch(items):
        return jax.tree.map(lambda *x: jnp.asarray(np.stack(x)), *items)

    states, per = batch([scenes[i] for i in pick]), batch([inputs[i] for i in pick])

    def plan(state, inp):
        feats = features.build_features(
            state, inp.reference_lines, cfg.features, map_polylines=inp.map_polylines
        )
        return feats, policy.plan(params, feats, cfg)

    def plan_and_select(state, inp):  # as evaluation.carplan_actor, no previous plan
        feats, out = plan(state, inp)
        return evaluation.select_candidate(out, feats, state, inp, pp, ctrl)

    def sdc_now(state):
        cur = jax.tree.map(lambda a: a[:, 0], state.current_sim_trajectory)
        sdc = state.object_metadata.sdc_index
        return cur, sdc, jnp.stack([cur.x[sdc], cur.y[sdc], cur.yaw[sdc]])

    num_scored = pp.top_n * (1 + pp.snap_to_reference + len(pp.speed_factors))

    def simulate(state, trajectories):
        cur, sdc, pose = sdc_now(state)
        speed = jnp.hypot(cur.vel_x[sdc], cur.vel_y[sdc])

        def one(tr):
            p = controller.Plan(xy=tr[:, :2], yaw=tr[:, 2], valid=jnp.asarray(True))
            return postprocess.simulate_plan(pose, speed, p, pp.horizon, ctrl)

        return jax.vmap(one)(trajectories)

    def score(state, inp, poses, speeds):
        cur, sdc, _ = sdc_now(state)
        route = inp.reference_lines
        on = route.on_route[:, 0] & jnp.any(route.valid, -1)
        line = jnp.argmax(on)
        return postprocess.score_rollouts(
            poses,
            speeds,
            jnp.stack([cur.length[sdc], cur.width[sdc]]),
            cur.z[sdc],
            postprocess.nearest_objects(state, pp.num_agents),
            inp.road_edges,
            jnp.stack([route.x[line], route.y[line]], -1),
            route.valid[line] & on[line],
            pp,
        )

    plan_s, (_, out) = _timed(plan, states, per, repeats=args.repeats)
    select_s, _ = _timed(plan_and_select, states, per, repeats=args.repeats)
    cands = jax.vmap(
        lambda t, s: policy.to_global(t.reshape((-1,) + t.shape[-2:])[:num_scored], s)
    )(out.trajectories, states)
    simulate_s, (poses, speeds) = _timed(simulate, states, cands, repeats=args.repeats)
    score_s, _ = _timed(score, states, per, poses, speeds, repeats=args.repeats)
    print(
        json.dumps(
            {
                "benchmark": "hybrid post-processing, one plan step by stage",
                "checkpoint": args.checkpoint,
                "batch": args.batch,
                "scored_candidates": num_scored,
                "plan_s": round(plan_s, 4),
                "plan_and_select_s": round(select_s, 4),
                "select_over_plan": round(select_s / plan_s, 2),
                "simulate_s": round(simulate_s, 4),
                "score_s": round(score_s, 4),
                "machine": {
                    "cpu_count": os.cpu_count(),
                    "platform": platform.platform(),
                    "backend": jax.default_backend(),
                },
                "versions": {"jax": jax.__version__},
            },
            indent=2,
        )
    )


if __name__ == "__main__":
    main()
