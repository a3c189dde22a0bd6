"""The junction layouts: four-way (lights), T-junction (stops), roundabout.

A junction is a set of arms (corridors pointing away from a centre, their
lanes ending at a stop line) joined at their kerbs by corner fillets, with
connector lanes for every allowed movement (or, in a roundabout, a ring of
lanes with entries and exits), and traffic lights or stop signs on the
incoming lanes. `junction_layout` builds one; its draws from the generator
happen in a fixed order (arms, crosswalks, corridors, connectors, signals).
"""

from __future__ import annotations

import dataclasses

import numpy as np
from scipy.spatial import cKDTree

from waymax_lite.synthetic.corridor import (
    CorridorSpec,
    add_crosswalk,
    build_corridor,
    reference_line,
)
from waymax_lite.synthetic.network import LANE_SURFACE, NetworkBuilder, RoadNetwork
from waymax_lite.synthetic.polylines import (
    bezier,
    curvature,
    line_intersection,
    resample,
    turn_connector,
    uturn_connector,
    wrap,
)

__all__ = ["JUNCTION_LAYOUTS", "junction_layout"]

JUNCTION_LAYOUTS = ("four_way", "t_junction", "roundabout")


@dataclasses.dataclass(frozen=True)
class _ArmPlan:
    """The drawn arms of a junction, in increasing heading order.

    Attributes:
      ang: `(n,)` outward headings of the arms, increasing in [-pi, pi).
      lanes_in, lanes_out: `[n]` lanes towards / away from the centre.
      arm_len: `[n]` arm lengths [m].
      n_a: lanes each way of the main road (four-way, T-junction).
      lane_w: lane width [m]; speed: speed limit [m/s].
      corner_r: kerb corner radius [m] (0 in a roundabout).
      control: "light", "stop" or "yield" on the incoming lanes.
    """

    ang: np.ndarray
    lanes_in: list
    lanes_out: list
    arm_len: list
    n_a: int
    lane_w: float
    speed: float
    corner_r: float
    control: str


@dataclasses.dataclass(frozen=True)
class _ArmGeometry:
    """Where the arms start and how wide they are (per arm `(n,)` arrays).

    Attributes:
      u, nrm: `(n, 2)` unit vectors along and to the left of each arm.
      w_r, w_l: right / left kerb offsets of each arm's reference [m].
      mouth: distance [m] of each arm's start from the centre.
      s_stop: arc length of each arm's stop line along the arm.
      crosswalk: `[n]` whether the arm has a crosswalk.
      r_in, r_ring, r_out: roundabout island, ring-lane and outer radii [m]
        (0 elsewhere); ring_w: ring width [m].
    """

    u: np.ndarray
    nrm: np.ndarray
    w_r: np.ndarray
    w_l: np.ndarray
    mouth: np.ndarray
    s_stop: np.ndarray
    crosswalk: list
    r_in: float = 0.0
    r_ring: float = 0.0
    r_out: float = 0.0
    ring_w: float = 0.0


def _movement(h_in, h_out):
    """The movement from heading `h_in` to `h_out`: straight/left/right/uturn."""
    d = wrap(h_out - h_in)
    if abs(d) < np.deg2rad(35):
        return "straight"
    if abs(d) > np.deg2rad(150):
        return "uturn"
    return "left" if d > 0 else "right"


def _is_minor(i, ang):
    """In a T-junction the minor arm is the one with no opposite arm."""
    opp = [
        abs(wrap(ang[j] - ang[i] - np.pi)) < np.deg2rad(35)
        for j in range(len(ang))
        if j != i
    ]
    return not any(opp)


def junction_layout(rng, layout: str) -> RoadNetwork:
    """A junction layout (`four_way`, `t_junction` or `roundabout`)."""
    b = NetworkBuilder(layout, rng)
    plan = _draw_arms(rng, layout)
    geo = _arm_geometry(rng, layout, plan)
    arms = []
    for i in range(len(plan.ang)):
        origin = geo.mouth[i] * geo.u[i]
        line = reference_line(
            plan.arm_len[i],
            lambda s: np.zeros_like(s),
            h0=float(plan.ang[i]),
            origin=origin,
        )
        spec = CorridorSpec(
            plan.lanes_out[i], plan.lanes_in[i], plan.lane_w, speed=plan.speed
        )
        c = build_corridor(b, line, spec, s_lo=geo.s_stop[i], edges=False, arm=i)
        for ln in c.bwd:
            ln.control = plan.control if plan.control != "yield" else ""
        arms.append(c)
        if geo.crosswalk[i]:
            s_c = 2.5 if layout != "roundabout" else 4.0
            add_crosswalk(b, line, s_c, geo.w_r[i], geo.w_l[i])
        # Centre line across the junction mouth area is absent (as in real maps).
    _add_kerbs(b, layout, plan, geo, arms)
    if layout != "roundabout":
        _add_connectors(b, layout, plan, geo, arms)
    else:
        _add_ring(b, plan, geo, arms)
    _add_controls(b, plan, arms)
    b.net.params = dict(
        arms=len(plan.ang),
        lanes_in=plan.lanes_in,
        lanes_out=plan.lanes_out,
        lane_w=plan.lane_w,
        speed=plan.speed,
    )
    return b.net.finalize()


def _draw_arms(rng, layout: str) -> _ArmPlan:
    """Draws the arms: headings, lane counts, lengths, corner radius, control."""
    lane_w = float(rng.uniform(3.2, 3.7))
    speed = float(rng.uniform(10.0, 15.5))
    n_a = 0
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
    return _ArmPlan(
        ang=ang[order],
        lanes_in=[lanes_in[i] for i in order],
        lanes_out=[lanes_out[i] for i in order],
        arm_len=[arm_len[i] for i in order],
        n_a=n_a,
        lane_w=lane_w,
        speed=speed,
        corner_r=corner_r,
        control=control,
    )


def _arm_geometry(rng, layout: str, plan: _ArmPlan) -> _ArmGeometry:
    """Draws the crosswalks (and the roundabout's size) and places the arms."""
    ang, lane_w, corner_r = plan.ang, plan.lane_w, plan.corner_r
    n = len(ang)
    u = np.stack([np.cos(ang), np.sin(ang)], -1)
    nrm = np.stack([-np.sin(ang), np.cos(ang)], -1)
    w_r = np.array([plan.lanes_out[i] * lane_w + 0.4 for i in range(n)])
    w_l = np.array([plan.lanes_in[i] * lane_w + 0.4 for i in range(n)])
    crosswalk = [
        rng.random() < (0.75 if layout != "roundabout" else 0.5) for _ in range(n)
    ]
    ring = {}
    if layout == "roundabout":
        r_in = float(rng.uniform(8.0, 15.0))
        ring_w = 5.5
        r_ring = r_in + ring_w / 2
        r_out = r_in + ring_w
        ring = dict(r_in=r_in, r_ring=r_ring, r_out=r_out, ring_w=ring_w)
        mouth = np.array(
            [np.sqrt(max(r_out**2 - max(w_l[i], w_r[i]) ** 2, 1.0)) for i in range(n)]
        )
    else:
        mouth = np.zeros(n)
        for i in range(n):
            j = (i + 1) % n
            A = w_l[i] * nrm[i]
            B = -w_r[j] * nrm[j]
            C = line_intersection(A, u[i], B, u[j])
            if C is None or np.dot(C, u[i]) < 0 or np.dot(C, u[j]) < 0:
                continue
            mouth[i] = max(mouth[i], np.dot(C, u[i]) + corner_r)
            mouth[j] = max(mouth[j], np.dot(C, u[j]) + corner_r)
        mouth = np.maximum(mouth, 4.0)
    s_stop = np.array([5.5 if crosswalk[i] else 1.5 for i in range(n)])
    if layout == "roundabout":
        s_stop = s_stop + 2.0
    return _ArmGeometry(u, nrm, w_r, w_l, mouth, s_stop, crosswalk, **ring)


def _add_kerbs(
    b: NetworkBuilder, layout: str, plan: _ArmPlan, geo: _ArmGeometry, arms
) -> None:
    """Kerb corners: arm i's left edge (inward) -> fillet -> arm i+1's right edge.

    In a roundabout the fillets join the outer circle, and the central island
    gets its own (clockwise) edge.
    """
    ang, u, corner_r = plan.ang, geo.u, plan.corner_r
    r_in, r_out = geo.r_in, geo.r_out
    n = len(ang)
    for i in range(n):
        j = (i + 1) % n
        le = arms[i].left_edge
        re = arms[j].right_edge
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
            C = line_intersection(A, -u[i], B, u[j])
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
    if layout == "roundabout":
        t = np.linspace(0, -2 * np.pi, int(2 * np.pi * r_in / 0.5) + 1)
        b.edge(np.stack([r_in * np.cos(t), r_in * np.sin(t)], -1))


def _straight_pairs(layout: str, ins: list, outs: list) -> list:
    """`(k_in, k_out)` lane pairs of a straight movement, outermost first.

    Through lanes map from the kerb side inwards; in a four-way junction with
    several incoming lanes the innermost one is a dedicated left-turn lane.
    """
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
    return pairs


def _add_connectors(
    b: NetworkBuilder, layout: str, plan: _ArmPlan, geo: _ArmGeometry, arms
):
    """Connector lanes of a four-way or T-junction, arm by arm, movement by movement.

    Straight: Bezier; left / right: line-arc-line (Bezier when that fails);
    U-turns (four-way only): a bulb kept 2.6 m from the kerbs. Connectors
    sharper than 0.28 1/m (U-turns aside) are left out.
    """
    rng = b.rng
    ang, lane_w, corner_r, speed = plan.ang, plan.lane_w, plan.corner_r, plan.speed
    mouth, s_stop, w_l = geo.mouth, geo.s_stop, geo.w_l
    n = len(ang)
    kerb_tree = None
    for i in range(n):
        ins = arms[i].bwd  # innermost (leftmost when driving inward) first
        for j in range(n):
            outs = arms[j].fwd
            h_in = ang[i] + np.pi
            mv = _movement(h_in, ang[j])
            if j == i:
                mv = "uturn"
                if layout != "four_way":
                    continue
            if mv == "straight":
                pairs = _straight_pairs(layout, ins, outs)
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
                        kerb_tree = cKDTree(np.concatenate([e for e, _ in b.net.edges]))
                    if kerb_tree.query(xy)[0].min() < 2.6:
                        continue
                elif mv in ("left", "right"):
                    margin = (
                        w_l[i] - (len(ins) - 0.5) * lane_w if mv == "right" else 0.0
                    )
                    dk = abs(float(wrap(h1 - h0)))
                    rad = corner_r / np.tan(dk / 2) + margin if mv == "right" else 1e3
                    xy = turn_connector(p0, h0, p1, h1, rad)
                if xy is None:
                    xy = bezier(p0, h0, p1, h1, k0, k1, n=80)
                if np.abs(curvature(resample(xy, 1.0))).max() > 0.28 and mv != "uturn":
                    continue
                prio = 2
                if layout == "t_junction":
                    minor = plan.lanes_in[i] == 1 and plan.n_a > 1 or _is_minor(i, ang)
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


def _add_ring(b: NetworkBuilder, plan: _ArmPlan, geo: _ArmGeometry, arms) -> None:
    """The roundabout's ring lanes (counter-clockwise) with entries and exits.

    Each arm exits the ring at `ang - dx` and enters it at `ang + dx`; the ring
    is split into one lane between each pair of successive split points.
    """
    ang, lane_w, speed = plan.ang, plan.lane_w, plan.speed
    r_ring, ring_w = geo.r_ring, geo.ring_w
    n = len(ang)

    def ring_lane(xy, movement, priority, width=lane_w, arm=-1):
        return b.lane(
            xy,
            width=width,
            speed_limit=min(speed, 8.5),
            kind=LANE_SURFACE,
            junction=True,
            movement=movement,
            priority=priority,
            arm=arm,
        )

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
        ring.append(ring_lane(xy, "ring", 3, width=ring_w))
    for q in range(m):
        ring[q].successors.append(ring[(q + 1) % m].id)
    for q, (a_q, kind, i) in enumerate(pts):
        p_ring = r_ring * np.array([np.cos(a_q), np.sin(a_q)])
        h_ring = a_q + np.pi / 2
        if kind == "entry":
            a = arms[i].bwd[0]
            xy = bezier(a.xy[-1], a.heading[-1], p_ring, h_ring, 5.0, 5.0)
            ln = ring_lane(xy, "entry", 1, arm=i)
            a.successors.append(ln.id)
            ln.successors.append(ring[q].id)
        else:
            c = arms[i].fwd[0]
            xy = bezier(p_ring, h_ring, c.xy[0], c.heading[0], 5.0, 5.0)
            ln = ring_lane(xy, "exit", 3, arm=i)
            ring[(q - 1) % m].successors.append(ln.id)
            ln.successors.append(c.id)


def _add_controls(b: NetworkBuilder, plan: _ArmPlan, arms) -> None:
    """Traffic lights (at most 16, one signal group per arm) or stop signs.

    Lights get a signal plan drawn here; stop signs go on the minor arms (the
    other arms' lanes lose their "stop" control).
    """
    rng = b.rng
    ang, lane_w = plan.ang, plan.lane_w
    n = len(ang)
    if plan.control == "light":
        for i in range(n):
            for ln in arms[i].bwd:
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
    elif plan.control == "stop":
        for i in range(n):
            minor = _is_minor(i, ang)
            for k, ln in enumerate(arms[i].bwd):
                if minor:
                    if k == len(arms[i].bwd) - 1:
                        side = ln.xy[-1] + (lane_w / 2 + 0.8) * np.array(
                            [np.sin(ln.heading[-1]), -np.cos(ln.heading[-1])]
                        )
                        b.net.stop_signs.append((side, ln.id))
                else:
                    ln.control = ""
