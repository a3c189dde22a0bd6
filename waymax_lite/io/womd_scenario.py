"""WOMD `Scenario` proto -> `SimulatorState` (spec Appendix A), without TF.

Tracks become the log trajectory (one state per timestamp); map features become
roadgraph samples with the tf.Example type ids, resampled along arc length at
about `roadgraph_spacing` metres (both end points kept, so the spacing is at most
`roadgraph_spacing`), dir = unit vector to the next sample and (0, 0, 0) at the
last sample of each polyline; polygons (crosswalks, speed bumps, driveways) are
closed before sampling. Samples fill the capacity in the conversion priority
order lanes, road lines, stop signs, crosswalks, speed bumps, driveways, road
edges last (proto order inside a group); cut samples raise a `TruncationWarning`.
Dynamic map states become traffic lights (slots by first appearance of a lane).
Arrays in the returned state are host numpy arrays.
"""

from __future__ import annotations

import os

import numpy as np
from google.protobuf import message as _message

from waymax_lite import datatypes as dt
from waymax_lite.config import DatasetConfig
from waymax_lite.io import _common
from waymax_lite.io.errors import DataError
from waymax_lite.io.protos import scenario_classes

# Map feature kind -> (priority group, type id offset, number of enum values).
_KINDS = {
    "lane": (0, 0, 4),
    "road_line": (1, 5, 9),
    "stop_sign": (2, 17, 1),
    "crosswalk": (3, 18, 1),
    "speed_bump": (4, 19, 1),
    "driveway": (5, 20, 1),
    "road_edge": (6, 14, 3),
}
_POLYGONS = ("crosswalk", "speed_bump", "driveway")
_STATE_FIELDS = (
    "center_x",
    "center_y",
    "center_z",
    "velocity_x",
    "velocity_y",
    "heading",
    "length",
    "width",
    "height",
)
_INT32 = np.iinfo(np.int32)


def resample_polyline(
    points: np.ndarray, spacing: float, closed: bool = False
) -> tuple[np.ndarray, np.ndarray]:
    """Resamples one polyline uniformly along its (3-D) arc length.

    Args:
      points: `(n, 3)` source points, n >= 1.
      spacing: target spacing [m]; the result's spacing is `L / ceil(L / spacing)`.
      closed: a polygon: the first point is appended when the ring is open.

    Returns:
      `(xyz (m, 3), dir (m, 3))`, dir the unit vector to the next sample and zero
      at the last one. A zero-length polyline gives one sample.
    """
    xyz, d, _ = resample_polylines([points], [closed], spacing)
    return xyz, d


def resample_polylines(
    polylines: list[np.ndarray], closed: list[bool], spacing: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Vectorised `resample_polyline` over many polylines (one numpy pass).

    Returns:
      `(xyz (M, 3), dir (M, 3), polyline_index (M,))`, samples of polyline k
      contiguous and in order.
    """
    k_all = len(polylines)
    if k_all == 0:
        return np.zeros((0, 3)), np.zeros((0, 3)), np.zeros((0,), np.int64)
    pts_list = []
    for pts, c in zip(polylines, closed, strict=True):
        pts = np.asarray(pts, np.float64).reshape(-1, 3)
        if len(pts) == 0:
            raise ValueError("empty polyline")
        if c and len(pts) > 1 and np.any(pts[0] != pts[-1]):
            pts = np.concatenate([pts, pts[:1]])
        pts_list.append(pts)
    counts = np.array([len(p) for p in pts_list])
    pts = np.concatenate(pts_list)
    g = np.repeat(np.arange(k_all), counts)
    # Drop consecutive duplicates inside a polyline.
    step = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    same = g[1:] == g[:-1]
    keep = np.r_[True, ~same | (step > 1e-9)]
    pts, g = pts[keep], g[keep]
    seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    seg = np.where(g[1:] == g[:-1], seg, 0.0)
    cs = np.r_[0.0, np.cumsum(seg)]
    starts = np.searchsorted(g, np.arange(k_all))
    ends = np.r_[starts[1:], len(g)] - 1
    s_local = cs - cs[starts][g]
    length = s_local[ends]
    offset = np.r_[0.0, np.cumsum(length + 1.0)[:-1]]
    s_global = s_local + offset[g]
    n_seg = np.where(length > 0, np.maximum(1, np.ceil(length / spacing - 1e-6)), 0)
    n_seg = n_seg.astype(np.int64)
    n_out = n_seg + 1
    out_g = np.repeat(np.arange(k_all), n_out)
    first = np.r_[0, np.cumsum(n_out)[:-1]]
    j = np.arange(len(out_g)) - first[out_g]
    t = j * (length / np.maximum(n_seg, 1))[out_g] + offset[out_g]
    xyz = np.stack([np.interp(t, s_global, pts[:, c]) for c in range(3)], -1)
    d = np.diff(xyz, axis=0)
    d_same = out_g[1:] == out_g[:-1]
    norm = np.linalg.norm(d, axis=1, keepdims=True)
    d = np.where(d_same[:, None], d / np.maximum(norm, 1e-12), 0.0)
    d = np.concatenate([d, np.zeros((1, 3))])
    return xyz, d, out_g


def _points(seq) -> np.ndarray:
    return np.array([(p.x, p.y, p.z) for p in seq], np.float64).reshape(-1, 3)


def _int32(value, path, record, field) -> int:
    if not _INT32.min <= value <= _INT32.max:
        raise DataError(f"id {value} does not fit int32", path, record, field)
    return int(value)


def _roadgraph(sc, cap, spacing, path, record) -> dt.RoadgraphPoints:
    entries = []  # (group, proto order, points, closed, type id, feature id)
    for i, feat in enumerate(sc.map_features):
        kind = feat.WhichOneof("feature_data")
        if kind is None:
            continue
        group, offset, n_types = _KINDS[kind]
        msg = getattr(feat, kind)
        where = f"map_features[{i}].{kind}"
        if kind == "stop_sign":
            if not msg.HasField("position"):
                raise DataError("stop sign without position", path, record, where)
            pts = _points([msg.position])
        else:
            pts = _points(msg.polygon if kind in _POLYGONS else msg.polyline)
        sub = msg.type if n_types > 1 else 0
        if not 0 <= sub < n_types:
            raise DataError(f"unknown type {sub}", path, record, where + ".type")
        if len(pts) == 0:
            continue
        field = where + (".position" if kind == "stop_sign" else ".polyline")
        if kind in _POLYGONS:
            field = where + ".polygon"
        fid = _int32(feat.id, path, record, f"map_features[{i}].id")
        entries.append((group, i, pts, kind in _POLYGONS, offset + sub, fid, field))
    # One finiteness test for the whole map (per feature only to name the bad one).
    if entries and not np.isfinite(np.concatenate([e[2] for e in entries])).all():
        for e in entries:
            _common.check_finite(
                e[2], True, path, record, e[6], ("point", "coordinate")
            )
    entries.sort(key=lambda e: (e[0], e[1]))
    xyz, d, k = resample_polylines(
        [e[2] for e in entries], [e[3] for e in entries], spacing
    )
    types = np.array([e[4] for e in entries], np.int64)[k]
    ids = np.array([e[5] for e in entries], np.int64)[k]
    n = len(xyz)
    if n > cap:
        cut_types = types[cap:]
        by_kind: dict[str, int] = {}
        for k, v in _KINDS.items():
            cnt = int(((cut_types >= v[1]) & (cut_types < v[1] + v[2])).sum())
            if cnt:
                by_kind[k] = cnt
        detail = ", ".join(f"{k}: {c}" for k, c in by_kind.items())
        _common.warn_truncation(
            f"roadgraph samples ({detail})", n - cap, cap, path, record
        )
    valid = _common.fit(np.ones(n, bool), cap, False)

    def f(a, fill, dtype):
        return _common.fit(a, cap, fill).astype(dtype)

    return dt.RoadgraphPoints(
        x=f(xyz[:, 0], -1.0, np.float32),
        y=f(xyz[:, 1], -1.0, np.float32),
        z=f(xyz[:, 2], -1.0, np.float32),
        dir_x=f(d[:, 0], -1.0, np.float32),
        dir_y=f(d[:, 1], -1.0, np.float32),
        dir_z=f(d[:, 2], -1.0, np.float32),
        types=f(types, -1, np.int32),
        ids=f(ids, -1, np.int32),
        valid=valid,
    )


def _traffic_lights(sc, n_t, t_out, cap, path, record) -> dt.TrafficLights:
    shape = (cap, t_out)
    xyz = np.full((3,) + shape, -1.0, np.float32)
    state = np.full(shape, -1, np.int32)
    lane_ids = np.full(shape, -1, np.int32)
    valid = np.zeros(shape, bool)
    n_dyn = len(sc.dynamic_map_states)
    if n_dyn not in (0, n_t):
        raise DataError(
            f"expected {n_t} dynamic map states (one per timestamp), got {n_dyn}",
            path,
            record,
            "dynamic_map_states",
        )
    slots: dict[int, int] = {}
    stops: list[tuple[str, tuple[float, float, float]]] = []
    for t, dyn in enumerate(sc.dynamic_map_states):
        for j, ls in enumerate(dyn.lane_states):
            slot = slots.setdefault(ls.lane, len(slots))
            if slot >= cap or valid[slot, t]:
                continue
            where = f"dynamic_map_states[{t}].lane_states[{j}]"
            if not 0 <= ls.state <= 8:
                raise DataError(f"unknown state {ls.state}", path, record, where)
            lane_ids[slot, t] = _int32(ls.lane, path, record, where + ".lane")
            state[slot, t] = ls.state
            p = ls.stop_point
            xyz[:, slot, t] = (p.x, p.y, p.z)
            valid[slot, t] = True
            stops.append((where, (p.x, p.y, p.z)))
    # One finiteness test (float64, as read); per point only to name the bad one.
    if stops and not np.isfinite(np.array([xyz for _, xyz in stops])).all():
        for where, point in stops:
            _common.check_finite(
                np.array(point),
                True,
                path,
                record,
                where + ".stop_point",
                ("coordinate",),
            )
    if len(slots) > cap:
        _common.warn_truncation(
            "traffic-light lanes", len(slots) - cap, cap, path, record
        )
    return dt.TrafficLights(
        x=xyz[0], y=xyz[1], z=xyz[2], state=state, lane_ids=lane_ids, valid=valid
    )


def scenario_to_state(
    sc,
    config: DatasetConfig = DatasetConfig(),
    roadgraph_spacing: float = 1.0,
    path: str | os.PathLike | None = None,
    record: int | None = None,
) -> dt.SimulatorState:
    """A parsed `Scenario` message -> unbatched `SimulatorState`."""
    n_t = len(sc.timestamps_seconds)
    t_out = dt.NUM_TIMESTEPS
    if n_t == 0 or n_t > t_out:
        raise DataError(
            f"expected 1..{t_out} timestamps, got {n_t}",
            path,
            record,
            "timestamps_seconds",
        )
    n = len(sc.tracks)
    if n == 0:
        raise DataError("no tracks", path, record, "tracks")
    if not sc.HasField("sdc_track_index"):
        raise DataError(
            "no SDC (sdc_track_index unset)", path, record, "sdc_track_index"
        )
    sdc = sc.sdc_track_index
    if not 0 <= sdc < n:
        raise DataError(
            f"SDC index {sdc} outside the {n} tracks", path, record, "sdc_track_index"
        )
    now = sc.current_time_index
    if not 0 <= now < n_t:
        raise DataError(
            f"current index {now} outside the {n_t} timestamps",
            path,
            record,
            "current_time_index",
        )
    rows = []
    for i, tr in enumerate(sc.tracks):
        if len(tr.states) != n_t:
            raise DataError(
                f"expected {n_t} states (one per timestamp), got {len(tr.states)}",
                path,
                record,
                f"tracks[{i}].states",
            )
        rows.append(
            [
                (
                    s.center_x,
                    s.center_y,
                    s.center_z,
                    s.velocity_x,
                    s.velocity_y,
                    s.heading,
                    s.length,
                    s.width,
                    s.height,
                    s.valid,
                )
                for s in tr.states
            ]
        )
    arr = np.asarray(rows, np.float64)  # (N, T, 10)
    valid = arr[..., 9] != 0
    axes = ("track", "state")
    for i, name in enumerate(_STATE_FIELDS):
        field = f"tracks.states.{name}"
        _common.check_finite(arr[..., i], valid, path, record, field, axes)
        if name in ("length", "width", "height"):
            _common.check_positive(arr[..., i], valid, path, record, field, axes)
    track_ids = np.array([tr.id for tr in sc.tracks], np.int64)
    types = np.array([tr.object_type for tr in sc.tracks], np.int64)
    _common.check_in(
        types,
        _common.OBJECT_TYPES,
        True,
        path,
        record,
        "tracks.object_type",
        "object type",
        ("track",),
    )
    is_sdc = np.arange(n) == sdc
    is_modeled = np.zeros(n, bool)
    for j, tp in enumerate(sc.tracks_to_predict):
        if not 0 <= tp.track_index < n:
            raise DataError(
                f"track index {tp.track_index} outside the {n} tracks",
                path,
                record,
                f"tracks_to_predict[{j}].track_index",
            )
        is_modeled[tp.track_index] = True
    ooi_ids = np.array(list(sc.objects_of_interest), np.int64)
    unknown = np.setdiff1d(ooi_ids, track_ids)
    if len(unknown):
        raise DataError(
            f"track ids {unknown.tolist()} are not in tracks",
            path,
            record,
            "objects_of_interest",
        )
    ooi = np.isin(track_ids, ooi_ids)

    keep = _common.select_objects(
        config.max_num_objects,
        np.ones(n, bool),
        is_sdc,
        is_modeled | ooi,
        arr[..., :2],
        valid,
        now,
        path,
        record,
    )
    a = config.max_num_objects

    def take(x, fill):
        x = _common.fit(x[keep], a, fill, 0)
        return x if x.ndim == 1 else _common.fit(x, t_out, fill, 1)

    micros = np.rint(np.asarray(sc.timestamps_seconds, np.float64) * 1e6)
    micros = np.broadcast_to(micros.astype(np.int64), (n, n_t))
    names = ("x", "y", "z", "vel_x", "vel_y", "yaw", "length", "width", "height")
    fields = {k: take(arr[..., i], -1.0) for i, k in enumerate(names)}
    fields["timestamp_micros"] = take(micros, -1)
    traj = _common.build_trajectory(fields, take(valid, False))
    real = take(np.ones(n, bool), False)
    for j in keep:
        _int32(track_ids[j], path, record, f"tracks[{j}].id")
    meta = dt.ObjectMetadata(
        ids=np.where(real, take(track_ids, -1), -1).astype(np.int32),
        object_types=np.where(real, take(types, -1), -1).astype(np.int32),
        is_sdc=take(is_sdc, False),
        is_modeled=take(is_modeled, False),
        is_valid=real,
        objects_of_interest=take(ooi, False),
        is_controlled=np.zeros((a,), bool),
    )
    return _common.assemble_state(
        traj,
        meta,
        _roadgraph(sc, config.max_num_rg_points, roadgraph_spacing, path, record),
        _traffic_lights(sc, n_t, t_out, config.num_traffic_lights, path, record),
        _common.empty_paths(config.num_paths, config.num_points_per_path),
        sc.scenario_id,
        now,
        path,
        record,
    )


def decode_scenario(data: bytes, path=None, record=None):
    """Parses a serialized `Scenario` (runtime-built message class)."""
    cls = scenario_classes()["Scenario"]
    try:
        return cls.FromString(bytes(data))
    except _message.DecodeError as e:
        raise DataError(
            f"undecodable Scenario: {e}", path, record, "Scenario"
        ) from None


def load_scenario_bytes(
    data: bytes,
    config: DatasetConfig = DatasetConfig(),
    roadgraph_spacing: float = 1.0,
    path: str | os.PathLike | None = None,
    record: int | None = None,
) -> dt.SimulatorState:
    """Serialized WOMD Scenario -> unbatched `SimulatorState` (numpy leaves).

    Args:
      data: the record payload.
      config: capacities. The Scenario has no `sdc_paths`: they are all invalid.
      roadgraph_spacing: roadgraph resampling step [m] (the WOMD conversion default
        is 1.0; the released v1.1 tf.Examples are sampled at about 0.5 m).
      path, record: where the bytes came from, for error messages.

    Raises:
      DataError: undecodable proto, missing SDC, inconsistent counts or indices,
        NaN or inf in a valid state or a map point, an object type, map feature
        type or light state outside WOMD's enums, a non-positive object size at a
        valid step (the message names the field and the index).
    """
    if not roadgraph_spacing > 0:
        raise ValueError(f"roadgraph_spacing must be > 0, got {roadgraph_spacing}")
    sc = decode_scenario(data, path, record)
    return scenario_to_state(sc, config, roadgraph_spacing, path, record)
