"""Pure 2-D geometry: angles, frames, rotated boxes and their overlap test.

All functions broadcast over leading dims and are jit/vmap/grad friendly.
Boxes are 5-DoF `(x, y, length, width, yaw)` in the last axis.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def wrap_angle(angle: jax.Array) -> jax.Array:
    """Wraps angles to [-pi, pi)."""
    return (angle + jnp.pi) % (2 * jnp.pi) - jnp.pi


def wrap_angle_bounded(angle: jax.Array) -> jax.Array:
    """`wrap_angle` bit for bit for `|angle| < 3 pi` (e.g. a difference of two
    wrapped angles), without the floating-point remainder.

    XLA:CPU runs `%` on floats as a scalar `fmod` call per element. Within
    `(-2 b, 2 b)`, `b = 2 pi`, the remainder is one exact subtraction or
    addition of `b` (Sterbenz) and the sign fix adds `b` once, rounded as
    `jnp.remainder` does. The multiples of `b` enter through selects, which
    XLA cannot fold into the constants (a folded `x + pi - 2 pi` rounds
    differently).
    """
    turn = 2 * jnp.pi
    a = angle + jnp.pi
    r = a - jnp.where(a >= turn, turn, 0.0) + jnp.where(a <= -turn, turn, 0.0)
    return (r + jnp.where(r < 0, turn, 0.0)) - jnp.pi


def first_argmin(x: jax.Array, axis: int = -1) -> jax.Array:
    """`jnp.argmin(x, axis)` (the first minimum; a NaN counts as the minimum).

    XLA:CPU runs an argmin as a scalar loop over (value, index) pairs; here it is
    two reductions that vectorise, the minimum and the smallest index holding it
    (4x faster on the (queries, road-edge points) distances of the metrics).
    """
    return _first_index_of(x, jnp.min(x, axis=axis, keepdims=True), axis)


def first_argmax(x: jax.Array, axis: int = -1) -> jax.Array:
    """`jnp.argmax(x, axis)` (the first maximum; NaN first; 0 for all-False)."""
    return _first_index_of(x, jnp.max(x, axis=axis, keepdims=True), axis)


def _first_index_of(x: jax.Array, best: jax.Array, axis: int) -> jax.Array:
    axis = axis % x.ndim
    hit = x == best
    if jnp.issubdtype(x.dtype, jnp.inexact):
        hit |= jnp.isnan(x) & jnp.isnan(best)
    index = jax.lax.broadcasted_iota(jnp.int32, x.shape, axis)
    return jnp.min(jnp.where(hit, index, x.shape[axis]), axis=axis)


def unwrap_angle(angle: jax.Array) -> jax.Array:
    """A heading track `(..., S)` continuous along its last axis (no 2 pi jumps)."""
    steps = wrap_angle(jnp.diff(angle, axis=-1))
    return angle[..., :1] + jnp.concatenate(
        [jnp.zeros_like(angle[..., :1]), jnp.cumsum(steps, axis=-1)], -1
    )


def rotation_matrix(yaw: jax.Array) -> jax.Array:
    """`(..., 2, 2)` CCW rotation by `yaw`."""
    c, s = jnp.cos(yaw), jnp.sin(yaw)
    return jnp.stack([jnp.stack([c, -s], -1), jnp.stack([s, c], -1)], -2)


def rotate(points: jax.Array, yaw: jax.Array) -> jax.Array:
    """Rotates `(..., 2)` vectors CCW by `yaw` (broadcast against `points[..., 0]`)."""
    c, s = jnp.cos(yaw), jnp.sin(yaw)
    x, y = points[..., 0], points[..., 1]
    return jnp.stack([c * x - s * y, s * x + c * y], axis=-1)


def to_frame(points: jax.Array, origin: jax.Array, yaw: jax.Array) -> jax.Array:
    """Global `(..., 2)` points into the frame at `origin (..., 2)` heading `yaw`."""
    return rotate(points - origin, -yaw)


def from_frame(points: jax.Array, origin: jax.Array, yaw: jax.Array) -> jax.Array:
    """Inverse of `to_frame`."""
    return rotate(points, yaw) + origin


def cross2(a: jax.Array, b: jax.Array) -> jax.Array:
    """2-D cross product `a_x b_y - a_y b_x` over the last axis."""
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def squared_distance2(a: jax.Array, b: jax.Array) -> jax.Array:
    """Squared 2-D distance of broadcast `(..., 2)` points: `(...)`.

    dx^2 + dy^2 written out (the same values up to one ulp) instead of a sum over
    the last axis, which XLA:CPU runs as a slow size-2 reduction on pairwise
    grids (nearest road-edge / lane samples).
    """
    dx = a[..., 0] - b[..., 0]
    dy = a[..., 1] - b[..., 1]
    return dx * dx + dy * dy


def box_corners(box: jax.Array) -> jax.Array:
    """Corners of 5-DoF boxes `(..., 5)` -> `(..., 4, 2)`.

    Order: front-right, front-left, rear-left, rear-right (counter-clockwise).
    """
    x, y, length, width, yaw = (box[..., i] for i in range(5))
    half_l, half_w = length / 2, width / 2
    local = jnp.stack(
        [
            jnp.stack([half_l, -half_w], -1),
            jnp.stack([half_l, half_w], -1),
            jnp.stack([-half_l, half_w], -1),
            jnp.stack([-half_l, -half_w], -1),
        ],
        axis=-2,
    )  # (..., 4, 2)
    center = jnp.stack([x, y], -1)[..., None, :]
    return rotate(local, yaw[..., None]) + center


def _box_axes(yaw: jax.Array) -> jax.Array:
    """The two unit axes of boxes with heading `yaw (...)` -> `(..., 2, 2)`."""
    c, s = jnp.cos(yaw), jnp.sin(yaw)
    return jnp.stack([jnp.stack([c, s], -1), jnp.stack([-s, c], -1)], -2)


def has_overlap(box_a: jax.Array, box_b: jax.Array) -> jax.Array:
    """Strict separating-axis overlap test of rotated boxes.

    Projects the 8 corners onto the 2 axes of each box; the boxes overlap iff the
    projections overlap with positive length on all 4 axes (touching is not overlap).

    Args:
      box_a: `(..., 5)` boxes (x, y, length, width, yaw).
      box_b: `(..., 5)` boxes, broadcast against `box_a`.

    Returns:
      `(...)` bool.
    """
    corners_a = box_corners(box_a)  # (..., 4, 2)
    corners_b = box_corners(box_b)
    axes_a = _box_axes(box_a[..., 4])
    axes_b = _box_axes(box_b[..., 4])
    axes_a, axes_b = jnp.broadcast_arrays(axes_a, axes_b)
    axes = jnp.concatenate([axes_a, axes_b], axis=-2)  # (..., 4, 2)
    # (..., 4 axes, 4 corners)
    proj_a = jnp.einsum("...kd,...cd->...kc", axes, corners_a)
    proj_b = jnp.einsum("...kd,...cd->...kc", axes, corners_b)
    overlap = jnp.minimum(proj_a.max(-1), proj_b.max(-1)) - jnp.maximum(
        proj_a.min(-1), proj_b.min(-1)
    )
    return jnp.all(overlap > 0, axis=-1)


def _sat_projection(
    box_a: jax.Array, box_b: jax.Array, rel_vel: jax.Array
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Per separating axis (the 2 axes of each box): the projected offset of b's
    centre from a's `(..., 4)`, its rate of change when b moves at `rel_vel`
    relative to a, and the sum of both boxes' projected half extents."""
    axes_a = _box_axes(box_a[..., 4])  # (..., 2, 2): rows = length, width axis
    axes_b = _box_axes(box_b[..., 4])
    axes_a, axes_b = jnp.broadcast_arrays(axes_a, axes_b)
    axes = jnp.concatenate([axes_a, axes_b], axis=-2)  # (..., 4, 2)
    offset = jnp.einsum("...kd,...d->...k", axes, box_b[..., :2] - box_a[..., :2])
    rate = jnp.einsum("...kd,...d->...k", axes, rel_vel)

    def half_extent(axes_box, box):  # (..., 4)
        half = jnp.stack([box[..., 2], box[..., 3]], -1) / 2  # (..., 2)
        cos = jnp.abs(jnp.einsum("...kd,...jd->...kj", axes, axes_box))  # (..., 4, 2)
        return jnp.einsum("...kj,...j->...k", cos, half)

    return offset, rate, half_extent(axes_a, box_a) + half_extent(axes_b, box_b)


def overlap_interval(
    box_a: jax.Array, vel_a: jax.Array, box_b: jax.Array, vel_b: jax.Array
) -> tuple[jax.Array, jax.Array]:
    """The open time interval over which two translating boxes overlap.

    Each box keeps its heading and moves at its constant velocity `(..., 2)`; at
    time t the boxes overlap (in `has_overlap`'s strict sense) iff
    `enter < t < exit`, t over all reals (negative = the past).

    Returns:
      `(enter, exit)`, each `(...)`; `enter >= exit` when they never overlap.
    """
    return _interval(*_sat_projection(box_a, box_b, vel_b - vel_a))


def _interval(offset, rate, radius):
    """`overlap_interval` from `_sat_projection`'s terms."""
    moving = rate != 0
    safe = jnp.where(moving, rate, 1.0)
    t1, t2 = (-radius - offset) / safe, (radius - offset) / safe
    inside = jnp.abs(offset) < radius  # a static axis: always or never
    enter = jnp.where(moving, jnp.minimum(t1, t2), jnp.where(inside, -jnp.inf, jnp.inf))
    exit_ = jnp.where(moving, jnp.maximum(t1, t2), jnp.where(inside, jnp.inf, -jnp.inf))
    return enter.max(-1), exit_.min(-1)


def first_overlap_time(
    box_a: jax.Array,
    vel_a: jax.Array,
    box_b: jax.Array,
    vel_b: jax.Array,
    dt: float,
    num_steps: int,
) -> jax.Array:
    """Earliest of `t = dt, 2 dt, ..., num_steps dt` at which two translating
    boxes overlap; inf if none.

    The same answer as `has_overlap` of the moved boxes at every sample time,
    from `overlap_interval` instead of `num_steps` overlap tests. The samples
    around the interval's start are tested directly, so float rounding of the
    entry time cannot move the answer by a step.

    Args:
      box_a, box_b: `(..., 5)` boxes at t = 0; vel_a, vel_b: `(..., 2)`.

    Returns:
      `(...)` float32 seconds.
    """
    offset, rate, radius = _sat_projection(box_a, box_b, vel_b - vel_a)
    enter, exit_ = _interval(offset, rate, radius)
    dt32 = jnp.float32(dt)
    start = jnp.floor(jnp.clip(enter, 0.0, (num_steps + 1) * dt) / dt32) + 1.0
    start = jnp.where(exit_ > enter, start, jnp.float32(num_steps + 2))
    first = jnp.full(start.shape, jnp.inf, jnp.float32)
    for shift in (1.0, 0.0, -1.0):  # the earliest passing sample wins
        k = start + shift
        tau = dt32 * k
        hit = (
            jnp.all(jnp.abs(offset + rate * tau[..., None]) < radius, axis=-1)
            & (k >= 1)
            & (k <= num_steps)
        )
        first = jnp.where(hit, tau, first)
    return first


def pairwise_overlap(boxes: jax.Array, valid: jax.Array) -> jax.Array:
    """All-pairs overlap of `(..., N, 5)` boxes -> `(..., N, N)` bool, diagonal False.

    Pairs where either box is invalid (`valid (..., N)`) are False.
    """
    n = boxes.shape[-2]
    result = has_overlap(boxes[..., :, None, :], boxes[..., None, :, :])
    pair_valid = valid[..., :, None] & valid[..., None, :]
    return result & pair_valid & ~jnp.eye(n, dtype=bool)


def polyline_arc_length(xy: jax.Array, valid: jax.Array | None = None) -> jax.Array:
    """Cumulative arc length of `(..., Q, 2)` polylines, starting at 0."""
    seg = jnp.linalg.norm(jnp.diff(xy, axis=-2), axis=-1)
    if valid is not None:
        seg = jnp.where(valid[..., 1:] & valid[..., :-1], seg, 0.0)
    return jnp.concatenate([jnp.zeros_like(seg[..., :1]), jnp.cumsum(seg, -1)], -1)
