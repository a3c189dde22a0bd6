"""A `RoadNetwork` as WOMD roadgraph samples (host numpy).

`build_roadgraph` resamples every map feature (lanes, road lines, stop signs,
crosswalks, speed bumps, road edges) at about 1 m, coarsening lanes and lines
until the samples fit the roadgraph capacity, and lays them out in WOMD
order with WOMD type ids and per-feature ids.
"""

from __future__ import annotations

import numpy as np

from waymax_lite.synthetic.network import (
    CROSSWALK,
    EDGE_BOUNDARY,
    EDGE_MEDIAN,
    LANE_TYPES,
    SPEED_BUMP,
    STOP_SIGN,
    RoadNetwork,
)
from waymax_lite.synthetic.polylines import resample

__all__ = ["build_roadgraph", "sample_dirs"]


def sample_dirs(xy: np.ndarray) -> np.ndarray:
    """Unit direction `(M, 2)` from each sample of `xy (M, 2)` to the next.

    Zero at the last sample and where two samples coincide.
    """
    d = np.diff(xy, axis=0)
    n = np.linalg.norm(d, axis=1, keepdims=True)
    d = np.where(n > 1e-9, d / np.maximum(n, 1e-9), 0.0)
    return np.concatenate([d, np.zeros((1, 2))])


def build_roadgraph(net: RoadNetwork, capacity: int) -> dict:
    """Roadgraph samples (~1 m) in WOMD order; coarser lines/lanes if over capacity.

    Spacings are tried from (lanes 1 m, lines 1 m) to (4 m, 6 m); signs,
    crosswalks, bumps and edges stay at 1 m. Whole features are then taken in
    the order lanes, edges, others, lines, each kept if it still fits, so
    edges survive when even the coarsest spacing is over capacity.

    Args:
      net: the road network (lane ids are its roadgraph ids; other features
        get ids after the largest lane id).
      capacity: roadgraph size R.

    Returns:
      `dict(x, y, z, dir_x, dir_y, dir_z)` float32 `(R,)`, `types`, `ids`
      int32 `(R,)` and `valid` bool `(R,)`; unused samples hold -1 / False.
    """
    next_id = max(ln.id for ln in net.lanes) + 1
    lines, edges, other = [], [], []
    for xy, t in net.lines:
        lines.append((xy, t, next_id))
        next_id += 1
    for xy, t in net.edges:
        edges.append((xy, t, next_id))
        next_id += 1
    for xy, _ in net.stop_signs:
        other.append((np.asarray(xy)[None], STOP_SIGN, next_id))
        next_id += 1
    for poly in net.crosswalks:
        other.append((poly, CROSSWALK, next_id))
        next_id += 1
    for poly in net.speed_bumps:
        other.append((poly, SPEED_BUMP, next_id))
        next_id += 1
    lanes = [(ln.xy, ln.kind, ln.id) for ln in net.lanes]

    def sample(feats, spacing):
        out = []
        for xy, t, i in feats:
            p = xy if len(xy) == 1 else resample(xy, spacing)
            out.append((p, t, i))
        return out

    for lane_sp, line_sp in (
        (1.0, 1.0),
        (1.0, 2.0),
        (2.0, 2.0),
        (2.0, 3.0),
        (3.0, 4.0),
        (4.0, 6.0),
    ):
        feats = (
            sample(lanes, lane_sp)
            + sample(lines, line_sp)
            + sample(other, 1.0)
            + sample(edges, 1.0)
        )
        total = sum(len(p) for p, _, _ in feats)
        if total <= capacity:
            break
    R = capacity
    x = np.full(R, -1.0, np.float32)
    y = np.full(R, -1.0, np.float32)
    z = np.full(R, -1.0, np.float32)
    dx = np.full(R, -1.0, np.float32)
    dy = np.full(R, -1.0, np.float32)
    dz = np.full(R, -1.0, np.float32)
    types = np.full(R, -1, np.int32)
    ids = np.full(R, -1, np.int32)
    valid = np.zeros(R, bool)
    # edges must survive truncation: lanes, edges, others, then lines
    order = (
        [f for f in feats if f[1] in LANE_TYPES]
        + [f for f in feats if f[1] in (EDGE_BOUNDARY, EDGE_MEDIAN)]
        + [f for f in feats if f[1] in (STOP_SIGN, CROSSWALK, SPEED_BUMP)]
        + [f for f in feats if 5 <= f[1] <= 13]
    )
    # lay out in WOMD priority order (lanes, lines, signs, crosswalks, bumps, edges)
    keep, used = [], 0
    for f in order:
        if used + len(f[0]) <= R:
            keep.append(f)
            used += len(f[0])
    rank = {1: 0, 2: 0, 3: 0, 17: 2, 18: 3, 19: 4, 15: 5, 16: 5}
    keep.sort(key=lambda f: rank.get(f[1], 1))
    k = 0
    for p, t, i in keep:
        m = len(p)
        dd = sample_dirs(p) if m > 1 else np.zeros((1, 2))
        x[k : k + m], y[k : k + m] = p[:, 0], p[:, 1]
        z[k : k + m] = 0.0
        dx[k : k + m], dy[k : k + m], dz[k : k + m] = dd[:, 0], dd[:, 1], 0.0
        types[k : k + m], ids[k : k + m], valid[k : k + m] = t, i, True
        k += m
    return dict(
        x=x, y=y, z=z, dir_x=dx, dir_y=dy, dir_z=dz, types=types, ids=ids, valid=valid
    )
