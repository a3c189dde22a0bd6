"""Hybrid post-processing on hand-built roads: the rules veto unsafe candidates."""

from __future__ import annotations

import dataclasses
import pathlib
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

sys.path.insert(0, str(pathlib.Path(__file__).parents[1] / "waymax_lite"))

from _scenes import straight_road_scene  # noqa: E402

from carplan_jax.evaluation import postprocess
from waymax_lite import controller, datatypes, metrics, simulator  # noqa: E402

H = 80
STEP = (np.arange(H) + 1) * datatypes.DT


def _state(**kw):
    # Road band -2 < y < 6; SDC (object 0) at x = 10 m, 10 m/s along +x at t = 10.
    return simulator.reset(straight_road_scene(**kw))


def _route():
    xs = np.arange(-50.0, 300.0, 1.0, dtype=np.float32)
    n = len(xs)
    return datatypes.Paths(
        x=jnp.asarray(xs)[None],
        y=jnp.zeros((1, n)),
        z=jnp.zeros((1, n)),
        ids=jnp.zeros((1, n), jnp.int32),
        valid=jnp.ones((1, n), bool),
        arc_length=jnp.asarray(xs - xs[0])[None],
        on_route=jnp.ones((1, 1), bool),
    )


def _traj(x, y):
    x, y = np.broadcast_to(x, (H,)), np.broadcast_to(y, (H,))
    yaw = np.arctan2(np.gradient(y), np.gradient(x))
    vx, vy = np.gradient(x, datatypes.DT), np.gradient(y, datatypes.DT)
    return np.stack([x, y, yaw, vx, vy], -1).astype(np.float32)


def _pick(state, cands, logits, **cfg):
    # The rule terms of the candidates themselves (no speed proposals) unless asked.
    config = postprocess.PostProcessConfig(**{"speed_factors": (), **cfg})
    edges = metrics.prefilter_road_edges(state)
    _, idx, final, terms = jax.jit(
        lambda c, lg: postprocess.select_plan(c, lg, state, edges, _route(), config)
    )(jnp.asarray(np.stack(cands)), jnp.asarray(logits, jnp.float32))
    return int(idx), np.asarray(final), jax.tree.map(np.asarray, terms)


X0 = 10.0  # the SDC's x at t = 10 (10 m/s from x = 0)
STRAIGHT = _traj(X0 + 10.0 * STEP, 0.0)
VEER = _traj(X0 + 10.0 * STEP, -0.25 * STEP**2)  # leaves the road (y < -2)
T_STOP = np.minimum(STEP, 2.0)
STOP = _traj(X0 + 10.0 * T_STOP - 2.5 * T_STOP**2, 0.0)  # stops in 2 s, 10 m


def test_simulate_plan_tracks_a_straight_plan():
    plan = controller.Plan(
        xy=jnp.asarray(STRAIGHT[:, :2]), yaw=jnp.asarray(STRAIGHT[:, 2]), valid=True
    )
    poses, speeds = postprocess.simulate_plan(
        jnp.array([X0, 0.0, 0.0]), jnp.float32(10.0), plan, 40
    )
    np.testing.assert_allclose(poses[-1], [X0 + 40.0, 0.0, 0.0], atol=0.05)
    np.testing.assert_allclose(speeds, 10.0, atol=0.05)


def test_offroad_candidate_is_vetoed():
    idx, final, terms = _pick(
        _state(speeds=(10.0,), starts=(0.0,), lanes=(0.0,)),
        [VEER, STRAIGHT],
        [5.0, 0.0],
    )
    assert idx == 1
    # top-N order is by logit: VEER first.
    np.testing.assert_array_equal(terms["dac"], [0.0, 1.0])


def test_collision_candidate_is_vetoed():
    # A stopped car 25 m ahead in the SDC's lane: straight on hits it in 4 s,
    # stopping in 10 m does not.
    state = _state(speeds=(10.0, 0.0), starts=(0.0, 35.0), lanes=(0.0, 0.0))
    idx, _, terms = _pick(state, [STRAIGHT, STOP], [5.0, 0.0])
    assert idx == 1
    np.testing.assert_array_equal(terms["nac"], [0.0, 1.0])


def test_progress_breaks_ties_between_safe_candidates():
    # Empty road: stopping is safe but makes less progress than driving on.
    state = _state(speeds=(10.0,), starts=(0.0,), lanes=(0.0,))
    idx, _, terms = _pick(state, [STOP, STRAIGHT], [0.2, 0.0])
    assert idx == 1
    assert terms["progress"][1] == pytest.approx(1.0)
    assert terms["progress"][0] < 0.5
    # A strong enough learned preference wins between safe candidates.
    idx, _, _ = _pick(state, [STOP, STRAIGHT], [10.0, 0.0], learned_weight=10.0)
    assert idx == 0


def test_learned_order_when_all_candidates_fail():
    state = _state(speeds=(10.0,), starts=(0.0,), lanes=(0.0,))
    idx, _, terms = _pick(state, [VEER, VEER], [0.0, 3.0])
    assert idx == 1 and terms["rule"].max() == 0.0


def test_invalid_candidates_never_chosen():
    state = _state(speeds=(10.0,), starts=(0.0,), lanes=(0.0,))
    idx, final, _ = _pick(state, [STRAIGHT, STRAIGHT, VEER], [-1e9, -1e9, 0.0], top_n=3)
    assert idx == 2


def test_vmap_matches_single():
    states = [
        _state(speeds=(10.0, 0.0), starts=(0.0, 35.0), lanes=(0.0, 0.0)),
        _state(speeds=(10.0, 0.0), starts=(0.0, 35.0), lanes=(0.0, 3.5)),
    ]
    cands = jnp.asarray(np.stack([STRAIGHT, STOP]))
    logits = jnp.asarray([5.0, 0.0])
    config = postprocess.PostProcessConfig()
    edges = [metrics.prefilter_road_edges(s) for s in states]

    def pick(s, e):
        return postprocess.select_plan(cands, logits, s, e, _route(), config)[1]

    one = jax.jit(pick)  # one compile for both scenes (op by op takes a minute)
    single = [int(one(s, e)) for s, e in zip(states, edges, strict=True)]
    batched = jax.jit(jax.vmap(pick))(
        datatypes.stack_states(states), jax.tree.map(lambda *x: jnp.stack(x), *edges)
    )
    assert single == [1, 0]  # the car in the other lane is no obstacle
    np.testing.assert_array_equal(np.asarray(batched), single)


def test_snap_to_reference_keeps_timing_and_joins_the_line():
    # A line along y = 1 (the SDC 1 m to its right), and a candidate that drifts
    # away from it to y = -3 at 10 m/s.
    q = np.arange(60, dtype=np.float32) * 3.0
    ref_pos = jnp.asarray(np.stack([q, np.ones_like(q)], -1))
    cand = jnp.asarray(_traj(10.0 * STEP, -0.05 * STEP**2))
    snap = np.asarray(
        postprocess.snap_to_reference(cand, ref_pos, jnp.ones(60, bool), 3.0)
    )
    steps = np.linalg.norm(
        np.diff(np.asarray(cand[:, :2]), axis=0, prepend=0.0), axis=-1
    )
    # Arc length along the line = the candidate's travelled distance.
    np.testing.assert_allclose(snap[:, 0], np.cumsum(steps), atol=0.05)
    # Starts at the SDC's offset (y ~ 0 after 0.1 s), on the line after 3 s.
    assert abs(snap[0, 1]) < 0.01
    np.testing.assert_allclose(snap[29:, 1], 1.0, atol=1e-5)
    assert np.all(np.diff(snap[:30, 1]) >= -1e-6)  # monotone blend
    np.testing.assert_allclose(snap[:, 2], 0.0, atol=1e-6)
    # Too short a line: the candidate unchanged.
    short = postprocess.snap_to_reference(cand, ref_pos, jnp.arange(60) < 1, 3.0)
    np.testing.assert_array_equal(np.asarray(short), np.asarray(cand))


def test_snapped_proposal_rescues_an_understeering_candidate():
    # The only learned candidate leaves the road; its proposal on the route
    # line (y = 0) keeps its speed and stays on the road.
    state = _state(speeds=(10.0,), starts=(0.0,), lanes=(0.0,))
    config = postprocess.PostProcessConfig(speed_factors=())
    edges = metrics.prefilter_road_edges(state)
    cands = jnp.asarray(VEER[None])
    proposal = jnp.asarray(STRAIGHT[None])
    plan, idx, final, terms = jax.jit(
        lambda c, p: postprocess.select_plan(
            c, jnp.zeros(1), state, edges, _route(), config, proposals=p
        )
    )(cands, proposal)
    assert int(idx) == 0
    np.testing.assert_array_equal(np.asarray(terms["dac"]), [0.0, 1.0])
    np.testing.assert_allclose(np.asarray(plan), STRAIGHT)


def test_local_road_edges_keep_predecessor_layout():
    state = _state(speeds=(10.0,), starts=(0.0,), lanes=(0.0,))
    edges = metrics.prefilter_road_edges(state, k=64)
    poses = jnp.asarray(np.stack([STRAIGHT[:40, :3]]))
    local = postprocess.local_road_edges(edges, poses, 16)
    assert local.num_points == 32
    assert not np.any(np.asarray(local.valid[0::2]))  # predecessor slots
    # The same signed distances at the candidate's probe poses (every 1 s) as
    # with the whole set.
    q = jnp.asarray(STRAIGHT[9:40:10, :2])
    full, _ = metrics.signed_distance_to_road_edge(q, jnp.zeros(len(q)), edges)
    near, _ = metrics.signed_distance_to_road_edge(q, jnp.zeros(len(q)), local)
    np.testing.assert_allclose(np.asarray(near), np.asarray(full), atol=1e-6)


def test_limit_acceleration_caps_speed_ups_and_keeps_path_and_braking():
    # From 5 m/s, a candidate that speeds up at 4 m/s^2 along a curve y = x^2/200.
    v0 = 5.0
    s = v0 * STEP + 0.5 * 4.0 * STEP**2
    fast = _traj(s, s**2 / 200.0)
    out = np.asarray(postprocess.limit_acceleration(jnp.asarray(fast), v0, 2.4))
    np.testing.assert_allclose(out[0, :2], fast[0, :2])  # the first point stays
    speed = np.linalg.norm(np.diff(out[:, :2], axis=0), axis=-1) / datatypes.DT
    # Segment k speeds up by 2.4 m/s^2 from the current speed (t = k dt).
    np.testing.assert_allclose(speed, v0 + 2.4 * STEP[:-1], atol=2e-3)
    np.testing.assert_allclose(np.hypot(*out[1:, 3:5].T), speed, atol=2e-3)
    # Still on the candidate's path, heading along it.
    np.testing.assert_allclose(out[:, 1], out[:, 0] ** 2 / 200.0, atol=0.03)  # chords
    np.testing.assert_allclose(out[1:, 2], np.arctan(out[1:, 0] / 100.0), atol=0.01)
    # Braking and a stop (from 10 m/s) are kept as planned.
    stop = postprocess.limit_acceleration(jnp.asarray(STOP), 10.0, 2.4)
    np.testing.assert_allclose(np.asarray(stop)[:, :2], STOP[:, :2], atol=1e-3)


def test_consistency_scores_distance_to_the_previous_plan_at_equal_times():
    prev = controller.Plan(
        xy=jnp.asarray(STRAIGHT[:, :2]), yaw=jnp.asarray(STRAIGHT[:, 2]), valid=True
    )
    # One step later the same motion is the previous plan shifted by one point.
    later = np.concatenate([STRAIGHT[1:], STRAIGHT[-1:]], 0)
    side = later + np.array([0.0, 1.0, 0, 0, 0], np.float32)
    got = np.asarray(
        postprocess.consistency(jnp.asarray(np.stack([later, side])), prev, 1, 20, 1.0)
    )
    np.testing.assert_allclose(got, [1.0, np.exp(-1.0)], rtol=1e-5)
    assert (
        got[0]
        > np.asarray(
            postprocess.consistency(jnp.asarray(later[None]), prev, 0, 20, 1.0)
        )[0]
    )  # compared at the wrong time it is further away
    invalid = prev.replace(valid=jnp.asarray(False))
    np.testing.assert_array_equal(
        np.asarray(
            postprocess.consistency(jnp.asarray(later[None]), invalid, 1, 20, 1.0)
        ),
        [0.0],
    )


def test_consistency_breaks_ties_but_never_overrules_safety():
    state = _state(speeds=(10.0,), starts=(0.0,), lanes=(0.0,))
    edges = metrics.prefilter_road_edges(state)
    left = _traj(X0 + 10.0 * STEP, 0.5)  # two safe candidates 1 m apart
    right = _traj(X0 + 10.0 * STEP, -0.5)
    config = postprocess.PostProcessConfig(snap_to_reference=False)

    @jax.jit
    def select(cands, logits, previous):
        plan = controller.Plan(xy=previous[:, :2], yaw=previous[:, 2], valid=True)
        return postprocess.select_plan(
            cands, logits, state, edges, _route(), config, previous=plan, previous_age=0
        )

    def pick(cands, logits, previous):
        out = select(
            jnp.asarray(np.stack(cands)),
            jnp.asarray(logits, jnp.float32),
            jnp.asarray(previous),
        )
        return int(out[1]), jax.tree.map(np.asarray, out[3])

    # The learned score slightly prefers `left`; the previous plan was `right`.
    assert pick([left, right], [0.1, 0.0], right)[0] == 1
    assert pick([left, right], [0.1, 0.0], left)[0] == 0
    # Following the previous plan off the road is vetoed all the same.
    idx, terms = pick([VEER, STRAIGHT], [0.0, 0.0], VEER)
    assert idx == 1 and terms["consistency"][0] == pytest.approx(1.0)


def test_speed_up_ramps_to_the_factor_along_the_same_path():
    # 8 m/s along the curve y = x^2 / 200 from the origin.
    s = 8.0 * STEP
    curve = _traj(s, s**2 / 200.0)
    start = jnp.zeros(3)
    same = np.asarray(postprocess.speed_up(jnp.asarray(curve), start, 1.0))
    np.testing.assert_allclose(same[:, :2], curve[:, :2], atol=1e-4)
    out = np.asarray(postprocess.speed_up(jnp.asarray(curve), start, 1.5, ramp_s=2.0))
    # x runs at 8 m/s on the candidate, so x' / 8 is the warp rate.
    rate = np.diff(out[:, 0], prepend=0.0) / datatypes.DT / 8.0
    # w(dt) = dt (1 + 0.5 dt / (2 R)): it starts at the candidate's own speed.
    assert rate[0] == pytest.approx(1 + 0.5 * 0.1 / 4.0, rel=1e-3)
    np.testing.assert_allclose(rate[9], 1 + 0.5 * 0.95 / 2.0, rtol=1e-3)  # ramping
    np.testing.assert_allclose(rate[20:55], 1.5, rtol=1e-3)  # 1.5 x after it
    # On the candidate's path, heading along it; past its end it stays there.
    np.testing.assert_allclose(out[:, 1], out[:, 0] ** 2 / 200.0, atol=0.02)
    np.testing.assert_allclose(out[:60, 2], np.arctan(out[:60, 0] / 100.0), atol=0.01)
    np.testing.assert_allclose(out[-1, :2], curve[-1, :2], atol=1e-4)
    np.testing.assert_allclose(out[-1, 3:5], 0.0)


def test_speed_proposal_wins_when_safe_and_never_when_it_crashes():
    # A cautious candidate (6 m/s from 10 m/s) on an empty road: its 1.5x
    # speed-up is safe and makes more progress, so it is chosen (and reported
    # as the candidate it came from).
    slow_x = X0 + 10.0 * T_STOP - 1.0 * T_STOP**2 + 6.0 * (STEP - T_STOP)
    slow = _traj(slow_x, 0.0)
    empty = _state(speeds=(10.0,), starts=(0.0,), lanes=(0.0,))
    idx, final, terms = _pick(
        empty, [slow, STOP], [3.0, 0.0], top_n=2, speed_factors=(1.5,)
    )
    assert final.shape == (4,)  # 2 candidates, then their 2 speed-ups
    assert idx == 0 and int(np.argmax(final)) == 2
    assert terms["progress"][2] == pytest.approx(1.0) and terms["progress"][0] < 0.9
    # A stopped car 40 m ahead of the SDC: the speed-up reaches it within 4 s,
    # the cautious candidate stays 7 m behind it.
    blocked = _state(speeds=(10.0, 0.0), starts=(0.0, 50.0), lanes=(0.0, 0.0))
    _, final, terms = _pick(
        blocked, [slow, STOP], [3.0, 0.0], top_n=2, speed_factors=(1.5,)
    )
    assert terms["nac"][2] == 0.0 and terms["nac"][0] == 1.0
    assert int(np.argmax(final)) == 0


def _moving_forecast(x0, speed, y=0.0):
    # Object track along +x from (x0, y) at `speed`, steps t + 1 .. t + H.
    return _traj(x0 + speed * STEP, y)


def test_object_tracks_follow_constant_velocity_and_blend_into_forecasts():
    state = _state(speeds=(10.0, 0.0, 5.0), starts=(0.0, 35.0, 20.0), lanes=(0, 0, 3.5))
    cur = jax.tree.map(lambda a: np.asarray(a[:, 0]), state.current_sim_trajectory)
    boxes, vel = postprocess.object_tracks(state, 40)
    assert boxes.shape == (cur.x.shape[0], 40, 5) and vel.shape == (
        cur.x.shape[0],
        40,
        2,
    )
    tau = STEP[:40]
    np.testing.assert_allclose(boxes[2, :, 0], cur.x[2] + 5.0 * tau, atol=1e-4)
    np.testing.assert_allclose(boxes[2, :, 1], cur.y[2], atol=1e-5)
    np.testing.assert_allclose(
        boxes[2, :, 2:4], np.broadcast_to(cur.box5[2, 2:4], (40, 2))
    )
    # Object 1 (stopped) forecast to drive off at 10 m/s; slot 1 is padding
    # (index -1) and must be ignored whatever it holds.
    fc = np.stack([_moving_forecast(35.0, 10.0), _moving_forecast(X0, 10.0)])
    b2, v2 = postprocess.object_tracks(
        state, 40, (jnp.asarray([1, -1]), jnp.asarray(fc)), blend_s=2.0
    )
    np.testing.assert_allclose(b2[1, 0, 0], 35.0, atol=0.05)  # starts on its CV track
    np.testing.assert_allclose(b2[1, 19:, 0], fc[0, 19:40, 0], atol=1e-4)  # from 2 s on
    assert np.all(np.diff(np.asarray(b2[1, :, 0])) >= 0)
    np.testing.assert_allclose(v2[1, -1], [10.0, 0.0], atol=1e-4)
    for obj in (0, 2):  # untouched: the SDC and the object without a forecast
        np.testing.assert_array_equal(b2[obj], boxes[obj])
        np.testing.assert_array_equal(v2[obj], vel[obj])


def test_forecast_removes_a_phantom_collision_and_catches_a_braking_lead():
    # A car stopped 25 m ahead that the model forecasts to drive off at 10 m/s:
    # under constant velocity straight on hits it (test above); with the
    # forecast it is safe, so the learned favourite is kept.
    state = _state(speeds=(10.0, 0.0), starts=(0.0, 35.0), lanes=(0.0, 0.0))
    config = postprocess.PostProcessConfig(speed_factors=())
    edges = metrics.prefilter_road_edges(state)
    cands = jnp.asarray(np.stack([STRAIGHT, STOP]))
    logits = jnp.asarray([5.0, 0.0])

    def pick(fc, cfg):
        return jax.jit(
            lambda f: postprocess.select_plan(
                cands, logits, state, edges, _route(), cfg, forecast=f
            )
        )(fc)

    drive_off = (jnp.asarray([1]), jnp.asarray(_moving_forecast(35.0, 10.0)[None]))
    _, idx, _, terms = pick(drive_off, config)
    assert int(idx) == 0
    np.testing.assert_array_equal(terms["nac"], [1.0, 1.0])
    # The same forecast is ignored under agent_forecast='constant_velocity'.
    cv = dataclasses.replace(config, agent_forecast="constant_velocity")
    _, idx, _, terms = pick(drive_off, cv)
    assert int(idx) == 1
    np.testing.assert_array_equal(terms["nac"], [0.0, 1.0])
    # A lead car at the SDC's speed 15 m ahead, forecast to brake to a stop in
    # 2 s: constant velocity sees no conflict, the forecast vetoes straight on.
    lead = _state(speeds=(10.0, 10.0), starts=(0.0, 15.0), lanes=(0.0, 0.0))
    brake = (
        jnp.asarray([1]),
        jnp.asarray(_traj(25.0 + 10.0 * T_STOP - 2.5 * T_STOP**2, 0.0)[None]),
    )
    edges = metrics.prefilter_road_edges(lead)
    run = jax.jit(
        lambda f, s: postprocess.select_plan(
            cands, logits, s, edges, _route(), config, forecast=f
        )
    )
    assert float(run(brake, lead)[3]["nac"][0]) == 0.0
    assert (
        float(
            jax.jit(
                lambda s: postprocess.select_plan(
                    cands, logits, s, edges, _route(), config
                )
            )(lead)[3]["nac"][0]
        )
        == 1.0
    )


def test_unknown_agent_forecast_is_rejected():
    with pytest.raises(ValueError, match="agent_forecast"):
        postprocess.PostProcessConfig(agent_forecast="oracle")


def test_speed_progress_cap_never_outruns_the_learned_candidates():
    # The cautious candidate of the test above, alone with a stop: its 1.5x
    # speed-up goes furthest, but with the cap its progress is clipped at the
    # cautious candidate's own, and the tie goes to the learned candidate.
    slow_x = X0 + 10.0 * T_STOP - 1.0 * T_STOP**2 + 6.0 * (STEP - T_STOP)
    slow = _traj(slow_x, 0.0)
    empty = _state(speeds=(10.0,), starts=(0.0,), lanes=(0.0,))
    kw = dict(top_n=2, speed_factors=(1.5,), speed_progress_cap=True)
    idx, final, terms = _pick(empty, [slow, STOP], [3.0, 0.0], **kw)
    assert idx == 0 and int(np.argmax(final)) == 0
    np.testing.assert_allclose(terms["progress"][[0, 2]], 1.0)
    # A faster learned candidate (straight on at 10 m/s, low learned score)
    # sets the reference: the cautious candidate's speed-up may now catch up
    # with it, and wins over its own slow version.
    idx, final, terms = _pick(empty, [slow, STRAIGHT], [3.0, 0.0], **kw)
    assert terms["progress"][0] < 0.95 and terms["progress"][2] > terms["progress"][0]
    assert idx == 0 and int(np.argmax(final)) == 2


def test_collision_margin_grows_with_look_ahead_and_vetoes_a_close_pass():
    # An oncoming car (8 m/s along -x) one lane over at y = 2.3: the boxes (2 m
    # wide) pass 0.3 m apart about 3 s ahead. The plain check calls straight on
    # safe; a margin of 0.15 m per second of look-ahead (0.45 m at 3 s) does
    # not, a constant 0.2 m margin still does, and stopping is safe under both.
    state = _state(speeds=(10.0, -8.0), starts=(0.0, 64.0), lanes=(0.0, 2.3))
    idx, _, terms = _pick(state, [STRAIGHT, STOP], [5.0, 0.0])
    assert idx == 0
    np.testing.assert_array_equal(terms["nac"], [1.0, 1.0])
    _, _, terms = _pick(state, [STRAIGHT, STOP], [5.0, 0.0], collision_margin_m=0.2)
    np.testing.assert_array_equal(terms["nac"], [1.0, 1.0])
    idx, _, terms = _pick(
        state, [STRAIGHT, STOP], [5.0, 0.0], collision_margin_per_s=0.15
    )
    assert idx == 1
    np.testing.assert_array_equal(terms["nac"], [0.0, 1.0])
    # The same pass 0.4 m wider (y = 2.7) is safe under that margin.
    wide = _state(speeds=(10.0, -8.0), starts=(0.0, 64.0), lanes=(0.0, 2.7))
    idx, _, terms = _pick(
        wide, [STRAIGHT, STOP], [5.0, 0.0], collision_margin_per_s=0.15
    )
    assert idx == 0 and terms["nac"][0] == 1.0


def test_stop_proposal_rescues_when_every_candidate_collides():
    # A car stopped 25 m ahead and only candidates that drive into it: without
    # proposals the rules reject both and the learned order decides; a factor-0
    # speed proposal (the top candidate's path, braked to a stop over the 2 s
    # ramp: 10 m from 10 m/s) is safe and wins.
    state = _state(speeds=(10.0, 0.0), starts=(0.0, 35.0), lanes=(0.0, 0.0))
    slower = _traj(X0 + 8.0 * STEP, 0.0)
    idx, final, terms = _pick(state, [STRAIGHT, slower], [5.0, 0.0])
    assert idx == 0 and terms["rule"].max() == 0.0
    idx, final, terms = _pick(
        state, [STRAIGHT, slower], [5.0, 0.0], speed_factors=(0.0,)
    )
    assert final.shape == (4,) and int(np.argmax(final)) == 2 and idx == 0
    np.testing.assert_array_equal(terms["nac"], [0.0, 0.0, 1.0, 1.0])


def test_agent_time_margin_vetoes_a_crossing_cleared_by_a_fraction_of_a_second():
    # A car forecast to cross the SDC's lane at x = 40 (8 m/s along +y) clears
    # it 0.18 s before straight on arrives (the SDC's front reaches x = 39 at
    # 2.68 s, the car's rear leaves y = 1 at 2.50 s). The plain check passes
    # straight on; +-0.2 of the look-ahead time of the car's travel (+-4.5 m at
    # 2.8 s) does not, and stopping short stays safe.
    state = _state(speeds=(10.0, 0.0), starts=(0.0, 40.0), lanes=(0.0, -16.75))
    cross = _traj(np.full(H, 40.0), -16.75 + 8.0 * STEP)
    forecast = (jnp.asarray([1]), jnp.asarray(cross[None]))
    edges = metrics.prefilter_road_edges(state)
    cands = jnp.asarray(np.stack([STRAIGHT, STOP]))

    def pick(margin):
        config = postprocess.PostProcessConfig(
            speed_factors=(), forecast_blend_s=1e-6, agent_time_margin=margin
        )
        _, idx, _, terms = jax.jit(
            lambda c, f: postprocess.select_plan(
                c, jnp.asarray([5.0, 0.0]), state, edges, _route(), config, forecast=f
            )
        )(cands, forecast)
        return int(idx), np.asarray(terms["nac"])

    idx, nac = pick(0.0)
    assert idx == 0
    np.testing.assert_array_equal(nac, [1.0, 1.0])
    idx, nac = pick(0.2)
    assert idx == 1
    np.testing.assert_array_equal(nac, [0.0, 1.0])


def test_fallback_brake_stops_along_the_top_candidate_when_nothing_is_safe():
    # Both candidates drive into a car stopped 25 m ahead. Without the fallback
    # the learned favourite is driven; with it (and both contacts within its
    # horizon), the favourite's path braked at 4 m/s^2 (a stop 12.5 m on).
    state = _state(speeds=(10.0, 0.0), starts=(0.0, 35.0), lanes=(0.0, 0.0))
    edges = metrics.prefilter_road_edges(state)
    cands = jnp.asarray(np.stack([STRAIGHT, _traj(X0 + 8.0 * STEP, 0.0)]))

    def plan(**cfg):
        config = postprocess.PostProcessConfig(speed_factors=(), **cfg)
        out = jax.jit(
            lambda c: postprocess.select_plan(
                c, jnp.asarray([5.0, 0.0]), state, edges, _route(), config
            )
        )(cands)
        return np.asarray(out[0]), int(out[1]), np.asarray(out[3]["contact_s"])

    driven, idx, contact_s = plan(fallback_brake=None)
    assert idx == 0
    np.testing.assert_allclose(driven, STRAIGHT)
    # First contacts: 2.05 s and 2.56 s ahead, on the 0.2 s check grid.
    assert 2.0 <= contact_s[0] <= 2.4 and 2.4 <= contact_s[1] <= 2.8
    # The slower candidate's contact is beyond the default 2 s: no fallback.
    driven, _, _ = plan(fallback_brake=4.0)
    np.testing.assert_allclose(driven, STRAIGHT)
    braked, idx, _ = plan(fallback_brake=4.0, fallback_within_s=3.0)
    assert idx == 0
    speed = np.hypot(braked[:, 3], braked[:, 4])
    np.testing.assert_allclose(speed[:20], 10.0 - 4.0 * STEP[:20], atol=0.05)
    np.testing.assert_allclose(speed[30:], 0.0, atol=1e-5)
    np.testing.assert_allclose(braked[-1, :2], [X0 + 12.5, 0.0], atol=0.05)
    # A safe candidate, when there is one, is chosen as before.
    free = _state(speeds=(10.0,), starts=(0.0,), lanes=(0.0,))
    config = postprocess.PostProcessConfig(
        speed_factors=(), fallback_brake=4.0, fallback_within_s=3.0
    )
    free_edges = metrics.prefilter_road_edges(free)
    out = jax.jit(
        lambda c: postprocess.select_plan(
            c, jnp.asarray([5.0, 0.0]), free, free_edges, _route(), config
        )
    )(cands)
    np.testing.assert_allclose(np.asarray(out[0]), STRAIGHT)


def test_vru_margin_keeps_clear_of_a_pedestrian_at_the_kerb():
    # A pedestrian standing 1.5 m beside the SDC's path (box edges) at x = 40,
    # passed about 2.6-3.4 s ahead: the plain check calls straight on safe; the
    # reach of a walker starting at 1 m/s^2 (3 m, capped, by then) does not,
    # and the same object typed as a vehicle is not grown.
    state = _state(speeds=(10.0, 0.0), starts=(0.0, 40.0), lanes=(0.0, -3.5))
    meta = state.object_metadata
    walker = dataclasses.replace(
        state,
        object_metadata=dataclasses.replace(
            meta,
            object_types=meta.object_types.at[1].set(
                int(datatypes.ObjectType.PEDESTRIAN)
            ),
        ),
    )
    _, _, terms = _pick(walker, [STRAIGHT, STOP], [5.0, 0.0])
    np.testing.assert_array_equal(terms["nac"], [1.0, 1.0])
    idx, _, terms = _pick(walker, [STRAIGHT, STOP], [5.0, 0.0], vru_accel=1.0)
    assert idx == 1
    np.testing.assert_array_equal(terms["nac"], [0.0, 1.0])
    _, _, terms = _pick(state, [STRAIGHT, STOP], [5.0, 0.0], vru_accel=1.0)
    np.testing.assert_array_equal(terms["nac"], [1.0, 1.0])
