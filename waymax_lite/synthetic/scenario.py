"""Assembles generated traffic into WOMD-layout `SimulatorState`s."""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp
import numpy as np

from waymax_lite import datatypes
from waymax_lite.synthetic import expert, roads, splits, traffic

NUM_T = datatypes.NUM_TIMESTEPS
DEFAULT_LAYOUT_WEIGHTS = (
    ("straight", 0.12),
    ("curve", 0.10),
    ("s_bend", 0.08),
    ("merge", 0.08),
    ("four_way", 0.27),
    ("t_junction", 0.18),
    ("roundabout", 0.17),
)


@dataclasses.dataclass(frozen=True)
class SyntheticConfig:
    """Capacities and options of generated scenarios.

    Attributes:
      max_num_objects: object slots A.
      max_num_rg_points: roadgraph capacity R.
      num_traffic_lights: light slots L.
      include_sdc_paths: record candidate routes as `sdc_paths` (else all invalid).
      num_paths, points_per_path: `sdc_paths` capacity P x Q (1 m spacing).
      observation_noise: std [m] of Gaussian noise on logged x/y of non-SDC
        objects (yaw noise = noise / 5 rad); 0 = clean logs.
      layouts: `(name, weight)` pairs of the layouts to sample.
      warmup_steps: simulated 10 Hz steps before the first logged step.
      sensor_range: objects farther than this from the SDC are invalid [m].
      max_attempts: re-draws (with attempt-indexed seeds) of a scene whose SDC
        would overlap, go off-road or leave the map.
    """

    max_num_objects: int = 32
    max_num_rg_points: int = 4000
    num_traffic_lights: int = 16
    include_sdc_paths: bool = True
    num_paths: int = 8
    points_per_path: int = 200
    observation_noise: float = 0.0
    layouts: tuple = DEFAULT_LAYOUT_WEIGHTS
    warmup_steps: int = 40
    sensor_range: float = 80.0
    max_attempts: int = 4

    def __post_init__(self):
        for name in (
            "max_num_objects",
            "max_num_rg_points",
            "num_traffic_lights",
            "num_paths",
            "points_per_path",
        ):
            v = getattr(self, name)
            if not isinstance(v, int) or v < 1:
                raise ValueError(
                    f"SyntheticConfig.{name} must be a positive int, got {v!r}"
                )
        names = [n for n, _ in self.layouts]
        bad = [n for n in names if n not in roads.LAYOUTS]
        if bad or not names:
            raise ValueError(f"unknown layouts {bad}; expected some of {roads.LAYOUTS}")


@dataclasses.dataclass
class ScenarioInfo:
    """Host-side facts about one generated scenario."""

    split: str
    index: int
    scenario_id: str
    layout: str
    movement: str  # planned SDC manoeuvre (straight/left/right/uturn/ringN)
    intention: int  # waymax_lite.evaluation intention class of the SDC log
    intention_name: str
    attempts: int
    num_objects: int  # valid tracks kept
    dropped_overlap: int  # non-SDC tracks removed because their boxes overlapped
    dropped_offroad: int  # vehicles removed because a corner left the road
    raw_vehicle_offroad_steps: int  # before removal: offroad vehicle-steps
    raw_vehicle_steps: int
    sdc_lane_change: bool
    window: int = 0  # index of the window within its episode (generate_windows)
    network: roads.RoadNetwork = dataclasses.field(repr=False, default=None)


import collections  # noqa: E402

_FAILS = collections.Counter()  # re-draw reasons (diagnostics only)


class GenerationError(RuntimeError):
    pass


# ----------------------------------------------------------------------------
# Sizes of objects


def _vehicle_size(rng, big_ok=True):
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
    for px, py, pl in placed:
        if np.hypot(xy[0] - px, xy[1] - py) < 0.5 * (length + pl) + extra:
            return False
    return True


def _populate(net, rng, sim: traffic.Sim, cfg: SyntheticConfig):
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
        bike = ln.kind == roads.LANE_BIKE
        s = float(rng.uniform(2.0, 25.0))
        while s < ln.length - 8.0:
            otype = traffic.CYCLIST if bike else traffic.VEHICLE
            size = (
                (1.8, 0.7, 1.7)
                if bike
                else _vehicle_size(rng, big_ok=not ln.incoming or ln.arm < 0)
            )
            k = min(int(s / roads.LANE_DS), len(ln.xy) - 1)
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
            p = roads.PedPath(shifted, path.start_s, zone)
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
            cum = roads.arclength(sw)
            p = roads.PedPath(sw, 0.0, None)
            s0 = float(rng.uniform(0, cum[-1] * 0.7))
            sim.add_ped(
                p, s0, float(rng.uniform(1.0, 1.6)), (0.7, 0.7, 1.7), sidewalk=True
            )
    return sdc, movement, side is not None


def _source_lanes(net) -> list:
    """The lanes that new traffic enters the map on."""
    return [
        ln
        for ln in net.lanes
        if not (ln.junction or ln.predecessors or ln.kind == roads.LANE_BIKE)
    ]


def _spawn_sources(net, rng, sim: traffic.Sim, rate, sources=None):
    for ln in _source_lanes(net) if sources is None else sources:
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


# ----------------------------------------------------------------------------
# Checks of the log (numpy versions of the waymax_lite metrics)


def _corners(x, y, yaw, length, width):
    c, s = np.cos(yaw), np.sin(yaw)
    hl, hw = length / 2, width / 2
    dx = np.stack([hl, hl, -hl, -hl], -1)
    dy = np.stack([-hw, hw, hw, -hw], -1)
    cx = x[..., None] + dx * c[..., None] - dy * s[..., None]
    cy = y[..., None] + dx * s[..., None] + dy * c[..., None]
    return np.stack([cx, cy], -1)  # (..., 4, 2)


def _sat_overlap(ca, cb):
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
    """All overlapping (object, object) pairs over time: `(K, 3)` rows (t, i, j)."""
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
    ca = _corners(x[a, t], y[a, t], yaw[a, t], length[a], width[a])
    cb = _corners(x[b, t], y[b, t], yaw[b, t], length[b], width[b])
    hit = _sat_overlap(ca, cb)
    return np.stack([t[hit], a[hit], b[hit]], -1).astype(int).reshape(-1, 3)


def edge_signed_distance(q, edges):
    """waymax offroad signed distance of points `q (Q, 2)` to edge samples.

    `edges` = (xy (R, 2), dir (R, 2), ids (R,), tree). Positive = off-road.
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


# ----------------------------------------------------------------------------
# Roadgraph


def _dirs(xy):
    d = np.diff(xy, axis=0)
    n = np.linalg.norm(d, axis=1, keepdims=True)
    d = np.where(n > 1e-9, d / np.maximum(n, 1e-9), 0.0)
    return np.concatenate([d, np.zeros((1, 2))])


def build_roadgraph(net: roads.RoadNetwork, capacity: int):
    """Roadgraph samples (~1 m) in WOMD order; coarser lines/lanes if over capacity."""
    next_id = max(ln.id for ln in net.lanes) + 1
    lines, edges, other = [], [], []
    for xy, t in net.lines:
        lines.append((xy, t, next_id))
        next_id += 1
    for xy, t in net.edges:
        edges.append((xy, t, next_id))
        next_id += 1
    for xy, _ in net.stop_signs:
        other.append((np.asarray(xy)[None], roads.STOP_SIGN, next_id))
        next_id += 1
    for poly in net.crosswalks:
        other.append((poly, roads.CROSSWALK, next_id))
        next_id += 1
    for poly in net.speed_bumps:
        other.append((poly, roads.SPEED_BUMP, next_id))
        next_id += 1
    lanes = [(ln.xy, ln.kind, ln.id) for ln in net.lanes]

    def sample(feats, spacing):
        out = []
        for xy, t, i in feats:
            p = xy if len(xy) == 1 else roads.resample(xy, spacing)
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
        [f for f in feats if f[1] in roads_lane_types]
        + [f for f in feats if f[1] in (15, 16)]
        + [f for f in feats if f[1] in (17, 18, 19)]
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
        dd = _dirs(p) if m > 1 else np.zeros((1, 2))
        x[k : k + m], y[k : k + m] = p[:, 0], p[:, 1]
        z[k : k + m] = 0.0
        dx[k : k + m], dy[k : k + m], dz[k : k + m] = dd[:, 0], dd[:, 1], 0.0
        types[k : k + m], ids[k : k + m], valid[k : k + m] = t, i, True
        k += m
    return dict(
        x=x, y=y, z=z, dir_x=dx, dir_y=dy, dir_z=dz, types=types, ids=ids, valid=valid
    )


roads_lane_types = (1, 2, 3)


# ----------------------------------------------------------------------------
# Generation


def _choose_layout(rng, cfg):
    names = [n for n, _ in cfg.layouts]
    w = np.array([float(wt) for _, wt in cfg.layouts])
    return names[int(rng.choice(len(names), p=w / w.sum()))]


def _simulate(split, index, attempt, cfg, extra_steps=0):
    return _simulate_many(split, [(index, attempt)], cfg, extra_steps)[0]


def _simulate_many(split, jobs, cfg, extra_steps=0):
    """The traffic of episodes `jobs = [(index, attempt), ...]`, stepped together.

    Each episode is exactly what it would be alone (its own generator,
    network and agents); batching only shares the array work of a step.
    Returns one `(rng, net, sim, sdc, layout, movement, lc, sdc_lanes)` per job.
    """
    table = traffic.RouteTable(64 * len(jobs))
    eps = []
    for index, attempt in jobs:
        # The layout is drawn from the attempt-0 stream so re-draws keep the
        # layout mix.
        layout = _choose_layout(splits.scenario_rng(split, index, 0), cfg)
        rng = splits.scenario_rng(split, index, attempt)
        if attempt == 0:
            _choose_layout(rng, cfg)
        net = roads.build_network(layout, rng)
        t0 = -cfg.warmup_steps * traffic.DT
        sim = traffic.Sim(net, rng, t0, table)
        sdc, movement, lc = _populate(net, rng, sim, cfg)
        rate = float(rng.uniform(0.05, 0.3))
        eps.append((rng, net, sim, sdc, layout, movement, lc, [], rate))
    sims = [ep[2] for ep in eps]
    sources = [_source_lanes(ep[1]) for ep in eps]
    total = cfg.warmup_steps + NUM_T + extra_steps
    for k in range(total):
        for (rng, net, sim, sdc, *_, sdc_lanes, rate), src in zip(
            eps, sources, strict=True
        ):
            if k >= cfg.warmup_steps:
                sim.record()
                sdc_lanes.append(sim.lane_of(sdc) if sim.active[sdc] else -1)
            if k < total - 1:
                _spawn_sources(net, rng, sim, rate, src)
        if k < total - 1:
            traffic.step_all(sims)
    return [ep[:-1] for ep in eps]


@dataclasses.dataclass
class _EpisodeLogs:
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


def _episode_logs(sim, sdc, cfg, edges) -> _EpisodeLogs:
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
    valid &= d <= cfg.sensor_range
    valid[sdc] = H[sdc, :, 5] > 0.5
    otype = np.array(sim.otype)
    vehicle = (otype == traffic.VEHICLE) & (np.arange(n) != sdc)
    checked = valid & (vehicle | (np.arange(n) == sdc))[:, None]
    offroad = np.zeros_like(valid)
    if len(edges[0]) and checked.any():
        ii, tt = np.nonzero(checked)
        c = _corners(x[ii, tt], y[ii, tt], yaw[ii, tt], size[ii, 0], size[ii, 1])
        sd = edge_signed_distance(c.reshape(-1, 2), edges).reshape(-1, 4)
        offroad[ii, tt] = (sd > 0).any(1)
    overlaps = overlap_pairs(x, y, yaw, size[:, 0], size[:, 1], valid)
    return _EpisodeLogs(x, y, yaw, vx, vy, valid, size, vehicle, offroad, overlaps)


def _edge_arrays(rg):
    m = rg["valid"] & ((rg["types"] == 15) | (rg["types"] == 16))
    xy = np.stack([rg["x"], rg["y"]], -1)
    d = np.stack([rg["dir_x"], rg["dir_y"]], -1)
    # keep the original indices so i-1 semantics match waymax (ids check)
    from scipy.spatial import cKDTree

    exy = xy[m].astype(np.float64)
    return (
        exy,
        d[m].astype(np.float64),
        rg["ids"][m],
        cKDTree(exy if len(exy) else np.zeros((1, 2))),
    )


def generate_flat(split: str, index: int, cfg: SyntheticConfig = SyntheticConfig()):
    """Generates scenario `index` of `split` as a dict of numpy arrays + info."""
    return generate_windows(split, index, cfg)[0]


def generate_windows(
    split: str,
    index: int,
    cfg: SyntheticConfig = SyntheticConfig(),
    num_windows: int = 1,
    stride: int = 30,
):
    """Several WOMD-layout windows of one longer simulated episode.

    The traffic of scenario `index` is simulated for `91 + (num_windows - 1) *
    stride` logged steps; window w is the 91 steps starting at `w * stride`,
    assembled like a scenario of its own (objects, routes, lights and
    `sdc_paths` as seen from that window; current index 10). A window whose SDC
    leaves the map, goes off-road or overlaps another object is dropped; when
    all are dropped the episode is re-drawn (up to `cfg.max_attempts`).
    `num_windows=1` is exactly `generate_flat`.

    Returns:
      A non-empty list of `(flat, ScenarioInfo)`; `info.window` is w.

    Raises:
      GenerationError: when no attempt yields an accepted window.
    """

    if num_windows < 1 or stride < 1:
        raise ValueError(
            f"need num_windows >= 1 and stride >= 1, got {num_windows}, {stride}"
        )
    extra = (num_windows - 1) * stride
    last_err = None
    for attempt in range(cfg.max_attempts):
        sim_out = _simulate(split, index, attempt, cfg, extra_steps=extra)
        out, last_err = _episode_windows(
            split, index, cfg, sim_out, attempt, num_windows, stride, last_err
        )
        if out:
            return out
    raise GenerationError(f"scenario {index} of {split}: {last_err} in all attempts")


def generate_windows_batch(
    split: str,
    indices,
    cfg: SyntheticConfig = SyntheticConfig(),
    num_windows: int = 1,
    stride: int = 30,
) -> list:
    """`generate_windows` for several episodes, simulated together (faster).

    The episodes' traffic is stepped in lockstep so that the array work of a
    step is shared; every episode (and each re-draw) is bit-identical to
    `generate_windows(split, index, cfg, num_windows, stride)`.

    Returns:
      One list per index, in order: its `(flat, ScenarioInfo)` windows, or
      `[]` where `generate_windows` raises `GenerationError`.
    """
    if num_windows < 1 or stride < 1:
        raise ValueError(
            f"need num_windows >= 1 and stride >= 1, got {num_windows}, {stride}"
        )
    indices = [int(i) for i in indices]
    extra = (num_windows - 1) * stride
    results = {i: [] for i in indices}
    last_err = dict.fromkeys(indices)
    pending = list(dict.fromkeys(indices))
    for attempt in range(cfg.max_attempts):
        if not pending:
            break
        sim_outs = _simulate_many(
            split, [(i, attempt) for i in pending], cfg, extra_steps=extra
        )
        retry = []
        for index, sim_out in zip(pending, sim_outs, strict=True):
            out, last_err[index] = _episode_windows(
                split,
                index,
                cfg,
                sim_out,
                attempt,
                num_windows,
                stride,
                last_err[index],
            )
            if out:
                results[index] = out
            else:
                retry.append(index)
        pending = retry
    return [results[i] for i in indices]


def _episode_windows(
    split, index, cfg, sim_out, attempt, num_windows, stride, last_err
):
    """The accepted windows of one simulated episode, and the last rejection."""
    from waymax_lite import evaluation

    # The roadgraph depends on the network only: built once per episode.
    rg = build_roadgraph(sim_out[1], cfg.max_num_rg_points)
    logs = _episode_logs(sim_out[2], sim_out[3], cfg, _edge_arrays(rg))
    out = []
    for w in range(num_windows):
        if num_windows == 1:
            rng = sim_out[0]
        else:  # each window its own stream: independent of the others
            seed = splits.get_split(split).seed
            rng = np.random.default_rng(
                np.random.SeedSequence([seed, int(index), attempt, 1000 + w])
            )
        res = _window(
            split, index, cfg, sim_out, rg, logs, rng, w * stride, attempt, evaluation
        )
        if isinstance(res, str):
            last_err = res
            _FAILS[res] += 1
            continue
        res[1].window = w
        out.append(res)
    return out, last_err


def _window(split, index, cfg, sim_out, rg, logs, rng, start, attempt, evaluation):
    """One accepted window `(flat, info)`, or the reason (str) it is rejected.

    `rg` is the episode's roadgraph (`build_roadgraph`; the window's flat gets
    its own copy), `logs` its `_EpisodeLogs`.
    """
    _, net, sim, sdc, layout, movement, lc, sdc_lanes = sim_out
    steps = slice(start, start + NUM_T)
    x, y, yaw, vx, vy, valid = (
        a[:, steps].copy()
        for a in (logs.x, logs.y, logs.yaw, logs.vx, logs.vy, logs.valid)
    )
    size = logs.size
    if not valid[sdc].all():
        return "sdc left the map"
    rg = {k: v.copy() for k, v in rg.items()}
    if logs.offroad[sdc, steps].any():
        return "sdc offroad"
    n = len(sim.kind)
    # vehicles offroad (raw rate) -> removed
    m = valid & logs.vehicle[:, None]
    raw_steps = int(m.sum())
    raw_off = dropped_off = 0
    dropped = np.zeros(n, bool)
    if raw_steps:
        off_steps = logs.offroad[:, steps] & m
        raw_off = int(off_steps.sum())
        dropped = off_steps.any(1)
        valid[dropped] = False
        dropped_off = int(dropped.sum())
    t, i, j = logs.overlaps.T
    in_window = (t >= start) & (t < start + NUM_T) & ~dropped[i] & ~dropped[j]
    pairs = logs.overlaps[in_window] - np.array([start, 0, 0])
    if len(pairs) and (pairs[:, 1:] == sdc).any() and attempt < cfg.max_attempts - 1:
        return "sdc overlap"
    dropped_ov = 0
    while len(pairs):
        cnt = np.bincount(pairs[:, 1:].ravel(), minlength=n)
        cnt[sdc] = -1
        worst = int(np.argmax(cnt))
        valid[worst] = False
        dropped_ov += 1
        keep = (pairs[:, 1] != worst) & (pairs[:, 2] != worst)
        pairs = pairs[keep]
    flat, info = _assemble(
        split,
        index,
        cfg,
        rng,
        net,
        sim,
        sdc,
        layout,
        movement,
        lc,
        sdc_lanes[start : start + NUM_T],
        x,
        y,
        yaw,
        vx,
        vy,
        valid,
        size,
        rg,
        evaluation,
        t_offset=start,
    )
    info.attempts = attempt + 1
    info.dropped_overlap = dropped_ov
    info.dropped_offroad = dropped_off
    info.raw_vehicle_offroad_steps = raw_off
    info.raw_vehicle_steps = raw_steps
    return flat, info


def _assemble(
    split,
    index,
    cfg,
    rng,
    net,
    sim,
    sdc,
    layout,
    movement,
    lc,
    sdc_lanes,
    x,
    y,
    yaw,
    vx,
    vy,
    valid,
    size,
    rg,
    evaluation,
    t_offset=0,
):
    n = len(sim.kind)
    A = cfg.max_num_objects
    alive = valid.any(1)
    cur = valid[:, 10]
    dist10 = np.hypot(x[:, 10] - x[sdc, 10], y[:, 10] - y[sdc, 10])
    dist_any = np.where(valid, np.hypot(x - x[sdc], y - y[sdc]), np.inf).min(1)
    otype = np.array(sim.otype)
    moved = np.array(
        [
            np.ptp(x[i][valid[i]]) + np.ptp(y[i][valid[i]]) if valid[i].any() else 0.0
            for i in range(n)
        ]
    )
    cands = [i for i in range(n) if alive[i]]
    # modeled: SDC + up to 7 nearby tracks valid now and for most of the future
    modeled = [sdc]
    pool = sorted(
        [
            i
            for i in cands
            if i != sdc
            and cur[i]
            and valid[i, 10:].sum() >= 40
            and (moved[i] > 2.0 or dist10[i] < 25.0)
        ],
        key=lambda i: dist10[i],
    )
    modeled += pool[:7]
    context = sorted(
        [i for i in cands if i not in modeled],
        key=lambda i: (not cur[i], dist_any[i], -valid[i].sum()),
    )
    ids = rng.choice(np.arange(1, 10000), size=n, replace=False)
    modeled_sorted = sorted(modeled, key=lambda i: ids[i])
    slots = (modeled_sorted + context)[:A]
    m = len(slots)
    sl = np.array(slots, int)
    T = NUM_T

    def pad_f(a, fill=-1.0):
        out = np.full((A, T), fill, np.float32)
        out[:m] = a[sl]
        return out

    v = np.zeros((A, T), bool)
    v[:m] = valid[sl]
    xs, ys, yaws = x.copy(), y.copy(), yaw.copy()
    if cfg.observation_noise > 0:
        nrng = np.random.default_rng(
            np.random.SeedSequence([splits.get_split(split).seed, index, 99])
        )
        noise = nrng.normal(0, cfg.observation_noise, (2,) + x.shape)
        noise[:, sdc] = 0.0
        xs = xs + noise[0]
        ys = ys + noise[1]
        yaws = yaws + noise[0] / 5.0 * (np.arange(n) != sdc)[:, None]
    yaws = (yaws + np.pi) % (2 * np.pi) - np.pi
    traj = dict(
        x=pad_f(xs),
        y=pad_f(ys),
        z=pad_f(np.zeros_like(x)),
        vel_x=pad_f(vx),
        vel_y=pad_f(vy),
        yaw=pad_f(yaws),
    )
    for k in traj:
        traj[k] = np.where(v, traj[k], np.float32(-1.0))
    traj["valid"] = v
    ts = np.broadcast_to(
        (np.arange(T) * datatypes.TIMESTEP_MICROS_INTERVAL).astype(np.int32), (A, T)
    )
    traj["timestamp_micros"] = np.where(v, ts, np.int32(-1)).astype(np.int32)
    ever = v.any(1)
    for k, col in (("length", 0), ("width", 1), ("height", 2)):
        a = np.full((A, T), -1.0, np.float32)
        a[:m] = size[sl, col][:, None]
        a[~ever] = -1.0
        traj[k] = a
    meta = dict(
        ids=np.full(A, -1, np.int32),
        object_types=np.zeros(A, np.int32),
        is_sdc=np.zeros(A, bool),
        is_modeled=np.zeros(A, bool),
        is_valid=np.zeros(A, bool),
        objects_of_interest=np.zeros(A, bool),
        is_controlled=np.zeros(A, bool),
    )
    meta["ids"][:m] = ids[sl]
    meta["object_types"][:m] = otype[sl]
    meta["is_sdc"][:m] = sl == sdc
    meta["is_modeled"][:m] = np.isin(sl, modeled)
    meta["is_valid"][:m] = ever[:m]
    # objects of interest: the nearest moving agent interacting with the SDC
    near = [i for i in pool if dist10[i] < 30.0][:1]
    meta["objects_of_interest"][:m] = np.isin(sl, near)
    # traffic lights
    L = cfg.num_traffic_lights
    tl = dict(
        x=np.full((L, T), -1.0, np.float32),
        y=np.full((L, T), -1.0, np.float32),
        z=np.full((L, T), -1.0, np.float32),
        state=np.zeros((L, T), np.int32),
        lane_ids=np.full((L, T), -1, np.int32),
        valid=np.zeros((L, T), bool),
    )
    times = (np.arange(T) + t_offset) * traffic.DT
    for k, light in enumerate(net.lights[:L]):
        tl["x"][k], tl["y"][k], tl["z"][k] = light["xy"][0], light["xy"][1], 0.0
        tl["state"][k] = [
            traffic.light_state(net.signal, light["group"], t) for t in times
        ]
        tl["lane_ids"][k] = light["lane"]
        tl["valid"][k] = True
    # paths
    P, Q = cfg.num_paths, cfg.points_per_path
    if cfg.include_sdc_paths:
        lane0 = sdc_lanes[0]
        ln0 = net.lane(lane0)
        starts = [lane0] + [t for t in (ln0.left, ln0.right) if t >= 0]
        paths = expert.build_paths(
            net,
            starts,
            np.array([x[sdc, 0], y[sdc, 0]]),
            np.stack([x[sdc], y[sdc]], -1),
            valid[sdc],
            P,
            Q,
            route_lanes=list(sim.route[sdc].lanes) + list(sdc_lanes),
        )
    else:
        paths = expert.build_paths(
            net, [], np.zeros(2), np.zeros((T, 2)), np.zeros(T, bool), P, Q
        )
    sid = splits.scenario_id(split, index)
    flat = dict(
        log={k: traj[k] for k in traj},
        meta=meta,
        roadgraph=rg,
        lights=tl,
        paths=paths,
        scenario_id=datatypes.encode_scenario_id(sid),
    )
    sdc_slot = int(np.nonzero(sl == sdc)[0][0])
    intent = evaluation.intention_class(
        np.stack([traj["x"][sdc_slot], traj["y"][sdc_slot]], -1),
        traj["yaw"][sdc_slot],
        v[sdc_slot],
    )
    info = ScenarioInfo(
        split=split,
        index=int(index),
        scenario_id=sid,
        layout=layout,
        movement=movement,
        intention=int(intent),
        intention_name=evaluation.INTENTION_CLASSES[intent],
        attempts=1,
        num_objects=int(ever.sum()),
        dropped_overlap=0,
        dropped_offroad=0,
        raw_vehicle_offroad_steps=0,
        raw_vehicle_steps=0,
        sdc_lane_change=bool(lc),
        network=net,
    )
    return flat, info


# ----------------------------------------------------------------------------
# numpy dict <-> SimulatorState


def state_from_flat(
    flat: dict, timestep: int = datatypes.CURRENT_INDEX
) -> datatypes.SimulatorState:
    """Builds a `SimulatorState` (any leading batch dims) from `generate_flat` arrays.

    The sim trajectory equals the log up to `timestep` and holds sentinels after.
    """
    log = flat["log"]
    T = log["x"].shape[-1]
    keep = np.arange(T) <= timestep
    sim = {}
    for k, a in log.items():
        if k == "valid":
            sim[k] = a & keep
        else:
            sim[k] = np.where(keep, a, np.asarray(-1, a.dtype))
    batch = log["x"].shape[:-2]
    j = lambda d: {k: jnp.asarray(v) for k, v in d.items()}  # noqa: E731
    return datatypes.SimulatorState(
        sim_trajectory=datatypes.Trajectory(**j(sim)),
        log_trajectory=datatypes.Trajectory(**j(log)),
        log_traffic_light=datatypes.TrafficLights(**j(flat["lights"])),
        object_metadata=datatypes.ObjectMetadata(**j(flat["meta"])),
        roadgraph_points=datatypes.RoadgraphPoints(**j(flat["roadgraph"])),
        sdc_paths=datatypes.Paths(**j(flat["paths"])),
        timestep=jnp.full(batch, timestep, jnp.int32),
        scenario_id=jnp.asarray(flat["scenario_id"], jnp.uint8),
    )


def stack_flat(flats: list) -> dict:
    """Stacks `generate_flat` dicts along a new leading axis."""
    out = {}
    for key, val in flats[0].items():
        if isinstance(val, dict):
            out[key] = {k: np.stack([f[key][k] for f in flats]) for k in val}
        else:
            out[key] = np.stack([f[key] for f in flats])
    return out


def generate_scenario(
    split: str, index: int, config: SyntheticConfig = SyntheticConfig()
):
    """Scenario `index` of `split` -> `(SimulatorState, ScenarioInfo)`.

    Deterministic: the same `(split, index, config)` gives bit-identical arrays.
    """
    flat, info = generate_flat(split, index, config)
    return state_from_flat(flat), info


def generate_batch(
    split: str,
    indices,
    config: SyntheticConfig = SyntheticConfig(),
    num_workers: int = 0,
):
    """Scenes `indices` of `split` -> `(SimulatorState (B, ...), [ScenarioInfo])`.

    `num_workers > 0` generates in a process pool (same results as serial).
    """
    indices = [int(i) for i in indices]
    if num_workers > 0:
        import concurrent.futures as cf
        import multiprocessing as mp

        ctx = mp.get_context("spawn")
        with cf.ProcessPoolExecutor(num_workers, mp_context=ctx) as ex:
            res = list(
                ex.map(
                    _flat_no_net,
                    [split] * len(indices),
                    indices,
                    [config] * len(indices),
                )
            )
    else:
        res = [generate_flat(split, i, config) for i in indices]
    flats = [r[0] for r in res]
    infos = [r[1] for r in res]
    return state_from_flat(stack_flat(flats)), infos


def _flat_no_net(split, index, config):
    flat, info = generate_flat(split, index, config)
    info.network = None
    return flat, info
