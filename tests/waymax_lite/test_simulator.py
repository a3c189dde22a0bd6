"""Tests of waymax_lite.simulator: reset, the common update path, validity rules."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from waymax_lite import datatypes, simulator
from waymax_lite.datatypes import Trajectory, TrajectoryUpdate
from waymax_lite.simulator import SimConfig


def _state(log_valid, num_t=91):
    """State whose log has x = 100 * obj + t, z = t, given `log_valid (A, T)`."""
    log_valid = jnp.asarray(log_valid, bool)
    a = log_valid.shape[0]
    t = jnp.arange(num_t, dtype=jnp.float32)
    obj = jnp.arange(a, dtype=jnp.float32)[:, None]
    shape = (a, num_t)
    log = Trajectory(
        x=100.0 * obj + t,
        y=jnp.broadcast_to(obj, shape) * 1.0,
        z=jnp.broadcast_to(t, shape),
        vel_x=jnp.full(shape, 10.0),
        vel_y=jnp.zeros(shape),
        yaw=jnp.broadcast_to(0.01 * t, shape),
        valid=log_valid,
        timestamp_micros=jnp.broadcast_to(
            jnp.arange(num_t, dtype=jnp.int32) * 100_000, shape
        ),
        length=jnp.full(shape, 4.0) + obj,
        width=jnp.full(shape, 2.0),
        height=jnp.full(shape, 1.5),
    )
    meta = datatypes.ObjectMetadata(
        ids=jnp.arange(a, dtype=jnp.int32),
        object_types=jnp.ones(a, jnp.int32),
        is_sdc=jnp.arange(a) == 0,
        is_modeled=jnp.zeros(a, bool),
        is_valid=jnp.ones(a, bool),
        objects_of_interest=jnp.zeros(a, bool),
        is_controlled=jnp.zeros(a, bool),
    )
    return datatypes.make_simulator_state(
        log,
        meta,
        datatypes.RoadgraphPoints.empty(4),
        datatypes.TrafficLights.empty(2, num_t),
    )


def _update(a, x=-7.0, valid=True):
    col = lambda v: jnp.full((a, 1), v, jnp.float32)
    return TrajectoryUpdate(
        x=col(x),
        y=col(3.0),
        yaw=col(0.5),
        vel_x=col(1.0),
        vel_y=col(2.0),
        valid=jnp.broadcast_to(jnp.asarray(valid), (a, 1)),
    )


def _tile(tree, batch):
    return jax.tree.map(lambda v: jnp.broadcast_to(v, batch + v.shape), tree)


@pytest.mark.parametrize("batch", [(), (2, 3)])
def test_reset_copies_warmup_and_sentinels(batch):
    state = _tile(_state(jnp.ones((3, 91), bool)), batch)
    # Pollute the sim to check reset ignores it.
    state = state.replace(
        sim_trajectory=state.sim_trajectory.replace(
            x=jnp.full_like(state.sim_trajectory.x, 5.0),
            valid=jnp.ones_like(state.sim_trajectory.valid),
        ),
        timestep=jnp.zeros(batch, jnp.int32),
    )
    out = simulator.reset(state)
    assert out.timestep.shape == batch
    np.testing.assert_array_equal(out.timestep, 10)
    sim, log = out.sim_trajectory, out.log_trajectory
    np.testing.assert_array_equal(sim.x[..., :11], log.x[..., :11])
    np.testing.assert_array_equal(sim.length[..., :11], log.length[..., :11])
    assert bool(sim.valid[..., :11].all()) and not bool(sim.valid[..., 11:].any())
    np.testing.assert_array_equal(sim.x[..., 11:], -1.0)
    np.testing.assert_array_equal(sim.timestamp_micros[..., 11:], -1)


def test_step_non_controlled_follow_log_and_fields_copied():
    state = simulator.reset(_state(jnp.ones((3, 91), bool)))
    ctrl = jnp.array([True, False, False])
    out = simulator.step(state, _update(3), ctrl)
    assert int(out.timestep) == 11
    sim, log = out.sim_trajectory, out.log_trajectory
    # Controlled row 0 takes the update.
    np.testing.assert_allclose(
        [sim.x[0, 11], sim.y[0, 11], sim.yaw[0, 11], sim.vel_x[0, 11]],
        [-7.0, 3.0, 0.5, 1.0],
    )
    # Others: the log at t = 11 for the 5 pose fields.
    for f in ("x", "y", "yaw", "vel_x", "vel_y"):
        np.testing.assert_array_equal(getattr(sim, f)[1:, 11], getattr(log, f)[1:, 11])
    # z and sizes copied from the current sim step (z frozen at t = 10).
    np.testing.assert_array_equal(sim.z[:, 11], 10.0)
    np.testing.assert_array_equal(sim.length[:, 11], log.length[:, 10])
    np.testing.assert_array_equal(sim.timestamp_micros[:, 11], 1_100_000)
    assert bool(sim.valid[:, 11].all())
    # Later steps untouched; earlier steps unchanged.
    assert not bool(sim.valid[:, 12:].any())
    np.testing.assert_array_equal(sim.x[:, :11], state.sim_trajectory.x[:, :11])
    out2 = simulator.step(out, _update(3, x=-8.0), ctrl)
    np.testing.assert_allclose(out2.sim_trajectory.x[0, 11:13], [-7.0, -8.0])
    np.testing.assert_array_equal(out2.sim_trajectory.z[:, 12], 10.0)


# Objects (columns: valid at t = 10, valid in log at t = 11, controlled, update valid):
CASES = [
    # 0: controlled & valid now, log ends -> stays valid.
    (True, False, True, True),
    # 1: controlled & valid now, invalid update -> removed only with the LD flag.
    (True, True, True, False),
    # 2: not controlled, appears in the log -> injected only with injection.
    (False, True, False, True),
    # 3: not controlled, disappears from the log.
    (True, False, False, True),
    # 4: controlled, invalid now, valid log next, invalid update (LD: stays out).
    (False, True, True, False),
    # 5: controlled, invalid now, valid log next, valid update.
    (False, True, True, True),
    # 6: not controlled, valid now and next.
    (True, True, False, False),
]

EXPECTED = {
    # (injection, ld flag): expected valid at t = 11 per case.
    (True, True): [True, False, True, False, False, True, True],
    (True, False): [True, True, True, False, True, True, True],
    (False, True): [True, False, False, False, False, False, True],
    (False, False): [True, True, False, False, False, False, True],
}


@pytest.mark.parametrize("flags", list(EXPECTED))
def test_step_validity_rules(flags):
    inject, ld = flags
    now, nxt, ctrl, upd = (jnp.array(c) for c in zip(*CASES, strict=True))
    a = len(CASES)
    log_valid = jnp.ones((a, 91), bool)
    log_valid = log_valid.at[:, 10].set(now).at[:, 11].set(nxt)
    state = simulator.reset(_state(log_valid))
    update = _update(a).replace(valid=upd[:, None])
    config = SimConfig(allow_object_injection=inject, invalid_action_removes_object=ld)
    out = simulator.step(state, update, ctrl, config)
    np.testing.assert_array_equal(out.sim_trajectory.valid[:, 11], EXPECTED[flags])
    out_j = jax.jit(simulator.step, static_argnums=3)(state, update, ctrl, config)
    np.testing.assert_array_equal(out_j.sim_trajectory.valid, out.sim_trajectory.valid)


def test_default_config_is_latentdriver():
    config = SimConfig()
    assert config.allow_object_injection and config.invalid_action_removes_object


def test_batched_step_with_different_timesteps_matches_unbatched():
    base = simulator.reset(_state(jnp.ones((3, 91), bool)))
    ctrl = jnp.array([False, True, False])
    s1 = simulator.step(base, _update(3, x=1.0), ctrl)
    states = datatypes.stack_states([base, s1])
    states = datatypes.stack_states([states, states])  # (2, 2)
    updates = _tile(_update(3, x=2.0), (2, 2))
    out = jax.jit(simulator.step)(states, updates, _tile(ctrl, (2, 2)))
    np.testing.assert_array_equal(out.timestep, [[11, 12], [11, 12]])
    for i in range(2):
        ref = simulator.step([base, s1][i], _update(3, x=2.0), ctrl)
        for a, b in zip(
            jax.tree.leaves(ref),
            jax.tree.leaves(jax.tree.map(lambda v, i=i: v[1, i], out)),
            strict=True,
        ):
            np.testing.assert_array_equal(a, b)


def test_log_replay_rollout_reproduces_log():
    log_valid = jnp.ones((3, 91), bool).at[2, 40:].set(False).at[1, :20].set(False)
    state = simulator.reset(_state(log_valid))
    a = state.num_objects

    def body(s, _):
        return simulator.step(s, _update(a), jnp.zeros(a, bool)), None

    final, _ = jax.jit(lambda s: jax.lax.scan(body, s, None, length=80))(state)
    assert int(final.timestep) == 90 and bool(final.is_done)
    sim, log = final.sim_trajectory, final.log_trajectory
    np.testing.assert_array_equal(sim.valid, log.valid)
    for f in ("x", "y", "yaw", "vel_x", "vel_y", "timestamp_micros"):
        np.testing.assert_array_equal(getattr(sim, f), getattr(log, f))
    np.testing.assert_array_equal(sim.z[:, 10:], 10.0)
