"""Model features from a `SimulatorState` (jittable), at any step.

One code path serves training (states at the logged current step) and the closed
loop (states at any step `t`): `build_features` reads the simulated trajectory up
to `t` (which equals the log in training), the roadgraph (cut into pieces by
`map_pieces`), the traffic lights at `t` and the per-scenario reference lines.

All functions take one unbatched state; `jax.vmap` them for batches.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from carplan_jax import types
from carplan_jax.config import FeatureConfig
from carplan_jax.features import distances
from carplan_jax.features.map_pieces import MapPolylines, prepare_map_polylines
from waymax_lite import datatypes, geometry

distances.BIG = 1e9
_ON_ROUTE_DIST = 1.5  # [m] a lane piece on the route line (lanes ~3.5 m apart)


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


def future(traj: datatypes.Trajectory, t: jax.Array, num: int):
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


def av_pose(traj: datatypes.Trajectory, sdc: jax.Array, t: jax.Array):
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
    d2 = jnp.where(valid, jnp.sum(xy**2, -1), distances.BIG)
    seg = jnp.concatenate([xy[1:] - xy[:-1], xy[-1:] - xy[-2:-1]], 0)
    seg_ok = jnp.concatenate([valid[1:] & valid[:-1], valid[-1:] & valid[-2:-1]])
    seg_len = jnp.linalg.norm(seg, axis=-1)
    cos_h = seg[:, 0] / jnp.maximum(seg_len, 1e-6)
    heads_ok = seg_ok & (seg_len > 1e-6) & (cos_h >= np.cos(np.deg2rad(75.0)))
    near = valid & heads_ok & (d2 <= 15.0**2)
    first = jnp.argmax(near)
    idx = jnp.arange(n)
    in_window = (idx >= first) & (idx < first + window)
    local = jnp.argmin(jnp.where(in_window, d2, distances.BIG))
    return jnp.where(near.any(), local, jnp.argmin(d2))


def _stable_sort_nearly_sorted(
    key: jax.Array, *payload: jax.Array
) -> tuple[jax.Array, ...]:
    """`key (n,)` sorted stably (as `jnp.argsort`), `payload (n,)` arrays with it.

    Odd-even transposition passes until no pair is out of order: exact for any
    input, and nearly free for the keys it is used on, the arc lengths of a line
    whose valid points form a prefix. XLA's cumulative sum is not monotone to the
    last unit (a zero-length segment can step back by an ulp), so those keys are
    sorted but for a few adjacent pairs, where a full sort costs 15x more.
    NaN keys are not moved.
    """
    n = key.shape[0]

    def unsorted(arrays):
        return jnp.any(arrays[0][1:] < arrays[0][:-1])

    def swap_pairs(arrays, start):
        m = (n - start) // 2 * 2
        pair = arrays[0][start : start + m].reshape(-1, 2)
        swap = pair[:, 0] > pair[:, 1]  # strictly: equal keys keep their order
        out = []
        for a in arrays:
            p = a[start : start + m].reshape(-1, 2)
            lo = jnp.where(swap, p[:, 1], p[:, 0])
            hi = jnp.where(swap, p[:, 0], p[:, 1])
            out.append(a.at[start : start + m].set(jnp.stack([lo, hi], -1).reshape(-1)))
        return tuple(out)

    return jax.lax.while_loop(
        unsorted, lambda arrays: swap_pairs(swap_pairs(arrays, 0), 1), (key, *payload)
    )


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
    offset = jnp.where(valid.any(), jnp.linalg.norm(proj), distances.BIG)
    s_max = jnp.max(jnp.where(valid, arc, -1.0))
    # Strictly increasing sample positions for interp: invalid points far away.
    key = jnp.where(valid, arc, s_max + 1e6 + jnp.arange(n, dtype=arc.dtype))
    key, pts_x, pts_y = _stable_sort_nearly_sorted(key, xy[:, 0], xy[:, 1])
    s = s0 + spacing * jnp.arange(num + 1, dtype=jnp.float32)
    px = jnp.interp(s, key, pts_x)
    py = jnp.interp(s, key, pts_y)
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
    score = jnp.where(usable, offset - jnp.where(on_route, 1e4, 0.0), distances.BIG)
    num = config.num_ref_lines
    n_in = score.shape[0]
    if n_in < num:
        pad = num - n_in
        score = jnp.concatenate([score, jnp.full((pad,), distances.BIG)])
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
        # Both headings come from arctan2, so their difference is within 2 pi.
        dh = jnp.abs(geometry.wrap_angle_bounded(center[:, None, 2] - head[p][None]))
        aligned = route[p][None] & (dh <= np.pi / 4)  # (M, Q0)
        fast = distances.sq_dist_fast(center[:, None, :2], pts[None]).reshape(-1)
        unsure = aligned.reshape(-1) & (jnp.abs(fast - r2) <= distances.SURE * r2)
        d2 = distances.refine(
            fast,
            unsure,
            lambda k: distances.sq_dist_exact(center[k // num_q, :2], pts[k % num_q]),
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
    origin, yaw0 = av_pose(traj, sdc, t)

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
    score = jnp.where(cand, dist, distances.BIG)
    n_obj = score.shape[0]
    num_a = config.num_agents
    if n_obj < num_a:
        score = jnp.concatenate([score, jnp.full((num_a - n_obj,), distances.BIG)])
    _, sel = jax.lax.top_k(-score, num_a)
    sel_ok = score[sel] < distances.BIG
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
    p_d2 = jnp.where(mp.valid, jnp.sum(m_xy**2, -1), distances.BIG)
    piece_d2 = p_d2.min(-1)
    piece_ok = (mp.cls >= 0) & (piece_d2 <= config.radius**2)
    _, msel = jax.lax.top_k(
        -jnp.where(piece_ok, piece_d2, distances.BIG), config.num_polylines
    )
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
