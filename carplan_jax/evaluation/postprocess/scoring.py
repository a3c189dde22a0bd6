"""Forward simulation of candidate plans and their rule scores (nuPlan's kernels).

Each plan is tracked with the closed-loop controller and the bicycle model for
the configured horizon (`simulate_plan`), against the other objects' tracks
(`object_tracks`: the prediction head's forecasts or constant velocity), and
scored with NAC, DAC, progress, TTC and comfort (`score_rollouts`).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from carplan_jax.evaluation.postprocess.config import PostProcessConfig
from waymax_lite import controller, datatypes, geometry, nuplan


def simulate_plan(
    pose: jax.Array,
    speed: jax.Array,
    plan: controller.Plan,
    horizon: int,
    ctrl: controller.ControllerConfig = controller.ControllerConfig(),
) -> tuple[jax.Array, jax.Array]:
    """Tracks a fixed plan for `horizon` steps with the controller and bicycle.

    Args:
      pose: `(3,)` current (x, y, yaw); speed: `()`; plan: global-frame plan.

    Returns:
      `(poses (horizon, 3), speeds (horizon,))` after each step.
    """
    dt = ctrl.dt

    def step(carry, h):
        p, v = carry
        accel, kappa = controller.track(p, v, plan, h, ctrl)
        c, s = jnp.cos(p[2]), jnp.sin(p[2])
        x = p[0] + v * c * dt + 0.5 * accel * c * dt**2
        y = p[1] + v * s * dt + 0.5 * accel * s * dt**2
        yaw = geometry.wrap_angle(p[2] + kappa * (v * dt + 0.5 * accel * dt**2))
        new = (jnp.stack([x, y, yaw]), v + accel * dt)
        return new, new

    _, (poses, speeds) = jax.lax.scan(step, (pose, speed), jnp.arange(horizon))
    return poses, speeds


def local_road_edges(
    road_edges: datatypes.RoadgraphPoints, poses: jax.Array, num_pairs: int
) -> datatypes.RoadgraphPoints:
    """The `num_pairs` kept samples of a `metrics.prefilter_road_edges` set nearest
    to the candidates' poses (every 10th), each with its predecessor slot.

    The prefiltered layout (slot 2j+1 a kept sample, slot 2j its predecessor) is
    preserved, so `metrics.signed_distance_to_road_edge`'s side rule still sees
    the true previous sample.
    """
    num = road_edges.num_points // 2
    if num_pairs >= num:
        return road_edges
    kept = jax.tree.map(lambda a: a[1::2], road_edges)  # (num,)
    probe = poses[:, 9::10, :2].reshape(-1, 2)  # (N * H/10, 2)
    d2 = jnp.sum((kept.xy[:, None, :] - probe[None]) ** 2, -1).min(-1)
    d2 = jnp.where(kept.valid, d2, jnp.inf)
    _, idx = jax.lax.top_k(-d2, num_pairs)
    idx = jnp.sort(idx)
    slots = jnp.stack([2 * idx, 2 * idx + 1], -1).reshape(-1)
    return jax.tree.map(lambda a: a[slots], road_edges)


def object_tracks(
    state: datatypes.SimulatorState,
    horizon: int,
    forecast: tuple[jax.Array, jax.Array] | None = None,
    blend_s: float = 2.0,
) -> tuple[jax.Array, jax.Array]:
    """Every object's boxes and velocities over the next `horizon` steps.

    Objects move at their current velocity and heading; with `forecast`, the
    objects it covers follow it instead, faded in from the constant-velocity
    track over `blend_s` (smoothstep), heading and velocity switching at the
    blend's midpoint.

    Args:
      state: the current simulator state (`O` objects).
      forecast: `(index (N_a,), trajectory (N_a, >=horizon, 5))`: the object
        index of each forecast (-1 = none) and its global-frame (x, y, yaw,
        vel_x, vel_y) at steps t + 1 ...

    Returns:
      `(boxes (O, horizon, 5), velocities (O, horizon, 2))`: step h is time
      t + (h + 1) dt.
    """
    cur = jax.tree.map(lambda a: a[:, 0], state.current_sim_trajectory)
    box, vel = cur.box5, cur.vel_xy  # (O, 5), (O, 2)
    tau = datatypes.DT * jnp.arange(1, horizon + 1, dtype=jnp.float32)  # (H,)
    xy = box[:, None, :2] + vel[:, None] * tau[None, :, None]
    yaw = jnp.broadcast_to(box[:, None, 4], xy.shape[:2])
    vel_t = jnp.broadcast_to(vel[:, None], xy.shape)
    if forecast is not None:
        index, traj = forecast
        traj = traj[:, :horizon]
        rows = jnp.where(index >= 0, index, box.shape[0])  # out of range: dropped
        w = jnp.clip(tau / max(blend_s, 1e-6), 0.0, 1.0)
        w = (w * w * (3.0 - 2.0 * w))[None, :, None]
        src = jnp.clip(rows, 0, box.shape[0] - 1)  # each forecast's CV track
        blended = xy[src] * (1 - w) + traj[..., :2] * w
        late = w[..., 0] >= 0.5
        xy = xy.at[rows].set(blended, mode="drop")
        yaw = yaw.at[rows].set(jnp.where(late, traj[..., 2], yaw[src]), mode="drop")
        vel_t = vel_t.at[rows].set(
            jnp.where(late[..., None], traj[..., 3:5], vel_t[src]), mode="drop"
        )
    size = jnp.broadcast_to(box[:, None, 2:4], xy.shape)
    return jnp.concatenate([xy, size, yaw[..., None]], -1), vel_t


def nearest_objects(
    state: datatypes.SimulatorState, num: int, tracks: tuple[jax.Array, jax.Array]
):
    """Tracks `(M, H, 5)`, velocities `(M, H, 2)`, valid `(M,)`, types `(M,)`
    of the `num` valid objects nearest to the SDC at the current step
    (`tracks` from `object_tracks`)."""
    cur = jax.tree.map(lambda a: a[:, 0], state.current_sim_trajectory)
    sdc = state.object_metadata.sdc_index
    d2 = jnp.sum((cur.xy - cur.xy[sdc]) ** 2, -1)
    ok = cur.valid & (jnp.arange(cur.x.shape[0]) != sdc)
    num = min(num, cur.x.shape[0])
    _, idx = jax.lax.top_k(-jnp.where(ok, d2, jnp.inf), num)
    return (
        tracks[0][idx],
        tracks[1][idx],
        ok[idx],
        state.object_metadata.object_types[idx],
    )


def score_rollouts(
    poses: jax.Array,
    speeds: jax.Array,
    size: jax.Array,
    z: jax.Array,
    objects: tuple,
    road_edges: datatypes.RoadgraphPoints,
    route_xy: jax.Array,
    route_valid: jax.Array,
    config: PostProcessConfig,
    progress_reference: jax.Array | None = None,
) -> dict[str, jax.Array]:
    """Rule terms of N simulated candidates.

    Args:
      poses: `(N, H, 3)`; speeds: `(N, H)`; size: `(2,)` SDC length, width;
      z: `()` SDC height; objects: `nearest_objects` output (tracks over at
        least `H` steps); road_edges: `(R,)`
      (e.g. `metrics.prefilter_road_edges`); route_xy `(Q, 2)`, route_valid `(Q,)`:
      the route line (all invalid: none); progress_reference: optional `(N,)`
      bool, the rows whose best progress normalises everyone's (the rest are
      clipped at it); default all.

    Returns:
      `{nac, dac, progress, ttc, comfort, rule, contact_s}`, each `(N,)`;
      `contact_s` [s]: look-ahead of the first at-fault contact (inf: none).
    """
    n, h = speeds.shape
    dt = datatypes.DT
    track, track_vel, valid, types = objects
    steps = jnp.arange(config.check_every - 1, h, config.check_every)  # (C,)
    slow = jnp.arange(config.slow_check_every - 1, h, config.slow_check_every)
    road_edges = local_road_edges(road_edges, poses, config.num_edge_pairs)

    obj_t = jnp.swapaxes(track[:, steps], 0, 1)  # (C, M, 5)
    obj_slow = jnp.swapaxes(track[:, slow], 0, 1)  # (C', M, 5)
    vel_slow = jnp.swapaxes(track_vel[:, slow], 0, 1)  # (C', M, 2)
    obj_speed = jnp.linalg.norm(track_vel[:, steps], axis=-1)  # (M, C)
    look_ahead = dt * (steps + 1).astype(jnp.float32)  # (C,)
    # The margins are static settings: off, they add nothing to the graph.
    if config.agent_time_margin:
        stretch = 2.0 * config.agent_time_margin * look_ahead[:, None] * obj_speed.T
        obj_t = obj_t.at[..., 2].add(stretch)  # lengths (C, M)
    if config.vru_accel:
        vru = (types == int(datatypes.ObjectType.PEDESTRIAN)) | (
            types == int(datatypes.ObjectType.CYCLIST)
        )  # (M,)
        reach = jnp.minimum(0.5 * config.vru_accel * look_ahead**2, config.vru_reach_m)
        obj_t = obj_t.at[..., 2:4].add(
            jnp.where(vru[None, :, None], 2.0 * reach[:, None, None], 0.0)
        )

    def ego_boxes(p):  # (H, 3) -> (H, 5)
        return jnp.concatenate(
            [p[:, :2], jnp.broadcast_to(size, (p.shape[0], 2)), p[:, 2:3]], -1
        )

    # The SDC's box, grown by the look-ahead margin (length and width).
    grow = 2.0 * (
        config.collision_margin_m + config.collision_margin_per_s * look_ahead
    )  # (C,)

    def one(p, v):
        eb = ego_boxes(p)[steps]  # (C, 5)
        if config.collision_margin_m or config.collision_margin_per_s:
            eb = eb.at[:, 2:4].add(grow[:, None])
        ev = v[steps]
        lateral = jnp.ones((len(steps),), bool)
        _, _, fault = nuplan.collision_events(
            eb,
            ev,
            jnp.ones((len(steps),), bool),
            jnp.swapaxes(obj_t, 0, 1),
            obj_speed,
            jnp.broadcast_to(valid[:, None], obj_speed.shape),
            lateral,
        )
        nac = nuplan.no_at_fault_collisions(fault, types)
        contact_s = jnp.min(jnp.where(jnp.any(fault, 0), look_ahead, jnp.inf))
        sb, sv = ego_boxes(p)[slow], v[slow]  # (C', 5), (C',)
        road = jax.vmap(lambda b: nuplan.corner_road_distance(b, z, road_edges))(sb)
        dac = (jnp.max(road) <= config.drivable_margin).astype(jnp.float32)
        ego_vel = sv[:, None] * jnp.stack([jnp.cos(sb[:, 4]), jnp.sin(sb[:, 4])], -1)
        ttc = jax.vmap(
            lambda b, u, ob, ov: nuplan.min_ttc(
                b, u, ob, ov, valid, config.ttc_horizon_s, dt
            )
        )(sb, ego_vel, obj_slow, vel_slow)
        moving = sv >= 0.05
        ttc_ok = jnp.all((ttc >= config.ttc_threshold_s) | ~moving)
        comfort = nuplan.comfort_ok(p[:, 0], p[:, 1], p[:, 2], jnp.ones((h,), bool))
        return nac, dac, ttc_ok.astype(jnp.float32), comfort, contact_s

    nac, dac, ttc, comfort, contact_s = jax.vmap(one)(poses, speeds)

    has_route = jnp.sum(route_valid) >= 2
    start = poses[:, 0, :2]
    end = poses[:, -1, :2]
    s = nuplan.path_position(
        jnp.concatenate([start[:1], end], 0), route_xy, route_valid
    )  # (1 + N,)
    along = s[1:] - s[0]
    travelled = jnp.sum(jnp.linalg.norm(jnp.diff(poses[..., :2], axis=1), axis=-1), -1)
    gain = jnp.where(has_route, along, travelled)
    if progress_reference is None:
        best = jnp.max(gain)
    else:
        best = jnp.max(jnp.where(progress_reference, gain, -jnp.inf))
    progress = jnp.where(
        best > config.min_progress_m,
        jnp.clip(gain / jnp.maximum(best, 1e-6), 0.0, 1.0),
        1.0,
    )
    w_p, w_t, w_c = config.weights
    rule = nac * dac * (w_p * progress + w_t * ttc + w_c * comfort) / (w_p + w_t + w_c)
    return {
        "nac": nac,
        "dac": dac,
        "progress": progress,
        "ttc": ttc,
        "comfort": comfort,
        "rule": rule,
        "contact_s": contact_s,
    }
