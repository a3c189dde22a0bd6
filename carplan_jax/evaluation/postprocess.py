"""Hybrid post-processing: rule-based scoring of CarPLAN's top candidates.

CarPLAN follows PLUTO (and STR / PDM) here: the learned planner proposes, rules
dispose. For the `top_n` candidates by learned score and their proposals (the
speed profile laid on the reference line, `snap_to_reference`; the path driven
up to 1.2x faster, `speed_up`), each plan is
forward-simulated for `horizon` steps with the closed-loop controller
(`waymax_lite.controller.track`) and the bicycle model, against the other objects'
futures from the model's auxiliary prediction head (PLUTO's; exported beside
the policy) where it sees them, constant velocity elsewhere or without a head
(`object_tracks`). Each rollout is scored with the
kernels of nuPlan's closed-loop score (`waymax_lite.nuplan`):

  rule = NAC * DAC * (w_p progress + w_t TTC + w_c comfort) / (w_p + w_t + w_c)

* NAC: 0 after an at-fault contact with a vehicle or vulnerable road user, 0.5
  with a static object (a lateral contact counts as at fault: the planner cannot
  know whether it will straddle lanes);
* DAC: 0 if a corner goes more than `drivable_margin` beyond a road edge;
* progress: distance gained along the route line (the on-route reference line;
  the travelled distance when there is none), over the best candidate's;
* TTC: 0 if a constant-velocity projection (nuPlan's, from each object's state
  on its track at the checked step) collides within `ttc_threshold_s`;
* comfort: nuPlan's bounds on the simulated poses.

The selected plan maximises `rule + learned_weight * softmax(logits) +
consistency_weight * consistency`, so rules decide between safe and unsafe
candidates, and the learned score and the closeness to the plan being tracked
(which keeps the selection from flipping every 0.1 s) between equally safe
ones. Everything is jittable and vmappable; it runs inside the closed-loop
`lax.scan` (`evaluate.carplan_actor(post_process=...)`).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from waymax_lite import controller, datatypes, geometry, nuplan

FORECASTS = ("predicted", "constant_velocity")


@dataclasses.dataclass(frozen=True)
class PostProcessConfig:
    """Settings of the hybrid post-processing.

    The defaults and what each setting does to AR / CR / CLS on synthetic-dev
    are in docs/carplan.md (hybrid post-processing).

    Attributes:
      top_n: candidates (by learned score) that are simulated and scored, each
        with its proposals (snapped, sped up).
      horizon: simulated steps (40 = 4 s).
      check_every: steps between collision checks.
      slow_check_every: steps between the costlier TTC and drivable checks.
      num_agents: nearest objects taken into account.
      num_edge_pairs: road-edge samples (with their predecessors) nearest to the
        candidates that the drivable check searches, out of the prefiltered set.
      drivable_margin: [m] a corner this far beyond a road edge fails DAC; the
        default -0.3 asks for 0.3 m inside, because the offroad metric's side
        test (nearest edge sample) flips by a few decimetres near the edge.
      ttc_threshold_s: TTC below this fails the term (nuPlan: 0.95 s).
      ttc_horizon_s: projection horizon of the TTC check (only < threshold
        matters).
      collision_margin_m: [m] the SDC's box is grown by this much on every side
        in the collision check (0 = the plain nuPlan check).
      collision_margin_per_s: [m/s] and by this much more per second of
        look-ahead, since the forecasts of the other agents (and the
        controller's tracking) drift with time.
      agent_time_margin: each other object's box is lengthened at both ends
        by the distance it covers in this fraction of the look-ahead time (at
        4 s ahead, 0.1 = +-0.4 s of its travel): the forecasts err mostly in
        timing along the agent's path. 0 = off.
      vru_accel: [m/s^2] pedestrians' and cyclists' boxes grow on every side
        by the distance they could cover from rest at this acceleration,
        `min(vru_accel tau^2 / 2, vru_reach_m)` at look-ahead `tau`: a road
        user standing at the kerb may start to cross. 0 = off.
      vru_reach_m: [m] the cap of that growth.
      min_progress_m: below this best progress, every candidate's progress is 1.
      weights: (progress, TTC, comfort) weights (nuPlan: 5, 5, 2).
      learned_weight: weight of the learned softmax score.
      snap_to_reference: also score each top candidate's speed profile laid on
        its own reference line (`snap_to_reference`), PDM-style proposals that
        keep the learned timing but the lane's geometry.
      snap_blend_s: [s] the snapped proposal's lateral offset from the line
        fades out over this time (it starts at the SDC's pose).
      consistency_weight: weight of the temporal-consistency score: candidates
        close to the previous plan (over `consistency_steps`, at the same
        times) are preferred, so the selection does not flip between similar
        candidates from one step to the next (each flip is a jolt of
        acceleration or yaw rate). 0 = off; needs the previous plan.
      consistency_steps: compared steps (20 = the first 2 s).
      consistency_scale_m: [m] mean distance at which the score is exp(-1).
      max_plan_accel: [m/s^2] re-time every candidate (and proposal) along its
        own path so that it never speeds up faster than this
        (`limit_acceleration`); braking is left as planned. None = off (it
        lifts comfort but costs progress, and so AR).
      speed_factors: for each factor f, the top-N candidates are also scored
        re-timed along their own paths at up to f times their speed
        (`speed_up`, PDM-style speed proposals with the learned geometry), so
        the progress term can pick a faster safe plan when the model is
        cautious (AR counts an episode below 95 % of the log's progress as a
        partial miss). () = off.
      speed_ramp_s: [s] the time over which a speed proposal's rate ramps from
        1 to f (it starts at the candidate's own speed).
      speed_progress_cap: the best progress that normalises the progress term
        is the learned candidates' (and their snapped proposals'), so a speed
        proposal scores at most as much progress as the furthest of them, and
        it ranks just below its own candidate on a tie: it can lift a cautious
        candidate up to what another learned candidate already reaches, but
        never push the car past all of them. Off by default (it trades AR for
        CLS).
      fallback_brake: [m/s^2] when the rules reject every scored plan (all
        rule scores 0), drive the learned top candidate's path braked to a
        stop at this deceleration (`speed_up` with factor 0) instead of the
        learned order's favourite: with nothing safe left, the least harmful
        choice is to slow down. Only when every scored plan's first at-fault
        contact is within `fallback_within_s` (a contact forecast further
        ahead is often a false alarm, and braking for it costs progress).
        None = off.
      fallback_within_s: [s] see `fallback_brake`.
      agent_forecast: how the other objects move in the simulated horizon:
        'predicted' follows the model's auxiliary prediction head
        (`policy.forecast_agents`) for the agents the model sees, and constant
        velocity for the rest; 'constant_velocity' projects every object at
        its current velocity. 'predicted' falls back to constant velocity when
        the checkpoint has no prediction head (`checkpointing.load_predictor`
        returns None).
      forecast_blend_s: [s] a predicted track fades in from constant velocity
        over this time (smoothstep), since the latter is the closer one over
        the first second.
    """

    top_n: int = 4
    horizon: int = 40
    check_every: int = 2
    slow_check_every: int = 4
    num_agents: int = 32
    num_edge_pairs: int = 256
    drivable_margin: float = -0.3
    ttc_threshold_s: float = 0.95
    ttc_horizon_s: float = 1.0
    collision_margin_m: float = 0.0
    collision_margin_per_s: float = 0.0
    agent_time_margin: float = 0.0
    vru_accel: float = 0.0
    vru_reach_m: float = 3.0
    min_progress_m: float = 5.0
    weights: tuple[float, float, float] = (5.0, 5.0, 2.0)
    learned_weight: float = 0.3
    snap_to_reference: bool = True
    snap_blend_s: float = 3.0
    consistency_weight: float = 0.1
    consistency_steps: int = 20
    consistency_scale_m: float = 1.0
    max_plan_accel: float | None = None
    speed_factors: tuple[float, ...] = (1.2,)
    speed_ramp_s: float = 2.0
    speed_progress_cap: bool = False
    fallback_brake: float | None = 4.0
    fallback_within_s: float = 2.0
    agent_forecast: str = "predicted"
    forecast_blend_s: float = 2.0

    def __post_init__(self):
        if min(self.top_n, self.check_every, self.slow_check_every) < 1 or (
            self.horizon < 2
        ):
            raise ValueError("PostProcessConfig needs top_n >= 1, horizon >= 2")
        if self.agent_forecast not in FORECASTS:
            raise ValueError(
                f"PostProcessConfig.agent_forecast must be one of {FORECASTS}, "
                f"got {self.agent_forecast!r}"
            )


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


def _nearest_objects(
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
      z: `()` SDC height; objects: `_nearest_objects` output (tracks over at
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
        _nearest_objects(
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
