"""2-D polyline geometry of the road generator (host numpy, float64).

Polylines are `(M, 2)` arrays of vertices in metres; headings are radians
counter-clockwise from +x. The helpers resample a polyline, measure it
(arc length, tangent heading, curvature), offset it sideways, and draw the
connector curves of junctions (cubic Bezier, line-arc-line turns, U-turn
bulbs).
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "arclength",
    "bezier",
    "curvature",
    "headings",
    "line_intersection",
    "offset",
    "resample",
    "turn_connector",
    "uturn_connector",
    "wrap",
]


def resample(xy: np.ndarray, ds: float) -> np.ndarray:
    """Resamples a polyline at (about) `ds`, keeping both ends.

    Args:
      xy: `(M, 2)` vertices; repeated vertices are dropped first.
      ds: target spacing [m]; the result's spacing is `L / ceil(L / ds)`.

    Returns:
      `(N, 2)` float64 vertices evenly spaced along the arc length, `N >= 2`.
    """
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
    """Tangent heading `(M,)` at each vertex of a `(M, 2)` polyline.

    The heading of segment k is given to vertex k; the last vertex repeats the
    last segment's.
    """
    d = np.diff(xy, axis=0)
    h = np.arctan2(d[:, 1], d[:, 0])
    return np.concatenate([h, h[-1:]])


def arclength(xy: np.ndarray) -> np.ndarray:
    """Cumulative arc length `(M,)` of a `(M, 2)` polyline, starting at 0."""
    seg = np.linalg.norm(np.diff(xy, axis=0), axis=1)
    return np.concatenate([[0.0], np.cumsum(seg)])


def wrap(a):
    """Wraps angles (scalar or any shape) to [-pi, pi)."""
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


def curvature(xy: np.ndarray) -> np.ndarray:
    """Signed curvature `(M,)` [1/m] at each vertex of a `(M, 2)` polyline.

    Positive turns left. The last vertex repeats the last value.
    """
    h = headings(xy)
    s = arclength(xy)
    dh = wrap(np.diff(h))
    ds = np.maximum(np.diff(s), 1e-6)
    k = dh / ds
    return np.concatenate([k, k[-1:]])


def offset(xy: np.ndarray, h: np.ndarray, d) -> np.ndarray:
    """Offsets a polyline sideways to its left.

    Args:
      xy: `(M, 2)` vertices.
      h: `(M,)` headings at the vertices.
      d: offset [m] to the left (negative: right), scalar or `(M,)`.

    Returns:
      `(M, 2)` offset vertices.
    """
    n = np.stack([-np.sin(h), np.cos(h)], -1)
    return xy + np.asarray(d, np.float64)[..., None] * n


def bezier(p0, h0, p1, h1, k0, k1, n=64) -> np.ndarray:
    """Cubic Bezier from `p0 (2,)` heading `h0` to `p1 (2,)` heading `h1`.

    The inner control points lie `k0` ahead of `p0` and `k1` behind `p1` along
    the headings. Returns `(n, 2)` points at evenly spaced curve parameters.
    """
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


def line_intersection(p, u, q, v):
    """Intersection `(2,)` of the lines `p + a u` and `q + b v` (all `(2,)`).

    Returns None when the lines are (nearly) parallel.
    """
    m = np.array([[u[0], -v[0]], [u[1], -v[1]]])
    if abs(np.linalg.det(m)) < 1e-6:
        return None
    a, _ = np.linalg.solve(m, q - p)
    return p + a * u


def turn_connector(p0, h0, p1, h1, radius):
    """Line - circular arc - line from `p0 (2,)` (heading h0) to `p1 (2,)` (h1).

    The arc radius is `radius`, reduced when the two straight legs are too
    short. Returns the `(M, 2)` polyline, or None when the headings are
    (anti-)parallel or the legs' intersection is not ahead of `p0` and behind
    `p1`.
    """
    u0 = np.array([np.cos(h0), np.sin(h0)])
    u1 = np.array([np.cos(h1), np.sin(h1)])
    x = line_intersection(np.asarray(p0, float), u0, np.asarray(p1, float), u1)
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

    Starts at `p0 (2,)` heading `h0` and ends at `p1 (2,)` heading `h0 + pi`,
    where `p1` lies `sep` metres to the left of `p0`. The arcs have `radius`
    (curvature 1/radius); the first straight leg is `straight` metres long.
    Returns the `(M, 2)` polyline, or None when `sep` is too large or negative
    for the bulb's geometry.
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
