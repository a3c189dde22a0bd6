"""nuPlan's closed-loop score (CLS) on waymax_lite episodes, and its kernels.

nuPlan scores a finished episode with four multipliers and four weighted terms:

  CLS = NAC * DAC * DDC * MP * (5 EP + 5 TTC + 4 SLC + 2 C) / 16

* NAC, no at-fault collision: 0 after an at-fault collision with a vehicle or a
  vulnerable road user (pedestrian, cyclist); `max(0, 1 - 0.5 n)` after `n`
  at-fault collisions with static objects only (WOMD type OTHER / UNSET). Each
  contact with an object is classified once, at its first step: the SDC stopped
  (speed < 0.05 m/s) -> not at fault; the object stopped -> at fault; the SDC's
  front bumper touches the object -> at fault; its rear bumper -> not at fault;
  otherwise lateral, at fault only while the SDC straddles lanes or is off the
  drivable area.
* DAC, drivable-area compliance: 0 once any SDC corner is more than 0.3 m on the
  off-road side of the road edges (the offroad metric's signed distance).
* DDC, driving-direction compliance: with the SDC's progress measured along the
  direction of its lane, the largest distance driven against it within any 1 s
  window: < 2 m -> 1, < 6 m -> 0.5, else 0. Its lane: among the lane samples
  within 1 m of the nearest one, the one best aligned with the SDC (where lanes
  overlap, e.g. in junctions, one going its way is enough); the expert's logged
  path counts as a lane in its direction of travel (nuPlan follows the expert's
  route, and WOMD maps often lack the junction connector the expert drives on).
* MP, making progress: 0 if EP < 0.2.
* EP, ego progress: the SDC's progress along the expert's (logged) path over the
  expert's own, clipped to [0, 1]; 1 when the expert moved less than 2 m.
* TTC: 0 if at any step with the SDC moving, a constant-velocity projection of the
  SDC and of the objects ahead of it (0.1 s steps over 3 s) collides within less
  than 0.95 s (objects it already touches are skipped).
* SLC, speed-limit compliance: `max(0, 1 - mean over steps of overspeed / 2.23)`.
  WOMD has no speed limits: they are derived from the type of the nearest lane
  (freeway 33.5 m/s = 75 mph, surface street / undefined 20.1 m/s = 45 mph, the
  top of the usual US limits, so ordinary driving in the logs complies).
* C, comfort: 1 if longitudinal acceleration stays in [-4.05, 2.40] m/s^2 and
  |lateral acceleration| <= 4.89 m/s^2, |yaw rate| <= 0.95 rad/s, |yaw
  acceleration| <= 1.93 rad/s^2, |longitudinal jerk| <= 4.13 m/s^3, |jerk| <= 8.37
  m/s^3, with derivatives of the 10 Hz poses from a Savitzky-Golay filter
  (window 15, order 2, scipy's 'interp' ends).

The reported CLS is the mean of the per-scenario scores (not a score of means).

Where this departs from nuPlan, by necessity: WOMD has no lane polygons, so "in a
lane" is "nearest lane centre sample", and "straddling lanes" is "the box's
corners are nearest to a different lane centre than its centre" (within 3 m);
"ahead" is "centre in front of the SDC's centre"; speed limits as above.

Kernels (`collision_events`, `corner_road_distance`, `lane_match`, `min_ttc`,
`comfort_ok`, `path_position`) work on plain arrays, so the planner's
post-processing scores candidate plans with the same code. All are pure,
jittable and written for one scenario; `jax.vmap` them over batches.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from waymax_lite import datatypes, geometry, metrics

# Per-episode keys, in report order.
NAC, DAC, DDC, MP = (
    "no_at_fault_collisions",
    "drivable_area_compliance",
    "driving_direction_compliance",
    "making_progress",
)
EP, TTC, SLC, COMFORT = (
    "ego_progress",
    "time_to_collision",
    "speed_limit_compliance",
    "comfort",
)
CLS_KEY = "CLS"
TERM_KEYS = (NAC, DAC, DDC, MP, EP, TTC, SLC, COMFORT)
DIAGNOSTIC_KEYS = ("min_ttc_s", "max_offroad_m", "wrong_way_m", "overspeed_mps")
EPISODE_KEYS = (CLS_KEY, *TERM_KEYS)

# Collision kinds at the first step of a contact.
STOPPED_EGO, STOPPED_TRACK, FRONT, REAR, LATERAL = range(5)
VEHICLE_LANE_TYPES = (0, 1, 2)  # undefined, freeway, surface street
STATIC_TYPES = (int(datatypes.ObjectType.UNSET), int(datatypes.ObjectType.OTHER))
BUMPER_DEPTH = 0.05  # [m] the bumper as a thin box at the end of the SDC's box


@dataclasses.dataclass(frozen=True)
class CLSConfig:
    """nuPlan's thresholds (defaults) and the derived WOMD speed limits."""

    stopped_speed: float = 0.05
    drivable_tolerance: float = 0.3
    direction_window: int = 10  # steps (1 s)
    direction_ok: float = 2.0
    direction_bad: float = 6.0
    min_progress_ratio: float = 0.2
    expert_min_progress: float = 2.0
    ttc_horizon_s: float = 3.0
    ttc_threshold_s: float = 0.95
    overspeed_threshold: float = 2.23
    freeway_limit: float = 33.5
    surface_limit: float = 20.1
    straddle_radius: float = 3.0
    lane_tolerance: float = 1.0
    comfort_window: int = 15
    comfort_order: int = 2
    min_lon_accel: float = -4.05
    max_lon_accel: float = 2.40
    max_lat_accel: float = 4.89
    max_yaw_rate: float = 0.95
    max_yaw_accel: float = 1.93
    max_lon_jerk: float = 4.13
    max_jerk: float = 8.37
    weights: tuple[float, float, float, float] = (5.0, 5.0, 4.0, 2.0)  # EP TTC SLC C
    dt: float = datatypes.DT


# --------------------------------------------------------------------------------
# Collisions


def _bumper(box: jax.Array, front: bool) -> jax.Array:
    """A thin box `(..., 5)` just inside the front (or rear) face of `box`."""
    x, y, length, width, yaw = (box[..., i] for i in range(5))
    sign = 1.0 if front else -1.0
    off = sign * (length / 2 - BUMPER_DEPTH / 2)
    return jnp.stack(
        [
            x + off * jnp.cos(yaw),
            y + off * jnp.sin(yaw),
            jnp.full_like(length, BUMPER_DEPTH),
            width,
            yaw,
        ],
        -1,
    )


def collision_kind(
    ego_box: jax.Array,
    ego_speed: jax.Array,
    other_box: jax.Array,
    other_speed: jax.Array,
    stopped_speed: float = 0.05,
) -> jax.Array:
    """nuPlan's collision type of a contact (broadcasting over leading dims).

    Args:
      ego_box, other_box: `(..., 5)` boxes (x, y, length, width, yaw).
      ego_speed, other_speed: `(...)` speeds [m/s].

    Returns:
      `(...)` int32: STOPPED_EGO, STOPPED_TRACK, FRONT, REAR or LATERAL.
    """
    front = geometry.has_overlap(_bumper(ego_box, True), other_box)
    rear = geometry.has_overlap(_bumper(ego_box, False), other_box)
    kind = jnp.where(rear, REAR, LATERAL)
    kind = jnp.where(front, FRONT, kind)
    kind = jnp.where(other_speed < stopped_speed, STOPPED_TRACK, kind)
    return jnp.where(ego_speed < stopped_speed, STOPPED_EGO, kind).astype(jnp.int32)


def collision_events(
    ego_box: jax.Array,
    ego_speed: jax.Array,
    ego_valid: jax.Array,
    other_box: jax.Array,
    other_speed: jax.Array,
    other_valid: jax.Array,
    lateral_at_fault: jax.Array,
    stopped_speed: float = 0.05,
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """At-fault collisions of a track of SDC boxes with objects' tracks.

    A contact starts where the boxes overlap and did not at the previous step
    (or at step 0); it is classified at that step with `collision_kind`.

    Args:
      ego_box: `(S, 5)` SDC boxes; `ego_speed (S,)`; `ego_valid (S,)`.
      other_box: `(A, S, 5)` object boxes; `other_speed (A, S)`; `other_valid (A, S)`
        (the SDC itself must be invalid here).
      lateral_at_fault: `(S,)` bool, a lateral contact at that step is at fault
        (the SDC straddles lanes or is off the drivable area).

    Returns:
      `(overlap (A, S), new (A, S), at_fault (A, S))` bool; `at_fault` marks the
      starting steps of at-fault contacts.
    """
    overlap = geometry.has_overlap(ego_box[None], other_box)
    overlap &= other_valid & ego_valid[None]
    prev = jnp.concatenate([jnp.zeros_like(overlap[:, :1]), overlap[:, :-1]], 1)
    new = overlap & ~prev
    kind = collision_kind(
        ego_box[None], ego_speed[None], other_box, other_speed, stopped_speed
    )
    fault = (kind == STOPPED_TRACK) | (kind == FRONT)
    fault |= (kind == LATERAL) & lateral_at_fault[None]
    return overlap, new, new & fault


def no_at_fault_collisions(at_fault: jax.Array, object_types: jax.Array) -> jax.Array:
    """NAC from `collision_events`' `at_fault (A, S)` and `object_types (A,)`."""
    static = jnp.zeros_like(object_types, bool)
    for t in STATIC_TYPES:
        static |= object_types == t
    per_object = jnp.sum(at_fault, -1)  # (A,)
    n_static = jnp.sum(jnp.where(static, per_object, 0))
    n_moving = jnp.sum(jnp.where(static, 0, per_object))
    return jnp.where(n_moving > 0, 0.0, jnp.maximum(0.0, 1.0 - 0.5 * n_static)).astype(
        jnp.float32
    )


# --------------------------------------------------------------------------------
# Map queries


def road_edge_distance(
    xy: jax.Array, z: jax.Array, roadgraph: datatypes.RoadgraphPoints
) -> jax.Array:
    """Signed distance of points to the road-edge polylines (> 0 = off-road).

    The side is the offroad metric's (`metrics.signed_distance_to_road_edge`);
    the magnitude is the distance to the edge polyline itself (the two segments
    at the nearest sample) rather than to the sample, so a tolerance such as
    DAC's 0.3 m does not depend on the sample spacing.

    Args:
      xy: `(Q, 2)`; z: `(Q,)`; roadgraph: `(R,)`.

    Returns:
      `(Q,)` float32 [m]; -inf without road edges.
    """
    signed, i, _ = metrics.nearest_road_edge(xy, z, roadgraph)
    cand = metrics.is_road_edge(roadgraph)
    r = roadgraph.num_points
    best = jnp.linalg.norm(xy - roadgraph.xy[i], axis=-1)
    for a, b in ((i - 1, i), (i, i + 1)):
        a_c, b_c = jnp.clip(a, 0, r - 1), jnp.clip(b, 0, r - 1)
        same = (a >= 0) & (b < r) & (roadgraph.ids[a_c] == roadgraph.ids[b_c])
        same &= cand[a_c] & cand[b_c]
        pa, pb = roadgraph.xy[a_c], roadgraph.xy[b_c]
        seg = pb - pa
        t = jnp.sum((xy - pa) * seg, -1) / jnp.maximum(jnp.sum(seg * seg, -1), 1e-12)
        foot = pa + jnp.clip(t, 0.0, 1.0)[:, None] * seg
        d = jnp.linalg.norm(xy - foot, axis=-1)
        best = jnp.where(same, jnp.minimum(best, d), best)
    return jnp.where(jnp.isfinite(signed), jnp.sign(signed) * best, signed)


def corner_road_distance(
    box: jax.Array, z: jax.Array, roadgraph: datatypes.RoadgraphPoints
) -> jax.Array:
    """Largest `road_edge_distance` of a box's 4 corners (> 0 = off-road).

    Args:
      box: `(5,)` box; z: `()` height; roadgraph: `(R,)` points (any; the road
        edges are selected, as by the offroad metric).

    Returns:
      `()` float32 [m]; -inf without road edges.
    """
    corners = geometry.box_corners(box)  # (4, 2)
    return jnp.max(road_edge_distance(corners, jnp.full((4,), z), roadgraph))


def _lane_points(roadgraph: datatypes.RoadgraphPoints) -> jax.Array:
    mask = jnp.zeros(roadgraph.types.shape, bool)
    for t in VEHICLE_LANE_TYPES:
        mask |= roadgraph.types == t
    return roadgraph.valid & mask


def lane_match(
    xy: jax.Array,
    roadgraph: datatypes.RoadgraphPoints,
    heading: jax.Array | None = None,
    tolerance: float = 1.0,
) -> tuple[jax.Array, jax.Array, jax.Array, jax.Array]:
    """Nearest vehicle-lane centre sample of each query point.

    With `heading`, the lane samples within `tolerance` of the nearest one are
    candidates and the one whose direction agrees best with the heading wins:
    where lanes overlap (junctions, merges) a car is "in a lane going its way"
    if one is there, while a car in the oncoming lane (its centre about a lane
    width away) still matches the oncoming lane.

    Args:
      xy: `(Q, 2)` points; roadgraph: `(R,)`; heading: optional `(Q,)` [rad].

    Returns:
      `(direction (Q, 2), lane_type (Q,), lane_id (Q,), distance (Q,))`; distance
      is inf (and direction 0, type -1, id -1) without lane samples.
    """
    cand = _lane_points(roadgraph)
    d2 = geometry.squared_distance2(xy[:, None, :], roadgraph.xy[None])
    d2 = jnp.where(cand[None], d2, jnp.inf)
    if heading is None:
        i = jnp.argmin(d2, -1)
    else:
        d = jnp.sqrt(d2)
        near = d <= jnp.min(d, -1, keepdims=True) + tolerance
        unit = jnp.stack([jnp.cos(heading), jnp.sin(heading)], -1)  # (Q, 2)
        align = jnp.einsum("qk,rk->qr", unit, roadgraph.dir_xy)
        i = jnp.argmax(jnp.where(near, align, -jnp.inf), -1)
    dist = jnp.sqrt(jnp.take_along_axis(d2, i[:, None], -1)[:, 0])
    found = jnp.isfinite(dist)
    direction = jnp.where(found[:, None], roadgraph.dir_xy[i], 0.0)
    lane_type = jnp.where(found, roadgraph.types[i], -1)
    lane_id = jnp.where(found, roadgraph.ids[i], -1)
    return direction, lane_type, lane_id, dist


def straddles_lanes(
    box: jax.Array, roadgraph: datatypes.RoadgraphPoints, radius: float = 3.0
) -> jax.Array:
    """Whether a box's corners are nearest to another lane than its centre.

    Corners farther than `radius` from any lane sample do not count.
    """
    pts = jnp.concatenate([box[None, :2], geometry.box_corners(box)], 0)  # (5, 2)
    _, _, ids, dist = lane_match(pts, roadgraph)
    other = (ids[1:] != ids[0]) & (dist[1:] <= radius) & (ids[0] >= 0)
    return jnp.any(other)


def path_position(
    xy: jax.Array, path_xy: jax.Array, path_valid: jax.Array
) -> jax.Array:
    """Arc length along a polyline of the projection of each query point.

    Args:
      xy: `(Q, 2)` points; path_xy: `(P, 2)`; path_valid: `(P,)`.

    Returns:
      `(Q,)` arc length [m] of the nearest point on the valid segments (0 without
      any valid segment).
    """
    a, b = path_xy[:-1], path_xy[1:]
    seg_ok = path_valid[:-1] & path_valid[1:]
    seg = b - a
    seg_len = jnp.linalg.norm(seg, axis=-1)
    cum = jnp.concatenate(
        [jnp.zeros((1,)), jnp.cumsum(jnp.where(seg_ok, seg_len, 0.0))]
    )
    rel = xy[:, None, :] - a[None]  # (Q, P-1, 2)
    t = jnp.sum(rel * seg[None], -1) / jnp.maximum(seg_len**2, 1e-12)[None]
    t = jnp.clip(t, 0.0, 1.0)
    foot = a[None] + t[..., None] * seg[None]
    d2 = geometry.squared_distance2(xy[:, None, :], foot)
    d2 = jnp.where(seg_ok[None], d2, jnp.inf)
    j = jnp.argmin(d2, -1)
    s = cum[j] + jnp.take_along_axis(t, j[:, None], -1)[:, 0] * seg_len[j]
    return jnp.where(jnp.any(seg_ok), s, 0.0)


# --------------------------------------------------------------------------------
# Time to collision


def min_ttc(
    ego_box: jax.Array,
    ego_vel: jax.Array,
    other_box: jax.Array,
    other_vel: jax.Array,
    other_valid: jax.Array,
    horizon_s: float = 3.0,
    dt: float = datatypes.DT,
) -> jax.Array:
    """Earliest constant-velocity collision time with an object ahead.

    The SDC box moves with `ego_vel` and each object's box with its velocity, at
    `dt, 2 dt, ..., horizon_s`; objects touching the SDC now, or whose centre is
    not in front of the SDC's centre, are skipped.

    Args:
      ego_box: `(5,)`; ego_vel: `(2,)`; other_box: `(A, 5)`; other_vel: `(A, 2)`;
      other_valid: `(A,)`.

    Returns:
      `()` float32 seconds; inf if none within the horizon.
    """
    local = geometry.to_frame(other_box[:, :2], ego_box[:2], ego_box[4])
    relevant = other_valid & (local[:, 0] > 0)
    relevant &= ~geometry.has_overlap(ego_box[None], other_box)
    # Exact swept-box arithmetic: the answer of an overlap test at every sample
    # time, at the cost of one (it is most of the post-processing's time).
    first = geometry.first_overlap_time(
        ego_box[None],
        ego_vel[None],
        other_box,
        other_vel,
        dt,
        int(round(horizon_s / dt)),
    )  # (A,)
    return jnp.min(jnp.where(relevant, first, jnp.inf))


# --------------------------------------------------------------------------------
# Comfort


@functools.lru_cache(maxsize=64)
def savgol_matrix(n: int, window: int, order: int, deriv: int, dt: float) -> np.ndarray:
    """`(n, n)` matrix of a Savitzky-Golay derivative with scipy's 'interp' ends.

    Row i fits a polynomial of `order` to the `window` samples centred on i (the
    window shifted inside [0, n) near the ends) and evaluates its `deriv`-th
    derivative at i; `window` shrinks to the largest odd size <= n.
    """
    window = min(window, n if n % 2 else n - 1)
    order = min(order, window - 1)
    out = np.zeros((n, n))
    if window < 1 or deriv > order:
        return out.astype(np.float32)
    half = window // 2
    for i in range(n):
        lo = min(max(i - half, 0), n - window)
        tt = (np.arange(lo, lo + window) - i) * dt
        vander = np.vander(tt, order + 1, increasing=True)  # (w, order+1)
        coef = np.linalg.pinv(vander)  # (order+1, w): samples -> poly coefs at i
        out[i, lo : lo + window] = coef[deriv] * float(np.prod(range(1, deriv + 1)))
    return out.astype(np.float32)


def comfort_signals(
    x: jax.Array, y: jax.Array, yaw: jax.Array, config: CLSConfig = CLSConfig()
) -> dict[str, jax.Array]:
    """Filtered derivatives of a 10 Hz pose track `(S,)` -> dict of `(S,)`."""
    n = x.shape[-1]
    mats = [
        jnp.asarray(
            savgol_matrix(n, config.comfort_window, config.comfort_order, d, config.dt)
        )
        for d in (1, 2)
    ]
    d1, d2 = mats
    yaw_u = geometry.unwrap_angle(yaw)
    ax, ay = d2 @ x, d2 @ y
    c, s = jnp.cos(yaw), jnp.sin(yaw)
    lon = ax * c + ay * s
    lat = -ax * s + ay * c
    return {
        "lon_accel": lon,
        "lat_accel": lat,
        "yaw_rate": d1 @ yaw_u,
        "yaw_accel": d2 @ yaw_u,
        "lon_jerk": d1 @ lon,
        "jerk": jnp.hypot(d1 @ ax, d1 @ ay),
    }


def comfort_ok(
    x: jax.Array,
    y: jax.Array,
    yaw: jax.Array,
    valid: jax.Array,
    config: CLSConfig = CLSConfig(),
) -> jax.Array:
    """nuPlan's comfort check over the valid steps of a pose track `(S,)`.

    Steps whose filter window holds an invalid pose are not checked.
    """
    sig = comfort_signals(x, y, yaw, config)
    n = x.shape[-1]
    support = np.abs(
        savgol_matrix(n, config.comfort_window, config.comfort_order, 0, config.dt)
    )
    window = jnp.asarray((support > 0) | np.eye(n, dtype=bool))
    checked = valid & ~jnp.any(window & ~valid[None, :], -1)
    good = (sig["lon_accel"] >= config.min_lon_accel) & (
        sig["lon_accel"] <= config.max_lon_accel
    )
    good &= jnp.abs(sig["lat_accel"]) <= config.max_lat_accel
    good &= jnp.abs(sig["yaw_rate"]) <= config.max_yaw_rate
    good &= jnp.abs(sig["yaw_accel"]) <= config.max_yaw_accel
    good &= jnp.abs(sig["lon_jerk"]) <= config.max_lon_jerk
    good &= jnp.abs(sig["jerk"]) <= config.max_jerk
    return jnp.all(good | ~checked).astype(jnp.float32)


# --------------------------------------------------------------------------------
# Episode score


def direction_violation(
    xy: jax.Array, valid: jax.Array, lane_dir: jax.Array, window: int
) -> jax.Array:
    """Largest distance driven against the lane direction within `window` steps.

    Args:
      xy: `(S, 2)` positions; valid: `(S,)`; lane_dir: `(S, 2)` unit direction of
        the nearest lane at each step.

    Returns:
      `()` metres (>= 0).
    """
    step = xy[1:] - xy[:-1]
    ok = valid[1:] & valid[:-1]
    prog = jnp.where(ok, jnp.sum(step * lane_dir[:-1], -1), 0.0)  # (S-1,)
    cum = jnp.concatenate([jnp.zeros((1,)), jnp.cumsum(prog)])
    w = min(window, prog.shape[0])
    sums = cum[w:] - cum[:-w] if w > 0 else jnp.zeros((1,))
    return jnp.maximum(0.0, -jnp.min(sums))


def _with_expert_lane(
    roadgraph: datatypes.RoadgraphPoints, log: datatypes.Trajectory, sdc: jax.Array
) -> datatypes.RoadgraphPoints:
    """The roadgraph plus the expert's logged path as one more lane (id -2).

    nuPlan measures driving direction along the expert's route; WOMD maps (the
    tf.Example's 20,000 samples especially) often lack the junction connector the
    expert drives on, so without it a legal turn across oncoming lanes reads as
    wrong-way driving.
    """
    xy = log.xy[sdc]  # (T, 2)
    valid = log.valid[sdc]
    step = jnp.diff(xy, axis=0, append=xy[-1:])
    ok = valid & jnp.concatenate([valid[1:], jnp.zeros((1,), bool)])
    norm = jnp.linalg.norm(step, axis=-1)
    moving = ok & (norm > 1e-2)
    unit = jnp.where(moving[:, None], step / jnp.maximum(norm, 1e-6)[:, None], 0.0)
    n = xy.shape[0]
    extra = datatypes.RoadgraphPoints(
        x=xy[:, 0],
        y=xy[:, 1],
        z=log.z[sdc],
        dir_x=unit[:, 0],
        dir_y=unit[:, 1],
        dir_z=jnp.zeros((n,)),
        types=jnp.full((n,), int(datatypes.MapElementIds.LANE_SURFACE_STREET)),
        ids=jnp.full((n,), -2, jnp.int32),
        valid=moving,
    )
    return jax.tree.map(
        lambda a, b: jnp.concatenate([a, b.astype(a.dtype)]), roadgraph, extra
    )


def _speed_limit(lane_type: jax.Array, config: CLSConfig) -> jax.Array:
    return jnp.where(
        lane_type == int(datatypes.MapElementIds.LANE_FREEWAY),
        config.freeway_limit,
        config.surface_limit,
    )


def combine(terms: dict[str, jax.Array], config: CLSConfig = CLSConfig()) -> jax.Array:
    """The per-scenario score from its eight terms (nuPlan's formula)."""
    mult = terms[NAC] * terms[DAC] * terms[DDC] * terms[MP]
    w_ep, w_ttc, w_slc, w_c = config.weights
    weighted = (
        w_ep * terms[EP]
        + w_ttc * terms[TTC]
        + w_slc * terms[SLC]
        + w_c * terms[COMFORT]
    ) / (w_ep + w_ttc + w_slc + w_c)
    return mult * weighted


def episode_scores(
    state: datatypes.SimulatorState,
    first_step: int = datatypes.CURRENT_INDEX,
    num_steps: int = datatypes.NUM_FUTURE_STEPS,
    config: CLSConfig = CLSConfig(),
) -> dict[str, jax.Array]:
    """CLS and its terms of one finished episode (unbatched state).

    Scores the SDC's simulated states `first_step .. first_step + num_steps`
    (inclusive) of `state.sim_trajectory` against the other objects' simulated
    states, the roadgraph and the SDC's logged path (the expert).

    Returns:
      `{CLS, the eight terms, min_ttc_s, max_offroad_m, wrong_way_m,
      overspeed_mps}`, each a `()` float32 (terms in [0, 1]).
    """
    end = first_step + num_steps + 1
    sim = jax.tree.map(lambda a: a[:, first_step:end], state.sim_trajectory)
    sdc = state.object_metadata.sdc_index
    ego = jax.tree.map(lambda a: a[sdc], sim)  # (S,)
    num_objects = sim.x.shape[0]
    not_sdc = jnp.arange(num_objects) != sdc
    ego_box = ego.box5  # (S, 5)
    ego_valid = ego.valid
    ego_speed = ego.speed
    rg = state.roadgraph_points
    lanes_and_expert = _with_expert_lane(rg, state.log_trajectory, sdc)

    def per_step(args):
        box, z, xy, oth_box, oth_vel, oth_valid, speed = args
        road = corner_road_distance(box, z, rg)
        direction, _, _, _ = lane_match(
            xy[None], lanes_and_expert, box[4][None], config.lane_tolerance
        )
        _, lane_type, _, _ = lane_match(xy[None], rg)
        straddle = straddles_lanes(box, rg, config.straddle_radius)
        vel = speed * jnp.stack([jnp.cos(box[4]), jnp.sin(box[4])])
        ttc = min_ttc(
            box, vel, oth_box, oth_vel, oth_valid, config.ttc_horizon_s, config.dt
        )
        return road, direction[0], lane_type[0], straddle, ttc

    oth_box = jnp.swapaxes(sim.box5, 0, 1)  # (S, A, 5)
    oth_vel = jnp.swapaxes(sim.vel_xy, 0, 1)  # (S, A, 2)
    oth_valid = jnp.swapaxes(sim.valid & not_sdc[:, None], 0, 1)  # (S, A)
    road, lane_dir, lane_type, straddle, ttc = jax.lax.map(
        per_step,
        (ego_box, ego.z, ego.xy, oth_box, oth_vel, oth_valid, ego_speed),
    )
    moving = ego_valid & (ego_speed >= config.stopped_speed)
    road = jnp.where(ego_valid, road, -jnp.inf)

    _, _, at_fault = collision_events(
        ego_box,
        ego_speed,
        ego_valid,
        sim.box5,
        sim.speed,
        sim.valid & not_sdc[:, None],
        straddle | (road > 0),
        config.stopped_speed,
    )
    nac = no_at_fault_collisions(at_fault, state.object_metadata.object_types)
    max_off = jnp.max(road)
    dac = (max_off <= config.drivable_tolerance).astype(jnp.float32)
    wrong = direction_violation(ego.xy, ego_valid, lane_dir, config.direction_window)
    ddc = jnp.where(
        wrong < config.direction_ok,
        1.0,
        jnp.where(wrong < config.direction_bad, 0.5, 0.0),
    )

    log = jax.tree.map(lambda a: a[sdc], state.log_trajectory)  # (T,)
    expert_xy = log.xy[first_step:end]
    expert_valid = log.valid[first_step:end]
    first_e = jnp.argmax(expert_valid)
    last_e = expert_valid.shape[0] - 1 - jnp.argmax(expert_valid[::-1])
    first_s = jnp.argmax(ego_valid)
    last_s = ego_valid.shape[0] - 1 - jnp.argmax(ego_valid[::-1])
    pts = jnp.stack(
        [expert_xy[first_e], expert_xy[last_e], ego.xy[first_s], ego.xy[last_s]]
    )
    s = path_position(pts, log.xy, log.valid)
    expert_prog = s[1] - s[0]
    ego_prog = s[3] - s[2]
    small = expert_prog < config.expert_min_progress
    ratio = jnp.clip(ego_prog / jnp.where(small, 1.0, expert_prog), 0.0, 1.0)
    ep = jnp.where(small | ~jnp.any(expert_valid), 1.0, ratio)
    ep = jnp.where(jnp.any(ego_valid), ep, 0.0)
    mp = (ep >= config.min_progress_ratio).astype(jnp.float32)

    ttc_checked = jnp.where(moving, ttc, jnp.inf)
    min_t = jnp.min(ttc_checked)
    ttc_term = (min_t >= config.ttc_threshold_s).astype(jnp.float32)

    over = jnp.maximum(0.0, ego_speed - _speed_limit(lane_type, config))
    over = jnp.where(ego_valid & (lane_type >= 0), over, 0.0)
    mean_over = jnp.sum(over) / jnp.maximum(jnp.sum(ego_valid), 1)
    slc = jnp.maximum(0.0, 1.0 - mean_over / config.overspeed_threshold)

    comfort = comfort_ok(ego.x, ego.y, ego.yaw, ego_valid, config)
    terms = {
        NAC: nac,
        DAC: dac,
        DDC: ddc.astype(jnp.float32),
        MP: mp,
        EP: ep.astype(jnp.float32),
        TTC: ttc_term,
        SLC: slc.astype(jnp.float32),
        COMFORT: comfort,
    }
    out = {CLS_KEY: combine(terms, config), **terms}
    out["min_ttc_s"] = min_t
    out["max_offroad_m"] = max_off
    out["wrong_way_m"] = wrong
    out["overspeed_mps"] = mean_over
    return {k: jnp.asarray(v, jnp.float32) for k, v in out.items()}


def aggregate(per_episode: dict[str, Any]) -> dict[str, Any]:
    """Means over episodes (x100, like the other benchmark numbers) of the CLS
    and its terms; the CLS is the mean of the per-scenario scores."""
    out: dict[str, Any] = {}
    for k in EPISODE_KEYS:
        if k in per_episode:
            out[k] = 100.0 * float(np.mean(np.asarray(per_episode[k], np.float64)))
    return out
