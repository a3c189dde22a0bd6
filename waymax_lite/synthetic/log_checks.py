"""Checks of a simulated episode's log: box overlaps and off-road corners.

Numpy versions (float64) of the waymax_lite metrics, run on the host over
every recorded step of an episode: `overlap_pairs` lists the overlapping
pairs of object boxes, `edge_signed_distance` is waymax's signed distance to
the road edges, and `episode_logs` gathers an episode's tracks with both
checks into `EpisodeLogs`, from which each window is cut.
"""

from __future__ import annotations

import dataclasses

import numpy as np
from scipy.spatial import cKDTree

from waymax_lite.synthetic import traffic
from waymax_lite.synthetic.network import EDGE_BOUNDARY, EDGE_MEDIAN

__all__ = [
    "EpisodeLogs",
    "box_corners",
    "edge_arrays",
    "edge_signed_distance",
    "episode_logs",
    "overlap_pairs",
    "sat_overlap",
]


def box_corners(x, y, yaw, length, width):
    """Corners `(..., 4, 2)` of boxes given by broadcast `(...)` arrays.

    Order: front-right, front-left, rear-left, rear-right.
    """
    c, s = np.cos(yaw), np.sin(yaw)
    hl, hw = length / 2, width / 2
    dx = np.stack([hl, hl, -hl, -hl], -1)
    dy = np.stack([-hw, hw, hw, -hw], -1)
    cx = x[..., None] + dx * c[..., None] - dy * s[..., None]
    cy = y[..., None] + dx * s[..., None] + dy * c[..., None]
    return np.stack([cx, cy], -1)  # (..., 4, 2)


def sat_overlap(ca, cb):
    """Strict SAT overlap of corner sets `(P, 4, 2)` -> `(P,)` bool."""
    out = np.ones(ca.shape[0], bool)
    for box in (ca, cb):
        for e in (box[:, 1] - box[:, 0], box[:, 3] - box[:, 0]):
            ax = e / np.maximum(np.linalg.norm(e, axis=-1, keepdims=True), 1e-9)
            pa = np.einsum("pkd,pd->pk", ca, ax)
            pb = np.einsum("pkd,pd->pk", cb, ax)
            out &= (
                np.minimum(pa.max(1), pb.max(1)) - np.maximum(pa.min(1), pb.min(1)) > 0
            )
    return out


def overlap_pairs(x, y, yaw, length, width, valid):
    """All overlapping (object, object) pairs over time.

    Args:
      x, y, yaw: `(n, T)` poses; valid: `(n, T)` bool.
      length, width: `(n,)` box sizes.

    Returns:
      `(K, 3)` int rows `(t, i, j)`, `i < j`, time-major, the pairs of a step
      in `np.triu_indices` order.
    """
    n, T = x.shape
    rad = 0.5 * np.hypot(length, width)
    ii, jj = np.triu_indices(n, 1)
    # Broad phase over all (time, pair) at once; rows come out time-major with
    # the pairs in `triu_indices` order, as a per-step loop would list them.
    d = np.hypot(x[ii].T - x[jj].T, y[ii].T - y[jj].T)  # (T, pairs)
    m = valid[ii].T & valid[jj].T & (d < rad[ii] + rad[jj])
    t, k = np.nonzero(m)
    if len(t) == 0:
        return np.zeros((0, 3), int)
    a, b = ii[k], jj[k]
    ca = box_corners(x[a, t], y[a, t], yaw[a, t], length[a], width[a])
    cb = box_corners(x[b, t], y[b, t], yaw[b, t], length[b], width[b])
    hit = sat_overlap(ca, cb)
    return np.stack([t[hit], a[hit], b[hit]], -1).astype(int).reshape(-1, 3)


def edge_signed_distance(q, edges):
    """waymax offroad signed distance `(Q,)` of points `q (Q, 2)` to edge samples.

    `edges` = (xy (R, 2), dir (R, 2), ids (R,), tree), as `edge_arrays` gives.
    Positive = off-road.
    """
    exy, edir, eid, tree = edges
    _, i = tree.query(q)
    ip = np.maximum(i - 1, 0)
    rel = q - exy[i]
    c = rel[:, 0] * edir[i, 1] - rel[:, 1] * edir[i, 0]
    cp = rel[:, 0] * edir[ip, 1] - rel[:, 1] * edir[ip, 0]
    use = (eid[i] == eid[ip]) & (cp < c)
    c = np.where(use, cp, c)
    return np.linalg.norm(rel, axis=-1) * np.sign(c)


def edge_arrays(rg: dict):
    """The road-edge samples of a roadgraph dict (`roadgraph.build_roadgraph`).

    Returns:
      `(xy (R, 2), dir (R, 2), ids (R,), cKDTree of xy)`, float64, in
      roadgraph order (the previous sample of the same id is `i - 1`, as in
      waymax).
    """
    m = rg["valid"] & ((rg["types"] == EDGE_BOUNDARY) | (rg["types"] == EDGE_MEDIAN))
    xy = np.stack([rg["x"], rg["y"]], -1)
    d = np.stack([rg["dir_x"], rg["dir_y"]], -1)
    exy = xy[m].astype(np.float64)
    return (
        exy,
        d[m].astype(np.float64),
        rg["ids"][m],
        cKDTree(exy if len(exy) else np.zeros((1, 2))),
    )


@dataclasses.dataclass(frozen=True)
class EpisodeLogs:
    """The logs of all recorded steps of an episode and their per-step checks.

    A window's arrays are the columns `start : start + 91` (every check below
    is per step or per pair of objects at one step, so a window's result is
    the same as if computed from the window alone).

    Attributes (n objects, T recorded steps):
      x, y, yaw, vx, vy: `(n, T)`; valid `(n, T)` (within sensor range of the
        SDC; the SDC where recorded).
      size: `(n, 3)`; vehicle `(n,)`: non-SDC vehicles.
      offroad: `(n, T)` a corner off the road (SDC and vehicles, valid steps).
      overlaps: `(K, 3)` rows (t, i, j) of overlapping valid boxes.
    """

    x: np.ndarray
    y: np.ndarray
    yaw: np.ndarray
    vx: np.ndarray
    vy: np.ndarray
    valid: np.ndarray
    size: np.ndarray
    vehicle: np.ndarray
    offroad: np.ndarray
    overlaps: np.ndarray


def episode_logs(sim: traffic.Sim, sdc: int, sensor_range: float, edges):
    """The `EpisodeLogs` of a simulated episode.

    Args:
      sim: the episode's simulation (its recorded `history`).
      sdc: the SDC's agent index.
      sensor_range: objects farther than this from the SDC are invalid [m].
      edges: the road edges (`edge_arrays`).
    """
    n = len(sim.kind)
    H = np.zeros((len(sim.history), n, 6))
    for t, fr in enumerate(sim.history):
        H[t, : len(fr)] = fr
    H = H.transpose(1, 0, 2)  # (n, T, 6)
    x, y, yaw, vx, vy = (H[..., k] for k in range(5))
    valid = H[..., 5] > 0.5
    size = np.array(sim.size)
    # sensor range
    d = np.hypot(x - x[sdc], y - y[sdc])
    valid &= d <= sensor_range
    valid[sdc] = H[sdc, :, 5] > 0.5
    otype = np.array(sim.otype)
    vehicle = (otype == traffic.VEHICLE) & (np.arange(n) != sdc)
    checked = valid & (vehicle | (np.arange(n) == sdc))[:, None]
    offroad = np.zeros_like(valid)
    if len(edges[0]) and checked.any():
        ii, tt = np.nonzero(checked)
        c = box_corners(x[ii, tt], y[ii, tt], yaw[ii, tt], size[ii, 0], size[ii, 1])
        sd = edge_signed_distance(c.reshape(-1, 2), edges).reshape(-1, 4)
        offroad[ii, tt] = (sd > 0).any(1)
    overlaps = overlap_pairs(x, y, yaw, size[:, 0], size[:, 1], valid)
    return EpisodeLogs(x, y, yaw, vx, vy, valid, size, vehicle, offroad, overlaps)
