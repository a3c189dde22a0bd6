"""Traffic simulation on a `RoadNetwork` (host numpy, 10 Hz).

Movers (vehicles, cyclists, the SDC) follow lane-graph routes in Frenet
coordinates (arc length `s` along the route, lateral offset `d` used only while
changing lanes). Longitudinal control is IDM against (a) the nearest obstacle
whose box lies in the path ahead (any object type, pedestrians predicted 2 s
ahead), (b) virtual stop lines: red/amber lights, stop signs, occupied or
unsafe junction conflicts, lane ends. Lane changes are MOBIL-style (incentive
with politeness, gap acceptance with a safe deceleration bound). Pedestrians
walk along crosswalk / jaywalk / sidewalk paths and only step onto the road
when every approaching vehicle can still stop comfortably.

Several simulations can be stepped together (`step_all` over simulations that
share a `RouteTable`): the array work of a step (look-ahead windows, leaders,
desired speeds, poses) then runs once for all of them, while each agent's
decisions stay sequential within its own simulation. The results are
bit-identical to stepping each simulation alone; the scalar code keeps the
operations (and Python vs numpy power / hypot calls) of the per-agent
formulation, since those round differently.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from waymax_lite.synthetic.network import LANE_DS, PedPath, RoadNetwork
from waymax_lite.synthetic.polylines import arclength, curvature, headings

DT = 0.1
DS = LANE_DS
WIN = 90  # look-ahead samples
STRIDE = 2  # route samples per look-ahead sample (1 m)
MAX_ROUTE = 1600  # route samples (800 m)

VEHICLE, PEDESTRIAN, CYCLIST = 1, 2, 3
MOVER, PED, PARKED = 0, 1, 2


@dataclasses.dataclass
class Route:
    lanes: list
    offsets: dict  # lane id -> start s in the route
    xy: np.ndarray
    heading: np.ndarray
    lane_at: np.ndarray  # lane id per sample
    vlim: np.ndarray  # speed limit per sample (curvature and lane limit)
    length: float
    events: list  # [(s, kind, payload)] sorted by s


def _smooth_speed_limit(xy, lane_limit, a_lat):
    k = np.abs(curvature(xy))
    k = np.convolve(k, np.ones(9) / 9, mode="same")
    return np.minimum(lane_limit, np.sqrt(a_lat / np.maximum(k, 1e-4)))


def build_route(net: RoadNetwork, lane_ids: list, a_lat=2.0) -> Route:
    pts, lane_of, offsets, lim = [], [], {}, []
    total = 0.0
    for m, lid in enumerate(lane_ids):
        ln = net.lane(lid)
        xy = ln.xy if m == 0 else ln.xy[1:]
        if m > 0:
            gap = np.linalg.norm(ln.xy[0] - pts[-1][-1])
            total += gap
        offsets[lid] = total
        pts.append(xy)
        lane_of.append(np.full(len(xy), lid))
        lim.append(np.full(len(xy), ln.speed_limit))
        total += ln.length
    xy = np.concatenate(pts)
    lane_of = np.concatenate(lane_of)
    lim = np.concatenate(lim)
    cum = arclength(xy)
    length = float(cum[-1])
    s = np.arange(0.0, length, DS)
    s = np.append(s, length) if length - s[-1] > 1e-6 else s
    s = s[:MAX_ROUTE]
    rx = np.interp(s, cum, xy[:, 0])
    ry = np.interp(s, cum, xy[:, 1])
    rxy = np.stack([rx, ry], -1)
    idx = np.clip(np.searchsorted(cum, s, side="right") - 1, 0, len(cum) - 1)
    vlim = _smooth_speed_limit(rxy, lim[idx], a_lat)
    length = float(s[-1])
    events = []
    for m, lid in enumerate(lane_ids):
        ln = net.lane(lid)
        end = offsets[lid] + ln.length
        if end > length:
            break
        if ln.control == "light" and ln.light >= 0:
            events.append((end, "light", ln.light))
        if ln.control == "stop":
            events.append((end, "stop", lid))
        if m + 1 < len(lane_ids) and net.conflicts.get(lane_ids[m + 1]):
            events.append((end, "conflict", lane_ids[m + 1]))
        if m + 1 == len(lane_ids) and ln.dead_end:
            events.append((end, "dead", lid))
    return Route(
        list(lane_ids),
        offsets,
        rxy,
        headings(rxy),
        lane_of[idx],
        vlim,
        length,
        events,
    )


def random_chain(net, lane_id, rng, prefer=None, min_len=700.0, max_lanes=12):
    """Lane ids from `lane_id` following successors; `prefer` picks movements."""
    out = [lane_id]
    total = net.lane(lane_id).length
    while total < min_len and len(out) < max_lanes:
        succ = net.lane(out[-1]).successors
        if not succ:
            break
        choice = None
        if prefer is not None:
            cand = [s for s in succ if net.lane(s).movement == prefer]
            if cand:
                choice = cand[0]
                prefer = None
        if choice is None:
            if len(succ) > 1:
                # default mix: mostly straight
                w = np.array(
                    [
                        {
                            "straight": 3.0,
                            "left": 1.0,
                            "right": 1.2,
                            "uturn": 0.05,
                            "ring": 2.0,
                            "exit": 1.0,
                        }.get(net.lane(s).movement, 1.0)
                        for s in succ
                    ]
                )
                choice = succ[int(rng.choice(len(succ), p=w / w.sum()))]
            else:
                choice = succ[0]
        if choice in out:  # ring loops
            if net.lane(choice).movement == "ring" and out.count(choice) >= 1:
                exits = [s for s in succ if net.lane(s).movement == "exit"]
                if exits:
                    choice = exits[0]
                else:
                    break
        out.append(choice)
        total += net.lane(choice).length
    return out


@dataclasses.dataclass
class Params:
    v0_factor: float
    T: float
    s0: float
    a: float
    b: float
    margin: float  # lateral safety margin [m]
    gap_time: float  # gap acceptance at yield conflicts [s]
    b_safe: float  # MOBIL safe deceleration of the new follower
    politeness: float
    a_lat: float


def sample_params(rng, kind, sdc=False):
    if sdc:
        return Params(
            float(rng.uniform(0.9, 1.02)),
            float(rng.uniform(1.5, 2.1)),
            3.0,
            float(rng.uniform(1.2, 1.7)),
            2.0,
            0.55,
            5.0,
            1.2,
            0.5,
            1.8,
        )
    if kind == CYCLIST:
        return Params(
            float(rng.uniform(0.6, 1.0)), 1.2, 1.5, 1.0, 2.0, 0.3, 5.0, 2.0, 0.2, 2.0
        )
    return Params(
        float(rng.uniform(0.85, 1.12)),
        float(rng.uniform(1.1, 2.0)),
        float(rng.uniform(2.0, 3.0)),
        float(rng.uniform(1.2, 2.2)),
        float(rng.uniform(2.0, 3.0)),
        0.35,
        float(rng.uniform(4.0, 5.5)),
        2.0,
        float(rng.uniform(0.1, 0.5)),
        float(rng.uniform(1.8, 2.6)),
    )


def idm(v, v0, gap, dv, p: Params, s0=None):
    """IDM acceleration (scalars; the powers are libm `pow`, as for numpy scalars)."""
    s0 = p.s0 if s0 is None else s0
    s_star = s0 + max(0.0, v * p.T + v * dv / (2 * math.sqrt(p.a * p.b)))
    return p.a * (1 - (v / max(v0, 0.1)) ** 4 - (s_star / max(gap, 0.1)) ** 2)


def light_state(signal, group, t):
    """GO / CAUTION / STOP (6/5/4) of light `group` at time `t` [s]."""
    if signal is None:
        return 6
    period = signal["green"] + signal["yellow"] + signal["all_red"]
    cycle = period * signal["groups"]
    tc = (t + signal["offset"]) % cycle
    tg = (tc - group * period) % cycle
    if tg < signal["green"]:
        return 6
    if tg < signal["green"] + signal["yellow"]:
        return 5
    return 4


# Every COARSE-th look-ahead sample is a coarse one; each sample's anchor is
# the coarse sample nearest along the route (the last one past the end), at
# most ANCHOR_REACH metres away (samples are `STRIDE * DS` apart along the
# route, so no farther in a straight line).
COARSE = 6
_ANCHOR = np.minimum((np.arange(WIN) + COARSE // 2) // COARSE, (WIN - 1) // COARSE)
ANCHOR_REACH = float(np.max(np.abs(np.arange(WIN) - COARSE * _ANCHOR))) * STRIDE * DS
# v^2 gained by braking comfortably (1.3 m/s^2) over the look-ahead distance.
_ANTICIPATION = 2 * 1.3 * (np.arange(WIN) * STRIDE * DS)


class RouteTable:
    """Route samples of the movers of one or more simulations, one row each.

    Arrays (R rows, `MAX_ROUTE` samples): `xy (R, S, 2)`, heading `h (R, S)`,
    lane id `lane (R, S)` (-1 past the end), squared desired speed `vlim_sq
    (R, S)` and the number of samples `len (R,)`. Simulations stepped together
    (`step_all`) share one table so that their look-ahead gathers are one.
    """

    def __init__(self, capacity: int = 64):
        self.xy = np.zeros((capacity, MAX_ROUTE, 2))
        self.h = np.zeros((capacity, MAX_ROUTE))
        self.lane = np.full((capacity, MAX_ROUTE), -1)
        self.vlim_sq = np.zeros((capacity, MAX_ROUTE))
        self.len = np.zeros(capacity, int)
        self.used = 0

    def new_row(self) -> int:
        if self.used == len(self.len):
            grow = len(self.len)
            self.xy = np.concatenate([self.xy, np.zeros((grow, MAX_ROUTE, 2))])
            self.h = np.concatenate([self.h, np.zeros((grow, MAX_ROUTE))])
            self.lane = np.concatenate([self.lane, np.full((grow, MAX_ROUTE), -1)])
            self.vlim_sq = np.concatenate([self.vlim_sq, np.zeros((grow, MAX_ROUTE))])
            self.len = np.concatenate([self.len, np.zeros(grow, int)])
        self.used += 1
        return self.used - 1

    def store(self, row: int, r: Route, v0_factor: float) -> None:
        m = len(r.xy)
        self.xy[row, :m] = r.xy
        self.h[row, :m] = r.heading
        self.lane[row, :m] = r.lane_at
        self.lane[row, m:] = -1
        self.vlim_sq[row, :m] = (r.vlim * v0_factor) ** 2
        self.len[row] = m


class Windows:
    """Look-ahead samples of movers: every `STRIDE`-th route sample, `WIN` of them.

    Attributes (M movers, W = `WIN`):
      rows: `(M,)` the movers' `RouteTable` rows.
      idx: `(M, W)` route sample indices (clamped to the route's last sample).
      valid: `(M, W)` whether the sample lies on the route.
      lane_now: `(M,)` lane id at each mover's current sample.
      vlim_sq: `(M, W)` squared desired speed (speed limit x v0 factor).
    Positions are gathered on demand (`coarse_xy`, `part(...).xy_at`).
    """

    def __init__(self, table: RouteTable, rows: np.ndarray, k0: np.ndarray):
        self.table, self.rows = table, rows
        ln = table.len[rows]
        self.lane_now = table.lane[rows, np.minimum(k0, ln - 1)]
        idx = k0[:, None] + STRIDE * np.arange(WIN)[None]
        self.valid = idx < ln[:, None]
        self.idx = np.minimum(idx, ln[:, None] - 1)
        self.vlim_sq = table.vlim_sq[rows[:, None], self.idx]
        self._coarse = None

    @property
    def coarse_xy(self) -> np.ndarray:
        """`(M, C, 2)` positions of every `COARSE`-th sample (gathered once)."""
        if self._coarse is None:
            self._coarse = self.table.xy[self.rows[:, None], self.idx[:, ::COARSE]]
        return self._coarse

    def samples(self, r: np.ndarray, w: np.ndarray) -> np.ndarray:
        """Route sample indices of window samples `w` (any shape) of movers `r`."""
        return self.idx[r, w]

    def part(self, lo: int, hi: int) -> _WindowsPart:
        """The windows of movers `lo:hi` (one simulation of a batch)."""
        return _WindowsPart(self, lo, hi)


class _WindowsPart:
    """Windows of a contiguous range of movers (one simulation of a batch)."""

    def __init__(self, whole: Windows, lo: int, hi: int):
        self.table = whole.table
        self.rows, self.idx = whole.rows[lo:hi], whole.idx[lo:hi]
        self.valid = whole.valid[lo:hi]
        self.coarse_xy = whole.coarse_xy[lo:hi]

    def xy_at(self, r: np.ndarray, w: np.ndarray) -> np.ndarray:
        """`(K, 2)` positions of window samples `w` of movers `r` (both `(K,)`)."""
        return self.table.xy[self.rows[r], self.idx[r, w]]


class Sim:
    """The traffic simulation of one scenario."""

    def __init__(
        self,
        net: RoadNetwork,
        rng: np.random.Generator,
        t0: float,
        table: RouteTable | None = None,
    ):
        self.net, self.rng, self.t = net, rng, t0
        self.lane_prio = {ln.id: ln.priority for ln in net.lanes}
        # Agent table (python lists; arrays rebuilt per step).
        self.kind, self.otype, self.size = [], [], []
        self.route, self.params, self.s, self.v, self.d = [], [], [], [], []
        self.lc = []  # (t_elapsed, duration, d0) or None
        self.active, self.pose = [], []  # pose = (x, y, yaw, vx, vy)
        self.ped_path, self.ped_wait = [], []
        self.stopped_at, self.stop_time, self.commit, self.go_light = [], [], [], []
        self.lc_intent = []  # (t_from, side) or None
        self.left_scene = []
        self.acc = []
        self.history = []
        self.is_sdc = -1
        self._ped_pose_cache = {}  # ped -> ((s, v), pose): waiting peds keep poses
        self._peds = []  # pedestrian agents
        self._kinds_arr = self._size_arr = np.zeros(0)
        self._ped_xy = {}  # ped -> contiguous x, y of its path
        self.table = RouteTable() if table is None else table
        self.row = []  # agent -> RouteTable row (-1: no route)
        self.margin = []  # agent -> lateral safety margin (0 without params)

    def _set_route(self, i, r):
        if self.row[i] < 0:
            self.row[i] = self.table.new_row()
        self.table.store(self.row[i], r, self.params[i].v0_factor)
        self.route[i] = r

    # -- agents ---------------------------------------------------------------

    def _new(self, kind, otype, size, pose, params=None, route=None, s=0.0, v=0.0):
        self.kind.append(kind)
        self.otype.append(otype)
        self.size.append(size)
        self.route.append(route)
        self.params.append(params)
        self.s.append(s)
        self.v.append(v)
        self.d.append(0.0)
        self.lc.append(None)
        self.active.append(True)
        self.pose.append(pose)
        self.ped_path.append(None)
        self.ped_wait.append(0.0)
        self.stopped_at.append(-1.0)
        self.stop_time.append(0.0)
        self.commit.append(None)
        self.go_light.append(-1.0)
        self.lc_intent.append(None)
        self.left_scene.append(False)
        self.acc.append(0.0)
        self.row.append(-1)
        self.margin.append(params.margin if params is not None else 0.0)
        return len(self.kind) - 1

    def add_mover(self, route: Route, s, v, size, otype, params):
        i = self._new(MOVER, otype, size, None, params, route, s, v)
        self._set_route(i, route)
        self.pose[i] = self._route_pose(i)
        return i

    def add_parked(self, xy, yaw, size):
        return self._new(PARKED, VEHICLE, size, (xy[0], xy[1], yaw, 0.0, 0.0))

    def add_ped(self, path: PedPath, s, speed, size, wait=0.0, sidewalk=False):
        h = headings(path.xy)
        i = self._new(PED, PEDESTRIAN, size, None, None, None, s, 0.0)
        self.ped_path[i] = (path, h, arclength(path.xy), speed, sidewalk)
        self._ped_xy[i] = (
            np.ascontiguousarray(path.xy[:, 0]),
            np.ascontiguousarray(path.xy[:, 1]),
        )
        self._peds.append(i)
        self.ped_wait[i] = wait
        self.pose[i] = self._ped_pose(i, 0.0)
        return i

    def _route_pose(self, i):
        r = self.route[i]
        f = min(self.s[i] / DS, len(r.xy) - 1.001)
        k = int(f)
        w = f - k
        xy = r.xy[k] * (1 - w) + r.xy[k + 1] * w
        h = r.heading[k] if w < 0.5 else r.heading[k + 1]
        d, dd = self.d[i], 0.0
        if self.lc[i] is not None:
            te, dur, d0 = self.lc[i]
            x = min(te / dur, 1.0)
            d = d0 * (1 - (10 * x**3 - 15 * x**4 + 6 * x**5))
            dd = -d0 * (30 * x**2 - 60 * x**3 + 30 * x**4) / dur
            self.d[i] = d
        nrm = np.array([-np.sin(h), np.cos(h)])
        p = xy + d * nrm
        v = self.v[i]
        vel = v * np.array([np.cos(h), np.sin(h)]) + dd * nrm
        yaw = h + (np.arctan2(dd, v) if v > 0.5 else 0.0)
        return (p[0], p[1], yaw, vel[0], vel[1])

    def _ped_pose(self, i, v):
        _, h, cum, _, _ = self.ped_path[i]
        px, py = self._ped_xy[i]
        s = self.s[i]
        x = np.interp(s, cum, px)
        y = np.interp(s, cum, py)
        k = min(int(np.searchsorted(cum, s)), len(h) - 1)
        yaw = h[k]
        return (x, y, yaw, v * np.cos(yaw), v * np.sin(yaw))

    # -- one step -------------------------------------------------------------

    def lane_of(self, i):
        r = self.route[i]
        k = min(int(self.s[i] / DS), len(r.lane_at) - 1)
        return int(r.lane_at[k])

    def step(self):
        step_all([self])

    def _snapshot(self):
        """Arrays of the agents at the start of a step (`_Snapshot`)."""
        n = len(self.kind)
        act = np.array(self.active)
        pose = np.array([p if p is not None else (0, 0, 0, 0, 0) for p in self.pose])
        if len(self._kinds_arr) != n:  # agents were added (they never change)
            self._kinds_arr = np.array(self.kind)
            self._size_arr = np.array(self.size)
        kinds = self._kinds_arr
        mv = np.nonzero(act & (kinds == MOVER))[0]
        return _Snapshot(
            n=n,
            pose=pose,
            size=self._size_arr,
            kinds=kinds,
            mv=mv,
            movers=mv.tolist(),
            obst=np.nonzero(act)[0],
        )

    def _agent_phase(self, snap, W, v0, gap_lead, v_lead):
        """Pedestrians, accelerations, lane changes and integration of one step.

        Sequential per agent (each may commit to a junction or change lanes
        before the next one decides). `W` holds this simulation's movers'
        windows, `v0` their desired speeds (list), `gap_lead` / `v_lead (n,)`.
        """
        self._pedestrians(W, snap.mv, snap.pose, snap.size)
        movers = snap.movers
        self._lights_now = {}  # light group -> state at this step's time
        acc = np.zeros(snap.n)
        self._v0 = v0
        gap_l, v_l = gap_lead.tolist(), v_lead.tolist()
        for r_i, i in enumerate(movers):
            acc[i] = self._accel(i, r_i, W, gap_l[i], v_l[i])
        acc_l = acc.tolist()
        for i in movers:
            self.acc[i] = acc_l[i]
        step_no = int(round(self.t / DT))
        for i in movers:
            if (step_no + i) % 10 == 0:
                self._mobil(i, acc, gap_lead, v_lead)
        for i in movers:
            self._integrate(i, acc_l[i])

    def _occupant(self, j, lane_id, s_conf):
        """Whether mover j is on `lane_id` before passing its conflict point."""
        r = self.route[j]
        if self.commit[j] == lane_id:
            return True
        off = r.offsets.get(lane_id)
        if off is None:
            return False
        hl = self.size[j][0] / 2
        return self.s[j] + hl > off + 0.3 and self.s[j] - hl < off + s_conf + 3.0

    def _clear(self, i, lane_c):
        """Whether mover i may enter junction lane `lane_c` now."""
        p_c = self.lane_prio[lane_c]
        p = self.params[i]
        for b, _s_c, s_b in self.net.conflicts[lane_c]:
            p_b = self.lane_prio[b]
            for j in range(len(self.kind)):
                if j == i or not self.active[j] or self.kind[j] != MOVER:
                    continue
                if self._occupant(j, b, s_b):
                    return False
                if p_b > p_c:
                    off = self.route[j].offsets.get(b)
                    if off is None:
                        continue
                    dist = off + s_b - (self.s[j] + self.size[j][0] / 2)
                    if dist >= -1.0 and (dist < 8.0 or dist < self.v[j] * p.gap_time):
                        return False
        return True

    def _accel(self, i, r_i, W, gap, vlead):
        p = self.params[i]
        v = self.v[i]
        r = self.route[i]
        # desired speed with anticipation of curves / lower limits ahead
        v0 = self._v0[r_i]
        a_free = p.a * (1 - (v / v0) ** 4)
        a = max(a_free, -3.0)
        if math.isfinite(gap):
            a = min(a, idm(v, v0, gap, v - vlead, p))
        # virtual stops
        blocked_at = None
        s_i, hl_i = self.s[i], self.size[i][0] / 2
        for s_e, kind, pay in r.events:
            d = s_e - s_i - hl_i  # distance of the front to the event
            if d < -0.5 or d > 90.0:
                if d < -0.5 and kind == "conflict" and self.commit[i] == pay:
                    # release commitment once the rear has left the lane
                    ln = self.net.lane(pay)
                    if self.s[i] - self.size[i][0] / 2 > r.offsets[pay] + ln.length:
                        self.commit[i] = None
                continue
            stop = False
            if kind == "light":
                group = self.net.lights[pay]["group"]
                st = self._lights_now.get(group)
                if st is None:
                    st = light_state(self.net.signal, group, self.t)
                    self._lights_now[group] = st
                if self.go_light[i] == s_e:
                    stop = False
                elif st == 6:
                    stop = False
                    if d < v * v / (2 * 2.5) + 2.0:
                        self.go_light[i] = s_e
                elif st == 5:
                    b_go = 2.5 if i == self.is_sdc else 3.5
                    if d < v * v / (2 * b_go) + 0.5 and v > 1.0:
                        self.go_light[i] = s_e
                    else:
                        stop = True
                else:
                    stop = True
            elif kind == "stop":
                if self.stopped_at[i] != s_e:
                    if d < 3.0 and v < 0.3:
                        self.stop_time[i] += DT
                        if self.stop_time[i] > 1.0:
                            self.stopped_at[i] = s_e
                            self.stop_time[i] = 0.0
                    stop = self.stopped_at[i] != s_e
            elif kind == "conflict":
                if blocked_at is not None and blocked_at <= s_e + 0.1:
                    pass  # stopping anyway (red light, stop sign) -> no commitment
                elif self.commit[i] != pay:
                    d_commit = v * v / (2 * 2.5) + 4.0
                    if d <= d_commit:
                        if self._clear(i, pay):
                            self.commit[i] = pay
                        else:
                            stop = True
            elif kind == "dead":
                stop = True
            if stop:
                a = min(a, idm(v, v0, d - 0.5, v, p, s0=0.5))
                if blocked_at is None:
                    blocked_at = s_e
        return float(min(max(a, -4.5 if i == self.is_sdc else -7.5), p.a))

    def _integrate(self, i, a):
        v = self.v[i]
        v_new = v + a * DT
        if v_new < 0:
            ds = v * v / (2 * max(-a, 1e-6)) if a < 0 else 0.0
            v_new = 0.0
        else:
            ds = 0.5 * (v + v_new) * DT
        self.v[i] = v_new
        self.s[i] += ds
        if self.lc[i] is not None:
            te, dur, d0 = self.lc[i]
            te += DT
            self.lc[i] = None if te >= dur else (te, dur, d0)
            if self.lc[i] is None:
                self.d[i] = 0.0
        r = self.route[i]
        if self.s[i] + self.size[i][0] / 2 >= r.length - 0.3:
            last = self.net.lane(r.lanes[-1])
            if not last.dead_end:
                self.active[i] = False
                self.left_scene[i] = True
                return
            self.s[i] = min(self.s[i], r.length - self.size[i][0] / 2 - 0.3)
            self.v[i] = 0.0

    # -- lane changes ---------------------------------------------------------

    def _mobil(self, i, acc, gap_lead, v_lead):
        if (
            self.lc[i] is not None
            or self.otype[i] != VEHICLE
            or self.commit[i] is not None
        ):
            return
        lid = self.lane_of(i)
        ln = self.net.lane(lid)
        if ln.junction or ln.arm >= 0:
            return
        r = self.route[i]
        remaining = r.offsets.get(lid, 0.0) + ln.length - self.s[i]
        mandatory = ln.dead_end
        intent = self.lc_intent[i]
        forced_side = None
        if intent is not None and self.t >= intent[0]:
            forced_side = intent[1]
        if not mandatory and remaining < 60.0:
            return
        if mandatory and remaining < 8.0:
            return
        p = self.params[i]
        best = None
        for side, tgt in (("left", ln.left), ("right", ln.right)):
            if tgt < 0:
                continue
            if forced_side is not None and side != forced_side:
                continue
            t_ln = self.net.lane(tgt)
            x, y = self.pose[i][0], self.pose[i][1]
            dd = np.hypot(t_ln.xy[:, 0] - x, t_ln.xy[:, 1] - y)
            k = int(np.argmin(dd))
            s_t = float(t_ln.s[k])
            if t_ln.length - s_t < 40.0:
                continue
            hk = t_ln.heading[k]
            rel = np.array([x, y]) - t_ln.xy[k]
            d0 = float(-rel[0] * np.sin(hk) + rel[1] * np.cos(hk))
            lead, fol = None, None
            for j in range(len(self.kind)):
                if j == i or not self.active[j] or self.kind[j] != MOVER:
                    continue
                off = self.route[j].offsets.get(tgt)
                if off is None:
                    continue
                sj = self.s[j] - off
                if sj < -10 or sj > t_ln.length + 10:
                    continue
                if self.lane_of(j) != tgt and not (self.lc[j] is not None):
                    continue
                if sj >= s_t:
                    if lead is None or sj < lead[1]:
                        lead = (j, sj)
                else:
                    if fol is None or sj > fol[1]:
                        fol = (j, sj)
            hl = self.size[i][0] / 2
            v = self.v[i]
            v0 = max(ln.speed_limit * p.v0_factor, 1.0)
            if lead is not None:
                j, sj = lead
                g_f = sj - s_t - hl - self.size[j][0] / 2
                if g_f < 3.0 + 0.6 * v:
                    continue
                a_new = idm(v, v0, g_f, v - self.v[j], p)
            else:
                a_new = p.a * (1 - (v / v0) ** 4)
            a_fol_new = a_fol_old = 0.0
            if fol is not None:
                j, sj = fol
                g_b = s_t - sj - hl - self.size[j][0] / 2
                if g_b < 4.0 + 0.8 * self.v[j]:
                    continue
                pj = self.params[j]
                v0j = max(t_ln.speed_limit * pj.v0_factor, 1.0)
                a_fol_new = idm(self.v[j], v0j, g_b, self.v[j] - v, pj)
                if a_fol_new < -min(p.b_safe, pj.b_safe):
                    continue
                a_fol_old = acc[j]
            gain = a_new - acc[i] + p.politeness * (a_fol_new - a_fol_old)
            if side == "right":
                gain += 0.1
            if mandatory or forced_side is not None or gain > 0.35:
                score = gain + (10.0 if (mandatory or forced_side) else 0.0)
                if best is None or score > best[0]:
                    best = (score, tgt, s_t, d0)
        if best is None:
            return
        _, tgt, s_t, d0 = best
        if abs(d0) > 6.0:
            return
        chain = random_chain(self.net, tgt, self.rng)
        new_r = build_route(self.net, chain, a_lat=self.params[i].a_lat)
        self._set_route(i, new_r)
        self.s[i] = s_t
        self.lc[i] = (0.0, float(np.clip(self.rng.uniform(3.5, 5.0), 3.0, 6.0)), d0)
        self.lc_intent[i] = None
        self.stopped_at[i] = -1.0
        self.go_light[i] = -1.0

    # -- pedestrians ----------------------------------------------------------

    def _pedestrians(self, W, mv, pose, size):
        # Crossing checks of this step by zone: pedestrians waiting at the same
        # crossing (either direction: only |u|, |w| matter) share the answer.
        safe = {}
        for i in self._peds:
            if not self.active[i]:
                continue
            path, h, cum, speed, sidewalk = self.ped_path[i]
            s = self.s[i]
            v = 0.0
            if s >= cum[-1] - 0.05:
                v = 0.0
            elif self.ped_wait[i] > 0:
                self.ped_wait[i] -= DT
            elif (
                sidewalk
                or s > path.start_s + 0.05
                or self._ped_safe_shared(safe, path, W, mv, pose, size)
            ):
                v = speed
            self.s[i] = min(s + v * DT, cum[-1])
            key = (self.s[i], v)
            cached = self._ped_pose_cache.get(i)
            if cached is None or cached[0] != key:
                cached = (key, self._ped_pose(i, v))
                self._ped_pose_cache[i] = cached
            self.pose[i] = cached[1]

    def _ped_safe_shared(self, safe, path, W, mv, pose, size):
        if path.zone is None:
            return True
        c, _, hl, hw = path.zone
        key = (id(c), hl, hw)
        if key not in safe:
            safe[key] = self._ped_safe(path, W, mv, pose, size)
        return safe[key]

    def _ped_safe(self, path, W, mv, pose, size):
        if path.zone is None or W is None or len(mv) == 0:
            return True
        c, ax, hl, hw = path.zone
        hw_i = size[mv, 1] / 2
        # Only samples that can lie in the zone are tested: a sample is within
        # `ANCHOR_REACH` of its anchor coarse sample, so the anchor is within
        # that of the zone's bounding circle (1 m of slack covers rounding).
        cw = W.coarse_xy
        dc = np.hypot(cw[..., 0] - c[0], cw[..., 1] - c[1])  # (M, C)
        bound = hl + hw + hw_i + 1.0 + ANCHOR_REACH + 1.0
        maybe = (dc < bound[:, None])[:, _ANCHOR] & W.valid  # (M, W)
        rm, jm = np.nonzero(maybe)
        if len(rm):
            rel = W.xy_at(rm, jm) - c
            u = rel @ ax
            w = rel @ np.array([-ax[1], ax[0]])
            hit = (np.abs(u) < hl + 0.5) & (np.abs(w) < hw + hw_i[rm] + 0.5)
            inside = np.zeros(maybe.shape, bool)
            inside[rm[hit], jm[hit]] = True
            has = inside.any(axis=1)
            k = np.argmax(inside, axis=1)
            for r_i in np.nonzero(has)[0]:
                i = mv[r_i]
                d = k[r_i] * STRIDE * DS - size[i, 0] / 2
                v = self.v[i]
                if d < v * v / (2 * 2.0) + 8.0 + v:
                    return False
        # nobody standing on the zone either
        rel = pose[mv, :2] - c
        u = rel @ ax
        w = rel @ np.array([-ax[1], ax[0]])
        if np.any((np.abs(u) < hl + 1.0) & (np.abs(w) < hw + size[mv, 0] / 2)):
            return False
        return True

    # -- recording --------------------------------------------------------------

    def record(self):
        n = len(self.kind)
        frame = np.zeros((n, 6))
        rec = [i for i in range(n) if self.active[i] and self.pose[i] is not None]
        if rec:
            frame[rec, :5] = [self.pose[i] for i in rec]
            frame[rec, 5] = 1.0
        self.history.append(frame)


# ----------------------------------------------------------------------------
# One step of several simulations at once


@dataclasses.dataclass
class _Snapshot:
    n: int
    pose: np.ndarray  # (n, 5)
    size: np.ndarray  # (n, 3)
    kinds: np.ndarray  # (n,)
    mv: np.ndarray  # active movers (M,)
    movers: list
    obst: np.ndarray  # active objects (O,)


def step_all(sims: list) -> None:
    """Advances the simulations `sims` by one step each.

    The simulations share one `RouteTable`; their array work (look-ahead
    windows, leaders, desired speeds, poses) runs batched, their per-agent
    decisions one simulation after the other. Each simulation evolves exactly
    as if stepped alone.
    """
    table = sims[0].table
    snaps = [sim._snapshot() for sim in sims]
    offsets = np.cumsum([0] + [sn.n for sn in snaps])
    m_off = np.cumsum([0] + [len(sn.mv) for sn in snaps])
    cat = (lambda xs: xs[0]) if len(sims) == 1 else np.concatenate
    pose = cat([sn.pose for sn in snaps])
    size = cat([sn.size for sn in snaps])
    kinds = cat([sn.kinds for sn in snaps])
    mv = cat([sn.mv + o for sn, o in zip(snaps, offsets, strict=False)])
    n_all = int(offsets[-1])
    W = None
    lane_now = np.full(n_all, -2)
    gap_lead = np.full(n_all, np.inf)
    v_lead = np.zeros(n_all)
    v0 = []
    if len(mv):
        rows = cat(
            [np.array(sim.row)[sn.mv] for sim, sn in zip(sims, snaps, strict=False)]
        )
        s_mv = np.array(
            [sim.s[i] for sim, sn in zip(sims, snaps, strict=False) for i in sn.movers]
        )
        W = Windows(table, rows, (s_mv / DS).astype(int))
        lane_now[mv] = W.lane_now
        # Each mover's candidate obstacles: the active objects of its own simulation.
        o_max = max(len(sn.obst) for sn in snaps)
        ob_sim = np.full((len(sims), o_max), -1)
        for b, (sn, o) in enumerate(zip(snaps, offsets, strict=False)):
            ob_sim[b, : len(sn.obst)] = sn.obst + o
        sim_of_mover = np.repeat(np.arange(len(sims)), np.diff(m_off))
        ob = ob_sim[sim_of_mover]
        margin = cat([np.array(sim.margin) for sim in sims])
        _leaders(
            table, mv, ob, pose, size, kinds, margin, lane_now, W, gap_lead, v_lead
        )
        vmax = np.sqrt(W.vlim_sq + _ANTICIPATION[None])
        v0 = np.maximum(np.min(np.where(W.valid, vmax, np.inf), axis=1), 0.5).tolist()
    for b, (sim, sn) in enumerate(zip(sims, snaps, strict=False)):
        lo, hi = int(offsets[b]), int(offsets[b + 1])
        m_lo, m_hi = int(m_off[b]), int(m_off[b + 1])
        sim._agent_phase(
            sn,
            None if W is None or m_lo == m_hi else W.part(m_lo, m_hi),
            v0[m_lo:m_hi],
            gap_lead[lo:hi],
            v_lead[lo:hi],
        )
    _poses(
        table,
        [
            (sim, [i for i in sn.movers if sim.active[i]])
            for sim, sn in zip(sims, snaps, strict=False)
        ],
    )
    for sim in sims:
        sim.t += DT


def _poses(table: RouteTable, groups: list) -> None:
    """Poses of movers on their routes: `groups` = [(sim, [agent, ...])].

    Writes each agent's `pose` (and its lateral offset `d` while changing lanes).
    """
    items = [(sim, i) for sim, idx in groups for i in idx]
    if not items:
        return
    ix = np.array([sim.row[i] for sim, i in items])
    s = np.array([sim.s[i] for sim, i in items])
    f = np.minimum(s / DS, table.len[ix] - 1.001)
    k = f.astype(int)
    w = f - k
    xy = table.xy[ix, k] * (1 - w)[:, None] + table.xy[ix, k + 1] * w[:, None]
    h = np.where(w < 0.5, table.h[ix, k], table.h[ix, k + 1])
    d = np.array([sim.d[i] for sim, i in items])
    dd = np.zeros(len(items))
    for n, (sim, i) in enumerate(items):
        if sim.lc[i] is not None:
            te, dur, d0 = sim.lc[i]
            x = min(te / dur, 1.0)
            d[n] = d0 * (1 - (10 * x**3 - 15 * x**4 + 6 * x**5))
            dd[n] = -d0 * (30 * x**2 - 60 * x**3 + 30 * x**4) / dur
            sim.d[i] = d[n]
    c, sn = np.cos(h), np.sin(h)
    px = xy[:, 0] - d * sn
    py = xy[:, 1] + d * c
    v = np.array([sim.v[i] for sim, i in items])
    vx = v * c - dd * sn
    vy = v * sn + dd * c
    yaw = h + np.where(v > 0.5, np.arctan2(dd, np.maximum(v, 1e-9)), 0.0)
    poses = zip(
        px.tolist(), py.tolist(), yaw.tolist(), vx.tolist(), vy.tolist(), strict=True
    )
    for (sim, i), p in zip(items, poses, strict=True):
        sim.pose[i] = p


def _leaders(table, mv, ob, pose, size, kinds, margin, lane_now, W, gap_lead, v_lead):
    """Gap to (and speed of) the nearest blocking object ahead of each mover.

    `mv (M,)` movers; `ob (M, K)` each mover's candidate objects (-1: none),
    in agent order; `pose (n, 5)`, `size (n, 3)`, `kinds`, `margin`, `lane_now
    (n,)` per agent; `W` the movers' windows. Writes `gap_lead` / `v_lead (n,)`
    at the movers that have a leader. Pairs are listed mover-major in object
    order, the order ties are broken in.
    """
    cx, cy = pose[:, 0], pose[:, 1]
    has = ob >= 0
    dist = np.hypot(cx[ob] - cx[mv][:, None], cy[ob] - cy[mv][:, None])
    keep = has & (mv[:, None] != ob) & (dist < STRIDE * DS * WIN + 12.0)
    if not keep.any():
        return
    ped_o = has & (kinds[ob] == PED)
    cj_o = pose[ob, :2]  # (M, K, 2)
    # Coarse filter: is the object near the coarse look-ahead polyline at all?
    coarse = slice(0, WIN, COARSE)
    reach = 0.5 * np.hypot(size[ob, 0], size[ob, 1]) + (size[mv, 1] / 2)[:, None] + 6.5
    cw_xy = W.coarse_xy
    cw_x, cw_y = cw_xy[..., 0], cw_xy[..., 1]
    cw_valid = W.valid[:, coarse]
    # Exact pre-filter: an object is near only inside the bounding box of the
    # valid coarse samples grown by its reach (1 m of slack covers rounding).
    grow = reach + 1.0
    lo_x = np.where(cw_valid, cw_x, np.inf).min(1)[:, None] - grow
    hi_x = np.where(cw_valid, cw_x, -np.inf).max(1)[:, None] + grow
    lo_y = np.where(cw_valid, cw_y, np.inf).min(1)[:, None] - grow
    hi_y = np.where(cw_valid, cw_y, -np.inf).max(1)[:, None] + grow

    def in_box(c):  # c (M, K, 2) -> (M, K)
        cx_, cy_ = c[..., 0], c[..., 1]
        return (cx_ > lo_x) & (cx_ < hi_x) & (cy_ > lo_y) & (cy_ < hi_y)

    def nearest_coarse(c, pm, pk):  # pairs (pm, pk) at c (P, 2) -> argmin, near
        rx = c[:, None, 0] - cw_x[pm]
        ry = c[:, None, 1] - cw_y[pm]
        d2 = np.where(cw_valid[pm], rx * rx + ry * ry, np.inf)
        return np.argmin(d2, 1), np.sqrt(np.min(d2, 1)) < reach[pm, pk]

    cjp_o = cj_o
    cand = keep & in_box(cj_o)
    if ped_o.any():  # pedestrians are also checked 2 s ahead
        cjp_o = cj_o.copy()
        cjp_o[ped_o] = cj_o[ped_o] + 2.0 * pose[ob[ped_o], 3:5]
        cand |= keep & ped_o & in_box(cjp_o)
    # Every pair that can be selected has both of its nearest coarse samples.
    kk0 = np.zeros(keep.shape, int)
    near = np.zeros(keep.shape, bool)
    pm, pk = np.nonzero(cand)
    kk0[pm, pk], near[pm, pk] = nearest_coarse(cj_o[pm, pk], pm, pk)
    kk1 = kk0
    pm, pk = np.nonzero(cand & ped_o)
    if len(pm):
        kk1 = kk0.copy()
        kk1[pm, pk], near_p = nearest_coarse(cjp_o[pm, pk], pm, pk)
        near[pm, pk] |= near_p
    pi, po = np.nonzero(keep & near)
    if len(pi) == 0:
        return
    pj = ob[pi, po]
    i_g = mv[pi]
    ped = ped_o[pi, po]
    local = np.arange(-6, 7)
    walking = ped & (np.hypot(pose[pj, 3], pose[pj, 4]) > 0.2)
    margin = margin[i_g] + 0.9 * walking
    dpsi_base = pose[pj, 2]
    hl_j, hw_j = size[pj, 0] / 2, size[pj, 1] / 2
    hl_i, hw_i = size[i_g, 0] / 2, size[i_g, 1] / 2
    vj_xy = pose[pj, 3:5]
    # One row per pair, then the pedestrian pairs again at their predicted
    # positions (a second candidate, taken where its gap is smaller).
    on_ped = np.nonzero(ped)[0]
    q = np.concatenate([np.arange(len(pi)), on_ped])
    c = np.concatenate([cj_o[pi, po], cjp_o[pi[on_ped], po[on_ped]]])
    kk = np.concatenate([kk0[pi, po], kk1[pi[on_ped], po[on_ped]]])
    pq = pi[q]
    widx = np.minimum(np.maximum(kk[:, None] * COARSE + local[None], 0), WIN - 1)
    rows = W.rows[pq]
    rel = c[:, None, :] - table.xy[rows[:, None], W.samples(pq[:, None], widx)]
    d2 = rel[..., 0] * rel[..., 0] + rel[..., 1] * rel[..., 1]
    d2 = np.where(W.valid[pq[:, None], widx], d2, np.inf)
    kl = np.argmin(d2, axis=1)
    ar = np.arange(len(q))
    k = widx[ar, kl]
    rk = rel[ar, kl]
    k_route = W.samples(pq, k)
    hk = table.h[rows, k_route]
    ct, st = np.cos(hk), np.sin(hk)
    lon = rk[:, 0] * ct + rk[:, 1] * st
    lat = rk[:, 1] * ct - rk[:, 0] * st
    dpsi = dpsi_base[q] - hk
    sin_d, cos_d = np.sin(dpsi), np.cos(dpsi)
    ext_lat = np.abs(hl_j[q] * sin_d) + np.abs(hw_j[q] * cos_d)
    ext_lon = np.abs(hl_j[q] * cos_d) + np.abs(hw_j[q] * sin_d)
    blocking = np.abs(lat) < hw_i[q] + ext_lat + margin[q]
    lane_k = table.lane[rows, k_route]
    blocking |= (lane_k == lane_now[pj[q]]) & (np.abs(lat) < 4.5)
    s_ahead = k * STRIDE * DS + lon
    ahead = (s_ahead > -0.2) & ~((k == WIN - 1) & (lon > 1.0))
    gap = s_ahead - hl_i[q] - ext_lon
    ok = blocking & ahead & (s_ahead + ext_lon > hl_i[q] - 0.5)
    g = np.where(ok, gap, np.inf)
    vj = vj_xy[q, 0] * ct + vj_xy[q, 1] * st
    v_ok = np.maximum(vj, 0.0) * (~ped[q])
    n_p = len(pi)
    best_gap = g[:n_p]
    best_v = np.where(best_gap < np.inf, v_ok[:n_p], 0.0)
    if len(on_ped):
        g2, old = g[n_p:], best_gap[on_ped]
        better = g2 < old
        best_gap[on_ped] = np.where(better, g2, old)
        best_v[on_ped] = np.where(better, v_ok[n_p:], best_v[on_ped])
    order = np.lexsort((best_gap, i_g))
    i_s, g_s, v_s = i_g[order], best_gap[order], best_v[order]
    first = np.ones(len(i_s), bool)
    first[1:] = i_s[1:] != i_s[:-1]
    gap_lead[i_s[first]] = g_s[first]
    v_lead[i_s[first]] = v_s[first]
