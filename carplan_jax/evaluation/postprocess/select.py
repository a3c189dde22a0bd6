"""The selected plan: rules between safe and unsafe, learned score between safe ones."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from carplan_jax.evaluation.postprocess.config import PostProcessConfig
from carplan_jax.evaluation.postprocess.proposals import (
    consistency,
    limit_acceleration,
    speed_up,
)
from carplan_jax.evaluation.postprocess.scoring import (
    nearest_objects,
    object_tracks,
    score_rollouts,
    simulate_plan,
)
from waymax_lite import controller, datatypes


def select_plan(
    trajectories: jax.Array,
    logits: jax.Array,
    state: datatypes.SimulatorState,
    road_edges: datatypes.RoadgraphPoints,
    route: datatypes.Paths,
    config: PostProcessConfig = PostProcessConfig(),
    ctrl: controller.ControllerConfig = controller.ControllerConfig(),
    proposals: jax.Array | None = None,
    previous: controller.Plan | None = None,
    previous_age: jax.Array | int = 0,
    forecast: tuple[jax.Array, jax.Array] | None = None,
) -> tuple[jax.Array, jax.Array, jax.Array, dict[str, jax.Array]]:
    """Picks a plan by rules + learned score (one unbatched scenario).

    Args:
      trajectories: `(C, T, 5)` candidates in the GLOBAL frame (x, y, yaw, vx, vy).
      logits: `(C,)` learned scores (-1e9 = invalid).
      state: the current simulator state.
      road_edges: `(R,)` road-edge points (prefiltered once per scenario).
      route: reference lines `(P, Q)` (global); the first on-route line is the
        progress reference.
      proposals: optional `(C, T, 5)` global-frame alternatives of each
        candidate (e.g. `snap_to_reference`); the top-N candidates' proposals
        are scored too, with their candidate's learned score.
      previous: the plan being tracked, made `previous_age` steps ago; with
        `config.consistency_weight > 0` candidates close to it score higher
        (`consistency`, reported in `terms`).
      forecast: `(object index (N_a,), global trajectory (N_a, T, 5))` of the
        agents the model forecasts (`object_tracks`); used when
        `config.agent_forecast == 'predicted'`, else (or when None) every
        object moves at constant velocity.

    Returns:
      `(plan (T, 5), index (), final scores (N x blocks,), terms)`: the chosen
      plan, the index into C of the candidate it comes from, and the combined
      scores and rule terms of the scored set (top-N, then their proposals,
      then one block per `config.speed_factors` entry).
    """
    num = min(config.top_n, logits.shape[0])
    top_logits, top = jax.lax.top_k(logits, num)
    probs = jax.nn.softmax(logits)[top]
    cand = trajectories[top]  # (N, T, 5)
    horizon = min(config.horizon, trajectories.shape[1])
    cur = jax.tree.map(lambda a: a[:, 0], state.current_sim_trajectory)
    sdc = state.object_metadata.sdc_index
    pose = jnp.stack([cur.x[sdc], cur.y[sdc], cur.yaw[sdc]])
    blocks = [cand]
    if proposals is not None:
        blocks.append(proposals[top])
    for factor in config.speed_factors:
        blocks.append(
            jax.vmap(lambda tr, f=factor: speed_up(tr, pose, f, config.speed_ramp_s))(
                cand
            )
        )
    is_learned = jnp.repeat(
        jnp.arange(len(blocks)) < len(blocks) - len(config.speed_factors), num
    )  # (N x blocks,) the candidates and their snapped proposals
    cand = jnp.concatenate(blocks, 0)
    probs = jnp.tile(probs, len(blocks))
    top_logits = jnp.tile(top_logits, len(blocks))
    speed = jnp.hypot(cur.vel_x[sdc], cur.vel_y[sdc])
    if config.max_plan_accel is not None:
        cand = jax.vmap(
            lambda tr: limit_acceleration(tr, speed, config.max_plan_accel)
        )(cand)

    def sim(tr):
        plan = controller.Plan(xy=tr[:, :2], yaw=tr[:, 2], valid=jnp.asarray(True))
        return simulate_plan(pose, speed, plan, horizon, ctrl)

    poses, speeds = jax.vmap(sim)(cand)
    on = route.on_route[:, 0] & jnp.any(route.valid, -1)
    line = jnp.argmax(on)
    route_xy = jnp.stack([route.x[line], route.y[line]], -1)
    route_valid = route.valid[line] & on[line]
    terms = score_rollouts(
        poses,
        speeds,
        jnp.stack([cur.length[sdc], cur.width[sdc]]),
        cur.z[sdc],
        nearest_objects(
            state,
            config.num_agents,
            object_tracks(
                state,
                horizon,
                forecast if config.agent_forecast == "predicted" else None,
                config.forecast_blend_s,
            ),
        ),
        road_edges,
        route_xy,
        route_valid,
        config,
        is_learned if config.speed_progress_cap else None,
    )
    final = terms["rule"] + config.learned_weight * probs
    if config.speed_progress_cap:
        final = final - 1e-3 * (~is_learned)  # ties go to the learned candidate
    if previous is not None and config.consistency_weight > 0:
        terms["consistency"] = consistency(
            cand,
            previous,
            jnp.asarray(previous_age),
            config.consistency_steps,
            config.consistency_scale_m,
        )
        final = final + config.consistency_weight * terms["consistency"]
    scored = top_logits > -1e8
    final = jnp.where(scored, final, -jnp.inf)
    chosen = jnp.argmax(final)
    plan, index = cand[chosen], top[chosen % num]
    if config.fallback_brake is not None:
        none_safe = jnp.max(jnp.where(scored, terms["rule"], 0.0)) <= 0
        none_safe &= (
            jnp.max(jnp.where(scored, terms["contact_s"], -jnp.inf))
            <= config.fallback_within_s
        )
        brake = speed_up(trajectories[top[0]], pose, 0.0, speed / config.fallback_brake)
        plan = jnp.where(none_safe, brake, plan)
        index = jnp.where(none_safe, top[0], index)
    return plan, index, final, terms
