"""The road-network data model: lanes, the lane graph and map features.

A `RoadNetwork` holds everything a layout builder produces: lane centres with
their lane-graph links (successors, neighbours, junction conflicts), road
lines, road edges, crosswalks, stop signs, speed bumps, traffic lights and
their signal plan, parking spots, and the paths pedestrians walk on.
`NetworkBuilder` is the incremental writer the layout builders use.

Road edges are oriented so that the drivable area is on their LEFT (the
waymax offroad convention). Lanes are dense polylines (`LANE_DS` spacing) that
the traffic simulator follows; the roadgraph resamples them at about 1 m.
"""

from __future__ import annotations

import dataclasses

import numpy as np
from scipy.spatial import cKDTree

from waymax_lite.synthetic.polylines import arclength, headings, resample

__all__ = [
    "BROKEN_WHITE",
    "BROKEN_YELLOW",
    "CROSSWALK",
    "EDGE_BOUNDARY",
    "EDGE_MEDIAN",
    "LANE_BIKE",
    "LANE_DS",
    "LANE_FREEWAY",
    "LANE_SURFACE",
    "LANE_TYPES",
    "SOLID_DOUBLE_YELLOW",
    "SOLID_WHITE",
    "SPEED_BUMP",
    "STOP_SIGN",
    "Lane",
    "NetworkBuilder",
    "PedPath",
    "RoadNetwork",
    "find_conflicts",
]

LANE_DS = 0.5  # [m] spacing of the dense lane polylines used by the simulator

# WOMD roadgraph type ids (waymax_lite.datatypes.MapElementIds).
LANE_FREEWAY, LANE_SURFACE, LANE_BIKE = 1, 2, 3
LANE_TYPES = (LANE_FREEWAY, LANE_SURFACE, LANE_BIKE)
BROKEN_WHITE, SOLID_WHITE, BROKEN_YELLOW = 6, 7, 9
SOLID_DOUBLE_YELLOW = 12
EDGE_BOUNDARY, EDGE_MEDIAN = 15, 16
STOP_SIGN, CROSSWALK, SPEED_BUMP = 17, 18, 19


@dataclasses.dataclass
class Lane:
    """One lane centre with its lane-graph links (ids are roadgraph ids).

    Attributes:
      id: roadgraph id of the lane.
      xy: `(M, 2)` centre polyline (`LANE_DS` spacing), in driving direction.
      width: lane width [m].
      speed_limit: [m/s].
      kind: roadgraph type (`LANE_FREEWAY`, `LANE_SURFACE` or `LANE_BIKE`).
      successors, predecessors: ids of the lanes that follow / precede it
        (`RoadNetwork.finalize` fills `predecessors` from the successors).
      left, right: same-direction neighbour usable for lane changes (-1: none).
      junction: a connector lane inside a junction.
      priority: right of way at conflicts (higher wins).
      control: at the lane end: "light", "stop" or "".
      light: index into `RoadNetwork.lights` (-1: none).
      movement: "straight", "left", "right", "uturn", "ring", "entry", "exit".
      dead_end: ends inside the map (lane drop): traffic must change lanes.
      arm: index of the junction arm it belongs to (-1: none).
      incoming: drives towards the junction centre.
      heading: `(M,)` tangent headings (derived from `xy`).
      s: `(M,)` arc length along `xy` (derived).
      length: total arc length [m] (derived).
    """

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
    """A walking path.

    Attributes:
      xy: `(M, 2)` polyline the pedestrian walks along.
      start_s: arc length where the pedestrian waits at the kerb before crossing.
      zone: the crossing rectangle `(centre (2,), unit axis along the walk (2,),
        half_len, half_wid)`, or None for a sidewalk.
    """

    xy: np.ndarray
    start_s: float  # where the pedestrian waits at the kerb before crossing
    zone: (
        tuple | None
    )  # (centre (2,), unit axis along the walk (2,), half_len, half_wid)


@dataclasses.dataclass
class RoadNetwork:
    """A generated road network (host numpy).

    Attributes:
      layout: the layout's name (one of `layouts.LAYOUTS`).
      lanes: `[Lane]`, ids increasing.
      lines: `[(xy (M, 2), type)]` painted road lines.
      edges: `[(xy (M, 2), type)]` road edges, drivable side on the left.
      crosswalks: `[(5, 2)]` closed polygons.
      stop_signs: `[(xy (2,), lane_id)]`.
      speed_bumps: `[(5, 2)]` closed polygons.
      lights: `[dict(lane=id, xy=(2,), group=int)]`.
      signal: the signal plan `dict(groups, green, yellow, all_red, offset)`
        (seconds), or None without lights.
      parking: `[(xy (2,), yaw)]` parking spots.
      ped_paths: `[PedPath]` crossing paths.
      sidewalks: `[(M, 2)]` walkable polylines along the road.
      params: the layout's drawn parameters (lane counts, widths, speed...).
      conflicts: `{lane_id: [(other_id, s_self, s_other), ...]}` of junction
        lanes (`find_conflicts`, filled by `finalize`).
    """

    layout: str
    lanes: list = dataclasses.field(default_factory=list)
    lines: list = dataclasses.field(default_factory=list)  # [(xy, type)]
    edges: list = dataclasses.field(default_factory=list)  # drivable side left
    crosswalks: list = dataclasses.field(default_factory=list)
    stop_signs: list = dataclasses.field(default_factory=list)
    speed_bumps: list = dataclasses.field(default_factory=list)
    lights: list = dataclasses.field(default_factory=list)
    signal: dict | None = None
    parking: list = dataclasses.field(default_factory=list)
    ped_paths: list = dataclasses.field(default_factory=list)
    sidewalks: list = dataclasses.field(default_factory=list)
    params: dict = dataclasses.field(default_factory=dict)
    conflicts: dict = dataclasses.field(default_factory=dict)

    def lane(self, lane_id: int) -> Lane:
        """The lane with roadgraph id `lane_id` (after `finalize`)."""
        return self._by_id[lane_id]

    def finalize(self):
        """Indexes the lanes, fills predecessors and conflicts; returns self."""
        self._by_id = {ln.id: ln for ln in self.lanes}
        for ln in self.lanes:
            ln.predecessors = []
        for ln in self.lanes:
            for s in ln.successors:
                self._by_id[s].predecessors.append(ln.id)
        self.conflicts = find_conflicts(self)
        return self


def find_conflicts(net: RoadNetwork, thresh: float = 2.9) -> dict:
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


class NetworkBuilder:
    """Writes a `RoadNetwork` piece by piece, numbering lanes from 1.

    Attributes:
      rng: the scenario's generator (layout pieces draw from it in order).
      net: the network being written (`net.finalize()` when done).
    """

    def __init__(self, layout: str, rng: np.random.Generator):
        self.rng = rng
        self.next_id = 1
        self.net = RoadNetwork(layout)

    def new_id(self) -> int:
        """The next unused roadgraph id."""
        self.next_id += 1
        return self.next_id - 1

    def lane(self, xy, **kw) -> Lane:
        """Adds a lane along `xy (M, 2)` (resampled at `LANE_DS`); kw: `Lane`'s."""
        ln = Lane(self.new_id(), resample(xy, LANE_DS), **kw)
        self.net.lanes.append(ln)
        return ln

    def line(self, xy, kind):
        """Adds a road line `(M, 2)` of roadgraph type `kind` if longer than 1 m."""
        if len(xy) >= 2 and arclength(xy)[-1] > 1.0:
            self.net.lines.append((np.asarray(xy), kind))

    def edge(self, xy, kind=EDGE_BOUNDARY):
        """Adds a road edge `(M, 2)` (drivable side on its left)."""
        self.net.edges.append((np.asarray(xy), kind))
