import jax
import jax.numpy as jnp
import numpy as np
import pytest
from _scenes import straight_road_scene

from waymax_lite import controller, datatypes, dynamics, rollout

H = 80
DT = datatypes.DT


def _arc_plan(x0, y0, yaw0, speed, curvature, accel=0.0, horizon=H):
    """Exact bicycle-feasible plan: constant speed change and curvature."""
    t = np.arange(1, horizon + 1) * DT
    s = speed * t + 0.5 * accel * t**2
    yaw = yaw0 + curvature * s
    if abs(curvature) < 1e-9:
        x = x0 + s * np.cos(yaw0)
        y = y0 + s * np.sin(yaw0)
    else:
        x = x0 + (np.sin(yaw) - np.sin(yaw0)) / curvature
        y = y0 - (np.cos(yaw) - np.cos(yaw0)) / curvature
    return controller.Plan(
        xy=jnp.asarray(np.stack([x, y], -1), jnp.float32),
        yaw=jnp.asarray(yaw, jnp.float32),
        valid=jnp.asarray(True),
    )


def _track_open_plan(plan, pose, speed, steps=60):
    """Follow one fixed plan (offset advancing) with the bicycle model."""
    model = dynamics.InvertibleBicycleModel()

    def body(carry, k):
        x, y, yaw, v = carry
        a, kappa = controller.track(jnp.stack([x, y, yaw]), v, plan, k)
        traj = datatypes.Trajectory.zeros((1, 1)).replace(
            x=x.reshape(1, 1),
            y=y.reshape(1, 1),
            yaw=yaw.reshape(1, 1),
            vel_x=(v * jnp.cos(yaw)).reshape(1, 1),
            vel_y=(v * jnp.sin(yaw)).reshape(1, 1),
            valid=jnp.ones((1, 1), bool),
        )
        act = datatypes.Action(
            data=jnp.stack([a, kappa]).reshape(1, 2), valid=jnp.ones((1, 1), bool)
        )
        up = model.compute_update(act, traj)
        nv = jnp.hypot(up.vel_x[0, 0], up.vel_y[0, 0])
        new = (up.x[0, 0], up.y[0, 0], up.yaw[0, 0], nv)
        return new, jnp.stack([new[0], new[1]])

    init = (
        jnp.float32(pose[0]),
        jnp.float32(pose[1]),
        jnp.float32(pose[2]),
        jnp.float32(speed),
    )
    _, xy = jax.lax.scan(body, init, jnp.arange(steps))
    return xy


@pytest.mark.parametrize(
    "speed, curvature, accel",
    [
        (10.0, 0.0, 0.0),
        (8.0, 0.02, 0.0),
        (12.0, -0.05, 0.0),
        (5.0, 0.0, 1.5),
        (10.0, 0.01, -1.0),
    ],
)
def test_tracks_feasible_plan_closely(speed, curvature, accel):
    plan = _arc_plan(0.0, 0.0, 0.3, speed, curvature, accel)
    xy = jax.jit(_track_open_plan, static_argnums=3)(plan, (0.0, 0.0, 0.3), speed, 60)
    err = np.linalg.norm(np.asarray(xy) - np.asarray(plan.xy[:60]), axis=-1)
    # Worst case (12 m/s, kappa 0.05: 7.2 m/s^2 lateral) measured 0.36 m.
    assert err.max() < 0.4, err.max()


def test_recovers_from_lateral_offset():
    plan = _arc_plan(0.0, 0.0, 0.0, 10.0, 0.0)
    xy = np.asarray(_track_open_plan(plan, (0.0, 1.0, 0.0), 10.0, 60))
    assert abs(xy[-1, 1]) < 0.2  # converged onto the line y = 0
    assert np.all(np.abs(xy[:, 1]) < 1.3)  # without overshooting far


def test_invalid_plan_brakes_and_limits_hold():
    plan = _arc_plan(0.0, 0.0, 0.0, 10.0, 0.0).replace(valid=jnp.asarray(False))
    a, k = controller.track(jnp.zeros(3), jnp.float32(10.0), plan)
    assert float(a) == -6.0 and float(k) == 0.0
    far = _arc_plan(0.0, 0.0, 0.0, 40.0, 0.5)
    a, k = controller.track(jnp.zeros(3), jnp.float32(0.0), far)
    assert abs(float(a)) <= 6.0 and abs(float(k)) <= 0.3 + 1e-6


def test_planning_actor_in_rollout_follows_the_log_plan():
    """A planner that returns the SDC's logged future is tracked closely."""
    state = straight_road_scene(sdc_decel=2.0)

    def plan_fn(params, st, rng):
        t = st.timestep
        sdc = st.object_metadata.sdc_index
        idx = jnp.clip(t + 1 + jnp.arange(H), 0, 90)
        log = st.log_trajectory
        xy = jnp.stack([log.x[sdc][idx], log.y[sdc][idx]], -1)
        return controller.Plan(
            xy=xy, yaw=log.yaw[sdc][idx], valid=jnp.asarray(True)
        ), None

    for every in (1, 5):
        actor = controller.planning_actor(plan_fn, H, replan_every=every)
        cfg = rollout.RolloutConfig(agents="log")
        out = jax.jit(lambda s, a=actor, c=cfg: rollout.rollout(s, a, c))(state)
        sim, log = out.final_state.sim_trajectory, state.log_trajectory
        err = np.abs(np.asarray(sim.x[0, 10:]) - np.asarray(log.x[0, 10:]))
        assert err.max() < 0.5, (every, err.max())
        assert not bool(out.metrics.overlap.any())


def test_replan_every_validation():
    with pytest.raises(ValueError, match="replan_every"):
        controller.planning_actor(lambda p, s, r: None, H, replan_every=0)


@pytest.mark.parametrize("every", [1, 3])
def test_planning_actor_passes_the_previous_plan(every):
    """With pass_previous the plan function sees the plan it made last and its age."""
    state = straight_road_scene()

    def plan_fn(params, st, rng, previous):
        # Encode the time of this plan in its first point; report what came in.
        xy = jnp.zeros((H, 2)).at[0, 0].set(st.timestep.astype(jnp.float32))
        plan = controller.Plan(xy=xy, yaw=jnp.zeros(H), valid=jnp.asarray(True))
        seen = {
            "valid": previous.plan.valid,
            "made_at": previous.plan.xy[0, 0],
            "age": previous.age,
        }
        return plan, seen

    init = {"valid": jnp.asarray(False), "made_at": jnp.float32(0), "age": jnp.int32(0)}
    actor = controller.planning_actor(
        plan_fn, H, replan_every=every, extra_init=init, pass_previous=True
    )
    cfg = rollout.RolloutConfig(agents="log", record_actor_state=True, num_steps=9)
    out = jax.jit(lambda s: rollout.rollout(s, actor, cfg))(state)
    seen = jax.tree.map(np.asarray, out.actor_states.extra)
    replans = np.arange(0, 9, every)
    assert not seen["valid"][0] and seen["valid"][replans[1:]].all()
    # Each replan received the plan made `every` steps earlier, aged `every`.
    np.testing.assert_array_equal(seen["made_at"][replans[1:]], 10 + replans[:-1])
    np.testing.assert_array_equal(seen["age"][replans[1:]], every)
