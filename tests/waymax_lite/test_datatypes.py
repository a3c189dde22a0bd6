import jax
import jax.numpy as jnp
import numpy as np
import pytest

from waymax_lite import datatypes


def _state(num_objects=3):
    traj = datatypes.Trajectory.zeros((num_objects, 91))
    traj = traj.replace(
        x=jnp.broadcast_to(jnp.arange(91.0), (num_objects, 91)),
        valid=jnp.ones((num_objects, 91), bool),
    )
    meta = datatypes.ObjectMetadata(
        ids=jnp.arange(num_objects, dtype=jnp.int32),
        object_types=jnp.ones(num_objects, jnp.int32),
        is_sdc=jnp.arange(num_objects) == 1,
        is_modeled=jnp.zeros(num_objects, bool),
        is_valid=jnp.ones(num_objects, bool),
        objects_of_interest=jnp.zeros(num_objects, bool),
        is_controlled=jnp.zeros(num_objects, bool),
    )
    return datatypes.make_simulator_state(
        traj,
        meta,
        datatypes.RoadgraphPoints.empty(7),
        datatypes.TrafficLights.empty(2),
        scenario_id="abc",
    )


def test_make_state_copies_log_until_current():
    s = _state()
    s.validate()
    assert s.shape == () and int(s.timestep) == 10
    assert bool(s.sim_trajectory.valid[:, :11].all())
    assert not bool(s.sim_trajectory.valid[:, 11:].any())
    np.testing.assert_allclose(s.current_sim_trajectory.x[:, 0], 10.0)
    assert datatypes.decode_scenario_id(s.scenario_id) == "abc"
    assert int(s.object_metadata.sdc_index) == 1


@pytest.mark.parametrize("batch", [(), (2,), (2, 3)])
def test_batched_current_slice(batch):
    s = _state()
    for n in reversed(batch):
        s = datatypes.stack_states([s] * n)
    s = s.replace(timestep=jnp.full(batch, 4, jnp.int32))
    s.validate()
    cur = s.current_log_trajectory
    assert cur.shape == batch + (3, 1)
    np.testing.assert_allclose(cur.x, 4.0)


def test_validate_rejects_bad_shapes():
    s = _state()
    bad = s.replace(log_trajectory=s.log_trajectory.replace(x=jnp.zeros((3, 90))))
    with pytest.raises(ValueError, match="Trajectory.x"):
        bad.validate()
    bad = s.replace(
        object_metadata=s.object_metadata.replace(is_sdc=jnp.zeros(3, jnp.int32))
    )
    with pytest.raises(ValueError, match="is_sdc"):
        bad.validate()


def test_state_is_a_pytree_under_jit():
    s = _state()
    out = jax.jit(lambda st: st.replace(timestep=st.timestep + 1))(s)
    assert int(out.timestep) == 11
    assert s.is_done == False  # noqa: E712
    assert int(s.remaining_timesteps) == 80
