"""Model features and training targets from a `SimulatorState` (jittable).

One code path serves training (states at the logged current step) and the closed
loop (states at any step `t`): `build_features` reads the simulated trajectory up
to `t` (which equals the log in training), the roadgraph, the traffic lights at
`t` and the per-scenario reference lines; `build_targets` adds the logged future.

Map pieces: the roadgraph is cut once per scenario into polyline pieces of at most
`points_per_polyline` points (`prepare_map_polylines`, jittable, cheap enough to
also run per step); `build_features` keeps the M pieces nearest to the AV.
Roadgraph samples of one polyline must be contiguous in the roadgraph arrays (as in
WOMD and waymax_lite's generators); a polyline = a run of equal (id, type).

All functions take one unbatched state; `jax.vmap` them for batches.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from carplan_jax import types
from carplan_jax.config import FeatureConfig
from waymax_lite import datatypes, geometry

_BIG = 1e9
_ON_ROUTE_DIST = 1.5  # [m] a lane piece on the route line (lanes ~3.5 m apart)

# WOMD roadgraph type -> map class (-1: dropped).
_MAP_CLASS = np.full((32,), -1, np.int32)
_MAP_CLASS[0:4] = types.MAP_LANE
_MAP_CLASS[5:14] = types.MAP_ROAD_LINE
_MAP_CLASS[14:17] = types.MAP_ROAD_EDGE
_MAP_CLASS[17] = types.MAP_STOP_SIGN
_MAP_CLASS[18] = types.MAP_CROSSWALK
_MAP_CLASS[19] = types.MAP_SPEED_BUMP
_MAP_CLASS[20] = types.MAP_DRIVEWAY
# WOMD traffic-light state -> TL class.
_TL_CLASS = np.array(
    [
        types.TL_UNKNOWN,  # 0 unknown
        types.TL_STOP,  # 1 arrow stop
        types.TL_CAUTION,  # 2 arrow caution
        types.TL_GO,  # 3 arrow go
        types.TL_STOP,  # 4 stop
        types.TL_CAUTION,  # 5 caution
        types.TL_GO,  # 6 go
        types.TL_STOP,  # 7 flashing stop
        types.TL_CAUTION,  # 8 flashing caution
    ],
    np.int32,
)
# WOMD object type -> agent category.
_AGENT_CLASS = np.array(
    [
        types.AGENT_OTHER,
        types.AGENT_VEHICLE,
        types.AGENT_PEDESTRIAN,
        types.AGENT_CYCLIST,
        types.AGENT_OTHER,
    ],
    np.int32,
)


# Squared distances: exact, but mostly computed the fast way.
#
# The feature definitions compare or rank squared distances written as
# `jnp.sum((a - b) ** 2, -1)`. XLA evaluates that reduction over the size-2
# axis without fusing a multiply into the add (bit for bit numpy's dx*dx + dy*dy),
# but slowly (tens of ns per pair on CPU, most of the feature time). The same sum
# written elementwise runs 30x faster, yet XLA contracts it into a fused
# multiply-add, which rounds once instead of twice: the two differ by at most a
# few units in the last place (relative 2**-22). So every comparison uses the
# fast value where it lies clearly (relative `_SURE`) on one side of the
# threshold, and the few others are recomputed with the exact expression: the
# results equal those of the exact expression everywhere.
_SURE = 1e-5
_REFINE_CHUNK = 64


def _sq_dist_exact(a: jax.Array, b: jax.Array) -> jax.Array:
    """`(...)` squared distance of `(..., 2)` points, as the features define it."""
    return jnp.sum((a - b) ** 2, -1)


def _sq_dist_fast(a: jax.Array, b: jax.Array) -> jax.Array:
    """`_sq_dist_exact` elementwise: within a relative 2**-22 of it."""
    dx, dy = a[..., 0] - b[..., 0], a[..., 1] - b[..., 1]
    return dx * dx + dy * dy


def _min_sq_dist_fast(
    points: jax.Array, targets: jax.Array, target_valid: jax.Array
) -> jax.Array:
    """`(N,)` nearest squared distance of `(N, 2)` points to valid `(T, 2)` targets.

    Within a relative 2**-22 of the exact value (`_BIG` exactly when no target
    is valid); one pass over the points per target instead of an `(N, T, 2)` array.
    """

    def closer(t, best):
        d2 = _sq_dist_fast(points, targets[t])
        return jnp.minimum(best, jnp.where(target_valid[t], d2, _BIG))

    init = jnp.full(points.shape[:1], _BIG, points.dtype)
    return jax.lax.fori_loop(0, targets.shape[0], closer, init, unroll=8)


def _min_sq_dist_exact(
    points: jax.Array, targets: jax.Array, target_valid: jax.Array
) -> jax.Array:
    """`_min_sq_dist_fast` with the exact expression (`(N, T, 2)` at once)."""
    d2 = _sq_dist_exact(points[:, None, :], targets[None])
    return jnp.where(target_valid[None], d2, _BIG).min(-1)


def _refine(values: jax.Array, todo: jax.Array, exact, chunk: int = _REFINE_CHUNK):
    """`values` with the entries flagged in `todo` replaced by `exact(indices)`.

    Args:
      values: `(N,)` fast values.
      todo: `(N,)` bool, the entries to recompute (usually none or a few).
      exact: `(K,) int indices -> (K,)` exact values (indices < N).
      chunk: entries recomputed per loop iteration.
    """
    n = values.shape[0]

    def pending(carry):
        return carry[1].any()

    def recompute(carry):
        vals, left = carry
        # The first `chunk` flagged entries (top_k: lowest index first among
        # equals; much cheaper than `jnp.nonzero` on CPU).
        idx = jax.lax.top_k(left.astype(jnp.float32), min(chunk, n))[1]
        idx = jnp.where(left[idx], idx, n)
        vals = vals.at[idx].set(exact(jnp.minimum(idx, n - 1)), mode="drop")
        return vals, left.at[idx].set(False, mode="drop")

    return jax.lax.while_loop(pending, recompute, (values, todo))[0]


def _near_any(
    points: jax.Array, targets: jax.Array, target_valid: jax.Array, radius2: float
) -> jax.Array:
    """`(N,)` exact `min_t sq_dist(points, targets[valid]) <= radius2`."""
    fast = _min_sq_dist_fast(points, targets, target_valid)
    unsure = jnp.abs(fast - radius2) <= _SURE * radius2
    d2 = _refine(
        fast,
        unsure,
        lambda i: _min_sq_dist_exact(points[i], targets, target_valid),
    )
    return d2 <= radius2


def _exact_where_ranked(fast: jax.Array, k: int, exact) -> jax.Array:
    """`fast` with exact values wherever they can decide the `k` smallest.

    The `k` smallest entries (ties: lowest index first, as `lax.top_k`) of the
    result are those of the exact values, and so are their values; entries that
    cannot be among them keep their fast value. `_BIG` entries are exact.

    Args:
      fast: `(N,)` values within a relative 2**-22 of the exact ones.
      k: how many of the smallest matter.
      exact: `(K,) int indices -> (K,)` exact values.
    """
    padded = fast
    if fast.shape[0] < k:
        padded = jnp.concatenate([fast, jnp.full((k - fast.shape[0],), _BIG)])
    kth = -jax.lax.top_k(-padded, k)[0][-1]
    contender = (fast < _BIG) & (fast <= kth * (1 + _SURE) + 1e-12)
    return _refine(fast, contender, exact, chunk=k)


@struct.dataclass
class MapPolylines:
    """Roadgraph cut into pieces, global frame (once per scenario).

    Attributes:
      xy: `(S, P, 2)` piece points.
      vec: `(S, P, 2)` vector to the next point of the same polyline.
      valid: `(S, P)` bool.
      cls: `(S,)` int32 `types.MAP_*` (-1 = empty slot).
      lane_id: `(S,)` int32 roadgraph id of the piece.
    """

    xy: jax.Array
    vec: jax.Array
    valid: jax.Array
    cls: jax.Array
    lane_id: jax.Array


def _map_class(rg_types: jax.Array) -> jax.Array:
    table = jnp.asarray(_MAP_CLASS)
    inside = (rg_types >= 0) & (rg_types < table.shape[0])
    return jnp.where(inside, table[jnp.clip(rg_types, 0, table.shape[0] - 1)], -1)


def prepare_map_polylines(
    state: datatypes.SimulatorState, config: FeatureConfig
) -> MapPolylines:
    """Cuts the roadgraph into pieces of <= `points_per_polyline` points.

    Consecutive pieces of one polyline share their boundary point. Samples
    further than `radius` from every valid logged AV position are dropped first,
    so the `max_map_pieces` slots are spent near where the AV drives; pieces
    beyond the cap are dropped (in roadgraph order).

    Args:
      state: an unbatched state.
      config: feature caps.

    Returns:
      `MapPolylines` with `S = max_map_pieces` slots.
    """
    state = jax.tree.map(jnp.asarray, state)  # numpy states (host readers) too
    rg = state.roadgraph_points
    num_p = config.points_per_polyline
    cls = _map_class(rg.types)
    xy = rg.xy
    sdc = state.object_metadata.sdc_index
    log = state.log_trajectory
    av_xy = log.xy[sdc]  # (T, 2)
    av_valid = log.valid[sdc]
    near = _near_any(xy, av_xy, av_valid, config.radius**2)
    valid = rg.valid & (cls >= 0) & near
    same_prev = (
        (rg.ids[1:] == rg.ids[:-1])
        & (rg.types[1:] == rg.types[:-1])
        & valid[1:]
        & valid[:-1]
    )
    same_prev = jnp.concatenate([jnp.zeros((1,), bool), same_prev])
    same_next = jnp.concatenate([same_prev[1:], jnp.zeros((1,), bool)])
    idx = jnp.arange(rg.num_points)
    is_start = valid & ~same_prev
    start_idx = jax.lax.cummax(jnp.where(is_start, idx, -1))
    pos = idx - start_idx
    step = num_p - 1
    is_boundary = valid & (is_start | (pos % step == 0))
    nxt = jnp.concatenate([xy[1:], xy[-1:]], 0)
    vec = jnp.where(same_next[:, None], nxt - xy, 0.0)

    # Gathered, not scattered (scatters are slow on CPU): piece s starts at its
    # boundary sample b_s and holds b_s + j (j < P) while those stay in b_s's
    # polyline; the last, b_s + P - 1, is the next piece's boundary (so pieces
    # share it).
    n_pieces = config.max_map_pieces
    n = rg.num_points
    piece = jnp.cumsum(is_boundary) - 1
    start = (
        jnp.full((n_pieces,), n, jnp.int32)
        .at[jnp.where(is_boundary, piece, n_pieces)]
        .set(idx.astype(jnp.int32), mode="drop")
    )  # (S,) b_s; n = no piece
    src = start[:, None] + jnp.arange(num_p)[None]  # (S, P)
    src_c = jnp.minimum(src, n - 1)
    start_c = jnp.minimum(start, n - 1)
    out_valid = (
        (src < n) & valid[src_c] & (start_idx[src_c] == start_idx[start_c][:, None])
    )
    out_xy = jnp.where(out_valid[..., None], xy[src_c], 0.0).astype(jnp.float32)
    out_vec = jnp.where(out_valid[..., None], vec[src_c], 0.0).astype(jnp.float32)
    has_piece = start < n
    out_cls = jnp.where(has_piece, cls[start_c], -1).astype(jnp.int32)
    out_id = jnp.where(has_piece, rg.ids[start_c], -1).astype(jnp.int32)
    return MapPolylines(
        xy=out_xy, vec=out_vec, valid=out_valid, cls=out_cls, lane_id=out_id
    )


def _pad_front(x: jax.Array, n: int, fill) -> jax.Array:
    """Pads the last axis of `x` with `n` entries at the front."""
    pad = [(0, 0)] * (x.ndim - 1) + [(n, 0)]
    return jnp.pad(x, pad, constant_values=fill)


def _history(traj: datatypes.Trajectory, t: jax.Array, num: int):
    """Frames t-num+1..t of every object (invalid before step 0)."""

    def take(a, fill):
        a = _pad_front(a, num - 1, fill)
        return jax.lax.dynamic_slice_in_dim(a, t, num, axis=-1)

    return {
        "xy": jnp.stack([take(traj.x, 0.0), take(traj.y, 0.0)], -1),
        "yaw": take(traj.yaw, 0.0),
        "vel": jnp.stack([take(traj.vel_x, 0.0), take(traj.vel_y, 0.0)], -1),
        "size": jnp.stack([take(traj.length, 0.0), take(traj.width, 0.0)], -1),
        "valid": take(traj.valid, False),
    }


def _future(traj: datatypes.Trajectory, t: jax.Array, num: int):
    """Frames t+1..t+num of every object (invalid after the last step)."""

    def take(a, fill):
        pad = [(0, 0)] * (a.ndim - 1) + [(0, num)]
        a = jnp.pad(a, pad, constant_values=fill)
        return jax.lax.dynamic_slice_in_dim(a, t + 1, num, axis=-1)

    return {
        "xy": jnp.stack([take(traj.x, 0.0), take(traj.y, 0.0)], -1),
        "yaw": take(traj.yaw, 0.0),
        "vel": jnp.stack([take(traj.vel_x, 0.0), take(traj.vel_y, 0.0)], -1),
        "valid": take(traj.valid, False),
    }


def _av_pose(traj: datatypes.Trajectory, sdc: jax.Array, t: jax.Array):
    xy = jnp.stack([traj.x[sdc, t], traj.y[sdc, t]])
    return xy, traj.yaw[sdc, t]


def _projection_index(xy: jax.Array, valid: jax.Array, window: int) -> jax.Array:
    """Index of the stored point the AV (origin, heading +x) projects onto.

    Not the globally nearest point: on a route that loops (a roundabout lap, a
    U-turn) a later part of the line can pass closer than the part the AV is on.
    The projection is the nearest point within `window` points after the FIRST
    point that is near (<= 15 m) and heads the AV's way (within 75 degrees);
    stored lines start behind the AV, so the first such point is where it is.
    Falls back to the globally nearest valid point when no point qualifies.
    """
    n = xy.shape[0]
    d2 = jnp.where(valid, jnp.sum(xy**2, -1), _BIG)
    seg = jnp.concatenate([xy[1:] - xy[:-1], xy[-1:] - xy[-2:-1]], 0)
    seg_ok = jnp.concatenate([valid[1:] & valid[:-1], valid[-1:] & valid[-2:-1]])
    seg_len = jnp.linalg.norm(seg, axis=-1)
    cos_h = seg[:, 0] / jnp.maximum(seg_len, 1e-6)
    heads_ok = seg_ok & (seg_len > 1e-6) & (cos_h >= np.cos(np.deg2rad(75.0)))
    near = valid & heads_ok & (d2 <= 15.0**2)
    first = jnp.argmax(near)
    idx = jnp.arange(n)
    in_window = (idx >= first) & (idx < first + window)
    local = jnp.argmin(jnp.where(in_window, d2, _BIG))
    return jnp.where(near.any(), local, jnp.argmin(d2))


def _resample_line(
    xy: jax.Array, valid: jax.Array, num: int, spacing: float, window: int = 40
) -> tuple[jax.Array, jax.Array, jax.Array, jax.Array]:
    """Resamples one AV-frame polyline from the AV's projection onward.

    Args:
      xy: `(Q0, 2)` points (a valid prefix is not required).
      valid: `(Q0,)` bool.
      num: output points Q.
      spacing: output spacing [m].
      window: stored points searched for the projection (`_projection_index`).

    Returns:
      points `(Q, 2)`, vectors `(Q, 2)`, valid `(Q,)`, offset `()` = distance
      from the AV (origin) to the line.
    """
    arc = geometry.polyline_arc_length(xy, valid)
    i0 = _projection_index(xy, valid, window)
    n = xy.shape[0]
    i1 = jnp.minimum(i0 + 1, n - 1)
    seg = xy[i1] - xy[i0]
    seg_len = jnp.linalg.norm(seg)
    seg_ok = valid[i1] & (i1 != i0) & (seg_len > 1e-6)
    along = jnp.where(
        seg_ok, jnp.clip(-jnp.dot(xy[i0], seg) / jnp.maximum(seg_len, 1e-6), 0, 1), 0
    )
    s0 = arc[i0] + along * jnp.where(seg_ok, seg_len, 0.0)
    proj = xy[i0] + along * jnp.where(seg_ok, seg, 0.0)
    offset = jnp.where(valid.any(), jnp.linalg.norm(proj), _BIG)
    s_max = jnp.max(jnp.where(valid, arc, -1.0))
    # Strictly increasing sample positions for interp: invalid points far away.
    key = jnp.where(valid, arc, s_max + 1e6 + jnp.arange(n, dtype=arc.dtype))
    order = jnp.argsort(key)
    key, pts = key[order], xy[order]
    s = s0 + spacing * jnp.arange(num + 1, dtype=jnp.float32)
    px = jnp.interp(s, key, pts[:, 0])
    py = jnp.interp(s, key, pts[:, 1])
    p = jnp.stack([px, py], -1)
    out_valid = (s[:num] <= s_max + 1e-3) & valid.any()
    vec = p[1:] - p[:-1]
    p = p[:num]
    p = jnp.where(out_valid[:, None], p, 0.0)
    vec = jnp.where(out_valid[:, None], vec, 0.0)
    return p, vec, out_valid, offset


def _select_reference_lines(
    reference_lines: datatypes.Paths,
    xy: jax.Array,
    config: FeatureConfig,
):
    """Crops and orders the stored lines; `xy (P0, Q0, 2)` = their AV-frame points."""
    pts, vec, valid, offset = jax.vmap(
        lambda a, b: _resample_line(a, b, config.ref_points, config.ref_spacing)
    )(xy, reference_lines.valid)
    on_route = reference_lines.on_route[..., 0] & reference_lines.valid.any(-1)
    usable = (offset <= config.ref_max_offset) & valid.any(-1)
    # On-route lines first, then by distance to the AV.
    score = jnp.where(usable, offset - jnp.where(on_route, 1e4, 0.0), _BIG)
    num = config.num_ref_lines
    n_in = score.shape[0]
    if n_in < num:
        pad = num - n_in
        score = jnp.concatenate([score, jnp.full((pad,), _BIG)])
        pts = jnp.concatenate([pts, jnp.zeros((pad,) + pts.shape[1:])])
        vec = jnp.concatenate([vec, jnp.zeros((pad,) + vec.shape[1:])])
        valid = jnp.concatenate([valid, jnp.zeros((pad,) + valid.shape[1:], bool)])
        on_route = jnp.concatenate([on_route, jnp.zeros((pad,), bool)])
        usable = jnp.concatenate([usable, jnp.zeros((pad,), bool)])
    _, keep = jax.lax.top_k(-score, num)
    keep_ok = usable[keep]
    return (
        jnp.where(keep_ok[:, None, None], pts[keep], 0.0),
        jnp.where(keep_ok[:, None, None], vec[keep], 0.0),
        valid[keep] & keep_ok[:, None],
        on_route[keep] & keep_ok,
    )


def _pieces_on_route(
    center: jax.Array,
    is_lane: jax.Array,
    reference_lines: datatypes.Paths,
    stored_xy: jax.Array,
) -> jax.Array:
    """`(M,)` lane pieces whose middle lies on an on-route reference line.

    On = within `_ON_ROUTE_DIST` of a point of an on-route stored line with a
    heading within 45 degrees (so the opposite lane of a two-way road and the
    crossing lanes of a junction are not on the route).

    Args:
      center: `(M, 3)` AV-frame (x, y, heading) of the pieces' middle points.
      is_lane: `(M,)` bool, valid lane-centre pieces.
      reference_lines: `(P0, Q0)` stored lines (their `on_route` flags).
      stored_xy: `(P0, Q0, 2)` the same lines in the AV frame.
    """
    route = jnp.asarray(reference_lines.valid & reference_lines.on_route)  # (P0, Q0)
    center, stored_xy = jnp.asarray(center), jnp.asarray(stored_xy)
    seg = jnp.concatenate(
        [stored_xy[:, 1:] - stored_xy[:, :-1], stored_xy[:, -1:] - stored_xy[:, -2:-1]],
        1,
    )
    head = jnp.arctan2(seg[..., 1], seg[..., 0])  # (P0, Q0)
    r2 = _ON_ROUTE_DIST**2
    num_q = stored_xy.shape[1]
    # Usually one line is on the route: visit only those (on-route lines first).
    lines = jnp.argsort(~route.any(-1), stable=True)
    num_route = route.any(-1).sum()

    def on_line(p):
        pts = stored_xy[p]
        dh = jnp.abs(geometry.wrap_angle(center[:, None, 2] - head[p][None]))
        aligned = route[p][None] & (dh <= np.pi / 4)  # (M, Q0)
        fast = _sq_dist_fast(center[:, None, :2], pts[None]).reshape(-1)
        unsure = aligned.reshape(-1) & (jnp.abs(fast - r2) <= _SURE * r2)
        d2 = _refine(
            fast,
            unsure,
            lambda k: _sq_dist_exact(center[k // num_q, :2], pts[k % num_q]),
        ).reshape(aligned.shape)
        return (aligned & (d2 <= r2)).any(-1)

    def visit(carry):
        i, hit = carry
        return i + 1, hit | on_line(lines[i])

    _, hit = jax.lax.while_loop(
        lambda carry: carry[0] < num_route,
        visit,
        (jnp.zeros((), num_route.dtype), jnp.zeros(center.shape[:1], bool)),
    )
    return is_lane & hit


def build_features(
    state: datatypes.SimulatorState,
    reference_lines: datatypes.Paths,
    config: FeatureConfig,
    *,
    t: jax.Array | int | None = None,
    map_polylines: MapPolylines | None = None,
) -> types.Features:
    """Model features of the AV at step `t` (jittable, unbatched).

    Args:
      state: an unbatched `SimulatorState`; the history is read from
        `sim_trajectory` (equal to the log up to the current step after reset).
      reference_lines: `(P0, Q0)` global-frame lines (`reference_lines.py` or
        `sdc_paths`); cropped to start at the AV and resampled to `(R, Q)`.
      config: feature caps.
      t: the step (defaults to `state.timestep`).
      map_polylines: `prepare_map_polylines(state, config)`, computed here if
        None (precompute it once per scenario in a closed loop to save time).

    Returns:
      `types.Features` in the AV frame at `t`.
    """
    state = jax.tree.map(jnp.asarray, state)  # numpy states (host readers) too
    reference_lines = jax.tree.map(jnp.asarray, reference_lines)
    t = state.timestep if t is None else jnp.asarray(t, jnp.int32)
    if map_polylines is None:
        map_polylines = prepare_map_polylines(state, config)
    traj = state.sim_trajectory
    meta = state.object_metadata
    sdc = meta.sdc_index
    origin, yaw0 = _av_pose(traj, sdc, t)

    # AV current state.
    tp = jnp.maximum(t - 1, 0)
    v_t = jnp.stack([traj.vel_x[sdc, t], traj.vel_y[sdc, t]])
    v_p = jnp.stack([traj.vel_x[sdc, tp], traj.vel_y[sdc, tp]])
    head = jnp.stack([jnp.cos(yaw0), jnp.sin(yaw0)])
    speed = jnp.dot(v_t, head)
    prev_ok = traj.valid[sdc, tp] & (t > 0)
    accel = jnp.where(prev_ok, (speed - jnp.dot(v_p, head)) / datatypes.DT, 0.0)
    yaw_rate = jnp.where(
        prev_ok, geometry.wrap_angle(yaw0 - traj.yaw[sdc, tp]) / datatypes.DT, 0.0
    )
    av_state = jnp.stack(
        [0.0, 0.0, 0.0, speed, jnp.clip(accel, -10, 10), jnp.clip(yaw_rate, -2, 2)]
    ).astype(jnp.float32)

    # Agents: the nearest valid non-AV objects at t within the radius.
    hist = _history(traj, t, config.num_history)
    cur_valid = hist["valid"][:, -1]
    cur_xy = hist["xy"][:, -1]
    dist = jnp.linalg.norm(cur_xy - origin, axis=-1)
    cand = cur_valid & ~meta.is_sdc & meta.is_valid & (dist <= config.radius)
    score = jnp.where(cand, dist, _BIG)
    n_obj = score.shape[0]
    num_a = config.num_agents
    if n_obj < num_a:
        score = jnp.concatenate([score, jnp.full((num_a - n_obj,), _BIG)])
    _, sel = jax.lax.top_k(-score, num_a)
    sel_ok = score[sel] < _BIG
    sel_c = jnp.clip(sel, 0, n_obj - 1)
    a_valid = hist["valid"][sel_c] & sel_ok[:, None]
    a_xy = geometry.to_frame(hist["xy"][sel_c], origin, yaw0)
    a_vel = geometry.rotate(hist["vel"][sel_c], -yaw0)
    a_yaw = geometry.wrap_angle(hist["yaw"][sel_c] - yaw0)
    a_size = hist["size"][sel_c]
    m2 = a_valid[..., None]
    agent_type = jnp.asarray(_AGENT_CLASS)[jnp.clip(meta.object_types[sel_c], 0, 4)]

    # Map pieces: the M nearest.
    mp = map_polylines
    m_xy = geometry.to_frame(mp.xy, origin, yaw0)
    m_vec = geometry.rotate(mp.vec, -yaw0)
    p_d2 = jnp.where(mp.valid, jnp.sum(m_xy**2, -1), _BIG)
    piece_d2 = p_d2.min(-1)
    piece_ok = (mp.cls >= 0) & (piece_d2 <= config.radius**2)
    _, msel = jax.lax.top_k(-jnp.where(piece_ok, piece_d2, _BIG), config.num_polylines)
    msel_ok = piece_ok[msel]
    m_valid = mp.valid[msel] & msel_ok[:, None]
    m_xy = jnp.where(m_valid[..., None], m_xy[msel], 0.0)
    m_vec = jnp.where(m_valid[..., None], m_vec[msel], 0.0)
    n_valid = m_valid.sum(-1)
    mid = jnp.clip((n_valid - 1) // 2, 0, config.points_per_polyline - 1)
    c_xy = jnp.take_along_axis(m_xy, mid[:, None, None], 1)[:, 0]
    c_vec = jnp.take_along_axis(m_vec, mid[:, None, None], 1)[:, 0]
    c_head = jnp.where(
        jnp.linalg.norm(c_vec, axis=-1) > 1e-6, jnp.arctan2(c_vec[:, 1], c_vec[:, 0]), 0
    )
    map_center = jnp.concatenate([c_xy, c_head[:, None]], -1)
    map_center = jnp.where(msel_ok[:, None], map_center, 0.0)
    m_cls = jnp.where(msel_ok, mp.cls[msel], 0)
    # Traffic lights controlling lane pieces at t.
    tl = state.log_traffic_light
    tl_ids = tl.lane_ids[:, t]
    tl_state = tl.state[:, t]
    tl_ok = tl.valid[:, t]
    match = (
        (mp.lane_id[msel][:, None] == tl_ids[None])
        & tl_ok[None]
        & (m_cls == types.MAP_LANE)[:, None]
    )  # (M, L)
    tl_cls = jnp.asarray(_TL_CLASS)[jnp.clip(tl_state, 0, 8)]
    has_tl = match.any(-1)
    first = jnp.argmax(match, -1)
    map_tl = jnp.where(has_tl & msel_ok, tl_cls[first], types.TL_NONE)

    stored_xy = geometry.to_frame(reference_lines.xy, origin, yaw0)  # (P0, Q0, 2)
    ref_pos, ref_vec, ref_valid, ref_on_route = _select_reference_lines(
        reference_lines, stored_xy, config
    )
    map_on_route = _pieces_on_route(
        map_center, (m_cls == types.MAP_LANE) & msel_ok, reference_lines, stored_xy
    )
    return types.Features(
        av_state=av_state,
        agent_pos=jnp.where(m2, a_xy, 0.0),
        agent_heading=jnp.where(a_valid, a_yaw, 0.0),
        agent_vel=jnp.where(m2, a_vel, 0.0),
        agent_size=jnp.where(m2, a_size, 0.0),
        agent_valid=a_valid,
        agent_type=jnp.where(sel_ok, agent_type, 0).astype(jnp.int32),
        agent_index=jnp.where(sel_ok, sel, -1).astype(jnp.int32),
        map_pos=m_xy,
        map_vec=m_vec,
        map_valid=m_valid,
        map_type=m_cls.astype(jnp.int32),
        map_center=map_center,
        map_tl=map_tl.astype(jnp.int32),
        map_on_route=map_on_route,
        ref_pos=ref_pos,
        ref_vec=ref_vec,
        ref_valid=ref_valid,
        ref_on_route=ref_on_route,
    )


def build_targets(
    state: datatypes.SimulatorState,
    reference_lines: datatypes.Paths,
    config: FeatureConfig,
    *,
    t: jax.Array | int | None = None,
    map_polylines: MapPolylines | None = None,
    features: types.Features | None = None,
) -> types.Targets:
    """Training targets at step `t` from the logged future (jittable, unbatched).

    Args:
      state, reference_lines, config, t, map_polylines: as `build_features`.
      features: `build_features(...)` of the same arguments (recomputed if None);
        the agent, map and reference-line slots of the targets follow it.

    Returns:
      `types.Targets` in the AV frame at `t`.
    """
    state = jax.tree.map(jnp.asarray, state)
    t = state.timestep if t is None else jnp.asarray(t, jnp.int32)
    if features is None:
        features = build_features(
            state, reference_lines, config, t=t, map_polylines=map_polylines
        )
    num_t = config.num_future
    log = state.log_trajectory
    sdc = state.object_metadata.sdc_index
    origin, yaw0 = _av_pose(state.sim_trajectory, sdc, t)
    fut = _future(log, t, num_t)

    def to_local(i):
        xy = geometry.to_frame(fut["xy"][i], origin, yaw0)
        yaw = geometry.wrap_angle(fut["yaw"][i] - yaw0)
        vel = geometry.rotate(fut["vel"][i], -yaw0)
        out = jnp.concatenate([xy, yaw[..., None], vel], -1)
        valid = fut["valid"][i]
        return jnp.where(valid[..., None], out, 0.0), valid

    av_future, av_valid = to_local(sdc)
    idx = features.agent_index
    ag_future, ag_valid = to_local(jnp.clip(idx, 0, log.num_objects - 1))
    ag_valid = ag_valid & (idx >= 0)[:, None]
    ag_future = jnp.where(ag_valid[..., None], ag_future, 0.0)

    disp_agent = ag_future[..., :2] - av_future[None, :, :2]
    disp_agent_valid = ag_valid & av_valid[None]
    disp_map = features.map_center[:, None, :2] - av_future[None, :, :2]
    disp_map_valid = features.map_mask[:, None] & av_valid[None]

    edges = _road_edges_near_path(
        state,
        av_xy=jnp.concatenate([jnp.zeros((1, 2)), av_future[:, :2]], 0),
        av_valid=jnp.concatenate([jnp.ones((1,), bool), av_valid]),
        origin=origin,
        yaw=yaw0,
        config=config,
    )
    return types.Targets(
        av_future=av_future,
        av_future_valid=av_valid,
        agent_future=ag_future,
        agent_future_valid=ag_valid,
        disp_agent=jnp.where(disp_agent_valid[..., None], disp_agent, 0.0),
        disp_agent_valid=disp_agent_valid,
        disp_map=jnp.where(disp_map_valid[..., None], disp_map, 0.0),
        disp_map_valid=disp_map_valid,
        ref_projection=ref_projection(features, av_future, av_valid, config),
        **edges,
    )


def ref_projection(
    features: types.Features,
    av_future: jax.Array,
    av_future_valid: jax.Array,
    config: FeatureConfig,
) -> jax.Array:
    """`(R, 2)` (s, d) of the last valid AV future point on each reference line.

    s = arc length along the line of its nearest point, d = the distance to it;
    `_BIG` for invalid lines or without a valid future (PLUTO's target rule).
    """
    num_t = av_future.shape[-2]
    last = jnp.max(jnp.where(av_future_valid, jnp.arange(num_t), -1))
    goal = av_future[jnp.maximum(last, 0), :2]
    d2 = jnp.where(
        features.ref_valid, jnp.sum((features.ref_pos - goal) ** 2, -1), _BIG
    )
    j = jnp.argmin(d2, -1)
    s = j.astype(jnp.float32) * config.ref_spacing
    d = jnp.sqrt(jnp.min(d2, -1))
    ok = features.ref_mask & (last >= 0)
    return jnp.where(ok[:, None], jnp.stack([s, d], -1), _BIG)


def _road_edges_near_path(
    state: datatypes.SimulatorState,
    *,
    av_xy: jax.Array,
    av_valid: jax.Array,
    origin: jax.Array,
    yaw: jax.Array,
    config: FeatureConfig,
) -> dict[str, jax.Array]:
    """The `num_edge_points` road-edge samples nearest the AV's logged path.

    The drivable-area loss (`training.drivable`) measures plans against them,
    with the offroad metric's side rule: the edge direction and, at a polyline's
    corner, the previous sample's direction (`edge_dir_prev`, 0 when the previous
    array entry belongs to another polyline). A polyline's last sample takes the
    direction of its last segment (the metric gives it none).

    Args:
      state: the unbatched state.
      av_xy: `(T', 2)` AV-frame path points (current + future); `av_valid (T',)`.
      origin, yaw: the AV pose (global).
      config: feature caps.

    Returns:
      Targets fields `edge_xy`, `edge_dir`, `edge_dir_prev` `(E, 2)` (AV frame)
      and `edge_valid (E,)`.
    """
    rg = state.roadgraph_points
    is_edge = rg.valid & ((rg.types == 15) | (rg.types == 16))
    xy = geometry.to_frame(rg.xy, origin, yaw)  # (Rg, 2)
    path, path_ok = av_xy[::4], av_valid[::4]  # (T'/4, 2)
    num_e = config.num_edge_points
    d2 = _exact_where_ranked(
        jnp.where(is_edge, _min_sq_dist_fast(xy, path, path_ok), _BIG),
        num_e,
        lambda i: _min_sq_dist_exact(xy[i], path, path_ok),
    )
    if d2.shape[0] < num_e:
        d2 = jnp.concatenate([d2, jnp.full((num_e - d2.shape[0],), _BIG)])
    _, sel = jax.lax.top_k(-d2, num_e)
    sel = jnp.sort(sel)  # roadgraph order: independent of distance ties
    ok = d2[sel] < _BIG
    sel = jnp.clip(sel, 0, rg.num_points - 1)
    prev = jnp.maximum(sel - 1, 0)
    same = (rg.ids[prev] == rg.ids[sel]) & (sel > 0)
    dirs = geometry.rotate(rg.dir_xy, -yaw)
    m = ok[:, None]
    d_prev = jnp.where(m & same[:, None], dirs[prev], 0.0)
    # A polyline's last sample has no direction (the metric scores it 0 = on the
    # edge, which as a cost would charge a full circle radius on either side):
    # use the previous segment's.
    d_sel = dirs[sel]
    d_sel = jnp.where(jnp.sum(d_sel**2, -1, keepdims=True) > 1e-12, d_sel, d_prev)
    return {
        "edge_xy": jnp.where(m, xy[sel], 0.0),
        "edge_dir": jnp.where(m, d_sel, 0.0),
        "edge_dir_prev": d_prev,
        "edge_valid": ok,
    }


def build_batch_item(
    state: datatypes.SimulatorState,
    reference_lines: datatypes.Paths,
    config: FeatureConfig,
    *,
    t: jax.Array | int | None = None,
) -> types.Batch:
    """Features and targets of one state (unbatched `types.Batch`)."""
    feats = build_features(state, reference_lines, config, t=t)
    return types.Batch(
        features=feats,
        targets=build_targets(state, reference_lines, config, t=t, features=feats),
    )


def dummy_targets(config: FeatureConfig) -> types.Targets:
    """All-invalid targets of the configured shapes (numpy)."""
    t, na, m = config.num_future, config.num_agents, config.num_polylines
    r, e = config.num_ref_lines, config.num_edge_points
    z = np.zeros
    return types.Targets(
        av_future=z((t, 5), np.float32),
        av_future_valid=z((t,), bool),
        agent_future=z((na, t, 5), np.float32),
        agent_future_valid=z((na, t), bool),
        disp_agent=z((na, t, 2), np.float32),
        disp_agent_valid=z((na, t), bool),
        disp_map=z((m, t, 2), np.float32),
        disp_map_valid=z((m, t), bool),
        ref_projection=z((r, 2), np.float32),
        edge_xy=z((e, 2), np.float32),
        edge_dir=z((e, 2), np.float32),
        edge_dir_prev=z((e, 2), np.float32),
        edge_valid=z((e,), bool),
    )


def dummy_features(config: FeatureConfig) -> types.Features:
    """All-invalid features of the configured shapes (for `init`)."""
    na, h, m, p = (
        config.num_agents,
        config.num_history,
        config.num_polylines,
        config.points_per_polyline,
    )
    r, q = config.num_ref_lines, config.ref_points
    f = lambda *s: jnp.zeros(s, jnp.float32)
    b = lambda *s: jnp.zeros(s, bool)
    i = lambda *s: jnp.zeros(s, jnp.int32)
    return types.Features(
        av_state=f(6),
        agent_pos=f(na, h, 2),
        agent_heading=f(na, h),
        agent_vel=f(na, h, 2),
        agent_size=f(na, h, 2),
        agent_valid=b(na, h),
        agent_type=i(na),
        agent_index=i(na) - 1,
        map_pos=f(m, p, 2),
        map_vec=f(m, p, 2),
        map_valid=b(m, p),
        map_type=i(m),
        map_center=f(m, 3),
        map_tl=i(m),
        map_on_route=b(m),
        ref_pos=f(r, q, 2),
        ref_vec=f(r, q, 2),
        ref_valid=b(r, q),
        ref_on_route=b(r),
    )
