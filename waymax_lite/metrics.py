"""Per-object and SDC metrics of a `SimulatorState`.

Every metric returns a `MetricResult(value, valid)`; `masked_value()` sets invalid
entries to 0, which is what the evaluation protocol aggregates.

Two families:

* Full per-object metrics (`overlap`, `offroad`, `log_divergence`,
  `kinematic_infeasibility`), each `(A,)`, and the SDC route metrics
  (`ld_progression`, `route_progression`), each `()`. These follow Waymax's
  definitions and are meant for analysis and tests.
* Fast SDC-only kernels for the rollout (`sdc_overlap`, `sdc_offroad`,
  `sdc_metrics`), which compute only the SDC row: A-1 box tests instead of A^2, and
  4 corners against a pre-filtered set of road-edge points
  (`prefilter_road_edges`, computed once per scenario) instead of 4A x R distances.

Batching: all kernels are written for ONE scenario (unbatched `SimulatorState`,
scalar `timestep`); callers `jax.vmap` them over leading batch dims. None of them
is jitted here; all are jittable and vmap-safe.
"""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp
from flax import struct

from waymax_lite import datatypes, geometry

# Kinematic-infeasibility acceleration bounds [m/s^2]: LatentDriver's patch (the
# default) and upstream Waymax.
LD_MAX_ACCEL = 6.0
UPSTREAM_MAX_ACCEL = 10.4
MAX_CURVATURE = 0.3
INFEASIBILITY_TOL = 1e-3
# Offroad: z distances count double, separating over- and underpasses.
Z_STRETCH = 2.0
# LatentDriver progression: within this distance [m] of the log end counts as 1.
LD_ARRIVAL_DIST = 3.0
DEFAULT_PREFILTER_K = 1024


@struct.dataclass
class MetricResult:
    """A metric value with its validity mask.

    Attributes:
      value: `(...)` float32 metric value.
      valid: `(...)` bool, same shape; False where the metric is undefined.
    """

    value: jax.Array
    valid: jax.Array

    @property
    def shape(self) -> tuple[int, ...]:
        return tuple(self.value.shape)

    def masked_value(self) -> jax.Array:
        """`value` with invalid entries set to 0."""
        return jnp.where(self.valid, self.value, jnp.zeros_like(self.value))


def _result(value: jax.Array, valid: jax.Array) -> MetricResult:
    value = jnp.asarray(value, jnp.float32)
    valid = jnp.broadcast_to(jnp.asarray(valid, bool), value.shape)
    return MetricResult(value=value, valid=valid)


def _current(traj: datatypes.Trajectory, t: jax.Array) -> datatypes.Trajectory:
    """Time step `t` of an unbatched `(A, T)` trajectory, squeezed to `(A,)`."""
    return jax.tree.map(lambda a: a[..., 0], traj.at(t))


def _sdc_index(state: datatypes.SimulatorState) -> jax.Array:
    return state.object_metadata.sdc_index


# --------------------------------------------------------------------------------
# Overlap


def overlap(state: datatypes.SimulatorState) -> MetricResult:
    """Whether each object's box overlaps any other valid object's box (2-D SAT).

    Uses the sim trajectory at `state.timestep`; touching boxes do not overlap.

    Args:
      state: unbatched state.

    Returns:
      `(A,)` value 1.0 for overlap; valid = object valid at `timestep`.
    """
    cur = _current(state.sim_trajectory, state.timestep)
    pairs = geometry.pairwise_overlap(cur.box5, cur.valid)  # (A, A)
    return _result(jnp.any(pairs, axis=-1), cur.valid)


def sdc_overlap(state: datatypes.SimulatorState) -> MetricResult:
    """The SDC row of `overlap`: A-1 box tests instead of A^2.

    Args:
      state: unbatched state.

    Returns:
      `()` value 1.0 if the SDC overlaps any other valid object; valid = SDC valid.
    """
    cur = _current(state.sim_trajectory, state.timestep)
    sdc = _sdc_index(state)
    boxes = cur.box5  # (A, 5)
    hits = geometry.has_overlap(boxes[sdc][None, :], boxes)  # (A,)
    others = cur.valid & (jnp.arange(boxes.shape[0]) != sdc)
    sdc_valid = cur.valid[sdc]
    return _result(jnp.any(hits & others) & sdc_valid, sdc_valid)


# --------------------------------------------------------------------------------
# Offroad


def is_road_edge(rg: datatypes.RoadgraphPoints) -> jax.Array:
    """`(..., R)` bool: valid roadgraph samples of a road-edge type."""
    is_edge = jnp.zeros(rg.types.shape, bool)
    for t in datatypes.ROAD_EDGE_TYPES:
        is_edge = is_edge | (rg.types == t)
    return rg.valid & is_edge


def signed_distance_to_road_edge(
    xy: jax.Array, z: jax.Array, roadgraph: datatypes.RoadgraphPoints
) -> tuple[jax.Array, jax.Array]:
    """Signed xy distance of query points to the nearest road-edge sample.

    Nearest = argmin over valid samples of type 15/16 of
    `dx^2 + dy^2 + (2 dz)^2` (the z stretch separates overpasses). The side comes
    from `c = cross2(q - p_i, dir_i)`; if sample `i-1` (clamped at 0, taken from
    the same roadgraph array, not re-checked for type or validity) has the same id
    and `c_prior = cross2(q - p_i, dir_{i-1}) < c`, `c_prior` is used (this fixes
    the side at a polyline's corner; `p_i` lies on segment `i-1`, so this equals
    using `q - p_{i-1}`). Negative = on-road (drivable side to the left of the edge
    direction); `dir = 0` at polyline ends gives 0 = not offroad.

    Args:
      xy: `(Q, 2)` query points.
      z: `(Q,)` query heights.
      roadgraph: `(R,)` unbatched roadgraph.

    Returns:
      `(signed_dist (Q,), has_edges ())`. Without any road-edge sample the
      distances are -inf (never offroad) and `has_edges` is False.
    """
    dist, _, has_edges = nearest_road_edge(xy, z, roadgraph)
    return dist, has_edges


def nearest_road_edge(
    xy: jax.Array, z: jax.Array, roadgraph: datatypes.RoadgraphPoints
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """`signed_distance_to_road_edge` plus the index of the nearest sample.

    Returns:
      `(signed_dist (Q,), index (Q,) int, has_edges ())`.
    """
    cand = is_road_edge(roadgraph)  # (R,)
    dx = xy[:, 0:1] - roadgraph.x[None, :]
    dy = xy[:, 1:2] - roadgraph.y[None, :]
    dz = Z_STRETCH * (z[:, None] - roadgraph.z[None, :])
    d2 = jnp.where(cand[None, :], dx * dx + dy * dy + dz * dz, jnp.inf)  # (Q, R)
    i = geometry.first_argmin(d2)  # (Q,)
    ip = jnp.maximum(i - 1, 0)
    p_xy = roadgraph.xy[i]  # (Q, 2)
    rel = xy - p_xy
    c = geometry.cross2(rel, roadgraph.dir_xy[i])
    c_prior = geometry.cross2(rel, roadgraph.dir_xy[ip])
    use_prior = (roadgraph.ids[i] == roadgraph.ids[ip]) & (c_prior < c)
    c = jnp.where(use_prior, c_prior, c)
    dist = jnp.linalg.norm(rel, axis=-1) * jnp.sign(c)
    has_edges = jnp.any(cand)
    return jnp.where(has_edges, dist, -jnp.inf), i, has_edges


def corners_offroad(
    corners: jax.Array, z: jax.Array, roadgraph: datatypes.RoadgraphPoints
) -> tuple[jax.Array, jax.Array]:
    """`corners (N, 4, 2)`, `z (N,)` -> (offroad (N,) bool, has_edges ())."""
    n = corners.shape[0]
    q_z = jnp.repeat(z, 4)
    dist, has_edges = signed_distance_to_road_edge(
        corners.reshape(n * 4, 2), q_z, roadgraph
    )
    return jnp.any(dist.reshape(n, 4) > 0, axis=-1), has_edges


def offroad(
    state: datatypes.SimulatorState,
    roadgraph: datatypes.RoadgraphPoints | None = None,
) -> MetricResult:
    """Whether any box corner of each object is on the off-road side of the map.

    Query points are the 4 corners at `timestep` with the object's sim z. Like
    Waymax, the value is computed for every slot and not masked by object validity
    (invalid slots hold sentinel boxes; mask them downstream). Cost 4A x R
    distances; use `sdc_offroad` in rollouts.

    Args:
      state: unbatched state.
      roadgraph: `(R,)` points to use; defaults to `state.roadgraph_points`.

    Returns:
      `(A,)` value 1.0 for offroad; valid = the roadgraph has at least one valid
      road-edge sample (type 15 or 16). Without any, value is 0 and valid False.
    """
    rg = state.roadgraph_points if roadgraph is None else roadgraph
    cur = _current(state.sim_trajectory, state.timestep)
    value, has_edges = corners_offroad(cur.bbox_corners, cur.z, rg)
    return _result(value, has_edges)


def sdc_offroad(
    state: datatypes.SimulatorState, road_edges: datatypes.RoadgraphPoints
) -> MetricResult:
    """The SDC entry of `offroad`, against (pre-filtered) `road_edges`.

    Args:
      state: unbatched state.
      road_edges: `(K,)` points, normally `prefilter_road_edges(state)`; the full
        `state.roadgraph_points` also works (then it equals `offroad(state)[sdc]`).

    Returns:
      `()` value 1.0 for offroad; valid = any road-edge sample in `road_edges`.
    """
    cur = _current(state.sim_trajectory, state.timestep)
    sdc = _sdc_index(state)
    value, has_edges = corners_offroad(
        cur.bbox_corners[sdc][None], cur.z[sdc][None], road_edges
    )
    return _result(value[0], has_edges)


def prefilter_road_edges(
    state: datatypes.SimulatorState, k: int = DEFAULT_PREFILTER_K
) -> datatypes.RoadgraphPoints:
    """Keeps the `k` road-edge samples nearest to the SDC's logged path.

    Computed once per scenario (after reset, when the SDC's sim z is frozen).
    Ranking distance of a valid type-15/16 sample p:
    `m(p)^2 = min_t |L_t.xy - p.xy|^2 + (2 (z_sdc - p.z))^2` over the SDC's valid
    log points `L_t` and its sim z at `state.timestep` — the offroad metric's own
    distance, measured from the logged path.

    Layout (size `2k`): slot `2j+1` holds kept sample `i_j` (indices sorted
    ascending) and slot `2j` holds its predecessor `max(i_j - 1, 0)` with
    `valid=False`, so `signed_distance_to_road_edge`'s argmin never picks it but
    its prior-index rule (slot - 1) sees the true `i-1` sample (dir and id). Kept
    slots that are not road edges (fewer than k exist) are invalid.

    Exactness: with `r` = the k-th smallest `m`, `sdc_offroad(state, filtered)`
    equals the full metric whenever every SDC corner is within `rho` (xy) of some
    valid log point `L` and `r >= 2 rho + d(L)`, `d(L)` being the distance from
    `(L.xy, z_sdc)` to its nearest road edge (triangle inequality in the stretched
    metric). Roughly: exact while the SDC stays within about `(r - d)/2` minus its
    half diagonal of its log. If fewer than `k` road-edge samples exist, all are
    kept and the result is always exact.

    Args:
      state: unbatched state.
      k: number of samples kept (static); clipped to the roadgraph size.

    Returns:
      `(2 * min(k, R),)` `RoadgraphPoints`.
    """
    rg = state.roadgraph_points
    k = min(int(k), rg.num_points)
    sdc = _sdc_index(state)
    log_xy = state.log_trajectory.xy[sdc]  # (T, 2)
    log_valid = state.log_trajectory.valid[sdc]  # (T,)
    z_sdc = _current(state.sim_trajectory, state.timestep).z[sdc]
    dx = log_xy[:, 0:1] - rg.x[None, :]
    dy = log_xy[:, 1:2] - rg.y[None, :]
    d2_xy = jnp.min(
        jnp.where(log_valid[:, None], dx * dx + dy * dy, jnp.inf), axis=0
    )  # (R,)
    dz = Z_STRETCH * (rg.z - z_sdc)
    cand = is_road_edge(rg)
    m2 = jnp.where(cand, d2_xy + dz * dz, jnp.inf)
    _, idx = jax.lax.top_k(-m2, k)
    idx = jnp.sort(idx)
    keep_valid = cand[idx] & jnp.isfinite(m2[idx])
    both = jnp.stack([jnp.maximum(idx - 1, 0), idx], axis=-1).reshape(2 * k)
    out = jax.tree.map(lambda a: a[both], rg)
    valid = jnp.stack([jnp.zeros_like(keep_valid), keep_valid], -1).reshape(2 * k)
    return out.replace(valid=valid)


# --------------------------------------------------------------------------------
# Log divergence, kinematic infeasibility


def log_divergence(state: datatypes.SimulatorState) -> MetricResult:
    """xy distance between the sim and the log at `timestep`.

    Returns:
      `(A,)` distance [m]; valid = sim and log both valid.
    """
    sim = _current(state.sim_trajectory, state.timestep)
    log = _current(state.log_trajectory, state.timestep)
    dist = jnp.hypot(sim.x - log.x, sim.y - log.y)
    return _result(dist, sim.valid & log.valid)


def kinematic_infeasibility(
    state: datatypes.SimulatorState,
    max_accel: float = LD_MAX_ACCEL,
    max_curvature: float = MAX_CURVATURE,
) -> MetricResult:
    """Whether the sim transition `timestep-1 -> timestep` breaks the bicycle limits.

    Infers (a, kappa) with `dynamics.bicycle_inverse_controls` (the unclipped
    bicycle inverse) on the sim trajectory and flags
    `|a| > max_accel + 1e-3` or `|kappa| > max_curvature + 1e-3`.

    Args:
      state: unbatched state.
      max_accel: LatentDriver's 6.0 (default) or upstream `UPSTREAM_MAX_ACCEL`.
      max_curvature: 0.3 [1/m].

    Returns:
      `(A,)` value 1.0 if infeasible; valid = both steps valid and `timestep >= 1`.
    """
    from waymax_lite.dynamics import bicycle_inverse_controls

    t = jnp.asarray(state.timestep, jnp.int32)
    prev = state.sim_trajectory.at(jnp.maximum(t - 1, 0))
    cur = state.sim_trajectory.at(t)
    accel, kappa, valid = bicycle_inverse_controls(prev, cur, datatypes.DT)
    bad = (jnp.abs(accel) > max_accel + INFEASIBILITY_TOL) | (
        jnp.abs(kappa) > max_curvature + INFEASIBILITY_TOL
    )
    return _result(bad[..., 0], valid[..., 0] & (t >= 1))


# --------------------------------------------------------------------------------
# Progression (sections 5.5, 5.7)


def ld_progression(state: datatypes.SimulatorState) -> MetricResult:
    """LatentDriver progress of the SDC along its own logged trajectory.

    With `L` the SDC's 91 logged xy (arc length over ALL points, as LatentDriver),
    `D` the total length and `remain_k` the length left after point k: the nearest
    valid log point `k*` to the SDC's sim xy gives `(D - remain_k*) / D`, or 1 if
    `D <= 3 m` or `remain_k* <= 3 m`. In [0, 1].

    Returns:
      `()` progress; valid = SDC sim valid at `timestep`.
    """
    sdc = _sdc_index(state)
    log_xy = state.log_trajectory.xy[sdc]  # (T, 2)
    log_valid = state.log_trajectory.valid[sdc]
    cum = geometry.polyline_arc_length(log_xy)  # (T,), all points
    total = cum[-1]
    cur = _current(state.sim_trajectory, state.timestep)
    d = jnp.linalg.norm(log_xy - cur.xy[sdc], axis=-1)
    k = jnp.argmin(jnp.where(log_valid, d, jnp.inf))
    remain = total - cum[k]
    arrived = (total <= LD_ARRIVAL_DIST) | (remain <= LD_ARRIVAL_DIST)
    ratio = (total - remain) / jnp.where(arrived, 1.0, total)
    return _result(jnp.where(arrived, 1.0, ratio), cur.valid[sdc])


@struct.dataclass
class RouteTable:
    """Per-scenario constants of `route_progression`, computed once.

    Attributes:
      s_start: `(P,)` arc length on each path of its point nearest to log[0].
      s_end: `(P,)` same for the SDC's last log point.
      candidate: `(P, Q)` valid on-route path points.
    """

    s_start: jax.Array  # [P]
    s_end: jax.Array  # [P]
    candidate: jax.Array  # [P, Q] bool


def _nearest_on_paths(paths: datatypes.Paths, xy: jax.Array, mask: jax.Array):
    """Per path: squared distance and arc length of the point nearest to `xy`."""
    d2 = (paths.x - xy[0]) ** 2 + (paths.y - xy[1]) ** 2
    d2 = jnp.where(mask, d2, jnp.inf)  # (P, Q)
    best = jnp.min(d2, axis=-1, keepdims=True)
    # min-and-match instead of argmin: variadic reductions are slow on XLA:CPU.
    iota = jax.lax.broadcasted_iota(jnp.int32, d2.shape, 1)
    idx = jnp.min(jnp.where(d2 == best, iota, d2.shape[-1] - 1), axis=-1)
    s = jnp.take_along_axis(paths.arc_length, idx[:, None], axis=-1)[:, 0]
    return best[:, 0], s


def prepare_route_table(state: datatypes.SimulatorState) -> RouteTable:
    """The scenario constants of `route_progression` (unbatched state)."""
    paths = state.sdc_paths
    sdc = _sdc_index(state)
    log_xy = state.log_trajectory.xy[sdc]
    _, s_start = _nearest_on_paths(paths, log_xy[0], paths.valid)
    _, s_end = _nearest_on_paths(paths, log_xy[-1], paths.valid)
    return RouteTable(
        s_start=s_start, s_end=s_end, candidate=paths.valid & paths.on_route
    )


def route_progression(
    state: datatypes.SimulatorState, table: RouteTable | None = None
) -> MetricResult:
    """Waymax route progress of the SDC along its on-route `sdc_paths` (uncapped).

    Reference path = the on-route path holding the valid point nearest to the SDC's
    sim xy; `s(p)` = arc length of the reference path's valid point nearest to p;
    progress = `(s(cur) - s(log[0])) / (s(log[-1]) - s(log[0]))`, 1 if the
    denominator is 0. Not clipped.

    Args:
      state: unbatched state.
      table: `prepare_route_table(state)`, to compute the scenario constants once
        per rollout instead of every step (same result).

    Returns:
      `()` progress; 0 and invalid when no valid on-route path exists; otherwise
      valid = SDC sim valid at `timestep`.
    """
    if table is None:
        table = prepare_route_table(state)
    paths = state.sdc_paths
    sdc = _sdc_index(state)
    cur = _current(state.sim_trajectory, state.timestep)
    cur_xy = cur.xy[sdc]
    # s(cur) on every path (valid points), then pick the reference path: the
    # on-route path whose on-route points come nearest.
    _, s_all = _nearest_on_paths(paths, cur_xy, paths.valid)
    d2 = (paths.x - cur_xy[0]) ** 2 + (paths.y - cur_xy[1]) ** 2
    d_route = jnp.min(jnp.where(table.candidate, d2, jnp.inf), axis=-1)
    num_paths = d_route.shape[0]
    best = jnp.min(d_route)
    ref = jnp.min(jnp.where(d_route == best, jnp.arange(num_paths), num_paths - 1))
    onehot = jnp.arange(num_paths) == ref
    pick = lambda v: jnp.sum(jnp.where(onehot, v, 0.0))
    s_cur, s_start, s_end = pick(s_all), pick(table.s_start), pick(table.s_end)
    denom = s_end - s_start
    zero = denom == 0
    progress = jnp.where(zero, 1.0, (s_cur - s_start) / jnp.where(zero, 1.0, denom))
    has_path = jnp.any(table.candidate)
    return _result(jnp.where(has_path, progress, 0.0), has_path & cur.valid[sdc])


# --------------------------------------------------------------------------------
# Bundles


def sdc_metrics(
    state: datatypes.SimulatorState,
    road_edges: datatypes.RoadgraphPoints,
    route_table: RouteTable | None = None,
) -> dict[str, MetricResult]:
    """The SDC metrics scored at every pre-step state of a rollout.

    Args:
      state: unbatched state.
      road_edges: `prefilter_road_edges(state0)` of this scenario.
      route_table: `prepare_route_table(state0)` of this scenario (optional).

    Returns:
      `{"overlap", "offroad", "progression" (LD), "route_progression"}`, each a
      scalar `MetricResult`.
    """
    return {
        "overlap": sdc_overlap(state),
        "offroad": sdc_offroad(state, road_edges),
        "progression": ld_progression(state),
        "route_progression": route_progression(state, route_table),
    }


METRICS: dict[str, Callable[[datatypes.SimulatorState], MetricResult]] = {
    "overlap": overlap,
    "offroad": offroad,
    "log_divergence": log_divergence,
    "kinematic_infeasibility": kinematic_infeasibility,
    "ld_progression": ld_progression,
    "route_progression": route_progression,
}


def run_metrics(
    state: datatypes.SimulatorState, names: tuple[str, ...] = tuple(METRICS)
) -> dict[str, MetricResult]:
    """Runs the named full metrics of `METRICS` on one unbatched state."""
    unknown = [n for n in names if n not in METRICS]
    if unknown:
        raise ValueError(f"unknown metrics {unknown}; known: {sorted(METRICS)}")
    return {n: METRICS[n](state) for n in names}
