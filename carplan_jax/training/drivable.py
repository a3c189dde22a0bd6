"""Drivable-area cost of planned trajectories (PLUTO's L_col on road edges).

PLUTO samples an ESDF raster of the drivable area; here the signed distance is
measured directly against the road-edge samples kept in the targets
(`features.targets`), with the same side rule as the offroad metric
(`waymax_lite.metrics.signed_distance_to_road_edge`): the nearest edge sample, the
sign of `cross(q - p, dir)` (drivable side on the left of the edge direction),
and at a polyline's corner the previous sample's direction if it gives the
smaller value. It is exact where the metric is, needs no raster, and its gradient
(through the distance to the nearest sample) points back onto the road.

The AV footprint is PLUTO's: 3 circles along the heading at offsets
-1.127 + 1.725 (i + 0.5) m, radius 1.236 m; cost = max(0, radius + sd) per circle
(sd > 0 off the road), summed over circles, averaged over the positive entries.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from waymax_lite import geometry

CIRCLE_OFFSETS = tuple(-1.127 + 1.725 * (i + 0.5) for i in range(3))
CIRCLE_RADIUS = 1.236


def signed_distance(
    points: jax.Array,
    edge_xy: jax.Array,
    edge_dir: jax.Array,
    edge_dir_prev: jax.Array,
    edge_valid: jax.Array,
) -> jax.Array:
    """Signed distance of points to the road edge (> 0 = off the road).

    Args:
      points: `(..., Q, 2)` query points (the same frame as the edges).
      edge_xy, edge_dir, edge_dir_prev: `(..., E, 2)` edge samples.
      edge_valid: `(..., E)` bool.

    Returns:
      `(..., Q)` distances; -inf where there is no valid edge sample.
    """
    # Not a sum over the last axis: a slow size-2 reduction on XLA:CPU.
    d2 = geometry.squared_distance2(points[..., :, None, :], edge_xy[..., None, :, :])
    d2 = jnp.where(edge_valid[..., None, :], d2, jnp.inf)  # (..., Q, E)
    i = jnp.argmin(d2, -1)  # (..., Q)
    take = lambda a: jnp.take_along_axis(a, i[..., None], -2)  # (..., Q, 2)
    r = points - take(edge_xy)
    c = geometry.cross2(r, take(edge_dir))
    c_prior = geometry.cross2(r, take(edge_dir_prev))
    has_prior = jnp.any(take(edge_dir_prev) != 0, -1)
    c = jnp.where(has_prior & (c_prior < c), c_prior, c)
    # sqrt with a safe gradient at 0.
    n2 = jnp.sum(r**2, -1)
    dist = jnp.sqrt(jnp.maximum(n2, 1e-12)) * jnp.sign(c)
    return jnp.where(jnp.any(edge_valid, -1)[..., None], dist, -jnp.inf)


def footprint_circles(traj_raw: jax.Array) -> jax.Array:
    """`(..., T, 6)` (x, y, cos, sin, vx, vy) -> circle centres `(..., T, 3, 2)`."""
    head = traj_raw[..., 2:4]
    head = head / jnp.maximum(jnp.linalg.norm(head, axis=-1, keepdims=True), 1e-6)
    off = jnp.asarray(CIRCLE_OFFSETS, traj_raw.dtype)
    return traj_raw[..., None, :2] + off[:, None] * head[..., None, :]


def drivable_cost(
    traj_raw: jax.Array,
    step_valid: jax.Array,
    edge_xy: jax.Array,
    edge_dir: jax.Array,
    edge_dir_prev: jax.Array,
    edge_valid: jax.Array,
) -> tuple[jax.Array, jax.Array]:
    """Per-step drivable-area cost of trajectories.

    Args:
      traj_raw: `(..., T, 6)` trajectories (x, y, cos, sin, vx, vy).
      step_valid: `(..., T)` bool steps to score.
      edge_*: `(..., E, ...)` road-edge samples (broadcast against `traj_raw`'s
        leading dims, e.g. `(B, 1, E, 2)` for `(B, K, T, 6)`).

    Returns:
      `(cost (..., T), positive (..., T, 3))`: cost summed over the 3 circles,
      and which circle entries are positive (for the PLUTO normaliser).
    """
    circles = footprint_circles(traj_raw)  # (..., T, 3, 2)
    shape = circles.shape
    flat = circles.reshape(shape[:-3] + (shape[-3] * 3, 2))
    sd = signed_distance(flat, edge_xy, edge_dir, edge_dir_prev, edge_valid)
    sd = sd.reshape(shape[:-1])  # (..., T, 3)
    cost = jnp.maximum(CIRCLE_RADIUS + sd, 0.0) * step_valid[..., None]
    return cost.sum(-1), cost > 0


def drivable_loss(
    traj_raw: jax.Array,
    step_valid: jax.Array,
    edge_xy: jax.Array,
    edge_dir: jax.Array,
    edge_dir_prev: jax.Array,
    edge_valid: jax.Array,
) -> jax.Array:
    """PLUTO's normalisation: sum of cost / (number of positive entries + 1e-6).

    Shapes as `drivable_cost`; every leading dim is pooled. Returns `()`.
    """
    cost, positive = drivable_cost(
        traj_raw, step_valid, edge_xy, edge_dir, edge_dir_prev, edge_valid
    )
    return jnp.sum(cost) / (jnp.sum(positive) + 1e-6)


__all__ = [
    "CIRCLE_OFFSETS",
    "CIRCLE_RADIUS",
    "drivable_cost",
    "drivable_loss",
    "footprint_circles",
    "signed_distance",
]
