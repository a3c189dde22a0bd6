"""Fidelity to Waymax: object sizes, end-of-log IDM, constant-velocity
SDC, the t = 0 overlap exclusion, the compat switch, capacity selection and the
readers' value checks, each on a hand-built case with a known answer."""

from __future__ import annotations

import struct

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from _scenes import straight_road_scene

from waymax_lite import agents, datatypes, io, rollout, runner
from waymax_lite.config import DatasetConfig
from waymax_lite.io.protos import scenario_classes

T = datatypes.NUM_TIMESTEPS
PARTS = (("past", slice(0, 10)), ("current", slice(10, 11)), ("future", slice(11, T)))


# ------------------------------------------------------------- hand-built inputs


def _example_features(x, valid, length=4.0, types=None, light_state=4):
    """tf.Example features of `(n, 91)` objects moving along +x at y = 0.

    Object 0 is the SDC; speeds come from the x differences; road edges at
    y = -6 (direction +x) and y = +6 (direction -x); one traffic light, valid at
    every step with `light_state`.
    """
    x = np.asarray(x, np.float32)
    valid = np.asarray(valid, bool)
    n = x.shape[0]
    vx = np.gradient(x, 0.1, axis=1).astype(np.float32)
    per = {
        "x": x,
        "y": np.zeros_like(x),
        "z": np.zeros_like(x),
        "velocity_x": vx,
        "velocity_y": np.zeros_like(x),
        "bbox_yaw": np.zeros_like(x),
        "length": np.broadcast_to(np.asarray(length, np.float32), x.shape),
        "width": np.full_like(x, 2.0),
        "height": np.full_like(x, 1.5),
    }
    f = {
        "scenario/id": [b"00000000000000f9"],
        "state/id": np.arange(n, dtype=np.float32) + 100,
        "state/type": np.ones(n, np.float32) if types is None else types,
        "state/is_sdc": (np.arange(n) == 0).astype(np.int64),
        "state/tracks_to_predict": np.zeros(n, np.int64),
        "state/objects_of_interest": np.zeros(n, np.int64),
    }
    ts = np.broadcast_to(np.arange(T, dtype=np.int64) * 100_000, x.shape)
    for part, sl in PARTS:
        for key, arr in per.items():
            f[f"state/{part}/{key}"] = np.where(valid, arr, -1.0)[:, sl].astype(
                np.float32
            )
        f[f"state/{part}/valid"] = valid[:, sl].astype(np.int64)
        f[f"state/{part}/timestamp_micros"] = np.where(valid, ts, -1)[:, sl]
        steps = sl.stop - sl.start
        for key in ("x", "y", "z"):
            f[f"traffic_light_state/{part}/{key}"] = np.full(
                (steps, 1), 5.0, np.float32
            )
        f[f"traffic_light_state/{part}/state"] = np.full((steps, 1), light_state)
        f[f"traffic_light_state/{part}/id"] = np.full((steps, 1), 7, np.int64)
        f[f"traffic_light_state/{part}/valid"] = np.ones((steps, 1), np.int64)
    xs = np.arange(-100.0, 100.0, 1.0, dtype=np.float32)
    m = len(xs)
    xyz = np.stack(
        [
            np.r_[xs, xs[::-1]],
            np.r_[np.full(m, -6.0), np.full(m, 6.0)],
            np.zeros(2 * m),
        ],
        -1,
    )
    d = np.stack([np.r_[np.ones(m), -np.ones(m)], np.zeros(2 * m), np.zeros(2 * m)], -1)
    f["roadgraph_samples/xyz"] = xyz.astype(np.float32)
    f["roadgraph_samples/dir"] = d.astype(np.float32)
    f["roadgraph_samples/type"] = np.full(2 * m, 15, np.int64)
    f["roadgraph_samples/id"] = np.r_[np.zeros(m), np.ones(m)].astype(np.int64)
    f["roadgraph_samples/valid"] = np.ones(2 * m, np.int64)
    return f


def _late_comer_features():
    """SDC parked at x = 0 (4 m long); object 1 appears at t = 20 at x = -5.5,
    drives at 2 m/s and parks at x = -3.5 at t = 30: its 4 m box then overlaps the
    SDC's (centres 3.5 m apart < 2 + 2); a -1 x -1 placeholder box would not
    (0.5 + 2 < 3.5). Slot 2 is never valid."""
    t = np.arange(T)
    x = np.stack(
        [
            np.zeros(T),
            -3.5 + 0.2 * (np.minimum(t, 30) - 30),
            np.full(T, -1.0),
        ]
    )
    valid = np.stack([np.ones(T, bool), t >= 20, np.zeros(T, bool)])
    return _example_features(x, valid)


def _load(features, **kw):
    return io.load_womd_example_bytes(io.encode_example(features), **kw)


# ------------------------------------------------------------ 1. sizes everywhere


def test_sizes_at_every_step_in_the_reader():
    state = _load(_late_comer_features())
    log = state.log_trajectory
    assert not bool(log.valid[1, :20].any())
    np.testing.assert_array_equal(log.length[1], 4.0)  # invalid steps included
    np.testing.assert_array_equal(log.width[1], 2.0)
    np.testing.assert_array_equal(log.length[2], -1.0)  # never valid
    assert (log.x[1, :20] == -1).all()  # poses keep their -1 sentinels


def test_object_appearing_later_is_flagged_when_it_meets_the_sdc():
    state = jax.tree.map(jnp.asarray, _load(_late_comer_features()))
    cfg = rollout.RolloutConfig(agents="log")
    actor = runner.builtin_sdc_actor("log")
    out = jax.jit(lambda s: rollout.rollout(s, actor, cfg))(state)
    overlap = np.asarray(out.metrics.overlap)
    steps = np.asarray(out.metrics.timestep)
    # x(t) = -3.5 + 0.2 (t - 30) passes -4 (centres 4 m apart) after t = 27.5.
    assert steps[overlap].tolist() == list(range(28, 90))
    sim = out.final_state.sim_trajectory
    np.testing.assert_array_equal(sim.length[1, 20:], 4.0)


def test_real_scene_slot_73_has_its_box_before_it_appears(womd_example_path):
    state = next(io.load_womd(womd_example_path))
    log = state.log_trajectory
    assert bool(log.valid[73, 17]) and not bool(log.valid[73, 10])
    np.testing.assert_allclose(log.length[73, 17], 4.65, atol=0.01)
    np.testing.assert_array_equal(log.length[73], log.length[73, 17])


def test_synthetic_sizes_at_every_step():
    from waymax_lite import synthetic

    state = synthetic.generate_scenario("synthetic-val", 0)[0]
    log = jax.tree.map(np.asarray, state.log_trajectory)
    ever = log.valid.any(-1)
    assert (~log.valid[ever]).any()  # some real object is invalid somewhere
    for name in ("length", "width", "height"):
        a = getattr(log, name)
        assert (a[ever] > 0).all() and (np.ptp(a[ever], axis=-1) == 0).all()
        assert (a[~ever] == -1).all()


# ---------------------------------------------------------- 2. end-of-log IDM


def _parked_then_gone_scene():
    """Object 1 parked at x = 35 (lane 3.5) whose log ends at t = 40."""
    state = straight_road_scene(
        speeds=(10.0, 0.0), starts=(0.0, 35.0), lanes=(0.0, 3.5)
    )
    log = state.log_trajectory
    gone = jnp.arange(T) > 40
    valid = log.valid.at[1].set(log.valid[1] & ~gone)
    fill = lambda a: a.at[1].set(jnp.where(gone, -1.0, a[1]))  # noqa: E731
    log = log.replace(valid=valid, x=fill(log.x), y=fill(log.y), vel_x=fill(log.vel_x))
    return state.replace(log_trajectory=log)


@pytest.mark.parametrize("compat", ["latentdriver", "waymax"])
def test_parked_car_at_the_end_of_its_log(compat):
    state = _parked_then_gone_scene()
    cfg = rollout.RolloutConfig(agents="idm", compat=compat)
    actor = runner.builtin_sdc_actor("stationary")
    out = jax.jit(lambda s: rollout.rollout(s, actor, cfg))(state)
    sim = out.final_state.sim_trajectory
    assert bool(sim.valid[1, 10:].all())
    np.testing.assert_allclose(np.hypot(sim.vel_x[1, 10:], sim.vel_y[1, 10:]), 0.0)
    if compat == "latentdriver":  # snapped to its log point: at rest
        np.testing.assert_allclose(sim.x[1, 10:], 35.0)
    else:
        # Waymax freezes the velocity (0) but still moves the car by IDM's
        # free-road step, (0 + 0.2) / 2 * 0.1 = 1 cm, along its log heading.
        np.testing.assert_allclose(np.diff(sim.x[1, 10:]), 0.01, atol=1e-5)
        np.testing.assert_allclose(sim.y[1, 10:], 3.5, atol=1e-5)


@pytest.mark.parametrize("compat", ["latentdriver", "waymax"])
def test_replayed_object_leaves_when_its_log_ends(compat):
    state = _parked_then_gone_scene()
    cfg = rollout.RolloutConfig(agents="log", compat=compat)
    actor = runner.builtin_sdc_actor("constant_velocity")
    out = jax.jit(lambda s: rollout.rollout(s, actor, cfg))(state)
    sim = out.final_state.sim_trajectory
    np.testing.assert_array_equal(sim.valid[1], state.log_trajectory.valid[1])
    assert not bool(sim.valid[1, 41:].any())


# -------------------------------------------------- 3. constant velocity, bicycle


def test_constant_velocity_sdc_turns_to_its_velocity_heading():
    state = straight_road_scene()
    # Box yaw 0.03 rad off the velocity heading (0) at the current step.
    sim = state.sim_trajectory
    state = state.replace(sim_trajectory=sim.replace(yaw=sim.yaw.at[0, 10].set(0.03)))
    cur = state.sim_trajectory.at(10)
    st = state.replace(timestep=jnp.asarray(10, jnp.int32))
    out = runner.builtin_sdc_actor("constant_velocity").select_action(
        None, st, None, jax.random.key(0)
    )
    up = out.update
    np.testing.assert_allclose(up.yaw[0, 0], 0.0, atol=1e-6)  # bicycle: kappa v dt
    np.testing.assert_allclose(up.x[0, 0], cur.x[0, 0] + 1.0, atol=1e-5)
    np.testing.assert_allclose(up.vel_x[0, 0], 10.0, rtol=1e-6)
    # Without a dynamics model the yaw is held.
    raw = agents.constant_velocity_actor(agents.sdc_mask).select_action(
        None, st, None, jax.random.key(0)
    )
    np.testing.assert_allclose(raw.update.yaw[0, 0], 0.03, atol=1e-6)


# ------------------------------------------------- 4. t = 0 overlap exclusion


def _bus_and_late_comer_scene():
    """Objects 1 and 2 overlap at t = 0 (an articulated pair, lane 3.5); object 3
    appears at t = 30 behind the SDC's lane; slots 4, 5 are padding. The SDC
    starts at x = 10, clear of the placeholder boxes at (-1, -1)."""
    state = straight_road_scene(
        speeds=(10.0, 6.0, 6.0, 8.0),
        starts=(10.0, 35.0, 38.0, -30.0),
        lanes=(0.0, 3.5, 3.5, 3.5),
    )
    log = state.log_trajectory
    late = jnp.arange(T) < 30
    fill = lambda a: a.at[3].set(jnp.where(late, -1.0, a[3]))  # noqa: E731
    log = log.replace(
        valid=log.valid.at[3].set(~late),
        x=fill(log.x),
        y=fill(log.y),
        vel_x=fill(log.vel_x),
    )
    return state.replace(log_trajectory=log)


def test_overlapping_at_start_mask():
    state = _bus_and_late_comer_scene()
    got = np.asarray(agents.overlapping_at_start(state))
    # 1-2: a real overlap; 3: invalid at t = 0, its placeholder box sits at
    # (-1, -1) on the padding slots' placeholders, so it counts too.
    assert got.tolist() == [False, True, True, True, True, True]


def _idm_run(state, compat):
    cfg = rollout.RolloutConfig(agents="idm", compat=compat)
    actor = runner.builtin_sdc_actor("log")
    return jax.jit(lambda s: rollout.rollout(s, actor, cfg))(state)


def test_waymax_mode_leaves_overlapping_objects_to_the_log():
    state = _bus_and_late_comer_scene()
    log = state.log_trajectory
    wm = _idm_run(state, "waymax").final_state.sim_trajectory
    ld = _idm_run(state, "latentdriver").final_state.sim_trajectory
    # Waymax: the pair and the late comer replay the log exactly, and the late
    # comer enters when it is logged.
    for i in (1, 2):
        np.testing.assert_allclose(wm.x[i], log.x[i])
    np.testing.assert_array_equal(wm.valid[3], log.valid[3])
    np.testing.assert_allclose(wm.x[3, 30:], log.x[3, 30:])
    # LatentDriver: IDM drives the pair (the rear one sees the front one as a lead
    # at 0 m and brakes), and the late comer never appears.
    assert float(ld.x[1, 90]) < float(log.x[1, 90]) - 5.0
    assert not bool(ld.valid[3].any())


# -------------------------------------------------------------- 5. compat switch


def test_compat_presets_and_overrides():
    ld, wm = rollout.RolloutConfig(), rollout.RolloutConfig(compat="waymax")
    assert ld.compat == "latentdriver"
    assert ld.idm.invalidate_on_end and not wm.idm.invalidate_on_end
    assert ld.sim.invalid_action_removes_object
    assert not wm.sim.invalid_action_removes_object
    assert not ld.score_final_state and wm.score_final_state
    assert not ld.exclude_overlapping_at_start and wm.exclude_overlapping_at_start
    mixed = rollout.RolloutConfig(compat="waymax", score_final_state=False)
    assert mixed.score_final_state is False and mixed.exclude_overlapping_at_start
    assert wm.protocol()["compat"] == "waymax"
    assert wm.protocol()["idm_invalidate_on_end"] is False
    with pytest.raises(ValueError, match="compat"):
        rollout.RolloutConfig(compat="carla")


def test_waymax_mode_scores_the_final_state_and_runner_records_it():
    cfg = rollout.RolloutConfig(agents="log", compat="waymax")
    result = runner.evaluate_policy(
        [straight_road_scene()],
        runner.builtin_sdc_actor("log"),
        cfg,
        batch_size=1,
        progress=False,
    )
    assert result.protocol["compat"] == "waymax"
    assert result.scenario_steps == 80
    out = _idm_run(straight_road_scene(), "waymax")
    assert int(out.metrics.timestep[-1]) == 90 and out.metrics.timestep.shape == (81,)


# ----------------------------------------------------------- 6. capacity selection


def _scenario_bytes(tracks, edit=None):
    """A Scenario proto: `tracks` = [(x (91,), valid (91,))], SDC = track 0."""
    classes = scenario_classes()
    sc = classes["Scenario"]()
    sc.scenario_id = "00000000000000c6"
    sc.timestamps_seconds.extend([0.1 * i for i in range(T)])
    sc.current_time_index = 10
    sc.sdc_track_index = 0
    for k, (x, valid) in enumerate(tracks):
        tr = sc.tracks.add()
        tr.id, tr.object_type = 500 + k, 1
        for t in range(T):
            st = tr.states.add()
            if valid[t]:
                st.center_x, st.center_y = float(x[t]), 0.0
                st.length, st.width, st.height = 4.5, 2.0, 1.5
                st.valid = True
    if edit is not None:
        edit(sc)
    return sc.SerializeToString()


def _capacity_tracks():
    t = np.arange(T)
    return [
        (np.zeros(T), np.ones(T, bool)),  # SDC
        (np.full(T, 60.0), t <= 10),  # only in the past, far away (valid now)
        (np.full(T, 8.0), t >= 50),  # appears later, near the SDC
        (np.full(T, 30.0), np.ones(T, bool)),  # always there, mid-distance
    ]


def test_capacity_keeps_the_current_tracks_before_a_late_near_one():
    data = _scenario_bytes(_capacity_tracks())
    msg = "dropped 1 tracks, 0 of them valid at the current step"
    with pytest.warns(io.TruncationWarning, match=msg):
        state = io.load_scenario_bytes(data, DatasetConfig(max_num_objects=3))
    assert state.object_metadata.ids.tolist() == [500, 501, 503]
    # With room for one other track, the current one nearest now wins.
    with pytest.warns(io.TruncationWarning, match="dropped 2 tracks, 1 of them"):
        two = io.load_scenario_bytes(data, DatasetConfig(max_num_objects=2))
    assert two.object_metadata.ids.tolist() == [500, 503]
    full = io.load_scenario_bytes(data)
    assert full.object_metadata.ids[:4].tolist() == [500, 501, 502, 503]


def test_capacity_in_the_tf_example_reader():
    x = np.stack([x for x, _ in _capacity_tracks()])
    valid = np.stack([v for _, v in _capacity_tracks()])
    f = _example_features(x, valid)
    with pytest.warns(io.TruncationWarning, match="dropped 1 tracks, 0 of them"):
        state = _load(f, config=DatasetConfig(max_num_objects=3))
    assert state.object_metadata.ids.tolist() == [100, 101, 103]


def _crowded_tracks(n_now=100, n_other=60):
    """SDC at x = 0; `n_now` tracks valid only around t = 10, 200 m + away;
    `n_other` tracks valid only in the past or the future, 5-10 m away.
    Slots interleave the two kinds so slot order cannot explain a result."""
    t = np.arange(T)
    now = [(np.full(T, 200.0 + k), (t >= 8) & (t <= 12)) for k in range(n_now)]
    other = [
        (np.full(T, 5.0 + 0.05 * k), t < 8 if k % 2 else t > 12) for k in range(n_other)
    ]
    tracks = [(np.zeros(T), np.ones(T, bool))]
    for k in range(max(n_now, n_other)):
        tracks += now[k : k + 1] + other[k : k + 1]
    return tracks


def _current_kept(state):
    return int(np.asarray(state.log_trajectory.valid[:, 10]).sum())


@pytest.mark.parametrize("reader", ["scenario", "example"])
def test_capacity_on_a_crowded_scene_keeps_every_current_track(reader):
    tracks = _crowded_tracks()  # 161 tracks, 101 valid now
    msg = "dropped 33 tracks, 0 of them valid at the current step"
    with pytest.warns(io.TruncationWarning, match=msg):
        if reader == "scenario":
            state = io.load_scenario_bytes(_scenario_bytes(tracks))
        else:
            x = np.stack([x for x, _ in tracks])
            valid = np.stack([v for _, v in tracks])
            state = _load(_example_features(x, valid))
    assert state.log_trajectory.valid.shape[0] == 128
    assert _current_kept(state) == 101
    # The 27 slots left go to the nearest of the past / future tracks.
    log = state.log_trajectory
    seen = np.asarray(log.valid).any(-1) & ~np.asarray(log.valid[:, 10])
    x = np.asarray(log.x).max(-1)[seen]
    np.testing.assert_allclose(np.sort(x), 5.0 + 0.05 * np.arange(27), atol=1e-5)


def test_capacity_with_more_current_tracks_than_slots_keeps_the_nearest_now():
    tracks = _crowded_tracks(n_now=140, n_other=10)
    msg = "dropped 23 tracks, 13 of them valid at the current step"
    with pytest.warns(io.TruncationWarning, match=msg):
        state = io.load_scenario_bytes(_scenario_bytes(tracks))
    x_now = np.asarray(state.log_trajectory.x[:, 10])[1:]
    assert _current_kept(state) == 128
    np.testing.assert_array_equal(np.sort(x_now), 200.0 + np.arange(127))


# ------------------------------------------------------------- 7. value checks


def _set(key, index, value):
    def edit(f):
        a = np.array(f[key]).ravel()
        a[index] = value
        f[key] = a

    return edit


BAD_EXAMPLES = [
    # (edit, field, text in the message)
    (_set("state/current/x", 0, np.nan), "state/current/x", "object 0, step 0"),
    (
        _set("state/future/velocity_y", 80 + 15, np.inf),
        "state/future/velocity_y",
        "object 1, step 15",
    ),
    (_set("state/type", 1, 7.0), "state/type", "object type outside the WOMD enum"),
    (_set("state/type", 1, 1.5), "state/type", "object 1"),
    (_set("roadgraph_samples/type", 3, 99), "roadgraph_samples/type", "sample 3"),
    (
        _set("roadgraph_samples/xyz", 3 * 4 + 1, np.nan),
        "roadgraph_samples/xyz",
        "sample 4, coordinate 1",
    ),
    (
        _set("traffic_light_state/current/state", 0, 12),
        "traffic_light_state/current/state",
        "light state outside the WOMD enum",
    ),
    (
        _set("traffic_light_state/past/x", 3, np.inf),
        "traffic_light_state/past/x",
        "step 3, light 0",
    ),
    (
        _set("state/past/width", 2, 0.0),
        "state/past/width",
        "non-positive size at a valid step",
    ),
    (_set("state/future/length", 0, -1.0), "state/future/length", "object 0, step 0"),
]


@pytest.mark.parametrize("edit, field, text", BAD_EXAMPLES)
def test_bad_example_values_raise_and_name_the_field(edit, field, text):
    f = _late_comer_features()
    edit(f)
    with pytest.raises(io.DataError) as e:
        _load(f, path="bad.tfrecord", record=4)
    msg = str(e.value)
    assert e.value.field == field and e.value.record == 4
    assert msg.startswith("bad.tfrecord: record 4: field") and text in msg, msg


def test_bad_values_in_invalid_slots_are_ignored():
    f = _late_comer_features()
    _set("state/past/x", 10 + 3, np.nan)(f)  # object 1 is invalid in the past
    _set("state/past/length", 10 + 3, -1.0)(f)
    # Slot 2 is padding (tracks_to_predict -1): its type is not checked.
    _set("state/type", 2, 9.0)(f)
    f["state/tracks_to_predict"] = np.array([0, 0, -1])
    state = _load(f)
    np.testing.assert_array_equal(state.log_trajectory.length[1], 4.0)


def _edit_track(i, t, **values):
    def edit(sc):
        for k, v in values.items():
            if k == "object_type":
                sc.tracks[i].object_type = v
            else:
                setattr(sc.tracks[i].states[t], k, v)

    return edit


@pytest.mark.parametrize(
    "edit, field, text",
    [
        (
            _edit_track(0, 12, center_x=float("nan")),
            "tracks.states.center_x",
            "track 0, state 12",
        ),
        (_edit_track(3, 0, heading=float("inf")), "tracks.states.heading", "track 3"),
        (_edit_track(2, 0, object_type=9), "tracks.object_type", "track 2"),
        (
            _edit_track(2, 60, length=-1.0),
            "tracks.states.length",
            "non-positive size at a valid step",
        ),
    ],
)
def test_bad_scenario_values_raise_and_name_the_field(edit, field, text):
    data = _scenario_bytes(_capacity_tracks(), edit)
    with pytest.raises(io.DataError) as e:
        io.load_scenario_bytes(data, path="bad.tfrecord", record=2)
    assert e.value.field == field and text in str(e.value), str(e.value)
    assert str(e.value).startswith("bad.tfrecord: record 2: field")


def test_corrupt_length_without_crc_is_a_data_error(tmp_path):
    path = tmp_path / "c.tfrecord"
    io.write_tfrecord(path, [b"abc", b"defg"])
    raw = bytearray(path.read_bytes())
    raw[0:8] = struct.pack("<Q", 2**62)  # record 0's length
    path.write_bytes(bytes(raw))
    with pytest.raises(io.DataError, match="corrupt length field") as e:
        list(io.read_tfrecord(path, check_crc=False))
    assert e.value.record == 0 and str(path) in str(e.value)
    raw[0:8] = struct.pack("<Q", 2**64 - 1)
    path.write_bytes(bytes(raw))
    with pytest.raises(io.DataError, match=r"record 0: field 'data'"):
        list(io.read_tfrecord(path, check_crc=False))


# ------------------------------------------- 8. Waymax's all-object workload


def test_object_metrics_equal_the_full_metrics():
    # Object 1 drifts across the y = 6 road edge; object 2 runs into the SDC.
    state = straight_road_scene(
        speeds=(10.0, 6.0, 14.0), starts=(0.0, 35.0, -30.0), lanes=(0.0, 3.5, 0.0)
    )
    log = state.log_trajectory
    t = jnp.arange(T) * 0.1
    log = log.replace(y=log.y.at[1].set(3.5 + 0.6 * t), vel_y=log.vel_y.at[1].set(0.6))
    state = state.replace(log_trajectory=log)
    cfg = rollout.RolloutConfig(
        agents="log", object_metrics=True, object_edge_points=1024
    )
    actor = runner.builtin_sdc_actor("stationary")
    out = jax.jit(lambda s: rollout.rollout(s, actor, cfg))(state)
    ob = out.metrics.objects
    assert bool(ob["edges_fit"].all())
    final = out.final_state
    from waymax_lite import metrics

    for j, step in enumerate(np.asarray(out.metrics.timestep)):
        s = final.replace(timestep=jnp.asarray(step, jnp.int32))
        valid = np.asarray(s.sim_trajectory.valid[:, step])
        full = np.asarray(metrics.offroad(s).value > 0)
        # Valid objects as the full metric; placeholder slots report False.
        np.testing.assert_array_equal(ob["offroad"][j], full & valid)
        np.testing.assert_array_equal(ob["overlap"][j], metrics.overlap(s).value > 0)
    assert bool(ob["offroad"][:, 1].any()) and not bool(ob["offroad"][0, 1])
    assert bool(ob["overlap"][:, 0].any())
    # Too small an edge capacity is reported, not hidden.
    assert bool(ob["exact"].all())
    small = rollout.RolloutConfig(
        agents="log", object_metrics=True, object_edge_points=8
    )
    out = jax.jit(lambda s: rollout.rollout(s, actor, small))(state)
    assert not bool(out.metrics.objects["edges_fit"].any())
