"""WOMD tf.Example reader on the real scene a3bb37c25ce56418, plus corruptions."""

from __future__ import annotations

import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from waymax_lite import datatypes as dt
from waymax_lite import io
from waymax_lite.config import DatasetConfig

SDC_SLOT = 8


@pytest.fixture(scope="module")
def raw(womd_example_path):
    return next(io.read_tfrecord(womd_example_path))


@pytest.fixture(scope="module")
def feats(raw):
    return io.decode_example(raw)


@pytest.fixture(scope="module")
def state(raw):
    return io.load_womd_example_bytes(raw)


def _all(feats, suffix, n=128):
    parts = [
        np.asarray(feats[f"state/{p}/{suffix}"]).reshape(n, -1)
        for p in ("past", "current", "future")
    ]
    return np.concatenate(parts, axis=1)


def test_real_scene_facts(state):
    state.validate()
    traj, meta = state.log_trajectory, state.object_metadata
    assert traj.shape == (128, 91) and state.timestep == 10
    assert dt.decode_scenario_id(state.scenario_id) == "a3bb37c25ce56418"
    now = traj.valid[:, 10]
    assert now.sum() == 73
    assert np.bincount(meta.object_types[now], minlength=5).tolist() == [0, 68, 4, 1, 0]
    assert np.nonzero(meta.is_sdc)[0].tolist() == [SDC_SLOT]
    assert meta.ids[SDC_SLOT] == 336 and traj.valid[SDC_SLOT].all()
    rg = state.roadgraph_points
    assert rg.shape == (20_000,) and rg.valid.sum() == 20_000
    assert sorted(np.unique(rg.types[rg.valid])) == [2, 3, 6, 7, 11, 12, 15, 16]
    assert np.isin(rg.types[rg.valid], dt.ROAD_EDGE_TYPES).sum() == 6_761
    assert len(np.unique(rg.ids[rg.valid])) == 254
    tl = state.log_traffic_light
    assert tl.shape == (16, 91) and tl.valid[:, 10].sum() == 11
    assert meta.is_modeled.sum() == 8 and meta.is_valid.all()
    assert not meta.is_controlled.any()


def test_numpy_leaves_and_dtypes(state):
    for leaf in jax.tree.leaves(state):
        assert isinstance(leaf, np.ndarray)
    t = state.log_trajectory
    assert t.timestamp_micros.dtype == np.int32 and t.x.dtype == np.float32
    assert t.valid.dtype == bool and state.object_metadata.ids.dtype == np.int32
    # The state is a normal pytree for jitted code.
    speed_sum = jax.jit(lambda s: jnp.sum(jnp.where(s.log_trajectory.valid, 1.0, 0)))
    assert float(speed_sum(state)) == t.valid.sum()


def test_values_follow_the_file(state, feats):
    t = state.log_trajectory
    valid = _all(feats, "valid") == 1
    np.testing.assert_array_equal(t.valid, valid)
    np.testing.assert_array_equal(t.x[valid], _all(feats, "x")[valid])
    np.testing.assert_array_equal(t.vel_y[valid], _all(feats, "velocity_y")[valid])
    np.testing.assert_array_equal(
        t.timestamp_micros[valid], _all(feats, "timestamp_micros")[valid]
    )
    assert (t.x[~valid] == -1).all() and (t.timestamp_micros[~valid] == -1).all()
    # Yaw wrapped to [-pi, pi) and equal to the raw yaw modulo 2 pi.
    raw_yaw = _all(feats, "bbox_yaw")[valid].astype(np.float64)
    assert raw_yaw.max() > np.pi or raw_yaw.min() < -np.pi  # the file needs it
    yaw = t.yaw[valid]
    assert yaw.min() >= -np.pi and yaw.max() < np.pi
    np.testing.assert_allclose(np.cos(yaw), np.cos(raw_yaw), atol=1e-5)
    np.testing.assert_allclose(np.sin(yaw), np.sin(raw_yaw), atol=1e-5)
    # Bit for bit the float32 wrap of Waymax's loader (a float64 wrap differs in
    # the last bit for hundreds of these values).
    raw32 = _all(feats, "bbox_yaw")[valid].astype(np.float32)
    pi = np.float32(np.pi)
    np.testing.assert_array_equal(yaw, np.mod(raw32 + pi, np.float32(2 * np.pi)) - pi)
    # Sizes: masked mean over valid steps, constant per object.
    raw_len = _all(feats, "length")
    for i in (0, SDC_SLOT, 50):
        m = valid[i]
        assert np.allclose(t.length[i][m], raw_len[i][m].mean(), rtol=1e-5)
        assert np.ptp(t.length[i][m]) == 0
    # Traffic lights: time-major (T, L) in the file -> (L, T).
    tl = state.log_traffic_light
    np.testing.assert_array_equal(
        tl.lane_ids[:, :10], feats["traffic_light_state/past/id"].reshape(10, 16).T
    )
    np.testing.assert_array_equal(tl.x[:, 10], feats["traffic_light_state/current/x"])
    # Sim trajectory = log up to the current step, invalid after.
    s = state.sim_trajectory
    np.testing.assert_array_equal(s.x[:, :11], t.x[:, :11])
    assert not s.valid[:, 11:].any()
    # Positions are consistent with velocities (units: m, m/s, 0.1 s steps).
    both = t.valid[:, 1:] & t.valid[:, :-1]
    vx = (t.vel_x[:, 1:] + t.vel_x[:, :-1]) / 2 * dt.DT
    vy = (t.vel_y[:, 1:] + t.vel_y[:, :-1]) / 2 * dt.DT
    err = np.hypot(np.diff(t.x, axis=1) - vx, np.diff(t.y, axis=1) - vy)[both]
    assert np.median(err) < 0.05 and np.percentile(err, 99) < 0.3
    assert t.speed[t.valid].max() < 40


def test_roadgraph_dirs(state):
    rg = state.roadgraph_points
    norm = np.linalg.norm(np.stack([rg.dir_x, rg.dir_y, rg.dir_z], -1), axis=-1)
    same_next = np.r_[rg.ids[1:] == rg.ids[:-1], False]
    assert np.allclose(norm[same_next], 1, atol=1e-4)
    assert (norm[~same_next][:-1] == 0).all()  # last sample of each polyline


def test_encode_decode_round_trip(feats):
    again = io.decode_example(io.encode_example(feats))
    assert again.keys() == feats.keys()
    for k, v in feats.items():
        if isinstance(v, list):
            assert again[k] == v
        else:
            np.testing.assert_array_equal(again[k], v)
            assert again[k].dtype == v.dtype


def test_object_capacity_keeps_sdc_and_tracks_to_predict(raw, state):
    cfg = DatasetConfig(max_num_objects=16)
    msg = "objects: dropped 112 tracks, 57 of them valid at the current step"
    with pytest.warns(io.TruncationWarning, match=msg) as w:
        small = io.load_womd_example_bytes(raw, cfg, path="scene.tfrecord", record=3)
    assert len(w) == 1 and "scene.tfrecord: record 3" in str(w[0].message)
    small.validate()
    meta, full = small.object_metadata, state.object_metadata
    assert small.log_trajectory.shape == (16, 91)
    assert meta.is_sdc.sum() == 1 and meta.ids[meta.is_sdc][0] == 336
    keep_ids = set(meta.ids.tolist())
    prio = full.is_modeled | full.objects_of_interest | full.is_sdc
    assert set(full.ids[prio].tolist()) <= keep_ids
    # The remaining slots go to the tracks valid now, nearest to the SDC now
    # first (more than 16 are valid now here).
    t = state.log_trajectory
    d = np.hypot(t.x[:, 10] - t.x[SDC_SLOT, 10], t.y[:, 10] - t.y[SDC_SLOT, 10])
    d = np.where(t.valid[:, 10], d, np.inf)
    rest = np.nonzero(~prio)[0]
    n_rest = 16 - prio.sum()
    nearest = rest[np.argsort(d[rest], kind="stable")[:n_rest]]
    assert np.isfinite(d[nearest]).all()
    assert set(full.ids[nearest].tolist()) == keep_ids - set(full.ids[prio].tolist())
    # Rows are copied whole, in their original slot order.
    rows = [int(np.nonzero(full.ids == i)[0][0]) for i in meta.ids]
    assert rows == sorted(rows)
    np.testing.assert_array_equal(small.log_trajectory.x, t.x[rows])


def test_roadgraph_and_light_capacity(raw):
    with pytest.warns(io.TruncationWarning) as w:
        s = io.load_womd_example_bytes(
            raw, DatasetConfig(max_num_rg_points=1000, num_traffic_lights=4)
        )
    assert any("dropped 19000 valid" in str(x.message) for x in w)
    assert any("traffic-light slots" in str(x.message) for x in w)
    assert s.roadgraph_points.valid.sum() == 1000
    assert s.log_traffic_light.shape == (4, 91)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        big = io.load_womd_example_bytes(raw, DatasetConfig(max_num_rg_points=30_000))
    rg = big.roadgraph_points
    assert rg.shape == (30_000,) and rg.valid.sum() == 20_000
    assert (rg.types[20_000:] == -1).all() and (rg.x[20_000:] == -1).all()


def test_reads_30k_roadgraph_and_sdc_paths(feats):
    f = dict(feats)
    pad = 10_000
    for k, width, fill in (
        ("xyz", 3, -1.0),
        ("dir", 3, -1.0),
        ("type", 1, -1),
        ("id", 1, -1),
        ("valid", 1, 0),
    ):
        key = f"roadgraph_samples/{k}"
        f[key] = np.concatenate([f[key], np.full(pad * width, fill, f[key].dtype)])
    p, q = 2, 5
    rng = np.random.default_rng(0)
    xyz = rng.normal(size=(p, q, 3)).astype(np.float32)
    valid = np.array([[1, 1, 1, 1, 1], [1, 1, 0, 0, 0]])
    f["path_samples/xyz"] = xyz.ravel()
    f["path_samples/valid"] = valid.ravel()
    f["path_samples/id"] = np.arange(p * q)
    f["path_samples/arc_length"] = np.arange(p * q, dtype=np.float32)
    f["path_samples/on_route"] = np.array([1, 0])
    data = io.encode_example(f)
    cfg = DatasetConfig(max_num_rg_points=30_000, num_paths=3, num_points_per_path=4)
    with pytest.warns(io.TruncationWarning, match="sdc path samples: dropped 1"):
        s = io.load_womd_example_bytes(data, cfg)
    s.validate()
    assert s.roadgraph_points.valid.sum() == 20_000
    paths = s.sdc_paths
    assert paths.shape == (3, 4) and paths.on_route[:, 0].tolist() == [1, 0, 0]
    np.testing.assert_array_equal(paths.valid[:2], valid[:, :4] == 1)
    np.testing.assert_array_equal(paths.x[0], xyz[0, :4, 0])
    assert paths.ids[1, 1] == 6 and paths.ids[1, 2] == -1
    off = io.load_womd_example_bytes(data, DatasetConfig(include_sdc_paths=False))
    assert not off.sdc_paths.valid.any()


def _bad_file(tmp_path, raw, feats, edit):
    f = {k: (list(v) if isinstance(v, list) else v.copy()) for k, v in feats.items()}
    edit(f)
    path = tmp_path / "bad.tfrecord"
    io.write_tfrecord(path, [raw, io.encode_example(f)])
    return path


@pytest.mark.parametrize(
    "edit, field, reason",
    [
        (
            lambda f: f.__setitem__("state/past/x", f["state/past/x"][:-1]),
            "state/past/x",
            "expected 1280 values, got 1279",
        ),
        (lambda f: f.pop("state/current/valid"), "state/current/valid", "missing"),
        (
            lambda f: f.__setitem__("state/is_sdc", np.zeros(128, np.int64)),
            "state/is_sdc",
            "got 0",
        ),
        (
            lambda f: f.__setitem__("state/is_sdc", np.ones(128, np.int64)),
            "state/is_sdc",
            "got 128",
        ),
        (
            lambda f: f.__setitem__("state/is_sdc", np.zeros(128, np.float32)),
            "state/is_sdc",
            "expected a int64 list, got float",
        ),
        (
            lambda f: f.__setitem__(
                "roadgraph_samples/dir", f["roadgraph_samples/dir"][:-3]
            ),
            "roadgraph_samples/dir",
            "expected 60000 values",
        ),
        (
            lambda f: f.__setitem__(
                "traffic_light_state/future/state",
                f["traffic_light_state/future/state"][:16],
            ),
            "traffic_light_state/future/state",
            "expected 1280 values",
        ),
    ],
)
def test_bad_records_name_file_record_field(tmp_path, raw, feats, edit, field, reason):
    path = _bad_file(tmp_path, raw, feats, edit)
    it = io.load_womd(path, format="example")
    assert next(it).object_metadata.ids[SDC_SLOT] == 336  # record 0 is fine
    with pytest.raises(io.DataError) as e:
        next(it)
    msg = str(e.value)
    assert str(path) in msg and "record 1" in msg and f"'{field}'" in msg, msg
    assert reason in msg, msg
    assert isinstance(e.value, ValueError)


def test_undecodable_example(tmp_path):
    path = tmp_path / "junk.tfrecord"
    io.write_tfrecord(path, [b"\x0a\xff\xff\xff\xff\x0f\x01"])
    with pytest.raises(io.DataError, match=r"junk.tfrecord: record 0: field "):
        list(io.load_womd(path))
    with pytest.raises(io.DataError, match="undecodable tf.Example"):
        list(io.load_womd(path, format="example"))
