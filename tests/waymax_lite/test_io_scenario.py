"""WOMD Scenario reader on the real scene 637f20cafde22ff8, resampling, errors."""

from __future__ import annotations

import collections

import numpy as np
import pytest

from waymax_lite import datatypes as dt
from waymax_lite import io
from waymax_lite.config import DatasetConfig

SDC = 82
TTP = [42, 43, 72]
KIND_COUNTS = {
    "lane": 199,
    "road_line": 59,
    "road_edge": 28,
    "stop_sign": 8,
    "crosswalk": 4,
    "speed_bump": 3,
}
GROUP = {  # roadgraph type id -> conversion priority group
    **{t: 0 for t in range(4)},
    **{t: 1 for t in range(5, 14)},
    17: 2,
    18: 3,
    19: 4,
    20: 5,
    14: 6,
    15: 6,
    16: 6,
}


@pytest.fixture(scope="module")
def raw(womd_scenario_path):
    return next(io.read_tfrecord(womd_scenario_path))


@pytest.fixture(scope="module")
def proto(raw):
    return io.decode_scenario(raw)


@pytest.fixture(scope="module")
def state(raw):
    return io.load_scenario_bytes(raw)


def _expected_type(feat):
    kind = feat.WhichOneof("feature_data")
    sub = getattr(feat, kind)
    return {
        "lane": lambda: sub.type,
        "road_line": lambda: 5 + sub.type,
        "road_edge": lambda: 14 + sub.type,
        "stop_sign": lambda: 17,
        "crosswalk": lambda: 18,
        "speed_bump": lambda: 19,
        "driveway": lambda: 20,
    }[kind]()


def test_proto_facts(proto):
    assert proto.scenario_id == "637f20cafde22ff8"
    assert len(proto.timestamps_seconds) == 91 and proto.current_time_index == 10
    assert len(proto.tracks) == 83 and len(proto.map_features) == 301
    kinds = collections.Counter(
        f.WhichOneof("feature_data") for f in proto.map_features
    )
    assert dict(kinds) == KIND_COUNTS
    assert proto.sdc_track_index == SDC
    assert sorted(p.track_index for p in proto.tracks_to_predict) == TTP


def test_state_facts(state, proto):
    state.validate()
    traj, meta = state.log_trajectory, state.object_metadata
    assert traj.shape == (128, 91) and int(state.timestep) == 10
    assert dt.decode_scenario_id(state.scenario_id) == "637f20cafde22ff8"
    assert meta.is_valid.sum() == 83 and not meta.is_valid[83:].any()
    assert np.nonzero(meta.is_sdc)[0].tolist() == [SDC]
    assert np.nonzero(meta.is_modeled)[0].tolist() == TTP
    assert not meta.objects_of_interest.any()  # the scene lists none
    np.testing.assert_array_equal(meta.ids[:83], [t.id for t in proto.tracks])
    np.testing.assert_array_equal(
        meta.object_types[:83], [t.object_type for t in proto.tracks]
    )
    assert (meta.ids[83:] == -1).all() and not traj.valid[83:].any()
    assert traj.valid[SDC].all()
    # Timestamps: int32 micros from timestamps_seconds, -1 where invalid.
    micros = np.rint(np.array(proto.timestamps_seconds) * 1e6).astype(np.int32)
    assert traj.timestamp_micros.dtype == np.int32
    np.testing.assert_array_equal(traj.timestamp_micros[SDC], micros)
    assert (traj.timestamp_micros[~traj.valid] == -1).all()


def test_state_values_and_units(state, proto):
    traj = state.log_trajectory
    tr = proto.tracks[SDC]
    np.testing.assert_allclose(
        traj.x[SDC], [s.center_x for s in tr.states], rtol=0, atol=1e-3
    )
    heading = np.array([s.heading for s in tr.states])
    np.testing.assert_allclose(np.cos(traj.yaw[SDC]), np.cos(heading), atol=1e-5)
    yaw = traj.yaw[traj.valid]
    assert yaw.min() >= -np.pi and yaw.max() < np.pi
    assert traj.speed[traj.valid].max() < 40
    both = traj.valid[:, 1:] & traj.valid[:, :-1]
    vx = (traj.vel_x[:, 1:] + traj.vel_x[:, :-1]) / 2 * dt.DT
    vy = (traj.vel_y[:, 1:] + traj.vel_y[:, :-1]) / 2 * dt.DT
    err = np.hypot(np.diff(traj.x, axis=1) - vx, np.diff(traj.y, axis=1) - vy)[both]
    assert np.median(err) < 0.05 and np.percentile(err, 99) < 0.3
    # Sizes are a masked mean, constant over valid steps.
    lengths = np.array([s.length for s in tr.states])
    assert np.allclose(traj.length[SDC], lengths.mean(), rtol=1e-5)
    for i in range(83):
        lengths_i = traj.length[i][traj.valid[i]]
        assert (lengths_i == lengths_i[:1]).all()


def test_roadgraph(state, proto):
    rg = state.roadgraph_points
    v = rg.valid
    n = int(v.sum())
    assert rg.shape == (20_000,) and 10_000 < n < 11_000 and v[:n].all()
    # Every feature appears, with the Appendix A type mapping.
    want = {f.id: _expected_type(f) for f in proto.map_features}
    got = dict(zip(rg.ids[v].tolist(), rg.types[v].tolist(), strict=False))
    assert got == want
    per_kind = collections.Counter(GROUP[t] for t in rg.types[v].tolist())
    assert per_kind[0] > 5000 and per_kind[6] > 2500  # lanes, road edges
    # Priority order: group ids never decrease along the samples.
    groups = np.array([GROUP[t] for t in rg.types[:n]])
    assert (np.diff(groups) >= 0).all() and groups[-1] == 6
    # ~1 m spacing, unit dirs to the next sample, zero at each polyline's end.
    xyz = np.stack([rg.x, rg.y, rg.z], -1)[:n].astype(np.float64)
    d = np.stack([rg.dir_x, rg.dir_y, rg.dir_z], -1)[:n]
    same = rg.ids[1:n] == rg.ids[: n - 1]
    step = np.linalg.norm(np.diff(xyz, axis=0), axis=1)[same]
    assert step.max() < 1.0 + 1e-3 and 0.95 < np.median(step) <= 1.0
    norm = np.linalg.norm(d, axis=1)
    assert np.allclose(norm[:-1][same], 1, atol=1e-5)
    assert (norm[:-1][~same] == 0).all() and norm[-1] == 0
    unit = np.diff(xyz, axis=0)[same] / step[:, None]
    assert np.abs(unit - d[:-1][same]).max() < 1e-3
    # Polygons are closed: a crosswalk's first and last samples coincide.
    cw = rg.ids == next(f.id for f in proto.map_features if f.HasField("crosswalk"))
    np.testing.assert_allclose(xyz[cw[:n]][0], xyz[cw[:n]][-1], atol=1e-3)
    # Stop signs: one sample each at the sign's position.
    assert (rg.types[v] == 17).sum() == 8


def test_roadgraph_truncation_drops_road_edges_first(raw, state):
    rg_full = state.roadgraph_points
    n_non_edge = int((rg_full.valid & (rg_full.types < 14)).sum()) + int(
        (rg_full.valid & (rg_full.types > 16)).sum()
    )
    cap = n_non_edge + 100
    n_all = int(rg_full.valid.sum())
    with pytest.warns(io.TruncationWarning) as w:
        s = io.load_scenario_bytes(raw, DatasetConfig(max_num_rg_points=cap))
    msgs = [str(x.message) for x in w]
    assert len(msgs) == 1 and f"dropped {n_all - cap} valid" in msgs[0]
    assert "road_edge" in msgs[0] and "lane" not in msgs[0]
    rg = s.roadgraph_points
    assert rg.valid.all()
    assert np.isin(rg.types, [14, 15, 16]).sum() == 100


def test_traffic_lights(state, proto):
    tl = state.log_traffic_light
    assert tl.shape == (16, 91)
    assert (tl.valid.sum(0) == 12).all() and not tl.valid[12:].any()
    first = []
    for dyn in proto.dynamic_map_states:
        for ls in dyn.lane_states:
            if ls.lane not in first:
                first.append(ls.lane)
    np.testing.assert_array_equal(tl.lane_ids[:12, 10], first)
    ls = proto.dynamic_map_states[10].lane_states[2]
    slot = first.index(ls.lane)
    assert tl.state[slot, 10] == ls.state
    np.testing.assert_allclose(tl.x[slot, 10], ls.stop_point.x, atol=1e-3)
    lane_ids = {f.id for f in proto.map_features if f.HasField("lane")}
    assert set(first) <= lane_ids
    assert (tl.state[~tl.valid] == -1).all()


def test_object_capacity(raw, state):
    with pytest.warns(io.TruncationWarning, match="objects: dropped 75 tracks") as w:
        s = io.load_scenario_bytes(raw, DatasetConfig(max_num_objects=8))
    assert len(w) == 1
    meta = s.object_metadata
    full = state.object_metadata
    assert meta.ids[meta.is_sdc].tolist() == [full.ids[SDC]]
    assert set(full.ids[TTP].tolist()) <= set(meta.ids.tolist())
    t = state.log_trajectory
    # The rest: tracks valid now, nearest to the SDC now first (more than 8
    # are valid now here).
    d = np.hypot(t.x[:83, 10] - t.x[SDC, 10], t.y[:83, 10] - t.y[SDC, 10])
    d = np.where(t.valid[:83, 10], d, np.inf)
    assert np.isfinite(d).sum() > 8
    rest = [i for i in np.argsort(d, kind="stable") if i != SDC and i not in TTP]
    assert set(meta.ids.tolist()) == set(full.ids[[SDC, *TTP, *rest[:4]]].tolist())
    assert s.log_trajectory.shape == (8, 91)
    s.validate()


def test_resample_polyline_cases():
    line = np.stack([np.arange(0, 10.5, 0.5), np.zeros(21), np.zeros(21)], -1)
    xyz, d = io.resample_polyline(line, 1.0)
    np.testing.assert_allclose(xyz[:, 0], np.arange(11.0))
    np.testing.assert_allclose(d[:-1], [[1, 0, 0]] * 10)
    assert (d[-1] == 0).all()
    xyz, _ = io.resample_polyline([[0, 0, 0], [2.5, 0, 0]], 1.0)
    np.testing.assert_allclose(xyz[:, 0], [0, 2.5 / 3, 5 / 3, 2.5])
    xyz, d = io.resample_polyline([[1, 2, 3]], 1.0)
    assert xyz.tolist() == [[1, 2, 3]] and (d == 0).all()
    xyz, d = io.resample_polyline([[1, 2, 3], [1, 2, 3]], 1.0)  # zero length
    assert len(xyz) == 1 and (d == 0).all()
    sq = [[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]]
    xyz, d = io.resample_polyline(sq, 0.5, closed=True)
    assert len(xyz) == 9
    np.testing.assert_allclose(xyz[0], xyz[-1])
    np.testing.assert_allclose(xyz[2], [1, 0, 0])
    np.testing.assert_allclose(d[2], [0, 1, 0])


def _bad(tmp_path, raw, edit):
    sc = io.decode_scenario(raw)
    edit(sc)
    path = tmp_path / "bad_scenario.tfrecord"
    io.write_tfrecord(path, [raw, sc.SerializeToString()])
    return path


@pytest.mark.parametrize(
    "edit, field, reason",
    [
        (lambda sc: sc.ClearField("sdc_track_index"), "sdc_track_index", "no SDC"),
        (
            lambda sc: setattr(sc, "sdc_track_index", 83),
            "sdc_track_index",
            "outside the 83 tracks",
        ),
        (lambda sc: sc.tracks[3].states.pop(), "tracks[3].states", "got 90"),
        (
            lambda sc: sc.dynamic_map_states.pop(),
            "dynamic_map_states",
            "got 90",
        ),
        (
            lambda sc: setattr(sc.tracks_to_predict[0], "track_index", 500),
            "tracks_to_predict[0].track_index",
            "outside",
        ),
        (
            lambda sc: sc.objects_of_interest.append(999_999),
            "objects_of_interest",
            "track ids [999999] are not in tracks",
        ),
        (
            lambda sc: setattr(sc.map_features[0].lane, "type", 9),
            "map_features[0].lane.type",
            "unknown type 9",
        ),
        (
            lambda sc: setattr(sc.map_features[7].road_edge.polyline[1], "x", np.nan),
            "map_features[7].road_edge.polyline",
            "NaN or inf in a valid slot: nan at point 1, coordinate 0",
        ),
        (
            lambda sc: setattr(
                sc.dynamic_map_states[5].lane_states[3].stop_point, "y", np.inf
            ),
            "dynamic_map_states[5].lane_states[3].stop_point",
            "NaN or inf in a valid slot: inf at coordinate 1",
        ),
    ],
)
def test_bad_scenarios_name_file_record_field(tmp_path, raw, edit, field, reason):
    path = _bad(tmp_path, raw, edit)
    it = io.load_womd(path)
    assert next(it).object_metadata.is_sdc[SDC]
    with pytest.raises(io.DataError) as e:
        next(it)
    msg = str(e.value)
    assert str(path) in msg and "record 1" in msg and f"'{field}'" in msg, msg
    assert reason in msg, msg


def test_undecodable_scenario(tmp_path):
    path = tmp_path / "junk.tfrecord"
    io.write_tfrecord(path, [b"\x12\x05\x0a\xff\xff\xff\x0f"])
    with pytest.raises(io.DataError, match=r"record 0: field 'Scenario'"):
        list(io.load_womd(path, format="scenario"))


def test_mixed_formats_by_glob(womd_example_path, tmp_path, raw):
    both = tmp_path / "b.tfrecord"
    io.write_tfrecord(both, [raw, next(io.read_tfrecord(womd_example_path))])
    states = list(io.load_womd([str(tmp_path / "*.tfrecord")]))
    ids = [dt.decode_scenario_id(s.scenario_id) for s in states]
    assert ids == ["637f20cafde22ff8", "a3bb37c25ce56418"]


def test_detect_format(raw, womd_example_path):
    assert io.detect_format(raw) == "scenario"
    assert io.detect_format(next(io.read_tfrecord(womd_example_path))) == "example"
    with pytest.raises(io.DataError, match="empty record"):
        io.detect_format(b"")
    with pytest.raises(ValueError, match="format must be one of"):
        io.load_womd_bytes(raw, format="proto")
