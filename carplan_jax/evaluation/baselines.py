"""Rule-based planner baseline: IDM along the on-route reference line.

`idm_route_plan` is a pure, jittable planner with the same contract as the learned
one (`(params, state, rng) -> (Plan, extra)` for `controller.planning_actor`), so it
runs in the same closed-loop harness:

1. route = the on-route reference line (row 0 of `build_reference_lines`' output
   when flagged, else the valid line whose points come nearest to the SDC);
2. the SDC and every other valid object are projected onto the route; an object
   whose centre lies within `lane_half_width + its half width` of the route and
   ahead of the SDC is a leader candidate; red lights (STOP, ARROW_STOP,
   FLASHING_STOP) whose stop point is within `lane_half_width` of the route ahead
   are leaders standing still;
3. the nearest leader, assumed to keep its speed along the route, drives an IDM
   speed profile over the 8 s horizon; positions are sampled along the route at
   the integrated arc lengths.
Without a route the plan is invalid and the controller brakes.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from waymax_lite import controller, datatypes, geometry

RED_STATES = (1, 4, 7)  # ARROW_STOP, STOP, FLASHING_STOP


@dataclasses.dataclass(frozen=True)
class IDMPlannerConfig:
    """IDM parameters of the rule-based planner."""

    desired_speed: float = 13.0
    min_gap: float = 2.5
    time_headway: float = 1.5
    max_accel: float = 1.5
    comfortable_decel: float = 2.5
    delta: float = 4.0
    lane_half_width: float = 1.8
    horizon: int = datatypes.NUM_FUTURE_STEPS
    dt: float = datatypes.DT


def _project(line_xy, line_valid, point):
    """Arc position (1 m spaced line) and lateral distance of `point`."""
    d2 = jnp.where(line_valid, jnp.sum((line_xy - point) ** 2, -1), jnp.inf)
    best = jnp.min(d2)
    idx = jnp.min(jnp.where(d2 == best, jnp.arange(d2.shape[0]), d2.shape[0] - 1))
    nxt = jnp.minimum(idx + 1, d2.shape[0] - 1)
    prv = jnp.maximum(idx - 1, 0)
    tangent = line_xy[nxt] - line_xy[prv]
    tangent = tangent / jnp.maximum(jnp.linalg.norm(tangent), 1e-6)
    rel = point - line_xy[idx]
    along = jnp.dot(rel, tangent)
    lateral = jnp.abs(geometry.cross2(tangent, rel))
    return idx.astype(jnp.float32) + along, lateral, tangent


def _pick_route(lines: datatypes.Paths, sdc_xy):
    d2 = jnp.where(
        lines.valid, (lines.x - sdc_xy[0]) ** 2 + (lines.y - sdc_xy[1]) ** 2, jnp.inf
    )
    per_line = jnp.min(d2, -1)
    nearest = jnp.argmin(per_line)
    has_flag = lines.on_route[:, 0] & lines.valid.any(-1)
    row = jnp.where(has_flag.any(), jnp.argmax(has_flag), nearest)
    return row, jnp.isfinite(per_line[row])


def idm_route_plan(
    state: datatypes.SimulatorState,
    lines: datatypes.Paths,
    config: IDMPlannerConfig = IDMPlannerConfig(),
) -> controller.Plan:
    """IDM plan along the route for an unbatched state.

    Args:
      state: unbatched state at its current step.
      lines: `(L, Q)` global reference lines with 1 m spacing.
      config: IDM parameters.

    Returns:
      A `controller.Plan` of `config.horizon` steps.
    """
    cur = jax.tree.map(lambda a: a[:, 0], state.current_sim_trajectory)
    sdc = state.object_metadata.sdc_index
    sdc_xy = jnp.stack([cur.x[sdc], cur.y[sdc]])
    speed = jnp.hypot(cur.vel_x[sdc], cur.vel_y[sdc])
    row, has_route = _pick_route(lines, sdc_xy)
    line_xy, line_valid = lines.xy[row], lines.valid[row]
    s0, _, _ = _project(line_xy, line_valid, sdc_xy)

    # Leaders among objects.
    obj_xy = jnp.stack([cur.x, cur.y], -1)
    s_obj, lat, tangent = jax.vmap(lambda p: _project(line_xy, line_valid, p))(obj_xy)
    obj_speed = jnp.sum(jnp.stack([cur.vel_x, cur.vel_y], -1) * tangent, -1)
    half = 0.5 * (cur.length[sdc] + cur.length)
    gap = s_obj - s0 - half
    is_lead = (
        cur.valid
        & (jnp.arange(cur.x.shape[0]) != sdc)
        & (lat < config.lane_half_width + 0.5 * cur.width)
        & (s_obj > s0)
    )
    # Red lights as standing leaders at their stop points.
    t = state.timestep
    tl = jax.tree.map(lambda a: a[:, t], state.log_traffic_light)
    red = tl.valid & jnp.isin(tl.state, jnp.asarray(RED_STATES))
    tl_xy = jnp.stack([tl.x, tl.y], -1)
    s_tl, lat_tl, _ = jax.vmap(lambda p: _project(line_xy, line_valid, p))(tl_xy)
    gap_tl = s_tl - s0 - 0.5 * cur.length[sdc]
    # A light already behind the front bumper is ignored (we are in the junction).
    is_tl = red & (lat_tl < config.lane_half_width) & (gap_tl > 0.0)
    gaps = jnp.concatenate(
        [jnp.where(is_lead, gap, jnp.inf), jnp.where(is_tl, gap_tl, jnp.inf)]
    )
    speeds = jnp.concatenate([jnp.maximum(obj_speed, 0.0), jnp.zeros_like(gap_tl)])
    lead = jnp.argmin(gaps)
    lead_gap, lead_speed, has_lead = gaps[lead], speeds[lead], jnp.isfinite(gaps[lead])
    end_s = jnp.max(jnp.where(line_valid, jnp.arange(line_valid.shape[0]), 0)).astype(
        jnp.float32
    )
    # The end of the route is a standing leader, so the plan stops before it.
    route_gap = end_s - s0
    use_end = ~has_lead | (route_gap < lead_gap)
    lead_gap = jnp.where(use_end, route_gap, lead_gap)
    lead_speed = jnp.where(use_end, 0.0, lead_speed)

    c = config
    sqrt_ab = jnp.sqrt(c.max_accel * c.comfortable_decel)

    def step(carry, _):
        s, v, gap_now = carry
        s_star = c.min_gap + jnp.maximum(
            0.0, v * c.time_headway + v * (v - lead_speed) / (2 * sqrt_ab)
        )
        acc = c.max_accel * (
            1
            - (v / c.desired_speed) ** c.delta
            - (s_star / jnp.maximum(gap_now, 0.1)) ** 2
        )
        acc = jnp.clip(acc, -6.0, c.max_accel)
        v_next = jnp.maximum(v + acc * c.dt, 0.0)
        ds = 0.5 * (v + v_next) * c.dt
        gap_next = gap_now - ds + lead_speed * c.dt
        return (s + ds, v_next, gap_next), s + ds

    _, s_traj = jax.lax.scan(step, (s0, speed, lead_gap), None, length=c.horizon)
    s_traj = jnp.clip(s_traj, 0.0, end_s)
    i0 = jnp.clip(jnp.floor(s_traj).astype(jnp.int32), 0, line_xy.shape[0] - 2)
    frac = (s_traj - i0)[:, None]
    xy = line_xy[i0] * (1 - frac) + line_xy[i0 + 1] * frac
    seg = line_xy[i0 + 1] - line_xy[i0]
    yaw = jnp.arctan2(seg[:, 1], seg[:, 0])
    return controller.Plan(xy=xy, yaw=yaw, valid=has_route)


def idm_route_actor(config: IDMPlannerConfig = IDMPlannerConfig(), replan_every=1):
    """The IDM route planner as an SDC actor; params = `(None, reference_lines)`."""

    def plan_fn(params, state, rng):
        del rng
        _, lines = params
        return idm_route_plan(state, lines, config), None

    return controller.planning_actor(
        plan_fn, config.horizon, replan_every=replan_every, name="idm_route"
    )
