"""Failure breakdown of a CarPLAN evaluation: why each failed episode failed."""

from __future__ import annotations

import functools
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from carplan_jax import config as _config
from carplan_jax.evaluation import postprocess
from carplan_jax.evaluation.closed_loop import (
    carplan_actor,
    scenario_inputs,
)
from waymax_lite import datatypes, rollout, runner

# ----------------------------------------------------------------------------
# Failure breakdown of a CarPLAN evaluation.

PLAN_CHECK_STEPS = 30  # the tracked plan's first 3 s are checked against the road


def _first(flags: np.ndarray) -> int | None:
    idx = np.flatnonzero(flags)
    return int(idx[0]) if idx.size else None


@functools.lru_cache(maxsize=4)
def _plan_offroad_fn(steps: int):
    from waymax_lite import geometry, metrics  # noqa: PLC0415

    def fn(xy, yaw, length, width, roadgraph):
        box = jnp.concatenate(
            [
                xy[:steps],
                jnp.broadcast_to(length, (steps, 1)),
                jnp.broadcast_to(width, (steps, 1)),
                yaw[:steps, None],
            ],
            -1,
        )
        corners = geometry.box_corners(box)  # (steps, 4, 2)
        off, has_edges = metrics.corners_offroad(
            corners, jnp.zeros((steps,)), roadgraph
        )
        return off & has_edges

    return jax.jit(fn)


def failure_breakdown(
    params: Any,
    config: _config.ExperimentConfig,
    scenarios: list[datatypes.SimulatorState],
    result: runner.EvalResult,
    *,
    agents: str = "idm",
    replan_every: int = 1,
    batch_size: int = 16,
    post_process: postprocess.PostProcessConfig | None = None,
) -> list[dict[str, Any]]:
    """Per failed episode (offroad or collision) of `result`, what went wrong.

    The failed scenarios are rolled out again (the rollout is deterministic)
    recording the actor state, and at the onset (the first offroad or overlap
    step) we read: the SDC's speed and the logged expert's speed, whether the
    plan being tracked at that step itself leaves the road within its first 3 s
    (its poses with the SDC's box against the road edges, the offroad metric's
    test), and whether the selected candidate's reference line was on-route.

    Returns:
      One dict per failed episode: `index`, `scenario_id`, `offroad_step`,
      `overlap_step` (simulation step t, None if it did not happen), `onset_step`,
      `speed`, `log_speed` [m/s], `plan_offroad` (bool), `plan_offroad_s` (time
      ahead of the first off-road plan pose, None when on the road), `on_route`.
    """
    ep = result.episodes
    failed = [i for i in range(len(scenarios)) if ep["OR"][i] > 0 or ep["CR"][i] > 0]
    if not failed:
        return []
    actor = carplan_actor(config, replan_every, post_process=post_process)
    cfg = rollout.RolloutConfig(agents=agents, record_actor_state=True)
    fn = rollout.make_batched_rollout(actor, cfg, params_in_axes=(None, 0))
    params = jax.tree.map(jnp.asarray, params)
    edges = post_process is not None
    plan_off = _plan_offroad_fn(PLAN_CHECK_STEPS)
    t0 = datatypes.CURRENT_INDEX
    out_rows = []
    for lo in range(0, len(failed), batch_size):
        chunk = failed[lo : lo + batch_size]
        ids = chunk + [chunk[-1]] * (batch_size - len(chunk))
        host = [jax.tree.map(np.asarray, scenarios[i]) for i in ids]
        states = jax.tree.map(lambda *xs: np.stack(xs), *host)
        inputs = [
            jax.tree.map(np.asarray, scenario_inputs(h, config, road_edges=edges))
            for h in host
        ]
        inputs = jax.tree.map(lambda *xs: np.stack(xs), *inputs)
        keys = jax.vmap(lambda i: jax.random.fold_in(jax.random.key(0), i))(
            jnp.asarray(ids)
        )
        out = jax.tree.map(np.asarray, fn((params, inputs), states, keys))
        m, acts = out.metrics, out.actor_states
        for b, i in enumerate(chunk):
            valid = m.valid[b]
            off_s = _first((m.offroad[b] > 0) & valid)
            ov_s = _first((m.overlap[b] > 0) & valid)
            onset = min(s for s in (off_s, ov_s) if s is not None)
            t = t0 + onset
            sdc = int(np.argmax(host[b].object_metadata.is_sdc))
            sim = out.final_state.sim_trajectory
            log = host[b].log_trajectory
            speed = float(np.hypot(sim.vel_x[b, sdc, t], sim.vel_y[b, sdc, t]))
            log_speed = float(np.hypot(log.vel_x[sdc, t], log.vel_y[sdc, t]))
            length, width = log.length[sdc, t0], log.width[sdc, t0]
            poses_off = np.asarray(
                plan_off(
                    acts.plan.xy[b, onset],
                    acts.plan.yaw[b, onset],
                    length,
                    width,
                    host[b].roadgraph_points,
                )
            )
            first_off = _first(poses_off)
            out_rows.append(
                {
                    "index": int(i),
                    "scenario_id": result.scenario_ids[i],
                    "offroad_step": None if off_s is None else t0 + off_s,
                    "overlap_step": None if ov_s is None else t0 + ov_s,
                    "onset_step": t,
                    "speed": round(speed, 3),
                    "log_speed": round(log_speed, 3),
                    "plan_offroad": first_off is not None,
                    "plan_offroad_s": None
                    if first_off is None
                    else round((first_off + 1) * datatypes.DT, 1),
                    "on_route": bool(acts.extra["on_route"][b, onset]),
                }
            )
    return out_rows


def failure_table(rows: list[dict[str, Any]], num_episodes: int, title: str) -> str:
    """A markdown summary of `failure_breakdown` rows (offroad / collision)."""
    lines = [
        f"\n### Failure breakdown: {title}\n",
        "| Failure | Episodes | % of all | median onset step | median speed "
        "[m/s] | median speed / log | tracked plan leaves road (3 s) | selected "
        "line on-route |",
        "|---|---|---|---|---|---|---|---|",
    ]
    groups = {
        "offroad": [r for r in rows if r["offroad_step"] is not None],
        "collision": [r for r in rows if r["overlap_step"] is not None],
        "any": rows,
    }
    for name, rs in groups.items():
        if not rs:
            lines.append(f"| {name} | 0 | 0.0 | - | - | - | - | - |")
            continue
        onset = np.median([r["onset_step"] for r in rs])
        speed = np.median([r["speed"] for r in rs])
        ratio = np.median([r["speed"] / max(r["log_speed"], 0.1) for r in rs])
        plan = 100.0 * np.mean([r["plan_offroad"] for r in rs])
        route = 100.0 * np.mean([r["on_route"] for r in rs])
        lines.append(
            f"| {name} | {len(rs)} | {100.0 * len(rs) / max(num_episodes, 1):.1f} "
            f"| {onset:.0f} | {speed:.2f} | {ratio:.2f} | {plan:.1f} % "
            f"| {route:.1f} % |"
        )
    return "\n".join(lines) + "\n"
