"""Reference lines (the decoder's lateral queries, the paper's L_g), host side.

Built once per scenario with numpy (why: docs/architecture.md):
1. If the state has valid `sdc_paths` (WOMD v1.3.1), those are the candidates.
2. Otherwise a lane graph is built from lane-centre samples (types 1, 2, and 3 if
   `include_bike_lanes`), grouped into lanes by contiguous equal id; lane j
   succeeds lane i when j's first point lies within `lane_connect_tol` of i's last
   point and the heading change is below `lane_connect_heading` (a lane without
   successor may bridge a gap of up to `lane_bridge_tol` to a lane ahead). Start
   lanes are those within `lane_start_radius` of the AV at the current step with
   a heading difference below `lane_start_heading` (minus lanes that succeed
   another start lane); a depth-first search follows successors until `ref_build_length`
   metres ahead of the AV. Paths shorter than `ref_min_length` are dropped unless
   no path is that long.
3. The candidate the logged AV future follows best (smallest mean distance) is
   marked on-route; lines are sorted on-route first, then by that distance, and
   resampled at 1 m into a fixed `(stored_ref_lines, stored_ref_points)` `Paths`,
   starting `ref_back_margin` behind the AV.
A scene with no candidate gives an all-invalid `Paths`; the model then plans with
its fallback head. `features.build_features` crops and resamples these per step.
"""

from __future__ import annotations

import dataclasses

import jax
import numpy as np

from carplan_jax.config import FeatureConfig
from waymax_lite import datatypes

_MAX_PATHS = 64
_MAX_DEPTH = 40


def _wrap(a):
    return (a + np.pi) % (2 * np.pi) - np.pi


def _norm(v: np.ndarray) -> np.ndarray:
    """`(...)` Euclidean length of `(..., 2)` vectors.

    Bit for bit `np.linalg.norm(v, axis=-1)` (the same squares, summed in the
    same order, then `sqrt`), without its slow reduction over a size-2 axis.
    """
    x, y = v[..., 0], v[..., 1]
    return np.sqrt(x * x + y * y)


def _dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """`(...)` dot products of `(..., 2)` vectors, bit for bit `np.sum(a * b, -1)`."""
    return a[..., 0] * b[..., 0] + a[..., 1] * b[..., 1]


def _arc(xy: np.ndarray) -> np.ndarray:
    seg = _norm(np.diff(xy, axis=0))
    return np.concatenate([[0.0], np.cumsum(seg)])


def _project(xy: np.ndarray, p: np.ndarray) -> tuple[float, float, float]:
    """(distance, arc length, segment heading) of point p's projection on xy."""
    if len(xy) == 1:
        return float(_norm(xy[0] - p)), 0.0, 0.0
    a, b = xy[:-1], xy[1:]
    ab = b - a
    ll = np.maximum(_dot(ab, ab), 1e-12)
    u = np.clip(_dot(p - a, ab) / ll, 0.0, 1.0)
    proj = a + u[:, None] * ab
    d = _norm(proj - p)
    i = int(np.argmin(d))
    arc = _arc(xy)
    head = float(np.arctan2(ab[i, 1], ab[i, 0]))
    return float(d[i]), float(arc[i] + u[i] * np.sqrt(ll[i])), head


@dataclasses.dataclass(frozen=True)
class _LaneSet:
    """Lane-centre polylines, concatenated (lane l = `first[l]` .. + `count[l]`).

    Attributes:
      xy: `(N, 2)` float64 points of all lanes, lane after lane.
      first: `(L,)` index of each lane's first point.
      count: `(L,)` points per lane (>= 2).
      arc: `(N,)` arc length of each point along its own lane.
    """

    xy: np.ndarray
    first: np.ndarray
    count: np.ndarray
    arc: np.ndarray

    def __len__(self) -> int:
        return len(self.count)

    def points(self, lane: int) -> np.ndarray:
        """`(count, 2)` points of one lane."""
        return self.xy[self.first[lane] : self.first[lane] + self.count[lane]]

    def lane_arc(self, lane: int) -> np.ndarray:
        """`(count,)` arc length along one lane."""
        return self.arc[self.first[lane] : self.first[lane] + self.count[lane]]

    @property
    def last(self) -> np.ndarray:
        """`(L,)` index of each lane's last point."""
        return self.first + self.count - 1

    @property
    def length(self) -> np.ndarray:
        """`(L,)` total arc length."""
        return self.arc[self.last]


def _runs_arc(seg: np.ndarray, first: np.ndarray, count: np.ndarray) -> np.ndarray:
    """`(N,)` per-run cumulative sums of `seg` (`seg[k]` joins points k, k+1).

    Summed sequentially within each run, as `np.cumsum` of that run alone does
    (a global cumsum minus offsets would round differently).
    """
    n = int(count.sum())
    run = np.repeat(np.arange(len(count)), count)
    pos = np.arange(n) - first[run]
    padded = np.zeros((len(count), int(count.max())))
    inner = pos > 0
    padded[run[inner], pos[inner]] = seg[np.flatnonzero(inner) - 1]
    return np.cumsum(padded, 1)[run, pos]


def _lanes(rg, include_bike: bool) -> _LaneSet | None:
    """Runs of contiguous equal-id lane-centre samples longer than 0.5 m."""
    lane_types = (1, 2, 3) if include_bike else (1, 2)
    ok = rg["valid"] & np.isin(rg["types"], lane_types)
    idx = np.flatnonzero(ok)
    if idx.size == 0:
        return None
    ids = rg["ids"][idx]
    # Break runs where the id changes or the index is not contiguous.
    brk = np.flatnonzero((np.diff(ids) != 0) | (np.diff(idx) != 1)) + 1
    first = np.concatenate([[0], brk])
    count = np.diff(np.concatenate([first, [idx.size]]))
    xy = np.stack([rg["x"][idx], rg["y"][idx]], -1).astype(np.float64)
    seg = _norm(np.diff(xy, axis=0))
    arc = _runs_arc(seg, first, count)
    keep = (count >= 2) & (arc[first + count - 1] > 0.5)
    if not keep.any():
        return None
    keep_pt = np.repeat(keep, count)
    count = count[keep]
    return _LaneSet(
        xy=xy[keep_pt],
        first=np.concatenate([[0], np.cumsum(count)[:-1]]),
        count=count,
        arc=arc[keep_pt],
    )


@dataclasses.dataclass(frozen=True)
class _Successors:
    """Successor lists of all lanes: lane i -> `col[ptr[i]:ptr[i + 1]]`."""

    ptr: np.ndarray
    col: np.ndarray

    def __getitem__(self, lane: int) -> np.ndarray:
        """`(n,)` ascending successor lanes of `lane`."""
        return self.col[self.ptr[lane] : self.ptr[lane + 1]]


def _successors(
    lanes: _LaneSet, tol: float, max_turn: float, bridge_tol: float
) -> _Successors:
    """Successor lanes of every lane (ascending indices), see the module doc."""
    xy, first_i, last_i = lanes.xy, lanes.first, lanes.last
    first, last = xy[first_i], xy[last_i]
    d_start = xy[first_i + 1] - first
    d_end = last - xy[last_i - 1]
    h_start = np.arctan2(d_start[:, 1], d_start[:, 0])
    h_end = np.arctan2(d_end[:, 1], d_end[:, 0])
    gap_x = last[:, 0, None] - first[None, :, 0]
    gap_y = last[:, 1, None] - first[None, :, 1]
    dist = np.sqrt(gap_x * gap_x + gap_y * gap_y)  # = _norm
    # Only lane pairs within reach can connect: the rest of the (L, L) grid is
    # never needed.
    near = dist < max(tol, bridge_tol)
    np.fill_diagonal(near, False)
    row, col = np.nonzero(near)
    dist = dist[row, col]
    turn_ok = np.abs(_wrap(h_start[col] - h_end[row])) < max_turn
    conn = (dist < tol) & turn_ok
    # Dead ends may bridge a gap (WOMD lanes are often cut near crosswalks) to a
    # lane starting ahead within `bridge_tol` with a compatible heading.
    has_conn = np.zeros(len(lanes), bool)
    has_conn[row[conn]] = True
    dead = ~has_conn[row]
    if dead.any():
        end_dir = np.stack([np.cos(h_end), np.sin(h_end)], -1)
        gap = first[col[dead]] - last[row[dead]]
        ahead = np.einsum("kd,kd->k", gap, end_dir[row[dead]]) > 0
        conn[dead] = (dist[dead] < bridge_tol) & turn_ok[dead] & ahead
    row, col = row[conn], col[conn]
    return _Successors(np.searchsorted(row, np.arange(len(lanes) + 1)), col)


def _project_lanes(
    lanes: _LaneSet, p: np.ndarray, reach: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """`_project` of point `p` on every lane within `reach` of it.

    Returns:
      `(L,)` distance, arc length and segment heading of each lane's projection;
      `inf`, 0, 0 for lanes further than `reach`.
    """
    xy = lanes.xy
    num_lanes = len(lanes)
    # Segment k joins points k and k + 1 (the one after a lane's last point
    # joins two lanes: never used). A segment is further than `reach` from p
    # when its start is further than `reach` plus its length (Chebyshev bounds
    # the Euclidean distance from below); only the others are projected on.
    ab_all = xy[1:] - xy[:-1]
    off = np.abs(xy[:-1] - p).max(-1) - np.abs(ab_all).sum(-1)
    own = np.ones(len(xy) - 1, bool)
    own[lanes.last[:-1]] = False
    k = np.flatnonzero(own & (off <= reach + 1.0))
    lane_of = np.repeat(np.arange(num_lanes), lanes.count)[k]
    a, ab = xy[k], ab_all[k]
    ll = np.maximum(_dot(ab, ab), 1e-12)
    u = np.clip(_dot(p - a, ab) / ll, 0.0, 1.0)
    proj = a + u[:, None] * ab
    d = _norm(proj - p)
    best = np.full(num_lanes, np.inf)
    np.minimum.at(best, lane_of, d)
    # Each lane's first nearest segment (as np.argmin picks).
    hits = np.flatnonzero(d == best[lane_of])
    lanes_hit, at = np.unique(lane_of[hits], return_index=True)
    i = hits[at]
    dist = np.full(num_lanes, np.inf)
    s_av = np.zeros(num_lanes)
    head = np.zeros(num_lanes)
    dist[lanes_hit] = d[i]
    head[lanes_hit] = np.arctan2(ab[i, 1], ab[i, 0])
    s_av[lanes_hit] = lanes.arc[k[i]] + u[i] * np.sqrt(ll[i])
    return dist, s_av, head


def _lane_graph_paths(
    rg, av_xy: np.ndarray, av_yaw: float, cfg: FeatureConfig
) -> list[np.ndarray]:
    lanes = _lanes(rg, cfg.include_bike_lanes)
    if lanes is None:
        return []
    succ = _successors(
        lanes, cfg.lane_connect_tol, cfg.lane_connect_heading, cfg.lane_bridge_tol
    )
    reach = 2 * cfg.lane_start_radius
    dist, s_av_all, head_all = _project_lanes(lanes, av_xy, reach)
    heading_ok = np.abs(_wrap(head_all - av_yaw)) < cfg.lane_start_heading
    starts = []
    for radius in (cfg.lane_start_radius, 2 * cfg.lane_start_radius):
        starts = [int(i) for i in np.flatnonzero((dist <= radius) & heading_ok)]
        if starts:
            break
    start_set = set(starts)
    succeeds_a_start = {int(j) for i in start_set for j in succ[i] if j != i}
    starts = [i for i in starts if i not in succeeds_a_start] or starts
    lane_length = lanes.length
    paths: list[np.ndarray] = []
    for i in starts:
        s_av = float(s_av_all[i])
        first = lanes.points(i)
        arc = lanes.lane_arc(i)
        keep = arc >= s_av - cfg.ref_back_margin
        head = first[keep]
        ahead0 = arc[-1] - s_av
        stack = [(i, [head], ahead0, 0)]
        while stack and len(paths) < _MAX_PATHS:
            lane, pieces, ahead, depth = stack.pop()
            nxt = succ[lane] if ahead < cfg.ref_build_length else ()
            if len(nxt) == 0 or depth >= _MAX_DEPTH:
                paths.append(np.concatenate(pieces, 0))
                continue
            for j in nxt:
                pts = lanes.points(j)
                stack.append((j, pieces + [pts[1:]], ahead + lane_length[j], depth + 1))
    # Keep paths long enough ahead of the AV (unless none is).
    ahead_len = [
        (_arc(p)[-1] - min(cfg.ref_back_margin, _project(p, av_xy)[1])) for p in paths
    ]
    long_enough = [
        p for p, a in zip(paths, ahead_len, strict=True) if a >= cfg.ref_min_length
    ]
    return long_enough or paths


def _resample(xy: np.ndarray, spacing: float, num: int) -> np.ndarray:
    arc = _arc(xy)
    s = np.arange(num) * spacing
    s = s[s <= arc[-1] + 1e-6]
    keep = np.concatenate([[True], np.diff(arc) > 1e-9])
    x = np.interp(s, arc[keep], xy[keep, 0])
    y = np.interp(s, arc[keep], xy[keep, 1])
    return np.stack([x, y], -1)


def _follow_error(xy: np.ndarray, future: np.ndarray) -> float:
    if len(future) == 0:
        return 0.0
    # sqrt is monotonic: the sqrt of the nearest squared distance is the
    # nearest distance, bit for bit.
    dx = future[:, None, 0] - xy[None, :, 0]
    dy = future[:, None, 1] - xy[None, :, 1]
    d = np.sqrt((dx * dx + dy * dy).min(-1))
    return float(d.mean())


def build_reference_lines(
    state: datatypes.SimulatorState, config: FeatureConfig
) -> datatypes.Paths:
    """Reference lines of one unbatched state (host side, numpy; not jittable).

    Args:
      state: an unbatched `SimulatorState` (its current step is the start).
      config: feature caps and lane-graph parameters.

    Returns:
      `Paths` of shape `(stored_ref_lines, stored_ref_points)`, global frame,
      1 m spacing; `on_route` marks the line the logged AV future follows best;
      all invalid when the scene has none.
    """
    st = jax.tree.map(np.asarray, state)
    t = int(st.timestep)
    sdc = int(np.argmax(st.object_metadata.is_sdc))
    log = st.log_trajectory
    av_xy = np.array([log.x[sdc, t], log.y[sdc, t]], np.float64)
    av_yaw = float(log.yaw[sdc, t])
    fut_ok = log.valid[sdc, t + 1 :]
    future = np.stack([log.x[sdc, t + 1 :], log.y[sdc, t + 1 :]], -1)[fut_ok]

    candidates: list[np.ndarray] = []
    flagged: list[bool] = []
    paths = st.sdc_paths
    if paths.valid.any():
        for p in range(paths.valid.shape[0]):
            ok = paths.valid[p]
            if ok.sum() >= 2:
                xy = np.stack([paths.x[p][ok], paths.y[p][ok]], -1).astype(np.float64)
                _, s_av, _ = _project(xy, av_xy)
                arc = _arc(xy)
                candidates.append(xy[arc >= s_av - config.ref_back_margin])
                flagged.append(bool(paths.on_route[p, 0]))
    else:
        rg = {
            "x": st.roadgraph_points.x,
            "y": st.roadgraph_points.y,
            "types": st.roadgraph_points.types,
            "ids": st.roadgraph_points.ids,
            "valid": st.roadgraph_points.valid,
        }
        candidates = _lane_graph_paths(rg, av_xy, av_yaw, config)
        flagged = [False] * len(candidates)

    num_l, num_q = config.stored_ref_lines, config.stored_ref_points
    out = {
        "x": np.full((num_l, num_q), -1.0, np.float32),
        "y": np.full((num_l, num_q), -1.0, np.float32),
        "z": np.full((num_l, num_q), -1.0, np.float32),
        "ids": np.full((num_l, num_q), -1, np.int32),
        "valid": np.zeros((num_l, num_q), bool),
        "arc_length": np.full((num_l, num_q), -1.0, np.float32),
        "on_route": np.zeros((num_l, 1), bool),
    }
    lines = [_resample(c, 1.0, num_q) for c in candidates if len(c) >= 2]
    lines = [ln for ln in lines if len(ln) >= 2]
    if lines:
        err = np.array([_follow_error(ln, future) for ln in lines])
        flagged = np.array(flagged[: len(lines)])
        on_route = flagged if flagged.any() else np.arange(len(lines)) == np.argmin(err)
        order = np.lexsort((err, ~on_route))[:num_l]
        for row, i in enumerate(order):
            ln = lines[i]
            n = len(ln)
            out["x"][row, :n] = ln[:, 0]
            out["y"][row, :n] = ln[:, 1]
            out["z"][row, :n] = 0.0
            out["valid"][row, :n] = True
            out["arc_length"][row, :n] = np.arange(n, dtype=np.float32)
            out["on_route"][row, 0] = bool(on_route[i])
    return datatypes.Paths(**{k: np.asarray(v) for k, v in out.items()})
