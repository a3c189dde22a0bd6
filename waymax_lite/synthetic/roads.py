"""Road-network templates -> lanes, lane graph and roadgraph features (host numpy).

Every layout is built from the same pieces:

* a *corridor*: a reference curve (integrated from a curvature profile) with
  forward lanes on its right and backward lanes on its left, optional median,
  bike lanes and a parking strip, bounded by two road edges;
* a *junction*: arms (corridors pointing away from a centre) joined at their
  kerbs by corner fillets, with connector lanes for every allowed movement.

Road edges are oriented so that the drivable area is on their LEFT (the
waymax offroad convention). Lanes are dense polylines (`LANE_DS` spacing) that
the traffic simulator follows; the roadgraph is resampled at ~1 m later.
"""

from __future__ import annotations

import dataclasses

import numpy as np
from scipy.spatial import cKDTree

LANE_DS = 0.5  # [m] spacing of the dense lane polylines used by the simulator

# WOMD roadgraph type ids (waymax_lite.datatypes.MapElementIds).
LANE_FREEWAY, LANE_SURFACE, LANE_BIKE = 1, 2, 3
BROKEN_WHITE, SOLID_WHITE, BROKEN_YELLOW = 6, 7, 9
SOLID_DOUBLE_YELLOW = 12
EDGE_BOUNDARY, EDGE_MEDIAN = 15, 16
STOP_SIGN, CROSSWALK, SPEED_BUMP = 17, 18, 19


# ----------------------------------------------------------------------------
# Polyline helpers


def resample(xy: np.ndarray, ds: float) -> np.ndarray:
    """Resamples a `(M, 2)` polyline at (about) `ds`, keeping both ends."""
    xy = np.asarray(xy, np.float64)
    seg = np.linalg.norm(np.diff(xy, axis=0), axis=1)
    keep = np.concatenate([[True], seg > 1e-9])
    xy = xy[keep]
    cum = np.concatenate([[0.0], np.cumsum(seg[seg > 1e-9])])
    length = cum[-1]
    n = max(int(np.ceil(length / ds - 1e-6)), 1)
    s = np.linspace(0.0, length, n + 1)
    return np.stack([np.interp(s, cum, xy[:, 0]), np.interp(s, cum, xy[:, 1])], -1)


def headings(xy: np.ndarray) -> np.ndarray:
    """Tangent heading at each vertex of a `(M, 2)` polyline."""
    d = np.diff(xy, axis=0)
    h = np.arctan2(d[:, 1], d[:, 0])
    return np.concatenate([h, h[-1:]])


def arclength(xy: np.ndarray) -> np.ndarray:
    seg = np.linalg.norm(np.diff(xy, axis=0), axis=1)
    return np.concatenate([[0.0], np.cumsum(seg)])


def wrap(a):
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


def curvature(xy: np.ndarray) -> np.ndarray:
    """Unsigned-direction signed curvature at each vertex."""
    h = headings(xy)
    s = arclength(xy)
    dh = wrap(np.diff(h))
    ds = np.maximum(np.diff(s), 1e-6)
    k = dh / ds
    return np.concatenate([k, k[-1:]])


def offset(xy: np.ndarray, h: np.ndarray, d) -> np.ndarray:
    """Offsets a polyline by `d` (scalar or per vertex) to its left."""
    n = np.stack([-np.sin(h), np.cos(h)], -1)
    return xy + np.asarray(d, np.float64)[..., None] * n


def bezier(p0, h0, p1, h1, k0, k1, n=64) -> np.ndarray:
    """Cubic Bezier from `p0` heading `h0` to `p1` heading `h1`."""
    p0, p1 = np.asarray(p0, float), np.asarray(p1, float)
    c0 = p0 + k0 * np.array([np.cos(h0), np.sin(h0)])
    c1 = p1 - k1 * np.array([np.cos(h1), np.sin(h1)])
    t = np.linspace(0, 1, n)[:, None]
    return (
        (1 - t) ** 3 * p0
        + 3 * (1 - t) ** 2 * t * c0
        + 3 * (1 - t) * t**2 * c1
        + t**3 * p1
    )


def turn_connector(p0, h0, p1, h1, radius):
    """Line - circular arc - line from `p0` (heading h0) to `p1` (heading h1).

    The arc radius is `radius`, reduced when the two straight legs are too short.
    Returns None when the headings are (anti-)parallel.
    """
    u0 = np.array([np.cos(h0), np.sin(h0)])
    u1 = np.array([np.cos(h1), np.sin(h1)])
    x = _line_intersection(np.asarray(p0, float), u0, np.asarray(p1, float), u1)
    if x is None:
        return None
    a = np.dot(x - p0, u0)
    b = np.dot(p1 - x, u1)
    if a <= 0 or b <= 0:
        return None
    delta = float(wrap(h1 - h0))
    tan = np.tan(abs(delta) / 2)
    r = min(radius, a / tan, b / tan)
    t = r * tan
    q0 = x - t * u0
    sgn = np.sign(delta)
    c = q0 + sgn * r * np.array([-u0[1], u0[0]])
    a0 = np.arctan2(q0[1] - c[1], q0[0] - c[0])
    n_arc = max(int(abs(delta) * r / 0.25), 4)
    ang = a0 + np.linspace(0, delta, n_arc)
    arc = c + r * np.stack([np.cos(ang), np.sin(ang)], -1)
    return np.concatenate(
        [np.asarray(p0, float)[None], arc, np.asarray(p1, float)[None]]
    )


def uturn_connector(p0, h0, p1, radius=5.0, straight=4.0):
    """A U-turn "bulb": straight, right arc, left arc, right arc, straight back.

    Starts at `p0` heading `h0` and ends at `p1` heading `h0 + pi`, where `p1`
    lies `sep` metres to the left of `p0`. Arcs of `radius` (curvature 1/radius).
    """
    p0, p1 = np.asarray(p0, float), np.asarray(p1, float)
    u = np.array([np.cos(h0), np.sin(h0)])
    n = np.array([-u[1], u[0]])
    sep = float(np.dot(p1 - p0, n))
    c = (sep / (2 * radius) + 1) / 2
    if not (0.0 < c < 1.0):
        return None
    beta = float(np.arccos(c))
    pts = [np.zeros(2), np.array([straight, 0.0])]
    pos, head = np.array([straight, 0.0]), 0.0
    for sgn, ang in ((-1, beta), (1, np.pi + 2 * beta), (-1, beta)):
        m = max(int(ang * radius / 0.25), 4)
        for t in np.linspace(ang / m, ang, m):
            hh = head + sgn * t
            cen = pos + sgn * radius * np.array([-np.sin(head), np.cos(head)])
            pts.append(cen + sgn * radius * np.array([np.sin(hh), -np.cos(hh)]))
        pos, head = pts[-1], head + sgn * ang
    local = np.array(pts)
    local = np.concatenate([local, [[0.0, sep]]])
    return p0 + local[:, :1] * u + local[:, 1:] * n


def _line_intersection(p, u, q, v):
    """Intersection of lines p + a u and q + b v (None when parallel)."""
    m = np.array([[u[0], -v[0]], [u[1], -v[1]]])
    if abs(np.linalg.det(m)) < 1e-6:
        return None
    a, _ = np.linalg.solve(m, q - p)
    return p + a * u


def reference_line(length: float, kappa_fn, h0=0.0, origin=(0.0, 0.0)):
    """Integrates a curvature profile `kappa_fn(s)` into a dense reference line."""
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
    return np.stack([x, y], -1), h, s


# ----------------------------------------------------------------------------
# Network containers


@dataclasses.dataclass
class Lane:
    """One lane centre with its lane-graph links (ids are roadgraph ids)."""

    id: int
    xy: np.ndarray  # (M, 2)
    width: float
    speed_limit: float  # [m/s]
    kind: int  # roadgraph type 1/2/3
    successors: list = dataclasses.field(default_factory=list)
    predecessors: list = dataclasses.field(default_factory=list)
    left: int = -1  # same-direction neighbour usable for lane changes
    right: int = -1
    junction: bool = False
    priority: int = 2  # higher has the right of way at conflicts
    control: str = ""  # at the lane end: "light", "stop" or ""
    light: int = -1  # index into RoadNetwork.lights
    movement: str = "straight"
    dead_end: bool = False  # ends inside the map (lane drop): must change lanes
    arm: int = -1
    incoming: bool = False

    def __post_init__(self):
        self.heading = headings(self.xy)
        self.s = arclength(self.xy)
        self.length = float(self.s[-1])


@dataclasses.dataclass
class PedPath:
    """A walking path; `zone` = the crossing rectangle (centre, axis, half sizes)."""

    xy: np.ndarray
    start_s: float  # where the pedestrian waits at the kerb before crossing
    zone: (
        tuple | None
    )  # (centre (2,), unit axis along the walk (2,), half_len, half_wid)


@dataclasses.dataclass
class RoadNetwork:
    layout: str
    lanes: list
    lines: list  # [(xy, type)]
    edges: list  # [(xy, type)] drivable side on the left
    crosswalks: list  # [(5, 2) closed polygons]
    stop_signs: list  # [(xy (2,), lane_id)]
    speed_bumps: list  # [(5, 2) closed polygons]
    lights: list  # [dict(lane=id, xy=(2,), group=int)]
    signal: dict | None  # dict(groups, green, yellow, all_red, offset)
    parking: list  # [(xy (2,), yaw)]
    ped_paths: list  # [PedPath]
    sidewalks: list  # [(M, 2)] walkable polylines along the road
    params: dict
    conflicts: dict = dataclasses.field(default_factory=dict)

    def lane(self, lane_id: int) -> Lane:
        return self._by_id[lane_id]

    def finalize(self):
        self._by_id = {ln.id: ln for ln in self.lanes}
        for ln in self.lanes:
            ln.predecessors = []
        for ln in self.lanes:
            for s in ln.successors:
                self._by_id[s].predecessors.append(ln.id)
        self.conflicts = _find_conflicts(self)
        return self


def _find_conflicts(net: RoadNetwork, thresh: float = 2.9) -> dict:
    """Pairs of junction lanes whose centres come within `thresh` metres.

    Returns `{lane_id: [(other_id, s_self, s_other), ...]}` with the first close
    approach; diverging pairs (same predecessor) and successive lanes are skipped.
    """
    jl = [ln for ln in net.lanes if ln.junction]
    out = {ln.id: [] for ln in jl}
    trees = {ln.id: cKDTree(ln.xy[::2]) for ln in jl}
    for a_i, a in enumerate(jl):
        pa = a.xy[::2]
        for b in jl[a_i + 1 :]:
            if set(a.predecessors) & set(b.predecessors):
                continue
            if b.id in a.successors or a.id in b.successors:
                continue
            pb = b.xy[::2]
            if (pa.min(0) - thresh > pb.max(0)).any() or (
                pb.min(0) - thresh > pa.max(0)
            ).any():
                continue
            dmin, _ = trees[b.id].query(pa, distance_upper_bound=thresh)
            hit = dmin < thresh
            if not hit.any():
                continue
            ia = int(np.argmax(hit))
            ib = int(np.argmax(np.linalg.norm(pb - pa[ia], axis=-1) < thresh))
            sa, sb = a.s[::2][ia], b.s[::2][ib]
            # for merges use the point where they become close on both.
            out[a.id].append((b.id, float(sa), float(sb)))
            out[b.id].append((a.id, float(sb), float(sa)))
    return out


class _Builder:
    def __init__(self, layout, rng):
        self.rng = rng
        self.next_id = 1
        self.net = RoadNetwork(layout, [], [], [], [], [], [], [], None, [], [], [], {})

    def new_id(self):
        self.next_id += 1
        return self.next_id - 1

    def lane(self, xy, **kw) -> Lane:
        ln = Lane(self.new_id(), resample(xy, LANE_DS), **kw)
        self.net.lanes.append(ln)
        return ln

    def line(self, xy, kind):
        if len(xy) >= 2 and arclength(xy)[-1] > 1.0:
            self.net.lines.append((np.asarray(xy), kind))

    def edge(self, xy, kind=EDGE_BOUNDARY):
        self.net.edges.append((np.asarray(xy), kind))


# ----------------------------------------------------------------------------
# Corridor


@dataclasses.dataclass
class CorridorSpec:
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


def _sides(spec: CorridorSpec):
    """Offsets (left positive) of the lane centres and boundaries on each side."""
    half_m = spec.median_w / 2
    w = spec.lane_w
    bike_w = 1.6 if spec.bike else 0.0
    park_w = 2.5 if spec.parking else 0.0
    shoulder = 0.4
    return half_m, w, bike_w, park_w, shoulder


def build_corridor(
    b: _Builder,
    ref,
    h,
    s,
    spec: CorridorSpec,
    s_lo=0.0,
    s_hi=None,
    edges=True,
    arm=-1,
    outward_priority=2,
):
    """Adds a corridor along reference `ref`; lanes span `[s_lo, s_hi]`.

    Returns dict with forward/backward lane lists (innermost first), the edge
    polylines (right edge forward, left edge backward) and half widths.
    """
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
    out = dict(fwd=fwd, bwd=bwd, bikes=bikes, w_r=w_r, w_l=w_l, park=park_lines)
    # Full-length edges (independent of the lane range).
    right_edge = offset(
        ref, h, -np.interp(s, S, w_r_s) if spec.drop_s is not None else -w_r
    )
    left_edge = offset(ref, h, w_l)[::-1]
    out["right_edge"], out["left_edge"] = right_edge, left_edge
    if edges:
        b.edge(right_edge)
        b.edge(left_edge)
    if not undivided:
        b.edge(offset(ref, h, -half_m)[::-1], EDGE_MEDIAN)
        b.edge(offset(ref, h, half_m), EDGE_MEDIAN)
    # Sidewalks just outside the kerbs.
    b.net.sidewalks.append(offset(ref, h, -(w_r + 2.0)))
    b.net.sidewalks.append(offset(ref, h, w_l + 2.0)[::-1])
    out["ref"], out["h"], out["s"] = ref, h, s
    return out


def _crosswalk(b: _Builder, ref, h, s, s_c, w_r, w_l, depth=3.5, ped=True):
    """A crosswalk across a corridor at arc length `s_c` (kerb to kerb)."""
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


# ----------------------------------------------------------------------------
# Layout: straight / curve / S-bend / merge


def _corridor_layout(rng, layout: str) -> RoadNetwork:
    b = _Builder(layout, rng)
    if layout == "merge":
        n_f = int(rng.choice([2, 3], p=[0.6, 0.4]))
        n_b = int(rng.choice([0, 1, 2], p=[0.3, 0.4, 0.3]))
    else:
        n_f = int(rng.choice([1, 2, 3, 4], p=[0.3, 0.35, 0.22, 0.13]))
        n_b = n_f if rng.random() < 0.75 else int(rng.integers(0, 4))
        n_b = max(0, min(4, n_b))
        if layout != "straight":
            n_f, n_b = min(n_f, 2), min(n_b, 2)
    lane_w = float(rng.uniform(3.2, 3.8))
    big = n_f + n_b >= 5
    divided = n_f >= 2 and n_b >= 1 and rng.random() < (0.7 if big else 0.35)
    median_w = float(rng.uniform(1.5, 6.0)) if divided else 0.0
    freeway = divided and n_f >= 3 and rng.random() < 0.6
    small = n_f + n_b <= 4 and not freeway and layout != "merge"
    spec = CorridorSpec(
        n_fwd=n_f,
        n_bwd=n_b,
        lane_w=lane_w,
        median_w=median_w,
        bike=small and rng.random() < 0.35,
        parking=small and rng.random() < 0.4,
        speed=float(rng.uniform(24.0, 30.0) if freeway else rng.uniform(10.0, 17.5)),
        kind=LANE_FREEWAY if freeway else LANE_SURFACE,
    )
    total_lanes = n_f + n_b
    length = float(rng.uniform(240, 320) * (1.0 if total_lanes <= 4 else 0.75))
    if freeway:
        length = float(rng.uniform(300, 360))
    if layout == "straight":
        kfn = lambda s: np.zeros_like(s)  # noqa: E731
    else:
        half = spec.median_w / 2 + max(n_f, n_b) * lane_w + 5.0
        r_min = max(35.0, 3.0 * half)
        r = float(rng.uniform(r_min, max(r_min + 1, 160.0)))
        sign = rng.choice([-1.0, 1.0])
        a0 = float(rng.uniform(40, 100))
        arc = float(rng.uniform(40, min(130, 0.45 * np.pi * r)))
        tr = 20.0
        if layout == "curve":
            knots = [(a0, a0 + tr, sign / r), (a0 + tr + arc, a0 + 2 * tr + arc, 0.0)]
        else:  # s-bend
            arc2 = float(rng.uniform(40, min(110, 0.4 * np.pi * r)))
            s1 = a0 + 2 * tr + arc
            knots = [
                (a0, a0 + tr, sign / r),
                (s1 - tr, s1 + tr, -sign / r),
                (s1 + tr + arc2, s1 + 2 * tr + arc2, 0.0),
            ]
            length = max(length, s1 + 2 * tr + arc2 + 60)

        def kfn(s, knots=knots):
            k = np.zeros_like(s)
            prev = 0.0
            for s0, s1, val in knots:
                t = np.clip((s - s0) / (s1 - s0), 0, 1)
                k = np.where(s >= s0, prev + (val - prev) * t, k)
                prev = val
            return k

    if layout == "merge":
        spec.drop_s = float(rng.uniform(0.45, 0.6) * length)
        spec.taper = float(rng.uniform(40, 70))
    h0 = float(rng.uniform(-np.pi, np.pi))
    ref, h, s = reference_line(length, kfn, h0=h0)
    ref = ref - ref[len(ref) // 2]
    c = build_corridor(b, ref, h, s, spec)
    if spec.parking:
        for xy, hh in c["park"]:
            pos = 5.0
            while pos < length - 5:
                pos += float(rng.uniform(6.5, 25.0))
                i = min(int(pos / LANE_DS), len(xy) - 1)
                b.net.parking.append((xy[i], float(hh[i])))
    if spec.kind == LANE_SURFACE and rng.random() < 0.45:
        s_c = float(rng.uniform(0.35, 0.7) * length)
        _crosswalk(b, ref, h, s, s_c, c["w_r"], c["w_l"])
    elif rng.random() < 0.3:
        # Jaywalking path (no crosswalk) across the road.
        s_c = float(rng.uniform(0.3, 0.7) * length)
        i = int(s_c / LANE_DS)
        n = np.array([-np.sin(h[i]), np.cos(h[i])])
        t = np.array([np.cos(h[i]), np.sin(h[i])])
        walk = np.array([ref[i] - (c["w_r"] + 2) * n, ref[i] + (c["w_l"] + 2) * n])
        zone = (
            ref[i] + (c["w_l"] - c["w_r"]) / 2 * n,
            n,
            (c["w_r"] + c["w_l"]) / 2,
            1.5,
        )
        if rng.random() < 0.5:
            walk = walk[::-1]
            zone = (zone[0], -n, zone[2], zone[3])
        del t
        b.net.ped_paths.append(PedPath(resample(walk, 0.25), 1.2, zone))
    if spec.kind == LANE_SURFACE and rng.random() < 0.12:
        s_b = float(rng.uniform(0.2, 0.8) * length)
        i = int(s_b / LANE_DS)
        n = np.array([-np.sin(h[i]), np.cos(h[i])])
        t = np.array([np.cos(h[i]), np.sin(h[i])])
        cc = ref[i]
        p = [
            cc - c["w_r"] * n - 0.6 * t,
            cc - c["w_r"] * n + 0.6 * t,
            cc + c["w_l"] * n + 0.6 * t,
            cc + c["w_l"] * n - 0.6 * t,
        ]
        b.net.speed_bumps.append(np.array(p + [p[0]]))
    b.net.params = dict(
        n_fwd=n_f,
        n_bwd=n_b,
        lane_w=lane_w,
        median_w=median_w,
        speed=spec.speed,
        length=length,
    )
    return b.net.finalize()


# ----------------------------------------------------------------------------
# Junctions: four-way (lights), T (stop signs), roundabout


def _movement(h_in, h_out):
    d = wrap(h_out - h_in)
    if abs(d) < np.deg2rad(35):
        return "straight"
    if abs(d) > np.deg2rad(150):
        return "uturn"
    return "left" if d > 0 else "right"


def _junction_layout(rng, layout: str) -> RoadNetwork:
    b = _Builder(layout, rng)
    lane_w = float(rng.uniform(3.2, 3.7))
    speed = float(rng.uniform(10.0, 15.5))
    if layout == "four_way":
        base = np.deg2rad([0, 90, 180, 270]) + rng.uniform(-0.14, 0.14, 4)
        n_a = int(rng.choice([1, 2, 3], p=[0.35, 0.45, 0.2]))
        n_b = int(rng.choice([1, 2], p=[0.6, 0.4]))
        # Arms 0/2 carry the main road (n_a lanes each way), 1/3 the cross road.
        lanes_in = [n_a, n_b, n_a, n_b]
        lanes_out = [
            max(1, n_a - (rng.random() < 0.3)),
            n_b,
            max(1, n_a - (rng.random() < 0.3)),
            n_b,
        ]
        lanes_out = [lanes_out[0], n_b, lanes_out[2], n_b]
        # Straight-through needs as many outgoing lanes as through lanes arrive.
        lanes_out = [
            max(lanes_out[0], lanes_in[2] - (lanes_in[2] > 1)),
            lanes_out[1],
            max(lanes_out[2], lanes_in[0] - (lanes_in[0] > 1)),
            lanes_out[3],
        ]
        corner_r = float(rng.uniform(6.0, 12.0))
        arm_len = [float(rng.uniform(75, 100)) for _ in range(4)]
        control = "light"
    elif layout == "t_junction":
        base = np.deg2rad([0, 90, 180]) + np.array([0.0, rng.uniform(-0.2, 0.2), 0.0])
        rot = 0.0
        n_a = int(rng.choice([1, 2], p=[0.7, 0.3]))
        lanes_in = [n_a, 1, n_a]
        lanes_out = [n_a, 1, n_a]
        corner_r = float(rng.uniform(6.0, 12.0))
        arm_len = [
            float(rng.uniform(80, 110)),
            float(rng.uniform(60, 90)),
            float(rng.uniform(80, 110)),
        ]
        control = "stop"
        del rot
    else:  # roundabout
        n_arms = int(rng.choice([3, 4], p=[0.3, 0.7]))
        base = np.linspace(0, 2 * np.pi, n_arms, endpoint=False) + rng.uniform(
            -0.15, 0.15, n_arms
        )
        lanes_in = [1] * n_arms
        lanes_out = [1] * n_arms
        corner_r = 0.0
        arm_len = [float(rng.uniform(60, 90)) for _ in range(n_arms)]
        control = "yield"
        speed = float(rng.uniform(9.0, 13.0))
    rot = float(rng.uniform(-np.pi, np.pi))
    ang = wrap(base + rot)
    order = np.argsort(ang)
    ang = ang[order]
    lanes_in = [lanes_in[i] for i in order]
    lanes_out = [lanes_out[i] for i in order]
    arm_len = [arm_len[i] for i in order]
    n = len(ang)
    u = np.stack([np.cos(ang), np.sin(ang)], -1)
    nrm = np.stack([-np.sin(ang), np.cos(ang)], -1)
    specs = [
        CorridorSpec(lanes_out[i], lanes_in[i], lane_w, speed=speed) for i in range(n)
    ]
    w_r = np.array([lanes_out[i] * lane_w + 0.4 for i in range(n)])
    w_l = np.array([lanes_in[i] * lane_w + 0.4 for i in range(n)])
    crosswalk = [
        rng.random() < (0.75 if layout != "roundabout" else 0.5) for _ in range(n)
    ]
    if layout == "roundabout":
        r_in = float(rng.uniform(8.0, 15.0))
        ring_w = 5.5
        r_ring = r_in + ring_w / 2
        r_out = r_in + ring_w
        mouth = np.array(
            [np.sqrt(max(r_out**2 - max(w_l[i], w_r[i]) ** 2, 1.0)) for i in range(n)]
        )
    else:
        mouth = np.zeros(n)
        for i in range(n):
            j = (i + 1) % n
            A = w_l[i] * nrm[i]
            B = -w_r[j] * nrm[j]
            C = _line_intersection(A, u[i], B, u[j])
            if C is None or np.dot(C, u[i]) < 0 or np.dot(C, u[j]) < 0:
                continue
            mouth[i] = max(mouth[i], np.dot(C, u[i]) + corner_r)
            mouth[j] = max(mouth[j], np.dot(C, u[j]) + corner_r)
        mouth = np.maximum(mouth, 4.0)
    s_stop = np.array([5.5 if crosswalk[i] else 1.5 for i in range(n)])
    if layout == "roundabout":
        s_stop = s_stop + 2.0
    arms = []
    for i in range(n):
        length = arm_len[i]
        origin = mouth[i] * u[i]
        ref, h, s = reference_line(
            length, lambda s: np.zeros_like(s), h0=float(ang[i]), origin=origin
        )
        c = build_corridor(b, ref, h, s, specs[i], s_lo=s_stop[i], edges=False, arm=i)
        for ln in c["bwd"]:
            ln.control = control if control != "yield" else ""
        arms.append(c)
        if crosswalk[i]:
            _crosswalk(
                b, ref, h, s, 2.5 if layout != "roundabout" else 4.0, w_r[i], w_l[i]
            )
        # Centre line across the junction mouth area is absent (as in real maps).
    # Kerb corners: arm i left edge (inward) -> fillet -> arm i+1 right edge.
    for i in range(n):
        j = (i + 1) % n
        le = arms[i]["left_edge"]
        re = arms[j]["right_edge"]
        if layout == "roundabout":
            a0 = np.arctan2(le[-1, 1], le[-1, 0])
            a1 = np.arctan2(re[0, 1], re[0, 0])
            da = (a1 - a0) % (2 * np.pi)
            f = 6.0  # fillet size [m] at both kerb corners
            fa = f / r_out
            t = np.linspace(fa, da - fa, max(int(da * r_out / 0.5), 2))
            mid = np.stack([r_out * np.cos(a0 + t), r_out * np.sin(a0 + t)], -1)
            tq = np.linspace(0, 1, 16)[:, None]
            a_in = le[-1] + f * u[i]  # back along arm i's edge
            fil0 = (1 - tq) ** 2 * a_in + 2 * (1 - tq) * tq * le[-1] + tq**2 * mid[0]
            b_out = re[0] + f * u[j]
            fil1 = (1 - tq) ** 2 * mid[-1] + 2 * (1 - tq) * tq * re[0] + tq**2 * b_out
            k_le = int(np.argmin(np.linalg.norm(le - a_in, axis=1)))
            k_re = int(np.argmin(np.linalg.norm(re - b_out, axis=1)))
            le = le[: k_le + 1]
            re = re[k_re:]
            mid = np.concatenate([fil0[1:-1], mid, fil1[1:-1]])
        else:
            A, B = le[-1], re[0]
            C = _line_intersection(A, -u[i], B, u[j])
            gap = (ang[j] - ang[i]) % (2 * np.pi)
            mid = None
            if C is not None and gap <= np.deg2rad(165):
                dk = abs(float(wrap(ang[j] - ang[i] - np.pi)))
                mid = turn_connector(
                    A, ang[i] + np.pi, B, ang[j], corner_r / np.tan(dk / 2)
                )
            if mid is None:
                mid = np.stack([A, B])
        b.edge(np.concatenate([le, mid[1:-1] if layout != "roundabout" else mid, re]))
        # Sidewalk corner.
    if layout == "roundabout":
        t = np.linspace(0, -2 * np.pi, int(2 * np.pi * r_in / 0.5) + 1)
        b.edge(np.stack([r_in * np.cos(t), r_in * np.sin(t)], -1))
    # Connector lanes.
    conns = []
    kerb_tree = None
    if layout != "roundabout":
        for i in range(n):
            ins = arms[i]["bwd"]  # innermost (leftmost when driving inward) first
            for j in range(n):
                outs = arms[j]["fwd"]
                h_in = ang[i] + np.pi
                mv = _movement(h_in, ang[j])
                if j == i:
                    mv = "uturn"
                    if layout != "four_way":
                        continue
                if mv == "straight":
                    thr = list(range(len(ins)))
                    if layout == "four_way" and len(ins) > 1:
                        thr = thr[1:]  # the innermost lane is a dedicated left lane
                    pairs, used = [], set()
                    for k_in in reversed(thr):
                        k_out = len(outs) - 1 - (len(ins) - 1 - k_in)
                        if k_out < 0 or k_out in used:
                            continue
                        used.add(k_out)
                        pairs.append((k_in, k_out))
                elif mv == "left" or mv == "uturn":
                    pairs = [(0, 0)]
                else:
                    pairs = [(len(ins) - 1, len(outs) - 1)]
                for k_in, k_out in pairs:
                    a, c = ins[k_in], outs[k_out]
                    p0, p1 = a.xy[-1], c.xy[0]
                    h0, h1 = a.heading[-1], c.heading[0]
                    chord = np.linalg.norm(p1 - p0)
                    if mv == "uturn":
                        k0 = k1 = float(mouth[i] + 6.0)
                    elif mv == "straight":
                        k0 = k1 = chord / 3
                    else:
                        k0 = k1 = 0.42 * chord
                    xy = None
                    if mv == "uturn":
                        xy = uturn_connector(
                            p0,
                            h0,
                            p1,
                            float(rng.uniform(4.6, 5.4)),
                            straight=float(s_stop[i] + 0.5 * mouth[i]),
                        )
                        if xy is None:
                            continue
                        if kerb_tree is None:
                            kerb_tree = cKDTree(
                                np.concatenate([e for e, _ in b.net.edges])
                            )
                        if kerb_tree.query(xy)[0].min() < 2.6:
                            continue
                    elif mv in ("left", "right"):
                        margin = (
                            w_l[i] - (len(ins) - 0.5) * lane_w if mv == "right" else 0.0
                        )
                        dk = abs(float(wrap(h1 - h0)))
                        rad = (
                            corner_r / np.tan(dk / 2) + margin if mv == "right" else 1e3
                        )
                        xy = turn_connector(p0, h0, p1, h1, rad)
                    if xy is None:
                        xy = bezier(p0, h0, p1, h1, k0, k1, n=80)
                    if (
                        np.abs(curvature(resample(xy, 1.0))).max() > 0.28
                        and mv != "uturn"
                    ):
                        continue
                    prio = 2
                    if layout == "t_junction":
                        minor = lanes_in[i] == 1 and n_a > 1 or _is_minor(i, ang)
                        prio = 1 if minor else (2 if mv == "left" else 3)
                    ln = b.lane(
                        xy,
                        width=lane_w,
                        speed_limit=speed,
                        kind=LANE_SURFACE,
                        junction=True,
                        movement=mv,
                        priority=prio,
                        arm=i,
                    )
                    a.successors.append(ln.id)
                    ln.successors.append(c.id)
                    conns.append(ln)
    else:
        # Ring split points: exit at ang - dx, entry at ang + de (CCW circulation).
        pts = []
        for i in range(n):
            o = lane_w / 2 + 0.4
            dx = np.arcsin(min(0.9, (o + 2.0) / r_ring)) + 0.25
            pts.append((wrap(ang[i] - dx), "exit", i))
            pts.append((wrap(ang[i] + dx), "entry", i))
        pts.sort(key=lambda p: p[0])
        ring = []
        m = len(pts)
        for q in range(m):
            a0 = pts[q][0]
            a1 = pts[(q + 1) % m][0]
            da = (a1 - a0) % (2 * np.pi)
            t = np.linspace(0, da, max(int(da * r_ring / 0.5), 3))
            xy = np.stack([r_ring * np.cos(a0 + t), r_ring * np.sin(a0 + t)], -1)
            ln = b.lane(
                xy,
                width=ring_w,
                speed_limit=min(speed, 8.5),
                kind=LANE_SURFACE,
                junction=True,
                movement="ring",
                priority=3,
            )
            ring.append(ln)
        for q in range(m):
            ring[q].successors.append(ring[(q + 1) % m].id)
        for q, (a_q, kind, i) in enumerate(pts):
            p_ring = r_ring * np.array([np.cos(a_q), np.sin(a_q)])
            h_ring = a_q + np.pi / 2
            if kind == "entry":
                a = arms[i]["bwd"][0]
                xy = bezier(a.xy[-1], a.heading[-1], p_ring, h_ring, 5.0, 5.0)
                ln = b.lane(
                    xy,
                    width=lane_w,
                    speed_limit=min(speed, 8.5),
                    kind=LANE_SURFACE,
                    junction=True,
                    movement="entry",
                    priority=1,
                    arm=i,
                )
                a.successors.append(ln.id)
                ln.successors.append(ring[q].id)
            else:
                c = arms[i]["fwd"][0]
                xy = bezier(p_ring, h_ring, c.xy[0], c.heading[0], 5.0, 5.0)
                ln = b.lane(
                    xy,
                    width=lane_w,
                    speed_limit=min(speed, 8.5),
                    kind=LANE_SURFACE,
                    junction=True,
                    movement="exit",
                    priority=3,
                    arm=i,
                )
                ring[(q - 1) % m].successors.append(ln.id)
                ln.successors.append(c.id)
    # Traffic lights / stop signs on incoming lanes.
    if control == "light":
        for i in range(n):
            for ln in arms[i]["bwd"]:
                if len(b.net.lights) < 16:
                    ln.light = len(b.net.lights)
                    b.net.lights.append(dict(lane=ln.id, xy=ln.xy[-1].copy(), group=i))
                else:
                    ln.control = ""
        green = float(rng.uniform(7.0, 14.0))
        b.net.signal = dict(
            groups=n,
            green=green,
            yellow=3.0,
            all_red=float(rng.uniform(1.5, 2.5)),
            offset=float(rng.uniform(0, 100.0)),
        )
    elif control == "stop":
        for i in range(n):
            minor = _is_minor(i, ang)
            for k, ln in enumerate(arms[i]["bwd"]):
                if minor:
                    if k == len(arms[i]["bwd"]) - 1:
                        side = ln.xy[-1] + (lane_w / 2 + 0.8) * np.array(
                            [np.sin(ln.heading[-1]), -np.cos(ln.heading[-1])]
                        )
                        b.net.stop_signs.append((side, ln.id))
                else:
                    ln.control = ""
    b.net.params = dict(
        arms=n, lanes_in=lanes_in, lanes_out=lanes_out, lane_w=lane_w, speed=speed
    )
    return b.net.finalize()


def _is_minor(i, ang):
    """In a T-junction the minor arm is the one with no opposite arm."""
    opp = [
        abs(wrap(ang[j] - ang[i] - np.pi)) < np.deg2rad(35)
        for j in range(len(ang))
        if j != i
    ]
    return not any(opp)


LAYOUTS = (
    "straight",
    "curve",
    "s_bend",
    "merge",
    "four_way",
    "t_junction",
    "roundabout",
)


def build_network(layout: str, rng: np.random.Generator) -> RoadNetwork:
    """Builds a randomised road network of the named layout."""
    if layout in ("straight", "curve", "s_bend", "merge"):
        return _corridor_layout(rng, layout)
    if layout in ("four_way", "t_junction", "roundabout"):
        return _junction_layout(rng, layout)
    raise ValueError(f"unknown layout {layout!r}; expected one of {LAYOUTS}")
