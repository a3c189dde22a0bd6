"""The corridor: the building block of every layout (host numpy).

A corridor is a reference curve (`RefLine`, integrated from a curvature
profile by `reference_line`) with forward lanes on its right and backward
lanes on its left, an optional median, bike lanes and a parking strip,
bounded by two road edges. `build_corridor` writes one into a
`NetworkBuilder`; `add_crosswalk` adds a crosswalk (and its pedestrian path)
across one.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from waymax_lite.synthetic.network import (
    BROKEN_WHITE,
    BROKEN_YELLOW,
    EDGE_MEDIAN,
    LANE_BIKE,
    LANE_DS,
    LANE_SURFACE,
    SOLID_DOUBLE_YELLOW,
    SOLID_WHITE,
    NetworkBuilder,
    PedPath,
)
from waymax_lite.synthetic.polylines import offset, resample

__all__ = [
    "Corridor",
    "CorridorSpec",
    "RefLine",
    "add_crosswalk",
    "build_corridor",
    "reference_line",
]


@dataclasses.dataclass(frozen=True)
class RefLine:
    """A dense reference curve of a corridor.

    Attributes:
      xy: `(N, 2)` vertices, `LANE_DS` apart along the arc.
      heading: `(N,)` headings at the vertices.
      s: `(N,)` arc length at the vertices, from 0.
    """

    xy: np.ndarray
    heading: np.ndarray
    s: np.ndarray


def reference_line(length: float, kappa_fn, h0=0.0, origin=(0.0, 0.0)) -> RefLine:
    """Integrates a curvature profile into a dense reference line.

    Args:
      length: arc length [m].
      kappa_fn: curvature [1/m] as a function of arc length `(N,) -> (N,)`.
      h0: heading at the start.
      origin: `(2,)` start point.

    Returns:
      The `RefLine` (headings by the trapezoid rule, points by the midpoint
      heading of each step).
    """
    n = max(int(np.ceil(length / LANE_DS)), 2)
    s = np.linspace(0.0, length, n + 1)
    k = kappa_fn(s)
    ds = np.diff(s)
    h = h0 + np.concatenate([[0.0], np.cumsum(0.5 * (k[1:] + k[:-1]) * ds)])
    x = origin[0] + np.concatenate(
        [[0.0], np.cumsum(np.cos(h[:-1] + 0.5 * np.diff(h)) * ds)]
    )
    y = origin[1] + np.concatenate(
        [[0.0], np.cumsum(np.sin(h[:-1] + 0.5 * np.diff(h)) * ds)]
    )
    return RefLine(np.stack([x, y], -1), h, s)


@dataclasses.dataclass(frozen=True)
class CorridorSpec:
    """The cross-section of a corridor.

    Attributes:
      n_fwd, n_bwd: lanes along (right side) and against (left side) the
        reference.
      lane_w: lane width [m].
      median_w: median width [m] (0: undivided, a centre line instead).
      bike: a bike lane on each side with lanes.
      parking: a parking strip on each side with lanes.
      speed: speed limit [m/s].
      kind: roadgraph lane type.
      drop_s: the outermost forward lane ends at this arc length (lane drop).
      taper: length [m] over which the right kerb narrows after `drop_s`.
    """

    n_fwd: int
    n_bwd: int
    lane_w: float
    median_w: float = 0.0
    bike: bool = False
    parking: bool = False
    speed: float = 13.0
    kind: int = LANE_SURFACE
    drop_s: float | None = None  # forward outermost lane ends here (lane drop)
    taper: float = 50.0


@dataclasses.dataclass(frozen=True)
class Corridor:
    """What `build_corridor` added.

    Attributes:
      fwd, bwd: forward / backward `Lane`s, innermost first.
      bikes: bike `Lane`s.
      w_r, w_l: distance [m] from the reference to the right / left kerb.
      park: `[(xy (M, 2), yaw (M,))]` parking-strip centre lines.
      right_edge: `(N, 2)` right kerb along the reference.
      left_edge: `(N, 2)` left kerb against the reference.
    """

    fwd: list
    bwd: list
    bikes: list
    w_r: float
    w_l: float
    park: list
    right_edge: np.ndarray
    left_edge: np.ndarray


def _sides(spec: CorridorSpec):
    """Offsets (left positive) of the lane centres and boundaries on each side."""
    half_m = spec.median_w / 2
    w = spec.lane_w
    bike_w = 1.6 if spec.bike else 0.0
    park_w = 2.5 if spec.parking else 0.0
    shoulder = 0.4
    return half_m, w, bike_w, park_w, shoulder


def build_corridor(
    b: NetworkBuilder,
    line: RefLine,
    spec: CorridorSpec,
    *,
    s_lo=0.0,
    s_hi=None,
    edges=True,
    arm=-1,
    outward_priority=2,
) -> Corridor:
    """Adds a corridor along `line`; its lanes span arc lengths `[s_lo, s_hi]`.

    Args:
      b: the builder written to (lanes, lines, edges, sidewalks).
      line: the reference curve.
      spec: the cross-section.
      s_lo, s_hi: the lanes' arc-length range (`s_hi` None: to the end).
      edges: add the two kerbs as road edges (junction arms join theirs with
        corner fillets instead).
      arm: junction arm index given to the lanes (-1: none).
      outward_priority: right-of-way priority of the forward lanes.

    Returns:
      The `Corridor`: lanes, kerb offsets and kerb polylines (full length,
      independent of the lane range).
    """
    ref, h, s = line.xy, line.heading, line.s
    s_hi = s[-1] if s_hi is None else s_hi
    half_m, w, bike_w, park_w, sh = _sides(spec)
    sel = (s >= s_lo - 1e-6) & (s <= s_hi + 1e-6)
    R, H, S = ref[sel], h[sel], s[sel]
    fwd, bwd = [], []
    undivided = spec.median_w <= 0.0
    # Forward lanes (right side, along the reference).
    n_f = spec.n_fwd
    drop_mask = None
    if spec.drop_s is not None:
        drop_mask = S <= spec.drop_s
    for k in range(n_f):
        off = -(half_m + (k + 0.5) * w)
        xy = offset(R, H, off)
        dead = False
        if drop_mask is not None and k == n_f - 1:
            xy = xy[drop_mask]
            dead = True
        ln = b.lane(
            xy,
            width=w,
            speed_limit=spec.speed,
            kind=spec.kind,
            dead_end=dead,
            arm=arm,
            incoming=False,
            priority=outward_priority,
        )
        fwd.append(ln)
    for k in range(spec.n_bwd):
        off = half_m + (k + 0.5) * w
        xy = offset(R, H, off)[::-1]
        ln = b.lane(
            xy, width=w, speed_limit=spec.speed, kind=spec.kind, arm=arm, incoming=True
        )
        bwd.append(ln)
    for group in (fwd, bwd):
        for a, c in zip(group[:-1], group[1:], strict=False):
            a.right, c.left = c.id, a.id
    # Road lines.
    for k in range(1, n_f):
        xy = offset(R, H, -(half_m + k * w))
        if drop_mask is not None and k == n_f - 1:
            xy = xy[drop_mask]
        b.line(xy, BROKEN_WHITE)
    for k in range(1, spec.n_bwd):
        b.line(offset(R, H, half_m + k * w)[::-1], BROKEN_WHITE)
    if undivided and spec.n_fwd and spec.n_bwd:
        kind = (
            SOLID_DOUBLE_YELLOW
            if (spec.n_fwd + spec.n_bwd > 2 or b.rng.random() < 0.6)
            else BROKEN_YELLOW
        )
        b.line(R, kind)
    # Outer widths (to the kerb) on each side, possibly tapering for a lane drop.
    w_r = half_m + n_f * w + bike_w + park_w + sh
    w_l = half_m + spec.n_bwd * w + bike_w + park_w + sh
    w_r_s = np.full(len(S), w_r)
    if spec.drop_s is not None:
        t = np.clip((S - spec.drop_s) / spec.taper, 0.0, 1.0)
        w_r_s = w_r - w * (3 * t**2 - 2 * t**3)
    if spec.n_fwd and (bike_w or park_w):
        b.line(offset(R, H, -(half_m + n_f * w)), SOLID_WHITE)
    if spec.n_bwd and (bike_w or park_w):
        b.line(offset(R, H, half_m + spec.n_bwd * w)[::-1], SOLID_WHITE)
    # Bike lanes and parking spots.
    bikes = []
    if spec.bike:
        if spec.n_fwd:
            bikes.append(
                b.lane(
                    offset(R, H, -(half_m + n_f * w + bike_w / 2)),
                    width=bike_w,
                    speed_limit=6.0,
                    kind=LANE_BIKE,
                    arm=arm,
                )
            )
        if spec.n_bwd:
            bikes.append(
                b.lane(
                    offset(R, H, half_m + spec.n_bwd * w + bike_w / 2)[::-1],
                    width=bike_w,
                    speed_limit=6.0,
                    kind=LANE_BIKE,
                    arm=arm,
                    incoming=True,
                )
            )
    park_lines = []
    if spec.parking:
        if spec.n_fwd:
            park_lines.append((offset(R, H, -(w_r - sh - park_w / 2)), H))
        if spec.n_bwd:
            park_lines.append(
                (offset(R, H, w_l - sh - park_w / 2)[::-1], H[::-1] + np.pi)
            )
    # Full-length edges (independent of the lane range).
    right_edge = offset(
        ref, h, -np.interp(s, S, w_r_s) if spec.drop_s is not None else -w_r
    )
    left_edge = offset(ref, h, w_l)[::-1]
    if edges:
        b.edge(right_edge)
        b.edge(left_edge)
    if not undivided:
        b.edge(offset(ref, h, -half_m)[::-1], EDGE_MEDIAN)
        b.edge(offset(ref, h, half_m), EDGE_MEDIAN)
    # Sidewalks just outside the kerbs.
    b.net.sidewalks.append(offset(ref, h, -(w_r + 2.0)))
    b.net.sidewalks.append(offset(ref, h, w_l + 2.0)[::-1])
    return Corridor(fwd, bwd, bikes, w_r, w_l, park_lines, right_edge, left_edge)


def add_crosswalk(b: NetworkBuilder, line: RefLine, s_c, w_r, w_l, depth=3.5, ped=True):
    """Adds a crosswalk across a corridor at arc length `s_c` (kerb to kerb).

    Args:
      b: the builder written to.
      line: the corridor's reference curve.
      s_c: arc length of the crossing's centre.
      w_r, w_l: distances [m] from the reference to the right / left kerb.
      depth: width [m] of the crosswalk along the road.
      ped: also add the pedestrian path across it (2 m beyond each kerb).
    """
    ref, h, s = line.xy, line.heading, line.s
    i = int(np.clip(np.searchsorted(s, s_c), 0, len(s) - 1))
    c, hh = ref[i], h[i]
    t = np.array([np.cos(hh), np.sin(hh)])
    n = np.array([-np.sin(hh), np.cos(hh)])
    p = [
        c - w_r * n - depth / 2 * t,
        c - w_r * n + depth / 2 * t,
        c + w_l * n + depth / 2 * t,
        c + w_l * n - depth / 2 * t,
    ]
    poly = np.array(p + [p[0]])
    b.net.crosswalks.append(poly)
    if ped:
        walk = np.array([c - (w_r + 2.0) * n, c + (w_l + 2.0) * n])
        zone = (c + (w_l - w_r) / 2 * n, n, (w_r + w_l) / 2, depth / 2 + 0.5)
        b.net.ped_paths.append(PedPath(resample(walk, 0.25), 1.2, zone))
