"""Placing the agents of a scenario on its road network (host numpy).

`populate` picks the SDC's start and route (`expert.choose_sdc_start`), biases
the signal phase towards its approach, and places parked cars, vehicles and
cyclists along the lanes and pedestrians on the crossings and sidewalks.
`spawn_sources` lets new vehicles enter on the source lanes during the
simulation. All draws come from the scenario's generator, in a fixed order.
"""

from __future__ import annotations

import numpy as np

from waymax_lite.synthetic import expert, traffic
from waymax_lite.synthetic.config import SyntheticConfig
from waymax_lite.synthetic.network import LANE_BIKE, LANE_DS, PedPath, RoadNetwork
from waymax_lite.synthetic.polylines import arclength

__all__ = ["populate", "source_lanes", "spawn_sources"]


def _vehicle_size(rng, big_ok=True):
    """A random `(length, width, height)` [m]: car, van/SUV or (if `big_ok`) bus."""
    r = rng.random()
    if r < 0.7:
        return (
            float(rng.uniform(4.2, 4.9)),
            float(rng.uniform(1.75, 1.95)),
            float(rng.uniform(1.4, 1.7)),
        )
    if r < 0.92 or not big_ok:
        return (
            float(rng.uniform(4.9, 5.8)),
            float(rng.uniform(1.95, 2.15)),
            float(rng.uniform(1.7, 2.2)),
        )
    return (
        float(rng.uniform(8.0, 12.0)),
        float(rng.uniform(2.4, 2.6)),
        float(rng.uniform(2.8, 3.4)),
    )


# ----------------------------------------------------------------------------
# Population


def _far_from(xy, length, placed, extra=4.0):
    """Whether `xy (2,)` keeps `extra` m between its box and every placed one.

    `placed` = `[(x, y, length)]`; boxes are treated as circles of half their
    length.
    """
    for px, py, pl in placed:
        if np.hypot(xy[0] - px, xy[1] - py) < 0.5 * (length + pl) + extra:
            return False
    return True


def populate(net: RoadNetwork, rng, sim: traffic.Sim, cfg: SyntheticConfig):
    """Adds the SDC and the initial traffic to `sim` (before the warm-up).

    May change `net.signal["offset"]` (the phase of the SDC's light group).

    Args:
      net: the scenario's road network.
      rng: the scenario's generator.
      sim: the (empty) simulation, at `t = -warmup`.
      cfg: the generation options (`warmup_steps`).

    Returns:
      `(sdc, movement, lane_change)`: the SDC's agent index, its planned
      manoeuvre and whether it intends a lane change.
    """
    warm_s = cfg.warmup_steps * traffic.DT
    lanes, s_sdc, movement, waiting = expert.choose_sdc_start(net, rng, warm_s)
    sdc_size = (float(rng.uniform(4.6, 5.2)), float(rng.uniform(1.9, 2.1)), 1.7)
    sdc_params = traffic.sample_params(rng, traffic.VEHICLE, sdc=True)
    # extend the chosen sequence so the SDC never runs out of road
    tail = traffic.random_chain(net, lanes[-1], rng)[1:] if len(lanes) < 10 else []
    route = traffic.build_route(net, lanes + tail, a_lat=sdc_params.a_lat)
    lim = net.lane(lanes[0]).speed_limit
    v_sdc = 0.0 if waiting else float(lim * rng.uniform(0.5, 0.95))
    sdc = sim.add_mover(route, s_sdc, v_sdc, sdc_size, traffic.VEHICLE, sdc_params)
    sim.is_sdc = sdc
    if net.signal is not None:
        # Bias the signal phase so the SDC's approach often turns green soon.
        groups = [
            net.lights[net.lane(lid).light]["group"]
            for lid in lanes
            if net.lane(lid).light >= 0
        ]
        if groups:
            sg = net.signal
            period = sg["green"] + sg["yellow"] + sg["all_red"]
            cycle = period * sg["groups"]
            x = float(rng.uniform(-12.0, sg["green"]))
            if waiting:
                x = float(rng.uniform(-30.0, -4.0))  # red for a while longer
            # phase time of the SDC's group at log start t=0
            sg["offset"] = float((x + groups[0] * period) % cycle)
    side = expert.lane_change_intent(net, lanes[0], rng)
    if side is not None:
        sim.lc_intent[sdc] = (sim.t + warm_s + float(rng.uniform(0.5, 4.0)), side)
    placed = [(sim.pose[sdc][0], sim.pose[sdc][1], sdc_size[0] + 6.0)]
    density = float(rng.uniform(0.35, 1.0))
    # Parked cars.
    for xy, yaw in net.parking:
        if rng.random() < 0.55:
            size = _vehicle_size(rng, big_ok=False)
            if _far_from(xy, size[0], placed, 1.0):
                sim.add_parked(xy, yaw, size)
                placed.append((xy[0], xy[1], size[0]))
    # Moving vehicles and cyclists on lanes.
    for ln in net.lanes:
        if ln.junction:
            continue
        bike = ln.kind == LANE_BIKE
        s = float(rng.uniform(2.0, 25.0))
        while s < ln.length - 8.0:
            otype = traffic.CYCLIST if bike else traffic.VEHICLE
            size = (
                (1.8, 0.7, 1.7)
                if bike
                else _vehicle_size(rng, big_ok=not ln.incoming or ln.arm < 0)
            )
            k = min(int(s / LANE_DS), len(ln.xy) - 1)
            xy = ln.xy[k]
            if _far_from(xy, size[0], placed, 5.0):
                params = traffic.sample_params(rng, otype)
                chain = traffic.random_chain(net, ln.id, rng)
                if size[0] > 7.0:
                    chain = [c for c in chain[:1]]
                    nxt = chain
                    while True:
                        succ = [
                            x
                            for x in net.lane(nxt[-1]).successors
                            if net.lane(x).movement in ("straight",)
                        ]
                        if not succ or len(nxt) > 8:
                            break
                        nxt = nxt + [succ[0]]
                    chain = nxt
                r = traffic.build_route(net, chain, a_lat=params.a_lat)
                v = float(
                    min(ln.speed_limit * params.v0_factor, ln.speed_limit)
                    * rng.uniform(0.5, 0.95)
                )
                if bike:
                    v = float(rng.uniform(3.0, 5.5))
                # slower when a stop line is near
                d_end = ln.length - s
                if ln.control or ln.dead_end or (ln.incoming and ln.arm >= 0):
                    v = min(
                        v, float(np.sqrt(max(0.0, 2 * 1.5 * max(d_end - 6.0, 0.0))))
                    )
                sim.add_mover(r, s, v, size, otype, params)
                placed.append((xy[0], xy[1], size[0]))
            gap = (float(rng.uniform(8.0, 40.0)) / density) * (3.0 if bike else 1.0)
            s += gap
    # Pedestrians.
    for path in net.ped_paths:
        n_p = int(rng.choice([0, 1, 2, 3], p=[0.25, 0.4, 0.25, 0.1]))
        # distinct lateral lanes across the crosswalk so pedestrians never collide
        lats = rng.permutation([-1.5, -0.5, 0.5, 1.5])[:n_p]
        for lat in lats:
            xy = path.xy
            lat = float(lat + rng.uniform(-0.1, 0.1))
            d = xy[-1] - xy[0]
            nrm = np.array([-d[1], d[0]]) / np.linalg.norm(d)
            shifted = xy + lat * nrm
            if rng.random() < 0.5:
                shifted = shifted[::-1]
                zone = path.zone and (
                    path.zone[0],
                    -path.zone[1],
                    path.zone[2],
                    path.zone[3],
                )
            else:
                zone = path.zone
            p = PedPath(shifted, path.start_s, zone)
            s0 = float(rng.uniform(0.0, path.start_s))
            sim.add_ped(
                p,
                s0,
                float(rng.uniform(1.1, 1.6)),
                (float(rng.uniform(0.5, 0.8)),) * 2 + (1.7,),
                wait=float(rng.uniform(0.0, 8.0)),
            )
    for sw in net.sidewalks:
        if rng.random() < 0.25:
            cum = arclength(sw)
            p = PedPath(sw, 0.0, None)
            s0 = float(rng.uniform(0, cum[-1] * 0.7))
            sim.add_ped(
                p, s0, float(rng.uniform(1.0, 1.6)), (0.7, 0.7, 1.7), sidewalk=True
            )
    return sdc, movement, side is not None


def source_lanes(net: RoadNetwork) -> list:
    """The lanes that new traffic enters the map on."""
    return [
        ln
        for ln in net.lanes
        if not (ln.junction or ln.predecessors or ln.kind == LANE_BIKE)
    ]


def spawn_sources(net, rng, sim: traffic.Sim, rate, sources=None):
    """One step of new traffic entering at the start of the source lanes.

    Each source lane spawns a vehicle with probability `rate * DT` when no
    mover is within 25 m of its start.

    Args:
      net: the road network; rng: the scenario's generator; sim: the
        simulation written to.
      rate: spawns per second per source lane.
      sources: the source lanes (`source_lanes(net)` when None).
    """
    for ln in source_lanes(net) if sources is None else sources:
        if rng.random() > rate * traffic.DT:
            continue
        start = ln.xy[0]
        ok = True
        for j in range(len(sim.kind)):
            if sim.active[j] and sim.kind[j] == traffic.MOVER:
                if (
                    np.hypot(sim.pose[j][0] - start[0], sim.pose[j][1] - start[1])
                    < 25.0
                ):
                    ok = False
                    break
        if not ok:
            continue
        size = _vehicle_size(rng, big_ok=False)
        params = traffic.sample_params(rng, traffic.VEHICLE)
        r = traffic.build_route(
            net, traffic.random_chain(net, ln.id, rng), a_lat=params.a_lat
        )
        sim.add_mover(
            r,
            size[0] / 2 + 0.5,
            float(ln.speed_limit * 0.7),
            size,
            traffic.VEHICLE,
            params,
        )
