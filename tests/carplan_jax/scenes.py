"""Hand-built small scenes for the carplan_jax tests (numpy, deterministic).

A straight 3-lane road along +x (lanes y = -3.5, 0, 3.5, cut into 50 m lane
segments chained as successors), two road lines, two road edges, a crosswalk; the
AV drives the middle lane at `speed`; other vehicles drive at constant speed. The
whole scene can be rotated by `yaw` and shifted by `offset` (global frame).
"""

from __future__ import annotations

import numpy as np

from waymax_lite import datatypes

LANE_Y = (-3.5, 0.0, 3.5)
SEG_LEN = 50.0
X0, X1 = -100.0, 400.0


def _roadgraph(num_points: int):
    pts = []  # (x, y, type, id)
    next_id = 100
    for y in LANE_Y:
        for x in np.arange(X0, X1, SEG_LEN):
            xs = np.arange(x, x + SEG_LEN + 1e-6, 1.0)  # both ends included
            for xi in xs:
                pts.append((xi, y, 2, next_id))
            next_id += 1
    for y, typ in ((-1.75, 6), (1.75, 6), (-5.25, 15), (5.25, 15)):
        for seg, x in enumerate(np.arange(X0, X1, 100.0)):
            del seg
            for xi in np.arange(x, x + 100.0, 2.0):
                pts.append((xi, y, typ, next_id))
            next_id += 1
    for yi in np.arange(-5.0, 5.01, 1.0):  # crosswalk at x = 60
        pts.append((60.0, yi, 18, next_id))
    pts = np.asarray(pts, np.float64)
    if len(pts) > num_points:
        raise ValueError(f"scene needs {len(pts)} roadgraph points")
    out = {
        "x": np.full(num_points, -1.0),
        "y": np.full(num_points, -1.0),
        "types": np.full(num_points, -1, np.int32),
        "ids": np.full(num_points, -1, np.int32),
        "valid": np.zeros(num_points, bool),
    }
    n = len(pts)
    out["x"][:n], out["y"][:n] = pts[:, 0], pts[:, 1]
    out["types"][:n], out["ids"][:n] = pts[:, 2], pts[:, 3]
    out["valid"][:n] = True
    return out


def make_scene(
    num_objects: int = 8,
    num_points: int = 3000,
    yaw: float = 0.0,
    offset: tuple[float, float] = (0.0, 0.0),
    speed: float = 10.0,
    with_lanes: bool = True,
    av_lane: int = 1,
) -> datatypes.SimulatorState:
    """A synthetic state at t = 10 (see module docstring)."""
    t = np.arange(datatypes.NUM_TIMESTEPS) * datatypes.DT
    rng = np.random.default_rng(0)
    xs, ys, vx, valid = [], [], [], []
    specs = [(0.0, LANE_Y[av_lane], speed)]  # the AV
    for i in range(1, num_objects):
        lane = LANE_Y[i % 3]
        specs.append((-30.0 + 12.0 * i, lane, speed * (0.6 + 0.1 * (i % 5))))
    for x0, y0, v in specs:
        xs.append(x0 + v * (t - 1.0))
        ys.append(np.full_like(t, y0))
        vx.append(np.full_like(t, v))
        valid.append(np.ones_like(t, bool))
    xs, ys, vx = np.stack(xs), np.stack(ys), np.stack(vx)
    valid = np.stack(valid)
    if num_objects > 2:
        valid[1, :5] = False  # one agent appears late in the history
    c, s = np.cos(yaw), np.sin(yaw)

    def rot(x, y):
        return c * x - s * y + offset[0], s * x + c * y + offset[1]

    gx, gy = rot(xs, ys)
    gvx, gvy = c * vx, s * vx
    shape = xs.shape
    f32 = lambda a: np.asarray(a, np.float32)
    traj = datatypes.Trajectory(
        x=f32(gx),
        y=f32(gy),
        z=np.zeros(shape, np.float32),
        vel_x=f32(gvx),
        vel_y=f32(gvy),
        yaw=np.full(shape, np.float32(np.arctan2(s, c))),
        valid=valid,
        timestamp_micros=np.tile(
            (np.arange(shape[1]) * 100_000).astype(np.int32), (shape[0], 1)
        ),
        length=np.full(shape, 4.5, np.float32),
        width=np.full(shape, 2.0, np.float32),
        height=np.full(shape, 1.6, np.float32),
    )
    traj = datatypes.fill_invalid_trajectory(traj)
    types_ = np.ones(num_objects, np.int32)
    if num_objects > 3:
        types_[3] = 2  # a pedestrian-typed object
    meta = datatypes.ObjectMetadata(
        ids=np.arange(num_objects, dtype=np.int32),
        object_types=types_,
        is_sdc=np.arange(num_objects) == 0,
        is_modeled=np.zeros(num_objects, bool),
        is_valid=np.ones(num_objects, bool),
        objects_of_interest=np.zeros(num_objects, bool),
        is_controlled=np.arange(num_objects) == 0,
    )
    rg = _roadgraph(num_points)
    if not with_lanes:
        lane = rg["types"] == 2
        rg["valid"][lane] = False
        rg["types"][lane] = -1
    rx, ry = rot(rg["x"], rg["y"])
    rx = np.where(rg["valid"], rx, -1.0)
    ry = np.where(rg["valid"], ry, -1.0)
    # Unit direction to the next sample of the same polyline.
    dx, dy = np.zeros(num_points), np.zeros(num_points)
    same = (rg["ids"][1:] == rg["ids"][:-1]) & rg["valid"][1:] & rg["valid"][:-1]
    ddx, ddy = rx[1:] - rx[:-1], ry[1:] - ry[:-1]
    norm = np.maximum(np.hypot(ddx, ddy), 1e-9)
    dx[:-1] = np.where(same, ddx / norm, 0.0)
    dy[:-1] = np.where(same, ddy / norm, 0.0)
    roadgraph = datatypes.RoadgraphPoints(
        x=f32(rx),
        y=f32(ry),
        z=np.zeros(num_points, np.float32),
        dir_x=f32(dx),
        dir_y=f32(dy),
        dir_z=np.zeros(num_points, np.float32),
        types=rg["types"],
        ids=rg["ids"],
        valid=rg["valid"],
    )
    num_t = datatypes.NUM_TIMESTEPS
    lights = datatypes.TrafficLights(
        x=np.full((2, num_t), -1.0, np.float32),
        y=np.full((2, num_t), -1.0, np.float32),
        z=np.full((2, num_t), -1.0, np.float32),
        state=np.stack([np.full(num_t, 4), np.full(num_t, 6)]).astype(np.int32),
        lane_ids=np.stack([np.full(num_t, 102), np.full(num_t, 112)]).astype(np.int32),
        valid=np.ones((2, num_t), bool),
    )
    del rng
    return datatypes.make_simulator_state(
        traj, meta, roadgraph, lights, scenario_id="synthetic"
    )
