"""Tests of waymax_lite.agents: masks, merging, simple actors, expert, IDM."""

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from waymax_lite import agents, datatypes, dynamics, geometry, simulator
from waymax_lite.agents import IDMConfig
from waymax_lite.datatypes import Trajectory, TrajectoryUpdate

NUM_T = 91


def _state(x, y=0.0, yaw=0.0, speed=0.0, valid=True, length=4.0, width=2.0):
    """Reset state from `(A, T)` log arrays (scalars broadcast); SDC = object 0."""
    x = jnp.asarray(x, jnp.float32)
    shape = x.shape
    b = lambda v, dt=jnp.float32: jnp.broadcast_to(jnp.asarray(v, dt), shape)
    yaw, speed = b(yaw), b(speed)
    log = Trajectory(
        x=x,
        y=b(y),
        z=jnp.zeros(shape),
        vel_x=speed * jnp.cos(yaw),
        vel_y=speed * jnp.sin(yaw),
        yaw=yaw,
        valid=b(valid, bool),
        timestamp_micros=jnp.broadcast_to(
            jnp.arange(shape[1], dtype=jnp.int32) * 100_000, shape
        ),
        length=b(length),
        width=b(width),
        height=jnp.full(shape, 1.5),
    )
    a = shape[0]
    meta = datatypes.ObjectMetadata(
        ids=jnp.arange(a, dtype=jnp.int32),
        object_types=jnp.ones(a, jnp.int32),
        is_sdc=jnp.arange(a) == 0,
        is_modeled=jnp.zeros(a, bool),
        is_valid=jnp.ones(a, bool),
        objects_of_interest=jnp.zeros(a, bool),
        is_controlled=jnp.zeros(a, bool),
    )
    state = datatypes.make_simulator_state(
        log,
        meta,
        datatypes.RoadgraphPoints.empty(4),
        datatypes.TrafficLights.empty(2, shape[1]),
    )
    return simulator.reset(state)


def _rollout(state, actors, steps, config=simulator.SimConfig()):
    def body(s, _):
        outs = [a.select_action(None, s, None, None) for a in actors]
        update, ctrl = agents.merge_actor_outputs(outs)
        return simulator.step(s, update, ctrl, config), None

    return jax.jit(lambda s: jax.lax.scan(body, s, None, length=steps)[0])(state)


def _straight(v, num_t=NUM_T, x0=0.0):
    """x of a log moving at `v` m/s along +x with x = x0 at t = 10."""
    return x0 + v * 0.1 * (jnp.arange(num_t, dtype=jnp.float32) - 10)


FAR = 1000.0  # an SDC parked far away from everything
_IDM_SELECT = jax.jit(agents.idm_route_actor(IDMConfig()).select_action)
_IDM_UPDATE = jax.jit(agents.idm_update)


# ---------------------------------------------------------------- masks/merge


def test_masks():
    state = _state(jnp.zeros((3, NUM_T)))
    meta = state.object_metadata.replace(is_valid=jnp.array([True, True, False]))
    state = state.replace(object_metadata=meta)
    np.testing.assert_array_equal(agents.sdc_mask(state), [True, False, False])
    np.testing.assert_array_equal(agents.non_sdc_mask(state), [False, True, True])
    np.testing.assert_array_equal(
        agents.valid_non_sdc_mask(state), [False, True, False]
    )


def _const_update(value, a=4):
    col = jnp.full((a, 1), value, jnp.float32)
    return TrajectoryUpdate(col, col, col, col, col, jnp.ones((a, 1), bool))


def test_merge_later_actors_win():
    outs = [
        agents.ActorOutput(_const_update(1.0), jnp.array([True, True, False, False])),
        agents.ActorOutput(_const_update(2.0), jnp.array([False, True, True, False])),
        agents.ActorOutput(_const_update(3.0), jnp.array([False, False, True, False])),
    ]
    update, ctrl = agents.merge_actor_outputs(outs)
    np.testing.assert_array_equal(update.x[:, 0], [1.0, 2.0, 3.0, 1.0])
    np.testing.assert_array_equal(update.vel_y[:, 0], [1.0, 2.0, 3.0, 1.0])
    np.testing.assert_array_equal(ctrl, [True, True, True, False])
    update1, ctrl1 = agents.merge_actor_outputs(outs[:1])
    np.testing.assert_array_equal(update1.x, outs[0].update.x)
    with pytest.raises(ValueError):
        agents.merge_actor_outputs([])


# ------------------------------------------------------------- simple actors


def test_log_playback_reproduces_log():
    x = jnp.stack([_straight(5.0), _straight(-3.0, x0=20.0)])
    valid = jnp.ones((2, NUM_T), bool).at[1, 50:].set(False)
    state = _state(x, speed=jnp.array([[5.0], [3.0]]), valid=valid)
    actor = agents.log_playback_actor(lambda s: jnp.ones(2, bool))
    final = _rollout(state, [actor], 80)
    np.testing.assert_array_equal(final.sim_trajectory.valid, valid)
    np.testing.assert_array_equal(final.sim_trajectory.x, final.log_trajectory.x)


def test_stationary_stays_put():
    state = _state(jnp.stack([_straight(10.0), _straight(4.0, x0=30.0)]), speed=10.0)
    final = _rollout(state, [agents.stationary_actor(agents.sdc_mask)], 20)
    sim = final.sim_trajectory
    np.testing.assert_array_equal(sim.x[0, 10:31], 0.0)
    np.testing.assert_array_equal(sim.vel_x[0, 11:31], 0.0)
    np.testing.assert_array_equal(sim.yaw[0, 10:31], 0.0)
    assert bool(sim.valid[0, :31].all())
    # The other object follows the log.
    np.testing.assert_array_equal(sim.x[1, :31], final.log_trajectory.x[1, :31])


def test_constant_velocity_actor():
    state = _state(jnp.stack([_straight(10.0)]), yaw=0.3, speed=10.0)
    out = agents.constant_velocity_actor(agents.sdc_mask).select_action(
        None, state, None, None
    )
    np.testing.assert_allclose(out.update.x[0, 0], math.cos(0.3), rtol=1e-6)
    np.testing.assert_allclose(out.update.y[0, 0], math.sin(0.3), rtol=1e-6)
    np.testing.assert_allclose(out.update.vel_x[0, 0], 10 * math.cos(0.3), rtol=1e-6)
    np.testing.assert_array_equal(out.is_controlled, [True])


def _bicycle_log(num_objects=3, seed=0):
    rng = np.random.default_rng(seed)
    dt = 0.1
    x, y, yaw, v = (np.zeros((num_objects, NUM_T)) for _ in range(4))
    x[:, 0] = rng.uniform(-50, 50, num_objects) * 10
    yaw[:, 0] = rng.uniform(-3, 3, num_objects)
    v[:, 0] = rng.uniform(6, 10, num_objects)
    for t in range(NUM_T - 1):
        a = 1.5 * np.sin(0.5 * t * dt + np.arange(num_objects))
        k = 0.04 * np.cos(0.3 * t * dt + np.arange(num_objects))
        x[:, t + 1] = x[:, t] + v[:, t] * np.cos(yaw[:, t]) * dt
        x[:, t + 1] += 0.5 * a * np.cos(yaw[:, t]) * dt**2
        y[:, t + 1] = y[:, t] + v[:, t] * np.sin(yaw[:, t]) * dt
        y[:, t + 1] += 0.5 * a * np.sin(yaw[:, t]) * dt**2
        yaw[:, t + 1] = yaw[:, t] + k * (v[:, t] * dt + 0.5 * a * dt**2)
        v[:, t + 1] = v[:, t] + a * dt
    yaw = (yaw + np.pi) % (2 * np.pi) - np.pi
    return x, y, yaw, v


def test_expert_actor_reproduces_synthetic_log():
    x, y, yaw, v = _bicycle_log()
    state = _state(x, y, yaw, v)
    actor = agents.expert_actor(
        dynamics.InvertibleBicycleModel(), lambda s: jnp.ones(3, bool)
    )
    final = _rollout(state, [actor], 80)
    sim, log = final.sim_trajectory, final.log_trajectory
    assert bool(sim.valid.all())
    err = jnp.hypot(sim.x - log.x, sim.y - log.y)
    assert float(err.max()) < 5e-3, float(err.max())
    np.testing.assert_allclose(jnp.sin(sim.yaw - log.yaw), 0.0, atol=1e-4)


def test_expert_actor_follows_real_sdc_log(womd_example_path):
    from waymax_lite import io

    state = jax.tree.map(jnp.asarray, next(iter(io.load_womd(womd_example_path))))
    state = simulator.reset(state)
    actor = agents.expert_actor(dynamics.InvertibleBicycleModel(), agents.sdc_mask)
    final = _rollout(state, [actor], 80)
    sdc = int(state.object_metadata.sdc_index)
    sim, log = final.sim_trajectory, final.log_trajectory
    assert bool(sim.valid[sdc].all())
    err = jnp.hypot(sim.x[sdc] - log.x[sdc], sim.y[sdc] - log.y[sdc])
    # Velocity integration drift of the Logged Oracle SDC; measured 0.48 m max
    # over 80 steps on scene a3bb37c25ce56418.
    assert float(err.max()) < 1.0, float(err.max())


# ----------------------------------------------------------------------- IDM


@pytest.mark.parametrize("speed", [0.0, 10.0, 25.0])
def test_idm_free_road(speed):
    x = jnp.stack([jnp.full(NUM_T, FAR), _straight(speed if speed else 10.0)])
    state = _state(x, speed=jnp.array([[0.0], [speed]]))
    cfg = IDMConfig()
    out = _IDM_SELECT(None, state, None, None)
    acc = 2.0 * (1 - (speed / 30.0) ** 4)
    v1 = speed + 0.1 * acc
    np.testing.assert_allclose(out.update.vel_x[1, 0], v1, rtol=1e-5)
    np.testing.assert_allclose(out.update.vel_y[1, 0], 0.0, atol=1e-6)
    np.testing.assert_allclose(out.update.x[1, 0], 0.05 * (v1 + speed), rtol=1e-5)
    np.testing.assert_array_equal(out.is_controlled, [False, True])
    assert bool(out.update.valid[1, 0])
    a = agents.idm_acceleration(np.float32(speed), 0.0, 0.0, False, cfg)
    np.testing.assert_allclose(a, acc, rtol=1e-6)


def _current(xs, ys=None, yaws=None, speeds=None, valid=None, length=4.0, width=2.0):
    n = len(xs)
    col = lambda v, d=0.0: jnp.asarray(
        np.broadcast_to(np.asarray(d if v is None else v, np.float32), (n,))
    )[:, None]
    yaw, speed = col(yaws), col(speeds)
    return Trajectory(
        x=col(xs),
        y=col(ys),
        z=jnp.zeros((n, 1)),
        vel_x=speed * jnp.cos(yaw),
        vel_y=speed * jnp.sin(yaw),
        yaw=yaw,
        valid=jnp.ones((n, 1), bool) if valid is None else jnp.asarray(valid)[:, None],
        timestamp_micros=jnp.zeros((n, 1), jnp.int32),
        length=col(length),
        width=col(width),
        height=jnp.ones((n, 1)),
    )


def test_idm_lead_distance_velocity_and_acceleration():
    # Agent 0 at x=0 heading +x. Leads 1 (3 m/s) and 2 (1 m/s) side by side at
    # x=10: probe centre d overlaps iff |10 - d| < 4 -> first probe d = 7.
    # Object 3 overlaps only the later probes (x=14) and is slower still.
    cur = _current(
        [0.0, 10.0, 10.0, 14.0], [0.0, -0.6, 0.6, 0.0], speeds=[10.0, 3.0, 1.0, 0.0]
    )
    find = jax.jit(agents.find_leads)
    dist, vel, has, overflow = find(cur)
    np.testing.assert_allclose(dist[0], 7.0)
    np.testing.assert_allclose(vel[0], 1.0)
    assert bool(has[0]) and not bool(overflow.any())
    # Objects 1 and 2 overlap each other: lead at distance 0 for both.
    np.testing.assert_allclose(dist[1:3], 0.0)
    assert bool(has[1]) and bool(has[2])
    v, s0, hw, a, b = 10.0, 2.0, 2.0, 2.0, 4.0
    s_star = s0 + max(0.0, v * hw + v * (v - 1.0) / (2 * math.sqrt(a * b)))
    expect = a * (1 - (v / 30.0) ** 4 - (s_star / 7.0) ** 2)
    got = agents.idm_acceleration(jnp.asarray(v), dist[0], vel[0], has[0])
    np.testing.assert_allclose(got, expect, rtol=1e-5)
    assert expect < -4.0 * 5  # no lower clamp
    # Overlapping lead -> gap 0.1 m.
    zero = agents.idm_acceleration(jnp.asarray(1.0), 0.0, 0.0, True)
    s_star = 2.0 + 1.0 * 2.0 + 1.0 / (2 * math.sqrt(8.0))
    np.testing.assert_allclose(
        zero, 2.0 * (1 - (1 / 30) ** 4 - (s_star / 0.1) ** 2), rtol=1e-5
    )
    # An invalid object is never a lead.
    cur_inv = cur.replace(valid=jnp.array([[True], [False], [False], [False]]))
    _, _, has_inv, _ = find(cur_inv)
    assert not bool(has_inv[0])


def test_idm_stops_behind_stopped_lead():
    x = jnp.stack([jnp.full(NUM_T, FAR), _straight(8.0), jnp.full(NUM_T, 35.0)])
    state = _state(x, speed=jnp.array([[0.0], [8.0], [0.0]]))
    final = _rollout(state, [agents.idm_route_actor(IDMConfig())], 80)
    sim = final.sim_trajectory
    assert bool(sim.valid[1:].all())
    speed = jnp.hypot(sim.vel_x[1, -1], sim.vel_y[1, -1])
    assert float(speed) < 0.05
    gaps = sim.x[2, 10:] - sim.x[1, 10:] - 4.0  # bumper gap (lengths 4)
    assert float(gaps.min()) > 0.0  # never touched
    assert 0.9 < float(gaps[-1]) <= 2.5, float(gaps[-1])  # ~ s0 (1 m probe grid)
    np.testing.assert_allclose(sim.x[2, 10:], 35.0)  # lead stays parked


def test_idm_waymax_rounding_of_lead_speed_and_distance():
    # Agent 0 far from the origin, heading 0.7 rad; object 1 about 4.3 m ahead
    # (the first colliding probe point is 1 m + ... ahead), moving at
    # (-1.9287109, -4.1589355) m/s, where sqrt(vx^2 + vy^2) and hypot differ
    # in float32.
    yaw = np.float32(0.7)
    x0, y0 = np.float32(400.3), np.float32(-300.7)
    x = jnp.stack([jnp.full(NUM_T, x0), jnp.full(NUM_T, x0 + 4.3 * np.cos(0.7))])
    y = jnp.stack([jnp.full(NUM_T, y0), jnp.full(NUM_T, y0 + 4.3 * np.sin(0.7))])
    state = _state(x, y=y, yaw=yaw)
    cur = state.current_sim_trajectory
    vx, vy = np.float32(-1.9287109), np.float32(-4.1589355)
    cur = cur.replace(vel_x=cur.vel_x.at[1].set(vx), vel_y=cur.vel_y.at[1].set(vy))
    sqrt_speed = np.sqrt(vx * vx + vy * vy)
    assert sqrt_speed != np.hypot(vx, vy)  # the case is a real one
    exact = agents.find_leads(cur, IDMConfig())
    wm = agents.find_leads(cur, IDMConfig(waymax_rounding=True))
    assert bool(exact[2][0]) and bool(wm[2][0])
    s = float(exact[0][0])
    assert s in (1.0, 2.0, 3.0)  # exact probe offset
    # Waymax: the norm back to the probe point placed at x + cos(yaw) s.
    c, sn = np.asarray(jnp.cos(yaw)), np.asarray(jnp.sin(yaw))
    dx = x0 - (c * np.float32(s) + x0)
    dy = y0 - (sn * np.float32(s) + y0)
    want = np.sqrt(dx * dx + dy * dy)
    assert want != np.float32(s)
    assert float(wm[0][0]) == float(want)
    assert float(wm[1][0]) == float(sqrt_speed)
    assert float(exact[1][0]) == float(np.asarray(jnp.hypot(vx, vy)))


@pytest.mark.parametrize("invalidate", [True, False])
def test_idm_log_end(invalidate):
    valid = jnp.ones((3, NUM_T), bool).at[1, 31:].set(False)
    x = jnp.stack([jnp.full(NUM_T, FAR), _straight(10.0), jnp.full(NUM_T, -40.0)])
    state = _state(x, speed=jnp.array([[0.0], [10.0], [0.0]]), valid=valid)
    cfg = IDMConfig(invalidate_on_end=invalidate)
    final = _rollout(state, [agents.idm_route_actor(cfg)], 40)
    sim = final.sim_trajectory
    assert bool(sim.valid[2, :51].all())
    if invalidate:
        # A parked object is at its log end all the time: it stays put.
        np.testing.assert_allclose(sim.x[2, 10:51], -40.0)
        # Moving past its last log point (x = 20 at t = 30) removes the agent.
        gone = np.flatnonzero(~np.asarray(sim.valid[1, :51]))
        assert gone.size and 25 <= gone[0] <= 31, gone
        assert not bool(sim.valid[1, gone[0] : 51].any())
        assert float(sim.x[1, gone[0] - 1]) <= 20.0 + 1e-4
    else:
        assert bool(sim.valid[1, :51].all())
        # Past its log end (x = 20 at t = 30) Waymax freezes the velocity but
        # still advances the point by IDM's step, (v + v') / 2 dt with the
        # free-road v' = v + a (1 - (v / v0)^4) dt, projected along the last
        # log heading: constant speed, straight, steps a bit longer than v dt.
        speed = np.hypot(np.asarray(sim.vel_x[1]), np.asarray(sim.vel_y[1]))
        np.testing.assert_allclose(speed[36:51], speed[35], rtol=1e-5)
        v = speed[35]
        assert v > 10.0  # IDM accelerated it while it had a log
        step = np.diff(np.asarray(sim.x[1, 36:51]))
        acc = cfg.max_accel * (1 - (v / cfg.desired_vel) ** cfg.delta)
        np.testing.assert_allclose(step, v * 0.1 + 0.5 * acc * 0.01, rtol=1e-4)
        assert float(sim.x[1, 50]) > 40.0
        # A parked object at its log end: velocity 0, and it creeps by IDM's
        # free-road step from rest, 2 / 2 * 0.1 * 0.1 = 1 cm per step.
        np.testing.assert_allclose(np.diff(sim.x[2, 10:51]), 0.01, atol=1e-5)
        np.testing.assert_allclose(sim.vel_x[2, 10:51], 0.0)
        np.testing.assert_allclose(sim.y[1, 10:51], 0.0, atol=1e-5)


def _random_scene(n, extent, seed):
    rng = np.random.default_rng(seed)
    xs = rng.uniform(0, extent, n)
    ys = rng.uniform(0, extent, n)
    yaws = rng.uniform(-np.pi, np.pi, n)
    speeds = rng.uniform(0, 15, n)
    length = rng.uniform(0.5, 12.0, n)
    width = rng.uniform(0.5, 3.0, n)
    valid = rng.uniform(size=n) < 0.9
    return _current(xs, ys, yaws, speeds, valid, length, width)


@jax.jit
def _probe_hits(box, offsets):
    yaw = box[:, 4]
    px = box[:, None, 0] + offsets[None] * jnp.cos(yaw)[:, None]
    py = box[:, None, 1] + offsets[None] * jnp.sin(yaw)[:, None]
    rest = jnp.broadcast_to(box[:, None, 2:], px.shape + (3,))
    probes = jnp.concatenate([px[..., None], py[..., None], rest], -1)  # (A, P, 5)
    return geometry.has_overlap(probes[:, :, None, :], box[None, None, :, :])


def _brute_force_leads(cur, cfg):
    """Reference: geometry.has_overlap of every probe box with every box."""
    box = cur.box5[:, 0]  # (A, 5)
    offsets = np.arange(cfg.lookahead_points + 1) * (
        cfg.lookahead_distance / cfg.lookahead_points
    )
    hit = _probe_hits(box, jnp.asarray(offsets, jnp.float32))
    valid = cur.valid[:, 0]
    n = box.shape[0]
    ok = valid[:, None] & valid[None, :] & ~np.eye(n, dtype=bool)
    hit = np.asarray(hit & ok[:, None, :])
    speed = np.asarray(jnp.hypot(cur.vel_x[:, 0], cur.vel_y[:, 0]))
    dist, vel, has = np.zeros(n), np.zeros(n), hit.any((1, 2))
    for i in np.flatnonzero(has):
        k = np.flatnonzero(hit[i].any(-1))[0]
        dist[i] = offsets[k]
        vel[i] = speed[hit[i, k]].min()
    return dist, vel, has


@pytest.mark.parametrize("n,extent,seed", [(128, 150.0, 0), (64, 60.0, 1)])
def test_culled_leads_equal_brute_force(n, extent, seed):
    cur = _random_scene(n, extent, seed)
    find = jax.jit(agents.find_leads, static_argnums=1)
    ref = _brute_force_leads(cur, IDMConfig())
    full = find(cur, IDMConfig(max_lead_candidates=None))
    culled = find(cur, IDMConfig(max_lead_candidates=16))
    assert ref[2].sum() >= 10  # the scene has plenty of leads
    for a, b in zip(ref, full[:3], strict=True):
        np.testing.assert_allclose(np.asarray(b), a, rtol=1e-6)
    ok = ~np.asarray(culled[3])  # exact where <= K objects are within reach
    assert ok.sum() > n // 4
    for a, b in zip(ref, culled[:3], strict=True):
        np.testing.assert_allclose(np.asarray(b)[ok], a[ok], rtol=1e-6)
    if seed == 0:
        assert ok.all()
    else:
        assert not ok.all()  # the dense scene does overflow K = 16
        big = find(cur, IDMConfig(max_lead_candidates=n - 1))
        assert not bool(big[3].any())
        for a, b in zip(ref, big[:3], strict=True):
            np.testing.assert_allclose(np.asarray(b), a, rtol=1e-6)


@pytest.mark.parametrize("batch", [(2, 1)])
def test_idm_batched_matches_unbatched(batch):
    x = jnp.stack([jnp.full(NUM_T, FAR), _straight(8.0), jnp.full(NUM_T, 12.0)])
    state = _state(x, speed=jnp.array([[0.0], [8.0], [0.0]]))
    ref = _IDM_UPDATE(state)
    bstate = jax.tree.map(lambda v: jnp.broadcast_to(v, batch + v.shape), state)
    out = _IDM_UPDATE(bstate)
    for a, b in zip(jax.tree.leaves(ref), jax.tree.leaves(out), strict=True):
        assert b.shape == batch + a.shape
        np.testing.assert_allclose(b, jnp.broadcast_to(a, b.shape), rtol=1e-6)
    # Invalid rows are filled with -1.
    inv = state.replace(
        sim_trajectory=state.sim_trajectory.replace(
            valid=state.sim_trajectory.valid.at[2].set(False)
        )
    )
    up = _IDM_UPDATE(inv)
    assert not bool(up.valid[2, 0])
    np.testing.assert_array_equal(up.x[2, 0], -1.0)


def test_idm_config_defaults():
    cfg = IDMConfig()
    expect = dict(
        desired_vel=30.0,
        min_spacing=2.0,
        safe_time_headway=2.0,
        max_accel=2.0,
        max_decel=4.0,
        delta=4.0,
        lookahead_points=10,
        lookahead_distance=10.0,
        invalidate_on_end=True,
        end_tolerance=0.05,
        off_log_tolerance=5.0,
        dt=0.1,
    )
    got = {k: getattr(cfg, k) for k in expect}
    assert got == expect
    assert dataclasses.is_dataclass(cfg) and hash(cfg) == hash(IDMConfig())
