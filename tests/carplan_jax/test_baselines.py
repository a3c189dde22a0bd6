import jax
import jax.numpy as jnp
import numpy as np
import pytest

from carplan_jax.evaluation import baselines
from waymax_lite import datatypes, rollout


def _scene(lead_x=None, lead_speed=0.0, num_objects=4):
    """SDC at x=0 going 10 m/s along a straight 1 m spaced route on y=0."""
    t = np.arange(91) * 0.1
    traj = datatypes.Trajectory.zeros((num_objects, 91))
    x = np.full((num_objects, 91), -1.0, np.float32)
    vx = np.full((num_objects, 91), -1.0, np.float32)
    valid = np.zeros((num_objects, 91), bool)
    x[0], vx[0], valid[0] = 10.0 * t, 10.0, True
    if lead_x is not None:
        x[1], vx[1], valid[1] = lead_x + lead_speed * t, lead_speed, True
    f = lambda a: jnp.asarray(a, jnp.float32)
    size = np.where(valid, 1.0, -1.0)
    traj = traj.replace(
        x=f(x),
        y=f(np.where(valid, 0.0, -1.0)),
        vel_x=f(vx),
        vel_y=f(np.where(valid, 0.0, -1.0)),
        yaw=f(np.where(valid, 0.0, -1.0)),
        z=f(np.where(valid, 0.0, -1.0)),
        valid=jnp.asarray(valid),
        length=f(4.5 * size),
        width=f(2.0 * size),
        height=f(1.5 * size),
    )
    meta = datatypes.ObjectMetadata(
        ids=jnp.arange(num_objects, dtype=jnp.int32),
        object_types=jnp.ones(num_objects, jnp.int32),
        is_sdc=jnp.arange(num_objects) == 0,
        is_modeled=jnp.zeros(num_objects, bool),
        is_valid=jnp.asarray(valid.any(-1)),
        objects_of_interest=jnp.zeros(num_objects, bool),
        is_controlled=jnp.zeros(num_objects, bool),
    )
    state = datatypes.make_simulator_state(
        traj, meta, datatypes.RoadgraphPoints.empty(4), datatypes.TrafficLights.empty(2)
    )
    q = 300
    lines = datatypes.Paths.empty(2, q).replace(
        x=jnp.arange(q, dtype=jnp.float32)[None].repeat(2, 0) - 5.0,
        y=jnp.zeros((2, q)),
        valid=jnp.zeros((2, q), bool).at[0].set(True),
        arc_length=jnp.arange(q, dtype=jnp.float32)[None].repeat(2, 0),
        on_route=jnp.array([[True], [False]]),
    )
    return state, lines


def test_free_road_accelerates_toward_desired_speed():
    state, lines = _scene()
    plan = jax.jit(baselines.idm_route_plan)(state, lines)
    assert bool(plan.valid)
    speed = np.diff(np.asarray(plan.xy[:, 0])) / 0.1
    assert speed[-1] > 10.0 and speed[-1] <= 13.0 + 1e-3
    np.testing.assert_allclose(np.asarray(plan.xy[:, 1]), 0.0, atol=1e-5)


def test_stops_behind_stopped_lead():
    state, lines = _scene(lead_x=60.0)
    plan = baselines.idm_route_plan(state, lines)
    final_x = float(plan.xy[-1, 0])
    # SDC at x=10 (t=10), stopped lead at 60: stops within a few metres of its tail.
    assert 60.0 - 4.5 - 6.0 < final_x < 60.0 - 4.5
    assert float(plan.xy[-1, 0] - plan.xy[-2, 0]) < 0.05  # standing still


def test_no_route_gives_invalid_plan():
    state, lines = _scene()
    lines = lines.replace(valid=jnp.zeros_like(lines.valid))
    assert not bool(baselines.idm_route_plan(state, lines).valid)


@pytest.mark.parametrize("lead", [None, 60.0])
def test_actor_in_closed_loop_does_not_collide(lead):
    state, lines = _scene(lead_x=lead)
    actor = baselines.idm_route_actor()
    cfg = rollout.RolloutConfig(agents="log")
    out = jax.jit(lambda s, p: rollout.rollout(s, actor, cfg, p))(state, (None, lines))
    assert not bool(out.metrics.overlap.any())
    final_x = float(out.final_state.sim_trajectory.x[0, 90])
    assert final_x > 90.0 if lead is None else 45.0 < final_x < 55.5
