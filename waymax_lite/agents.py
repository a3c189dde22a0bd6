"""Sim agents: actors that propose the next pose of the objects they control.

An `Actor` is a pair of pure functions (`init`, `select_action`) plus a name;
`select_action(params, state, actor_state, rng)` returns an `ActorOutput` holding a
`TrajectoryUpdate (..., A, 1)` and the `(..., A)` mask of the rows it controls.
`merge_actor_outputs` combines several actors (later ones win) into the
`(update, is_controlled)` pair that `simulator.step` consumes.

Every actor accepts states with any leading batch dims `(...)` and works under
jit and vmap; the IDM kernel is written for one scenario and vmapped over the
leading dims internally.

Actors: log playback, expert (log inverted through a
dynamics model and replayed forward: the "Logged Oracle"), constant velocity,
stationary, and `IDMRoutePolicy`-style IDM along each agent's own logged path.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence
from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from waymax_lite import geometry
from waymax_lite.datatypes import SimulatorState, Trajectory, TrajectoryUpdate

MaskFn = Callable[[SimulatorState], jax.Array]


@struct.dataclass
class ActorOutput:
    """What an actor proposes for the next step.

    Attributes:
      update: `(..., A, 1)` next poses; rows outside `is_controlled` are ignored.
      is_controlled: `(..., A)` bool, rows this actor controls.
      actor_state: the actor's carried state (any pytree, None if stateless).
    """

    update: TrajectoryUpdate
    is_controlled: jax.Array
    actor_state: Any = None


@dataclasses.dataclass(frozen=True)
class Actor:
    """A pure-functional actor.

    Attributes:
      init: `(rng, state) -> actor_state`.
      select_action: `(params, state, actor_state, rng) -> ActorOutput`.
      name: a label for logs and results.
    """

    init: Callable[[jax.Array, SimulatorState], Any]
    select_action: Callable[[Any, SimulatorState, Any, jax.Array], ActorOutput]
    name: str


# --------------------------------------------------------------------------- masks


def sdc_mask(state: SimulatorState) -> jax.Array:
    """`(..., A)` True for the SDC."""
    return state.object_metadata.is_sdc


def non_sdc_mask(state: SimulatorState) -> jax.Array:
    """`(..., A)` True for every slot except the SDC (padding included)."""
    return ~state.object_metadata.is_sdc


def no_object_mask(state: SimulatorState) -> jax.Array:
    """`(..., A)` False everywhere (the actor controls nothing)."""
    return jnp.zeros_like(state.object_metadata.is_sdc)


def valid_non_sdc_mask(state: SimulatorState) -> jax.Array:
    """`(..., A)` True for real tracks (`metadata.is_valid`) other than the SDC."""
    return state.object_metadata.is_valid & ~state.object_metadata.is_sdc


def overlapping_at_start(state: SimulatorState) -> jax.Array:
    """`(..., A)` True for objects whose log box at t = 0 overlaps another's.

    Upstream Waymax's planning environment leaves these to the log instead of the
    sim agents (articulated buses, pick-ups and drop-offs overlap in the log). As
    there, validity is not checked: invalid slots hold their placeholder boxes
    (centre (-1, -1)), so two objects that are both invalid at t = 0 overlap each
    other and both replay the log.
    """
    log0 = state.log_trajectory.at(0)
    boxes = jnp.stack([log0.x, log0.y, log0.length, log0.width, log0.yaw], -1)[
        ..., 0, :
    ]  # (..., A, 5)
    everything = jnp.ones(boxes.shape[:-1], bool)
    return jnp.any(geometry.pairwise_overlap(boxes, everything), axis=-1)


# ----------------------------------------------------------------------- helpers


def _no_state(rng: jax.Array, state: SimulatorState) -> None:
    del rng, state
    return None


def _update_from_traj(traj: Trajectory) -> TrajectoryUpdate:
    return TrajectoryUpdate(
        x=traj.x,
        y=traj.y,
        yaw=traj.yaw,
        vel_x=traj.vel_x,
        vel_y=traj.vel_y,
        valid=traj.valid,
    )


def _fill_invalid(update: TrajectoryUpdate) -> TrajectoryUpdate:
    """Sets the pose fields of invalid rows to -1."""

    def fill(v):
        return jnp.where(update.valid, v, -1.0)

    return TrajectoryUpdate(
        x=fill(update.x),
        y=fill(update.y),
        yaw=fill(update.yaw),
        vel_x=fill(update.vel_x),
        vel_y=fill(update.vel_y),
        valid=update.valid,
    )


def _vmap_leading(fn: Callable, num_dims: int) -> Callable:
    for _ in range(num_dims):
        fn = jax.vmap(fn)
    return fn


def merge_actor_outputs(
    outputs: Sequence[ActorOutput],
) -> tuple[TrajectoryUpdate, jax.Array]:
    """Merges actor outputs; later outputs overwrite the rows they control.

    Returns:
      `(update (..., A, 1), is_controlled (..., A))`, the mask being the union.
    """
    if not outputs:
        raise ValueError("merge_actor_outputs needs at least one output")
    update = outputs[0].update
    controlled = outputs[0].is_controlled
    for out in outputs[1:]:
        mask = out.is_controlled[..., None]
        update = jax.tree.map(
            lambda new, old, m=mask: jnp.where(m, new, old), out.update, update
        )
        controlled = controlled | out.is_controlled
    return update, controlled


# ------------------------------------------------------------------ simple actors


def log_playback_actor(mask_fn: MaskFn = non_sdc_mask) -> Actor:
    """Controlled objects copy log[t + 1] (valid = logged validity at t + 1)."""

    def select_action(params, state, actor_state, rng):
        del params, rng
        nxt = state.log_trajectory.at(state.timestep + 1)
        return ActorOutput(_update_from_traj(nxt), mask_fn(state), actor_state)

    return Actor(init=_no_state, select_action=select_action, name="log_playback")


def expert_actor(dynamics: Any, mask_fn: MaskFn = sdc_mask) -> Actor:
    """Inverts `sim[t] -> log[t + 1]` through `dynamics` and steps it forward.

    With `InvertibleBicycleModel` this is the "Logged Oracle" SDC: it follows the
    log up to what the model's limits and its velocity integration allow.
    """

    def select_action(params, state, actor_state, rng):
        del params, rng
        cur = state.current_sim_trajectory
        nxt = state.log_trajectory.at(state.timestep + 1)
        pair = jax.tree.map(lambda a, b: jnp.concatenate([a, b], -1), cur, nxt)
        action = dynamics.inverse(pair, 0)
        update = dynamics.compute_update(action, cur)
        return ActorOutput(update, mask_fn(state), actor_state)

    return Actor(init=_no_state, select_action=select_action, name="expert")


def constant_velocity_actor(
    mask_fn: MaskFn = non_sdc_mask, dt: float = 0.1, dynamics: Any = None
) -> Actor:
    """Keeps the current velocity: target x += vel_x dt, y += vel_y dt.

    With `dynamics` (Waymax's constant-speed actor) the target
    pose is inverted through the model and stepped forward, so the object moves as
    that model allows: through `InvertibleBicycleModel` the yaw turns to the
    velocity heading (within the curvature limit). Without, the target is applied
    as is and the yaw is held.
    """

    def select_action(params, state, actor_state, rng):
        del params, rng
        cur = state.current_sim_trajectory
        target = cur.replace(x=cur.x + cur.vel_x * dt, y=cur.y + cur.vel_y * dt)
        if dynamics is not None:
            pair = jax.tree.map(lambda a, b: jnp.concatenate([a, b], -1), cur, target)
            update = dynamics.compute_update(dynamics.inverse(pair, 0), cur)
        else:
            update = _update_from_traj(target)
        return ActorOutput(_fill_invalid(update), mask_fn(state), actor_state)

    return Actor(init=_no_state, select_action=select_action, name="constant_velocity")


def stationary_actor(mask_fn: MaskFn = sdc_mask) -> Actor:
    """Stays at the current pose with zero velocity."""

    def select_action(params, state, actor_state, rng):
        del params, rng
        cur = state.current_sim_trajectory
        zero = jnp.zeros_like(cur.vel_x)
        update = TrajectoryUpdate(
            x=cur.x, y=cur.y, yaw=cur.yaw, vel_x=zero, vel_y=zero, valid=cur.valid
        )
        return ActorOutput(_fill_invalid(update), mask_fn(state), actor_state)

    return Actor(init=_no_state, select_action=select_action, name="stationary")


# --------------------------------------------------------------------------- IDM


@dataclasses.dataclass(frozen=True)
class IDMConfig:
    """IDM route-following sim agents (LatentDriver defaults).

    Attributes:
      desired_vel: v0 [m/s].
      min_spacing: s0 [m].
      safe_time_headway: T [s].
      max_accel: a [m/s^2].
      max_decel: b [m/s^2] (comfortable deceleration in s*; the output is not
        clamped to it).
      delta: acceleration exponent.
      lookahead_points: extra probe points ahead of the current pose.
      lookahead_distance: distance of the last probe point [m] (points evenly
        spaced, 1 m apart by default).
      invalidate_on_end: at the end of the log: snap to the nearest log point,
        zero velocity, and remove the agent if it still moves faster than
        `end_speed_threshold` (LatentDriver: True; upstream Waymax: False, which
        keeps the current velocity but still moves the agent by IDM's step,
        projected along the nearest log point's heading: a parked car at its
        log end creeps 1 cm per step at zero velocity, as in Waymax).
      end_tolerance: nearest log point within this of the last valid log point
        counts as the end [m].
      off_log_tolerance: an advanced point farther than this from its nearest
        log point also counts as the end [m].
      end_speed_threshold: [m/s], see `invalidate_on_end`.
      dt: step length [s].
      max_lead_candidates: K, the nearest objects tested per agent (see
        `find_leads`); None tests all objects (brute force).
      waymax_rounding: compute as Waymax does, to the float32 rounding: speeds
        as `sqrt(vx^2 + vy^2)`, the lead distance as the norm of the offset to
        the probe point placed at `x + cos(yaw) s` (not `s` itself), distances
        to the log as `sqrt(dx^2 + dy^2)` (compat 'waymax'). False keeps
        `hypot` and exact offsets, the arithmetic the 'latentdriver' tables
        were measured with.
    """

    desired_vel: float = 30.0
    min_spacing: float = 2.0
    safe_time_headway: float = 2.0
    max_accel: float = 2.0
    max_decel: float = 4.0
    delta: float = 4.0
    lookahead_points: int = 10
    lookahead_distance: float = 10.0
    invalidate_on_end: bool = True
    end_tolerance: float = 0.05
    off_log_tolerance: float = 5.0
    end_speed_threshold: float = 1.0
    dt: float = 0.1
    max_lead_candidates: int | None = 16
    waymax_rounding: bool = False


def _norm(dx: jax.Array, dy: jax.Array, waymax_rounding: bool) -> jax.Array:
    """`|(dx, dy)|`, rounded as Waymax's `linalg.norm` or as `hypot`."""
    if waymax_rounding:
        return jnp.sqrt(dx * dx + dy * dy)
    return jnp.hypot(dx, dy)


def _probe_offsets(config: IDMConfig) -> jax.Array:
    """`(P,)` distances of the probe points ahead: 0, spacing, ..., distance."""
    n = config.lookahead_points
    spacing = config.lookahead_distance / max(n, 1)
    return jnp.arange(n + 1, dtype=jnp.float32) * spacing


def _probe_overlap(
    xy, yaw, half_l, half_w, cand_xy, cand_yaw, cand_hl, cand_hw, offsets
) -> jax.Array:
    """Strict SAT overlap of every probe box with every candidate box.

    Probe box p of agent i = agent i's box moved `offsets[p]` along its yaw.
    Uses the centre-distance form of the separating-axis test on the 4 box axes
    (same strict `> 0` criterion as `geometry.has_overlap`), written so that the
    per-probe work is a few fused multiply-adds.

    Args:
      xy: `(A, 2)`; yaw, half_l, half_w: `(A,)` agents.
      cand_xy: `(A, K, 2)`; cand_yaw, cand_hl, cand_hw: `(A, K)` candidates.
      offsets: `(P,)`.

    Returns:
      `(A, P, K)` bool.
    """
    ci, si = jnp.cos(yaw)[:, None], jnp.sin(yaw)[:, None]  # (A, 1)
    cj, sj = jnp.cos(cand_yaw), jnp.sin(cand_yaw)  # (A, K)
    dx = cand_xy[..., 0] - xy[:, None, 0]
    dy = cand_xy[..., 1] - xy[:, None, 1]
    # Axes: u = (c, s) along the length, n = (-s, c) along the width.
    uu = ci * cj + si * sj  # u_i . u_j
    un = -ci * sj + si * cj  # u_i . n_j
    nu = -si * cj + ci * sj  # n_i . u_j
    nn = si * sj + ci * cj  # n_i . n_j
    d_ui = ci * dx + si * dy
    d_ni = -si * dx + ci * dy
    d_uj = cj * dx + sj * dy
    d_nj = -sj * dx + cj * dy
    hli, hwi = half_l[:, None], half_w[:, None]
    ext_ui = hli + cand_hl * jnp.abs(uu) + cand_hw * jnp.abs(un)
    ext_ni = hwi + cand_hl * jnp.abs(nu) + cand_hw * jnp.abs(nn)
    ext_uj = cand_hl + hli * jnp.abs(uu) + hwi * jnp.abs(nu)
    ext_nj = cand_hw + hli * jnp.abs(un) + hwi * jnp.abs(nn)
    off = offsets[None, :, None]  # (1, P, 1)

    def sep(ext, proj):  # (A, 1, K) / (A, P, K) -> overlap on this axis
        return ext - jnp.abs(proj) > 0

    e = lambda a: a[:, None, :]
    return (
        sep(e(ext_ui), e(d_ui) - off)
        & sep(e(ext_ni), e(d_ni))
        & sep(e(ext_uj), e(d_uj) - off * e(uu))
        & sep(e(ext_nj), e(d_nj) - off * e(un))
    )


def find_leads(
    current: Trajectory, config: IDMConfig = IDMConfig()
) -> tuple[jax.Array, jax.Array, jax.Array, jax.Array]:
    """Lead detection for one scenario.

    For each agent i, probe boxes of i's size at 0, 1, ..., 10 m ahead along its
    current yaw are tested (strict SAT) against the current boxes of all other
    valid objects. `lead_dist` = distance of the first colliding probe point
    (0 for the agent's own pose), `lead_vel` = speed of the slowest object that
    overlaps that first colliding probe.

    Culling: a probe box's centre is at most `lookahead_distance` from i's centre,
    and two boxes whose centres are farther apart than the sum of their half
    diagonals cannot overlap. So only objects j with
    `|c_i - c_j| <= lookahead_distance + r_i + r_j` can be leads; the K =
    `max_lead_candidates` nearest valid objects (by centre distance, `top_k`) are
    tested. When at most K objects lie within that radius of agent i, they are
    all among the K nearest, so the result is exactly the brute-force one;
    `overflow` flags the agents where that is not guaranteed.

    Args:
      current: unbatched `(A, 1)` current sim poses.
      config: IDM options.

    Returns:
      `(lead_dist, lead_vel, has_lead, overflow)`, each `(A,)` (lead_dist and
      lead_vel are 0 where `has_lead` is False).
    """
    x, y, yaw = current.x[:, 0], current.y[:, 0], current.yaw[:, 0]
    valid = current.valid[:, 0]
    half_l, half_w = current.length[:, 0] / 2, current.width[:, 0] / 2
    speed = _norm(current.vel_x[:, 0], current.vel_y[:, 0], config.waymax_rounding)
    num = x.shape[0]
    xy = jnp.stack([x, y], -1)
    offsets = _probe_offsets(config)
    k = config.max_lead_candidates
    not_self = ~jnp.eye(num, dtype=bool)
    pair_ok = valid[None, :] & not_self & valid[:, None]  # (A, A)
    if k is None or k >= num:
        idx = jnp.broadcast_to(jnp.arange(num), (num, num))
        cand_ok = pair_ok
        overflow = jnp.zeros((num,), bool)
    else:
        radius = jnp.hypot(half_l, half_w)
        dist = jnp.hypot(x[:, None] - x[None, :], y[:, None] - y[None, :])
        reach = config.lookahead_distance + radius[:, None] + radius[None, :]
        near = pair_ok & (dist <= reach + 1e-3)
        score = jnp.where(near, -dist, -jnp.inf)
        top, idx = jax.lax.top_k(score, k)  # (A, K)
        cand_ok = jnp.isfinite(top)
        overflow = jnp.sum(near, axis=-1) > k
    hit = _probe_overlap(
        xy,
        yaw,
        half_l,
        half_w,
        xy[idx],
        yaw[idx],
        half_l[idx],
        half_w[idx],
        offsets,
    )
    hit = hit & cand_ok[:, None, :]  # (A, P, K)
    probe_hit = jnp.any(hit, axis=-1)  # (A, P)
    has_lead = jnp.any(probe_hit, axis=-1)
    first = geometry.first_argmax(probe_hit)  # (A,)
    lead_dist = offsets[first]
    if config.waymax_rounding:
        # Waymax places the probe point first, then measures back to it.
        c, s = jnp.cos(yaw), jnp.sin(yaw)
        lead_dist = _norm(x - (c * lead_dist + x), y - (s * lead_dist + y), True)
    lead_dist = jnp.where(has_lead, lead_dist, 0.0)
    first_hit = jnp.take_along_axis(hit, first[:, None, None], axis=1)[:, 0]
    lead_vel = jnp.min(jnp.where(first_hit, speed[idx], jnp.inf), axis=-1)
    lead_vel = jnp.where(has_lead, lead_vel, 0.0)
    return lead_dist, lead_vel, has_lead, overflow


def idm_acceleration(
    speed: jax.Array,
    lead_dist: jax.Array,
    lead_vel: jax.Array,
    has_lead: jax.Array,
    config: IDMConfig = IDMConfig(),
) -> jax.Array:
    """IDM acceleration (no lower clamp), elementwise.

    acc = a [1 - (v / v0)^delta - (s* / s)^2] with
    s* = s0 + max(0, v T + v (v - v_lead) / (2 sqrt(a b))) (0 on free road) and
    s = lead_dist, or 0.1 m when the lead overlaps the agent itself.
    """
    a, b = config.max_accel, config.max_decel
    s_star = config.min_spacing + jnp.maximum(
        0.0,
        speed * config.safe_time_headway
        + speed * (speed - lead_vel) / (2.0 * jnp.sqrt(a * b)),
    )
    s_star = jnp.where(has_lead, s_star, 0.0)
    gap = jnp.where(has_lead, jnp.where(lead_dist <= 0.0, 0.1, lead_dist), 1.0)
    return a * (
        1.0 - (speed / config.desired_vel) ** config.delta - (s_star / gap) ** 2
    )


def _idm_single(
    sim: Trajectory, log: Trajectory, t: jax.Array, config: IDMConfig
) -> TrajectoryUpdate:
    """IDM update for one scenario: `sim`, `log` `(A, T)`, `t ()`."""
    current = sim.at(t)
    x, y, yaw = current.x[:, 0], current.y[:, 0], current.yaw[:, 0]
    wr = config.waymax_rounding
    speed = _norm(current.vel_x[:, 0], current.vel_y[:, 0], wr)
    lead_dist, lead_vel, has_lead, _ = find_leads(current, config)
    acc = idm_acceleration(speed, lead_dist, lead_vel, has_lead, config)
    new_speed = jnp.maximum(0.0, speed + acc * config.dt)
    cos, sin = jnp.cos(yaw), jnp.sin(yaw)
    step = 0.5 * (new_speed + speed) * config.dt
    qx, qy = x + step * cos, y + step * sin  # (A,)

    # Project onto the agent's own logged trajectory (nearest valid point).
    d2 = (log.x - qx[:, None]) ** 2 + (log.y - qy[:, None]) ** 2  # (A, T)
    d2 = jnp.where(log.valid, d2, jnp.inf)
    near = geometry.first_argmin(d2)[:, None]  # (A, 1)
    px = jnp.take_along_axis(log.x, near, -1)[:, 0]
    py = jnp.take_along_axis(log.y, near, -1)[:, 0]
    pyaw = jnp.take_along_axis(log.yaw, near, -1)[:, 0]
    num_t = log.num_timesteps
    last = (num_t - 1 - jnp.argmax(log.valid[:, ::-1], axis=-1))[:, None]
    lx = jnp.take_along_axis(log.x, last, -1)[:, 0]
    ly = jnp.take_along_axis(log.y, last, -1)[:, 0]
    hx, hy = jnp.cos(pyaw), jnp.sin(pyaw)
    along = hx * (qx - px) + hy * (qy - py)
    proj_x, proj_y = px + along * hx, py + along * hy
    reached_end = (_norm(px - lx, py - ly, wr) < config.end_tolerance) | (
        _norm(qx - px, qy - py, wr) > config.off_log_tolerance
    )
    vel_x, vel_y = new_speed * cos, new_speed * sin
    valid = current.valid[:, 0]
    if config.invalidate_on_end:
        proj_x = jnp.where(reached_end, px, proj_x)
        proj_y = jnp.where(reached_end, py, proj_y)
        vel_x = jnp.where(reached_end, 0.0, vel_x)
        vel_y = jnp.where(reached_end, 0.0, vel_y)
        valid = valid & ~(reached_end & (new_speed > config.end_speed_threshold))
    else:
        # Waymax: the advanced point is still projected along the nearest log
        # point's heading (extrapolating past the end), only the velocity is
        # frozen at its current value.
        vel_x = jnp.where(reached_end, current.vel_x[:, 0], vel_x)
        vel_y = jnp.where(reached_end, current.vel_y[:, 0], vel_y)
    col = lambda v: v[:, None]
    update = TrajectoryUpdate(
        x=col(proj_x),
        y=col(proj_y),
        yaw=col(pyaw),
        vel_x=col(vel_x),
        vel_y=col(vel_y),
        valid=col(valid),
    )
    return _fill_invalid(update)


def idm_update(
    state: SimulatorState, config: IDMConfig = IDMConfig()
) -> TrajectoryUpdate:
    """IDM next poses of every object of `state (...)` -> `(..., A, 1)`."""
    fn = _vmap_leading(
        lambda sim, log, t: _idm_single(sim, log, t, config), len(state.shape)
    )
    return fn(state.sim_trajectory, state.log_trajectory, state.timestep)


def idm_route_actor(
    config: IDMConfig = IDMConfig(), mask_fn: MaskFn = non_sdc_mask
) -> Actor:
    """IDM sim agents following their own logged paths."""

    def select_action(params, state, actor_state, rng):
        del params, rng
        return ActorOutput(idm_update(state, config), mask_fn(state), actor_state)

    return Actor(init=_no_state, select_action=select_action, name="idm_route")
