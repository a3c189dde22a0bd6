"""Proposals beside the learned candidates: snapped to the reference line, re-timed.

`snap_to_reference` lays a candidate's speed profile on its own reference line;
`limit_acceleration` and `speed_up` re-time a path (capped acceleration, up to
f times the speed); `consistency` scores closeness to the previous plan.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from waymax_lite import controller, datatypes, geometry


def snap_to_reference(
    trajectory: jax.Array,
    ref_pos: jax.Array,
    ref_valid: jax.Array,
    blend_s: float = 3.0,
    dt: float = datatypes.DT,
) -> jax.Array:
    """A candidate's arc-length profile laid along a reference line (AV frame).

    The SDC is at the origin; the line starts at its projection (`features`'
    `ref_pos`). Point t of the result lies at the candidate's travelled distance
    `s(t)` along the line, shifted sideways by the SDC's offset from the line
    times a smoothstep that fades from 1 to 0 over `blend_s`, so the proposal
    starts at the SDC and joins the line smoothly.

    Args:
      trajectory: `(T, 5)` (x, y, yaw, vx, vy) candidate, AV frame.
      ref_pos: `(Q, 2)` line points; ref_valid: `(Q,)`.

    Returns:
      `(T, 5)` the snapped proposal (the candidate itself if the line has fewer
      than 2 valid points).
    """
    xy = trajectory[:, :2]
    steps = jnp.linalg.norm(jnp.diff(xy, axis=0, prepend=jnp.zeros((1, 2))), axis=-1)
    s = jnp.cumsum(steps)  # (T,)
    seg = jnp.diff(ref_pos, axis=0)
    seg_ok = ref_valid[1:] & ref_valid[:-1]
    seg_len = jnp.where(seg_ok, jnp.linalg.norm(seg, axis=-1), 0.0)
    cum = jnp.concatenate([jnp.zeros((1,)), jnp.cumsum(seg_len)])  # (Q,)
    # Strictly increasing knots for interp: invalid tails get tiny increments.
    knots = cum + 1e-4 * jnp.arange(cum.shape[0])
    heading = jnp.arctan2(seg[:, 1], seg[:, 0])
    heading = jnp.concatenate([heading, heading[-1:]])
    last = jnp.maximum(jnp.sum(ref_valid) - 1, 0)
    heading = jnp.where(ref_valid, heading, heading[jnp.maximum(last - 1, 0)])
    px = jnp.interp(s, knots, jnp.where(ref_valid, ref_pos[:, 0], ref_pos[last, 0]))
    py = jnp.interp(s, knots, jnp.where(ref_valid, ref_pos[:, 1], ref_pos[last, 1]))
    idx = jnp.clip(jnp.searchsorted(knots, s) - 1, 0, cum.shape[0] - 1)
    yaw = heading[idx]
    h0 = heading[0]
    normal0 = jnp.stack([-jnp.sin(h0), jnp.cos(h0)])
    offset = jnp.dot(-ref_pos[0], normal0)  # the SDC's signed offset from the line
    tt = jnp.clip((jnp.arange(1, xy.shape[0] + 1) * dt) / blend_s, 0.0, 1.0)
    fade = 1.0 - tt * tt * (3.0 - 2.0 * tt)
    normal = jnp.stack([-jnp.sin(yaw), jnp.cos(yaw)], -1)
    out_xy = jnp.stack([px, py], -1) + normal * (offset * fade)[:, None]
    speed = jnp.diff(s, prepend=0.0) / dt
    vel = speed[:, None] * jnp.stack([jnp.cos(yaw), jnp.sin(yaw)], -1)
    snapped = jnp.concatenate([out_xy, yaw[:, None], vel], -1)
    usable = jnp.sum(seg_ok) >= 1
    return jnp.where(usable, snapped, trajectory)


def limit_acceleration(
    trajectory: jax.Array,
    speed: jax.Array,
    max_accel: float,
    dt: float = datatypes.DT,
) -> jax.Array:
    """Re-times a trajectory along its own path so it speeds up at most `max_accel`.

    The first point stays; the speed on segment t (points t - 1 -> t) becomes
    `min(v_t, v'_{t-1} + max_accel dt)`, `v'_0` the vehicle's current `speed`,
    so the new arc-length profile never runs ahead of the candidate's and its
    path, its decelerations and a stop are kept; points are re-laid on the path
    at the new arc lengths. Only the candidate's own points are used (not the
    vehicle's position), so a plan the vehicle lags or leads is not distorted.

    Args:
      trajectory: `(T, 5)` (x, y, yaw, vx, vy), any frame.
      speed: `()` the vehicle's current speed.

    Returns:
      `(T, 5)` the re-timed trajectory (yaw interpolated like the position,
      velocity along it).
    """
    xy = trajectory[:, :2]
    cum = geometry.polyline_arc_length(xy)  # (T,)
    step = jnp.diff(cum)  # (T-1,)

    def retime(v_prev, v_want):
        v = jnp.minimum(v_want, v_prev + max_accel * dt)
        return v, v

    _, v_new = jax.lax.scan(retime, jnp.asarray(speed, jnp.float32), step / dt)
    s_new = jnp.concatenate([jnp.zeros((1,)), jnp.cumsum(v_new * dt)])
    s_new = jnp.minimum(s_new, cum[-1])  # (T,)
    # Point t lies on segment `seg` (points seg -> seg + 1); 'right' skips the
    # zero-length segments of a stop.
    seg = jnp.searchsorted(cum, s_new, side="right") - 1
    seg = jnp.clip(seg, 0, step.shape[0] - 1)
    frac = jnp.clip((s_new - cum[seg]) / jnp.maximum(step[seg], 1e-9), 0.0, 1.0)
    new_xy = xy[seg] + frac[:, None] * (xy[seg + 1] - xy[seg])
    yaw0, yaw1 = trajectory[seg, 2], trajectory[seg + 1, 2]
    yaw = yaw0 + frac * geometry.wrap_angle(yaw1 - yaw0)
    v_point = jnp.concatenate([v_new[:1], v_new])
    vel = v_point[:, None] * jnp.stack([jnp.cos(yaw), jnp.sin(yaw)], -1)
    return jnp.concatenate([new_xy, yaw[:, None], vel], -1)


def speed_up(
    trajectory: jax.Array,
    start: jax.Array,
    factor: float,
    ramp_s: float = 2.0,
    dt: float = datatypes.DT,
) -> jax.Array:
    """A trajectory re-timed along its own path to run up to `factor` times faster.

    Point i (time `tau_i = (i + 1) dt`) is the trajectory at the warped time
    `w(tau) = tau + (factor - 1) (tau^2 / (2 R) if tau < R else tau - R / 2)`,
    `R = ramp_s`: the rate `dw / dtau` ramps from 1 (so the proposal starts at
    the candidate's own speed) to `factor`. Past the trajectory's end it stays
    at its last point. Path, stops and the order of events are kept.

    Args:
      trajectory: `(T, 5)` (x, y, yaw, vx, vy), any frame.
      start: `(3,)` the pose at time 0 (x, y, yaw) in the same frame.
      factor: the final rate; 0 brakes to a stop over the ramp (at the
        candidate's speed / `ramp_s`).
      ramp_s: [s] a float or a traced scalar.

    Returns:
      `(T, 5)` the re-timed trajectory (velocities scaled by the rate).
    """
    num_t = trajectory.shape[0]
    knots = dt * jnp.arange(num_t + 1, dtype=jnp.float32)  # 0, tau_1 .. tau_T
    tau = knots[1:]
    ramp = jnp.maximum(ramp_s, dt)
    warped = tau + (factor - 1.0) * jnp.where(
        tau < ramp, tau**2 / (2 * ramp), tau - ramp / 2
    )
    warped = jnp.minimum(warped, knots[-1])
    rate = jnp.where(
        warped < knots[-1], 1.0 + (factor - 1.0) * jnp.minimum(tau / ramp, 1.0), 0.0
    )
    xy = jnp.concatenate([start[None, :2], trajectory[:, :2]], 0)
    yaw = geometry.unwrap_angle(jnp.concatenate([start[None, 2], trajectory[:, 2]]))
    vel = jnp.concatenate([trajectory[:1, 3:5], trajectory[:, 3:5]], 0)
    # The knots are uniform in time: index arithmetic, not a search per point.
    pos = warped / dt
    lo = jnp.clip(jnp.floor(pos).astype(jnp.int32), 0, num_t - 1)
    frac = pos - lo
    at = lambda v: v[lo] + frac * (v[lo + 1] - v[lo])  # noqa: E731
    return jnp.stack(
        [
            at(xy[:, 0]),
            at(xy[:, 1]),
            geometry.wrap_angle(at(yaw)),
            at(vel[:, 0]) * rate,
            at(vel[:, 1]) * rate,
        ],
        -1,
    )


def consistency(
    candidates: jax.Array,
    previous: controller.Plan,
    age: jax.Array,
    steps: int,
    scale_m: float,
) -> jax.Array:
    """How close each candidate stays to the previous plan, in (0, 1].

    Candidate point j (time now + (j + 1) dt) is compared with the previous
    plan's point j + age (the same time; its last point past its end):
    `exp(-mean distance over the first `steps` points / scale_m)`.

    Args:
      candidates: `(N, T, >=2)` global frame; previous: the plan made `age`
        steps ago (`(H, 2)` positions).

    Returns:
      `(N,)` scores; all 0 when `previous.valid` is false.
    """
    h = previous.xy.shape[0]
    steps = min(steps, candidates.shape[1])
    idx = jnp.clip(jnp.arange(steps) + age, 0, h - 1)
    ref = previous.xy[idx]  # (steps, 2)
    dist = jnp.linalg.norm(candidates[:, :steps, :2] - ref[None], axis=-1).mean(-1)
    return jnp.where(previous.valid, jnp.exp(-dist / scale_m), 0.0)
