"""The expert SDC: start pose, route choice (intention) and `sdc_paths`."""

from __future__ import annotations

import numpy as np

from waymax_lite.synthetic.network import LANE_BIKE, RoadNetwork
from waymax_lite.synthetic.polylines import arclength

# Sampling weights of the SDC's manoeuvre where the layout offers it.
MOVEMENT_WEIGHTS = {"straight": 1.0, "left": 1.0, "right": 1.0, "uturn": 0.35}


def enumerate_routes(net: RoadNetwork, start: int, max_len=420.0, max_routes=64):
    """Depth-first lane sequences from `start` (no lane repeated)."""
    out = []
    stack = [([start], net.lane(start).length)]
    while stack and len(out) < max_routes:
        lanes, total = stack.pop()
        succ = net.lane(lanes[-1]).successors
        nxt = [s for s in succ if s not in lanes]
        if total >= max_len or not nxt:
            out.append(lanes)
            continue
        for s in nxt:
            stack.append((lanes + [s], total + net.lane(s).length))
    return out


def route_movement(net, lanes):
    """The first junction manoeuvre along a lane sequence (or 'straight')."""
    ring = 0
    for lid in lanes:
        mv = net.lane(lid).movement
        if mv in ("left", "right", "uturn"):
            return mv
        if mv == "ring":
            ring += 1
        if mv == "exit":
            return f"ring{ring}"
    return "straight"


def travel_lanes(net, incoming_only=False):
    out = []
    for ln in net.lanes:
        if ln.junction or ln.kind == LANE_BIKE:
            continue
        if incoming_only and not ln.incoming:
            continue
        out.append(ln)
    return out


def choose_sdc_start(net: RoadNetwork, rng: np.random.Generator, warmup_s: float):
    """Picks the SDC's lane, arc length on it and its lane sequence.

    Returns `(lane_sequence, s_on_first_lane, movement, waiting)`; `waiting`
    means the SDC starts stopped at the stop line.
    """
    junction = any(ln.junction for ln in net.lanes)
    cands = travel_lanes(net, incoming_only=junction)
    cands = [ln for ln in cands if ln.length > 30.0]
    lane = cands[int(rng.integers(len(cands)))]
    waiting = False
    if junction:
        # Somewhere upstream of the stop line after the warm-up drive, or (for
        # signalised / stop-sign approaches) already waiting at the line.
        v = lane.speed_limit
        before = float(rng.uniform(0.0, 35.0)) + 0.6 * v * warmup_s
        if lane.control in ("light", "stop") and rng.random() < 0.3:
            waiting = True
            before = float(rng.uniform(3.2, 4.0))
        s = max(2.0, lane.length - before)
    else:
        s = float(rng.uniform(0.08, 0.3) * lane.length)
    routes = enumerate_routes(net, lane.id)
    mvs = [route_movement(net, r) for r in routes]
    w = np.array(
        [MOVEMENT_WEIGHTS.get(m, 1.0 if m.startswith("ring") else 0.5) for m in mvs]
    )
    # Equalise: each movement type equally likely, then uniform within it.
    kinds = sorted(set(mvs))
    kind = kinds[
        int(
            rng.choice(
                len(kinds),
                p=np.array([w[[m == k for m in mvs]].max() for k in kinds])
                / sum(w[[m == k for m in mvs]].max() for k in kinds),
            )
        )
    ]
    pick = [r for r, m in zip(routes, mvs, strict=False) if m == kind]
    lanes = pick[int(rng.integers(len(pick)))]
    return lanes, s, kind, waiting


def lane_change_intent(net, lane_id, rng):
    """A desired lane-change side for the SDC on multi-lane roads (or None)."""
    ln = net.lane(lane_id)
    sides = [side for side, t in (("left", ln.left), ("right", ln.right)) if t >= 0]
    if not sides or ln.arm >= 0:
        return None
    if ln.dead_end:
        return None
    if rng.random() < 0.45:
        return sides[int(rng.integers(len(sides)))]
    return None


def build_paths(
    net,
    start_lanes,
    start_xy,
    log_xy,
    log_valid,
    num_paths,
    num_points,
    spacing=1.0,
    route_lanes=None,
):
    """`sdc_paths`-style candidate routes from the SDC's lanes at the log start.

    Args:
      net: the road network.
      start_lanes: lane ids to start from (the SDC's lane and its neighbours).
      start_xy: `(2,)` SDC position at t=0.
      log_xy: `(T, 2)` SDC log; log_valid `(T,)`.
      num_paths, num_points: capacity P, Q.
      spacing: sample spacing [m].
      route_lanes: the lanes the expert SDC drives (planned route incl. lane
        changes); a path is on-route when all its lanes are on that route. The
        path closest to the logged future is on-route in any case.

    Returns:
      dict of numpy arrays x, y, z, ids, valid, arc_length `(P, Q)`, on_route `(P, 1)`.
    """
    P, Q = num_paths, num_points
    out = dict(
        x=np.full((P, Q), -1.0, np.float32),
        y=np.full((P, Q), -1.0, np.float32),
        z=np.full((P, Q), -1.0, np.float32),
        ids=np.full((P, Q), -1, np.int32),
        valid=np.zeros((P, Q), bool),
        arc_length=np.full((P, Q), -1.0, np.float32),
        on_route=np.zeros((P, 1), bool),
    )
    cands = []
    for lid in start_lanes:
        ln = net.lane(lid)
        k = int(np.argmin(np.linalg.norm(ln.xy - start_xy, axis=1)))
        s0 = max(0.0, ln.s[k] - 8.0)
        for seq in enumerate_routes(
            net, lid, max_len=Q * spacing + s0 + 10, max_routes=P * 3
        ):
            xy, ids = [], []
            for m, l2 in enumerate(seq):
                lx = net.lane(l2).xy
                xy.append(lx if m == 0 else lx[1:])
                ids.append(np.full(len(xy[-1]), l2))
            xy = np.concatenate(xy)
            ids = np.concatenate(ids)
            cum = arclength(xy)
            s = np.arange(s0, min(cum[-1], s0 + Q * spacing), spacing)[:Q]
            if len(s) < 2:
                continue
            px = np.interp(s, cum, xy[:, 0])
            py = np.interp(s, cum, xy[:, 1])
            pid = ids[
                np.clip(np.searchsorted(cum, s, side="right") - 1, 0, len(ids) - 1)
            ]
            cands.append((np.stack([px, py], -1), pid, s - s0))
    if not cands:
        return out
    # Distance of the logged future to each candidate.
    fut = log_xy[10:][log_valid[10:]]
    scores = []
    for xy, _, _ in cands:
        d = np.min(np.linalg.norm(fut[:, None] - xy[None], axis=-1), axis=1)
        scores.append((float(np.mean(d)), float(np.max(d))))
    best = int(np.argmin([s[0] for s in scores]))
    if route_lanes is not None:
        on_route = [set(np.unique(c[1]).tolist()) <= set(route_lanes) for c in cands]
    else:
        on_route = [s[1] < 1.5 for s in scores]
    if any(on_route):
        best = int(np.argmax(on_route))
    on_route[best] = True
    order = [best] + [i for i in range(len(cands)) if i != best]
    order = order[:P]
    # Shuffle deterministically so the on-route path is not always first.
    rng = np.random.default_rng(
        len(cands) * 7919 + int(1000 * abs(start_xy[0])) % 100003
    )
    perm = rng.permutation(len(order))
    for slot, ci in zip(perm, order, strict=False):
        xy, pid, arc = cands[ci]
        n = len(xy)
        out["x"][slot, :n] = xy[:, 0]
        out["y"][slot, :n] = xy[:, 1]
        out["z"][slot, :n] = 0.0
        out["ids"][slot, :n] = pid
        out["valid"][slot, :n] = True
        out["arc_length"][slot, :n] = arc
        out["on_route"][slot, 0] = on_route[ci]
    return out
