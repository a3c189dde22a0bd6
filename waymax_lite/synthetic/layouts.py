"""The road layouts and `build_network`, which draws one (host numpy).

`LAYOUTS` names the seven layouts. The four corridor layouts are built here:

* `straight`: a straight multi-lane road, divided or not, possibly a freeway;
* `curve`: one constant-curvature bend between clothoid-like transitions;
* `s_bend`: two opposite bends;
* `merge`: a straight road whose outermost forward lane ends (lane drop).

Each may get bike lanes, parking, a crosswalk or a jaywalking path, and a
speed bump. The junction layouts (`four_way`, `t_junction`, `roundabout`)
are in `junctions`. Every layout is a pure function of the generator it is
given: its draws happen in a fixed order.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from waymax_lite.synthetic.corridor import (
    CorridorSpec,
    add_crosswalk,
    build_corridor,
    reference_line,
)
from waymax_lite.synthetic.junctions import JUNCTION_LAYOUTS, junction_layout
from waymax_lite.synthetic.network import (
    LANE_DS,
    LANE_FREEWAY,
    LANE_SURFACE,
    NetworkBuilder,
    PedPath,
    RoadNetwork,
)
from waymax_lite.synthetic.polylines import resample

__all__ = ["CORRIDOR_LAYOUTS", "LAYOUTS", "build_network", "corridor_layout"]

LAYOUTS = (
    "straight",
    "curve",
    "s_bend",
    "merge",
    "four_way",
    "t_junction",
    "roundabout",
)
CORRIDOR_LAYOUTS = ("straight", "curve", "s_bend", "merge")


def build_network(layout: str, rng: np.random.Generator) -> RoadNetwork:
    """Builds a randomised road network of the named layout (one of `LAYOUTS`).

    Raises:
      ValueError: for an unknown layout.
    """
    if layout in CORRIDOR_LAYOUTS:
        return corridor_layout(rng, layout)
    if layout in JUNCTION_LAYOUTS:
        return junction_layout(rng, layout)
    raise ValueError(f"unknown layout {layout!r}; expected one of {LAYOUTS}")


def _draw_spec(rng, layout: str) -> CorridorSpec:
    """The corridor's cross-section: lane counts, widths, median, speed."""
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
    return CorridorSpec(
        n_fwd=n_f,
        n_bwd=n_b,
        lane_w=lane_w,
        median_w=median_w,
        bike=small and rng.random() < 0.35,
        parking=small and rng.random() < 0.4,
        speed=float(rng.uniform(24.0, 30.0) if freeway else rng.uniform(10.0, 17.5)),
        kind=LANE_FREEWAY if freeway else LANE_SURFACE,
    )


def _draw_profile(rng, layout: str, spec: CorridorSpec, length: float):
    """The curvature profile `kappa(s)` and the (possibly longer) road length."""
    if layout == "straight":
        return (lambda s: np.zeros_like(s)), length
    n_f, n_b, lane_w = spec.n_fwd, spec.n_bwd, spec.lane_w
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

    return kfn, length


def corridor_layout(rng, layout: str) -> RoadNetwork:
    """A corridor layout (`straight`, `curve`, `s_bend` or `merge`)."""
    b = NetworkBuilder(layout, rng)
    spec = _draw_spec(rng, layout)
    n_f, n_b = spec.n_fwd, spec.n_bwd
    freeway = spec.kind == LANE_FREEWAY
    total_lanes = n_f + n_b
    length = float(rng.uniform(240, 320) * (1.0 if total_lanes <= 4 else 0.75))
    if freeway:
        length = float(rng.uniform(300, 360))
    kfn, length = _draw_profile(rng, layout, spec, length)
    if layout == "merge":
        drop_s = float(rng.uniform(0.45, 0.6) * length)
        taper = float(rng.uniform(40, 70))
        spec = dataclasses.replace(spec, drop_s=drop_s, taper=taper)
    h0 = float(rng.uniform(-np.pi, np.pi))
    line = reference_line(length, kfn, h0=h0)
    line = dataclasses.replace(line, xy=line.xy - line.xy[len(line.xy) // 2])
    ref, h = line.xy, line.heading
    c = build_corridor(b, line, spec)
    if spec.parking:
        for xy, hh in c.park:
            pos = 5.0
            while pos < length - 5:
                pos += float(rng.uniform(6.5, 25.0))
                i = min(int(pos / LANE_DS), len(xy) - 1)
                b.net.parking.append((xy[i], float(hh[i])))
    if spec.kind == LANE_SURFACE and rng.random() < 0.45:
        s_c = float(rng.uniform(0.35, 0.7) * length)
        add_crosswalk(b, line, s_c, c.w_r, c.w_l)
    elif rng.random() < 0.3:
        # Jaywalking path (no crosswalk) across the road.
        s_c = float(rng.uniform(0.3, 0.7) * length)
        i = int(s_c / LANE_DS)
        n = np.array([-np.sin(h[i]), np.cos(h[i])])
        walk = np.array([ref[i] - (c.w_r + 2) * n, ref[i] + (c.w_l + 2) * n])
        zone = (ref[i] + (c.w_l - c.w_r) / 2 * n, n, (c.w_r + c.w_l) / 2, 1.5)
        if rng.random() < 0.5:
            walk = walk[::-1]
            zone = (zone[0], -n, zone[2], zone[3])
        b.net.ped_paths.append(PedPath(resample(walk, 0.25), 1.2, zone))
    if spec.kind == LANE_SURFACE and rng.random() < 0.12:
        s_b = float(rng.uniform(0.2, 0.8) * length)
        i = int(s_b / LANE_DS)
        n = np.array([-np.sin(h[i]), np.cos(h[i])])
        t = np.array([np.cos(h[i]), np.sin(h[i])])
        cc = ref[i]
        p = [
            cc - c.w_r * n - 0.6 * t,
            cc - c.w_r * n + 0.6 * t,
            cc + c.w_l * n + 0.6 * t,
            cc + c.w_l * n - 0.6 * t,
        ]
        b.net.speed_bumps.append(np.array(p + [p[0]]))
    b.net.params = dict(
        n_fwd=n_f,
        n_bwd=n_b,
        lane_w=spec.lane_w,
        median_w=spec.median_w,
        speed=spec.speed,
        length=length,
    )
    return b.net.finalize()
