"""nuPlan closed-loop score: hand-built episodes with known answers for every term."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from waymax_lite import datatypes, nuplan

T = datatypes.NUM_TIMESTEPS
DT = datatypes.DT
TIME = np.arange(T) * DT
VEHICLE, PED, OTHER = 1, 2, 4


def _track(x, y, yaw=None, length=4.5, width=2.0, valid=None):
    """One object's (T,) arrays; velocity from finite differences of x, y."""
    x = np.broadcast_to(np.asarray(x, np.float64), (T,)).astype(np.float32)
    y = np.broadcast_to(np.asarray(y, np.float64), (T,)).astype(np.float32)
    vx = np.gradient(x, DT).astype(np.float32)
    vy = np.gradient(y, DT).astype(np.float32)
    if yaw is None:
        yaw = np.zeros(T, np.float32)
    yaw = np.broadcast_to(np.asarray(yaw, np.float32), (T,))
    valid = np.ones(T, bool) if valid is None else np.asarray(valid, bool)
    return dict(
        x=x, y=y, vx=vx, vy=vy, yaw=yaw, length=length, width=width, valid=valid
    )


def _scene(tracks, types=None, lanes=((0.0, 1.0), (3.5, 1.0)), edges=(-2.0, 6.0)):
    """Objects on a straight road along x; object 0 is the SDC.

    Lanes: centre lines at the given y with direction +1 (+x) or -1 (-x), surface
    street type; road edges at `edges` (drivable between them).
    """
    n = len(tracks)
    cols = {
        k: np.stack([t[k] for t in tracks])
        for k in ("x", "y", "vx", "vy", "yaw", "valid")
    }
    size = lambda key: np.stack([np.full(T, t[key], np.float32) for t in tracks])  # noqa: E731
    traj = datatypes.Trajectory(
        x=jnp.asarray(cols["x"]),
        y=jnp.asarray(cols["y"]),
        z=jnp.zeros((n, T)),
        vel_x=jnp.asarray(cols["vx"]),
        vel_y=jnp.asarray(cols["vy"]),
        yaw=jnp.asarray(cols["yaw"]),
        valid=jnp.asarray(cols["valid"]),
        timestamp_micros=jnp.asarray(
            np.broadcast_to(np.arange(T) * 100_000, (n, T)), jnp.int32
        ),
        length=jnp.asarray(size("length")),
        width=jnp.asarray(size("width")),
        height=jnp.full((n, T), 1.5),
    )
    types = [VEHICLE] * n if types is None else list(types)
    meta = datatypes.ObjectMetadata(
        ids=jnp.arange(n, dtype=jnp.int32),
        object_types=jnp.asarray(types, jnp.int32),
        is_sdc=jnp.arange(n) == 0,
        is_modeled=jnp.zeros(n, bool),
        is_valid=jnp.ones(n, bool),
        objects_of_interest=jnp.zeros(n, bool),
        is_controlled=jnp.zeros(n, bool),
    )
    xs = np.arange(-100.0, 400.0, 1.0, dtype=np.float32)
    m = len(xs)
    # (y, direction, type, id) of every polyline: lane centres, then the edges.
    lines = [(ly, sign, 2, 10 + j) for j, (ly, sign) in enumerate(lanes)]
    sides = zip(edges, (1, -1), strict=True)
    lines += [(ey, sign, 15, 1 + j) for j, (ey, sign) in enumerate(sides)]
    px, py, dx, ty, ids = [], [], [], [], []
    for ly, sign, kind, pid in lines:
        px.append(xs if sign > 0 else xs[::-1])
        py.append(np.full(m, ly, np.float32))
        d = np.full(m, sign, np.float32)
        d[-1] = 0.0
        dx.append(d)
        ty.append(np.full(m, kind))
        ids.append(np.full(m, pid))
    cat = lambda v, dt=np.float32: jnp.asarray(np.concatenate(v).astype(dt))  # noqa: E731
    r = sum(len(p) for p in px)
    rg = datatypes.RoadgraphPoints(
        x=cat(px),
        y=cat(py),
        z=jnp.zeros(r),
        dir_x=cat(dx),
        dir_y=jnp.zeros(r),
        dir_z=jnp.zeros(r),
        types=cat(ty, np.int32),
        ids=cat(ids, np.int32),
        valid=jnp.ones(r, bool),
    )
    state = datatypes.make_simulator_state(
        traj, meta, rg, datatypes.TrafficLights.empty(1), scenario_id="nuplan"
    )
    # A finished episode that replayed the log.
    return state.replace(sim_trajectory=state.log_trajectory, timestep=jnp.int32(90))


# Jitted (one program per scene shape): op by op the scorer costs seconds a call.
_episode_scores = jax.jit(
    nuplan.episode_scores, static_argnames=("first_step", "num_steps", "config")
)


def _score(state, **kw):
    return {k: float(v) for k, v in _episode_scores(state, **kw).items()}


FAR = _track(x=300.0, y=3.5)  # a parked car far away: never involved


def test_clean_drive_scores_one():
    sdc = _track(x=10.0 * TIME, y=0.0)
    s = _score(_scene([sdc, FAR]))
    for key in nuplan.EPISODE_KEYS:
        assert s[key] == pytest.approx(1.0), key
    assert s["min_ttc_s"] == np.inf
    # Corners at y = -1, edge samples at y = -2, 1 m apart along x.
    assert s["max_offroad_m"] == pytest.approx(-1.0, abs=0.05)


def test_rear_end_by_another_car_is_not_at_fault():
    # The other car closes from behind at 15 m/s and runs into the SDC's rear.
    sdc = _track(x=10.0 * TIME, y=0.0)
    follower = _track(x=-20.0 + 15.0 * TIME, y=0.0)
    s = _score(_scene([sdc, follower]))
    assert s[nuplan.NAC] == 1.0
    assert s[nuplan.CLS_KEY] == pytest.approx(1.0)


def test_front_into_stopped_car_is_at_fault():
    sdc = _track(x=10.0 * TIME, y=0.0)
    parked = _track(x=60.0, y=0.0)
    s = _score(_scene([sdc, parked]))
    assert s[nuplan.NAC] == 0.0
    assert s[nuplan.CLS_KEY] == 0.0


def test_front_into_moving_car_is_at_fault_and_static_object_halves():
    sdc = _track(x=10.0 * TIME, y=0.0)
    slow = _track(x=30.0 + 5.0 * TIME, y=0.0)
    assert _score(_scene([sdc, slow]))[nuplan.NAC] == 0.0
    cone = _track(x=60.0, y=0.0, length=0.5, width=0.5)
    s = _score(_scene([sdc, cone], types=[VEHICLE, OTHER]))
    assert s[nuplan.NAC] == 0.5
    s2 = _score(
        _scene(
            [sdc, cone, _track(x=75.0, y=0.0, length=0.5, width=0.5)],
            types=[VEHICLE, OTHER, OTHER],
        )
    )
    assert s2[nuplan.NAC] == 0.0  # two static objects: 1 - 2 x 0.5


def test_pedestrian_hit_is_at_fault():
    sdc = _track(x=10.0 * TIME, y=0.0)
    ped = _track(x=60.0, y=0.0, length=0.5, width=0.5)
    assert _score(_scene([sdc, ped], types=[VEHICLE, PED]))[nuplan.NAC] == 0.0


def test_stopped_sdc_hit_is_not_at_fault():
    # The SDC waits (its expert too, so progress is not penalised); a car
    # coming from the side runs into it.
    sdc = _track(x=50.0, y=0.0)
    crosser = _track(x=50.0, y=np.maximum(-30.0 + 5.0 * TIME, -2.5), yaw=np.pi / 2)
    s = _score(_scene([sdc, crosser]))
    assert s[nuplan.NAC] == 1.0
    assert s[nuplan.EP] == 1.0  # the expert moved < 2 m
    assert s[nuplan.TTC] == 1.0  # skipped while the SDC is stopped


def _side_swipe(sdc_y: float):
    # Both drive +x at 10 m/s; the other car, in the left lane, drifts right
    # into the SDC's side; it is 3 m long and level with the SDC's middle, so
    # neither bumper touches it (a lateral contact).
    sdc = _track(x=10.0 * TIME, y=sdc_y)
    drift = np.clip(3.5 - 0.6 * np.maximum(TIME - 2.0, 0.0), sdc_y + 1.9, 3.5)
    other = _track(x=10.0 * TIME, y=drift, length=3.0)
    return _scene([sdc, other])


def test_side_swipe_at_fault_only_while_straddling():
    centred = _score(_side_swipe(0.0))
    straddling = _score(_side_swipe(1.2))  # left corners nearer the left lane
    assert centred[nuplan.NAC] == 1.0
    assert straddling[nuplan.NAC] == 0.0


def test_collision_kind_values():
    ego = jnp.array([0.0, 0.0, 4.0, 2.0, 0.0])
    ahead = jnp.array([2.5, 0.0, 4.0, 2.0, 0.0])
    behind = jnp.array([-2.5, 0.0, 4.0, 2.0, 0.0])
    side = jnp.array([0.0, 1.5, 2.0, 2.0, 0.0])
    kinds = [
        int(nuplan.collision_kind(ego, 5.0, b, 5.0)) for b in (ahead, behind, side)
    ]
    assert kinds == [nuplan.FRONT, nuplan.REAR, nuplan.LATERAL]
    assert int(nuplan.collision_kind(ego, 0.0, ahead, 5.0)) == nuplan.STOPPED_EGO
    assert int(nuplan.collision_kind(ego, 5.0, side, 0.0)) == nuplan.STOPPED_TRACK


@pytest.mark.parametrize(("sdc_y", "expected"), [(-1.2, 1.0), (-1.5, 0.0)])
def test_drivable_area_tolerance(sdc_y, expected):
    # Corners at sdc_y - 1: 0.2 m (within 0.3 m) or 0.5 m beyond the edge at -2.
    s = _score(_scene([_track(x=10.0 * TIME, y=sdc_y), FAR]))
    assert s[nuplan.DAC] == expected
    assert s["max_offroad_m"] == pytest.approx(-(sdc_y - 1.0) - 2.0, abs=0.05)


def _against(scene_track, expert_track, lanes=((0.0, 1.0), (3.5, 1.0))):
    """A scene whose expert (log) drives `expert_track` and whose simulated SDC
    drives `scene_track` (the expert's path counts as a lane its way)."""
    state = _scene([expert_track, FAR], lanes=lanes)
    sim = _scene([scene_track, FAR], lanes=lanes).log_trajectory
    return state.replace(sim_trajectory=sim)


EXPERT = _track(x=50.0 + 10.0 * TIME, y=0.0)


@pytest.mark.parametrize(("speed", "expected"), [(10.0, 0.0), (3.0, 0.5), (1.5, 1.0)])
def test_wrong_way(speed, expected):
    # Against the +x lane: speed x 1 s is driven against it in every window.
    sdc = _track(x=200.0 - speed * TIME, y=0.0, yaw=np.pi)
    s = _score(_against(sdc, EXPERT))
    assert s["wrong_way_m"] == pytest.approx(speed * 1.0, rel=1e-3)
    assert s[nuplan.DDC] == expected


def test_driving_direction_on_a_two_way_road():
    two_way = ((0.0, 1.0), (3.5, -1.0))  # +x lane at y = 0, -x lane at y = 3.5
    back = 200.0 - 10.0 * TIME
    own = _score(_against(_track(x=back, y=3.5, yaw=np.pi), EXPERT, two_way))
    assert own[nuplan.DDC] == 1.0 and own["wrong_way_m"] == pytest.approx(0.0)
    wrong = _score(_against(_track(x=back, y=0.0, yaw=np.pi), EXPERT, two_way))
    assert wrong[nuplan.DDC] == 0.0
    # Overlapping lanes (a junction): one going the SDC's way is enough.
    overlap = ((0.0, 1.0), (0.5, -1.0))
    junction = _score(_against(_track(x=back, y=0.2, yaw=np.pi), EXPERT, overlap))
    assert junction[nuplan.DDC] == 1.0


def test_expert_path_counts_as_a_lane():
    # The expert crosses where the map has only an oncoming lane (a junction
    # connector missing from the map): following it is not wrong-way driving.
    oncoming = ((0.0, -1.0),)
    expert = _track(x=10.0 * TIME, y=0.0)
    assert _score(_against(expert, expert, oncoming))[nuplan.DDC] == 1.0
    far_expert = _track(x=10.0 * TIME, y=30.0)
    assert _score(_against(expert, far_expert, oncoming))[nuplan.DDC] == 0.0


def test_ego_progress_and_making_progress():
    expert = 10.0 * TIME
    half = _scene([_track(x=expert, y=0.0), FAR])
    # Sim = the expert at half speed; the log (expert) unchanged.
    slow = half.sim_trajectory.replace(
        x=half.sim_trajectory.x.at[0].set(jnp.asarray(5.0 * TIME, jnp.float32))
    )
    s = _score(half.replace(sim_trajectory=slow))
    assert s[nuplan.EP] == pytest.approx(0.5, abs=1e-3)
    assert s[nuplan.MP] == 1.0
    assert s[nuplan.CLS_KEY] == pytest.approx((5 * 0.5 + 5 + 4 + 2) / 16, abs=1e-3)
    crawl = half.sim_trajectory.replace(
        x=half.sim_trajectory.x.at[0].set(jnp.asarray(1.0 * TIME, jnp.float32))
    )
    s = _score(half.replace(sim_trajectory=crawl))
    assert s[nuplan.EP] == pytest.approx(0.1, abs=1e-3)
    assert s[nuplan.MP] == 0.0 and s[nuplan.CLS_KEY] == 0.0


@pytest.mark.parametrize(("start_gap", "expected"), [(19.5, 0.0), (22.0, 1.0)])
def test_ttc_closing_on_a_slower_car(start_gap, expected):
    # SDC 10 m/s, the car ahead 8 m/s: the bumper gap closes by 2 m/s to 1.5 m
    # or 4 m at t = 9 s; TTC = gap / 2 m/s there: 0.75 s or 2 s.
    sdc = _track(x=10.0 * TIME, y=0.0)
    lead = _track(x=4.5 + start_gap + 8.0 * TIME, y=0.0)
    s = _score(_scene([sdc, lead]))
    assert s[nuplan.TTC] == expected
    assert s[nuplan.NAC] == 1.0


def test_min_ttc_kernel():
    ego = jnp.array([0.0, 0.0, 4.0, 2.0, 0.0])
    boxes = jnp.array([[9.0, 0.0, 4.0, 2.0, 0.0], [-9.0, 0.0, 4.0, 2.0, 0.0]])
    vel = jnp.zeros((2, 2))
    # 5 m bumper gap at 10 m/s: touching at 0.5 s, overlapping from 0.6 s.
    ttc = nuplan.min_ttc(
        ego, jnp.array([10.0, 0.0]), boxes, vel, jnp.array([1, 1], bool)
    )
    assert float(ttc) == pytest.approx(0.6, abs=1e-5)
    # Only the car behind (and it is not ahead): never.
    ttc = nuplan.min_ttc(
        ego, jnp.array([-10.0, 0.0]), boxes, vel, jnp.array([False, True])
    )
    assert float(ttc) == np.inf


@pytest.mark.parametrize(("speed", "expected"), [(20.0, 1.0), (25.0, 0.0)])
def test_speed_limit(speed, expected):
    s = _score(_scene([_track(x=speed * TIME, y=0.0), FAR]))
    over = max(speed - 20.1, 0.0)
    assert s["overspeed_mps"] == pytest.approx(over, abs=1e-3)
    assert s[nuplan.SLC] == pytest.approx(max(0.0, 1 - over / 2.23), abs=1e-3)
    assert s[nuplan.SLC] == expected


def test_speed_limit_partial():
    s = _score(_scene([_track(x=21.215 * TIME, y=0.0), FAR]))
    assert s[nuplan.SLC] == pytest.approx(0.5, abs=2e-3)


def test_comfort():
    smooth = _score(_scene([_track(x=10.0 * TIME, y=0.0), FAR]))
    assert smooth[nuplan.COMFORT] == 1.0
    # Braking at 6 m/s^2 from 25 m/s between t = 3 s and 7 s: beyond -4.05.
    t = np.clip(TIME - 3.0, 0.0, 4.0)
    x = 25.0 * np.minimum(TIME, 3.0) + 25.0 * t - 3.0 * t**2
    hard = _score(_scene([_track(x=x, y=0.0), FAR]))
    assert hard[nuplan.COMFORT] == 0.0
    # Turning at 1.2 rad/s (beyond 0.95) at 5 m/s.
    yaw = 1.2 * TIME
    r = 5.0 / 1.2
    turn = _score(
        _scene([_track(x=r * np.sin(yaw), y=r - r * np.cos(yaw), yaw=yaw), FAR])
    )
    assert turn[nuplan.COMFORT] == 0.0


def test_savgol_is_exact_on_quadratics():
    n = 40
    t = np.arange(n) * 0.1
    sig = 3.0 * t**2 - 2.0 * t + 1.0
    d1 = nuplan.savgol_matrix(n, 15, 2, 1, 0.1) @ sig
    d2 = nuplan.savgol_matrix(n, 15, 2, 2, 0.1) @ sig
    np.testing.assert_allclose(d1, 6.0 * t - 2.0, atol=1e-3)
    np.testing.assert_allclose(d2, 6.0, atol=1e-3)


def test_combine_formula():
    terms = {k: jnp.float32(1.0) for k in nuplan.TERM_KEYS}
    terms[nuplan.EP] = jnp.float32(0.5)
    terms[nuplan.SLC] = jnp.float32(0.25)
    terms[nuplan.DDC] = jnp.float32(0.5)
    want = 0.5 * (5 * 0.5 + 5 * 1 + 4 * 0.25 + 2 * 1) / 16
    assert float(nuplan.combine(terms)) == pytest.approx(want)


def test_aggregate_is_mean_of_scenario_scores():
    per = {nuplan.CLS_KEY: np.array([1.0, 0.0, 0.5]), nuplan.EP: np.array([1, 1, 0.5])}
    agg = nuplan.aggregate(per)
    assert agg[nuplan.CLS_KEY] == pytest.approx(50.0)
    assert agg[nuplan.EP] == pytest.approx(250 / 3)


@pytest.mark.parametrize("batch", [(), (3,), (2, 2)])
def test_jit_vmap_parity(batch):
    scenes = [
        _scene([_track(x=v * TIME, y=0.0), _track(x=30.0 + 5.0 * TIME, y=0.0)])
        for v in (4.0, 6.0, 10.0, 12.0)
    ]
    ref = [nuplan.episode_scores(s) for s in scenes]
    n = int(np.prod(batch)) if batch else 1
    stacked = datatypes.stack_states(scenes[:n])
    stacked = jax.tree.map(lambda a: a.reshape(batch + a.shape[1:]), stacked)
    fn = nuplan.episode_scores
    for _ in batch:
        fn = jax.vmap(fn)
    out = jax.jit(fn)(stacked)
    for i in range(n):
        idx = np.unravel_index(i, batch) if batch else ()
        for k, v in ref[i].items():
            np.testing.assert_allclose(np.asarray(out[k])[idx], v, rtol=1e-5, err_msg=k)


def test_real_womd_log_scores(womd_example_path, womd_scenario_path):
    # The logged SDC of real scenes: every term in [0, 1], CLS = the formula.
    from waymax_lite import io

    for path in (womd_example_path, womd_scenario_path):
        state = next(io.load_womd(path))
        state = state.replace(sim_trajectory=state.log_trajectory)
        s = jax.jit(nuplan.episode_scores)(state)
        for k in nuplan.TERM_KEYS:
            assert 0.0 <= float(s[k]) <= 1.0, k
        assert float(s[nuplan.CLS_KEY]) == pytest.approx(
            float(nuplan.combine({k: s[k] for k in nuplan.TERM_KEYS}))
        )
        assert float(s[nuplan.EP]) == pytest.approx(1.0)  # the log is the expert
        assert float(s[nuplan.DAC]) == 1.0
