import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from _scenes import straight_road_scene

from waymax_lite import datatypes, rollout, runner

NUM_STEPS = 80


def _run(state, policy, agents="log", **kw):
    cfg = rollout.RolloutConfig(agents=agents, **kw)
    actor = runner.builtin_sdc_actor(policy)
    return jax.jit(lambda s: rollout.rollout(s, actor, cfg))(state)


def test_log_playback_reproduces_the_log():
    state = straight_road_scene()
    out = _run(state, "log")
    final = out.final_state
    assert int(final.timestep) == 90
    log, sim = state.log_trajectory, final.sim_trajectory
    np.testing.assert_array_equal(sim.valid, log.valid)
    np.testing.assert_allclose(
        np.where(log.valid, sim.x, 0), np.where(log.valid, log.x, 0)
    )
    m = out.metrics
    np.testing.assert_array_equal(m.timestep, np.arange(10, 90))
    assert not bool(m.overlap.any()) and not bool(m.offroad.any())
    assert bool(m.valid.all())
    # LatentDriver progression of a log follower: cum_10 / D at t=10, 1 near the end.
    np.testing.assert_allclose(float(m.progress[0]), 10 / 90, atol=1e-3)
    assert float(m.progress[-1]) == 1.0


def test_stationary_sdc_is_rear_ended_by_log_agent_and_progress_stalls():
    # Object 2 drives in the SDC's lane from behind (lane 0, starts at -30, 8 m/s).
    state = straight_road_scene(lanes=(0.0, 3.5, 0.0))
    out = _run(state, "stationary", agents="log")
    m = out.metrics
    assert bool(m.overlap.any())
    np.testing.assert_allclose(np.asarray(m.progress), 10 / 90, atol=1e-3)
    # IDM agents brake behind the stopped SDC instead.
    out_idm = _run(state, "stationary", agents="idm")
    assert not bool(out_idm.metrics.overlap.any())
    sim = out_idm.final_state.sim_trajectory
    gap = float(sim.x[0, 90] - sim.x[2, 90])  # centre distance SDC - follower
    assert 4.5 < gap < 12.0


def test_constant_velocity_sdc_hits_stopped_car_the_log_brakes_for():
    state = straight_road_scene(
        speeds=(10.0, 0.0), starts=(0.0, 40.0), lanes=(0.0, 0.0), sdc_decel=3.0
    )
    assert not bool(_run(state, "log").metrics.overlap.any())
    assert bool(_run(state, "constant_velocity").metrics.overlap.any())


def test_offroad_detected_when_leaving_the_road():
    # Constant velocity with a lateral velocity component drifts off the road.
    state = straight_road_scene()
    log = state.log_trajectory
    vy = log.vel_y.at[0].set(jnp.where(log.valid[0], 1.0, -1.0))
    state = state.replace(
        log_trajectory=log.replace(vel_y=vy),
        sim_trajectory=state.sim_trajectory.replace(
            vel_y=state.sim_trajectory.vel_y.at[0, :11].set(1.0)
        ),
    )
    out = _run(state, "constant_velocity")
    off = np.asarray(out.metrics.offroad)
    assert not off[0] and off[-1]


def test_score_final_state_adds_one_step():
    out = _run(straight_road_scene(), "log", score_final_state=True)
    assert out.metrics.timestep.shape == (NUM_STEPS + 1,)
    assert int(out.metrics.timestep[-1]) == 90


@pytest.mark.parametrize("agents", ["log", "idm"])
def test_batched_equals_one_by_one_and_no_retrace(agents):
    states = [
        straight_road_scene(scenario_id="a"),
        straight_road_scene(speeds=(4.0, 9.0, 12.0), scenario_id="b"),
        straight_road_scene(lanes=(0.0, 0.0, 3.5), scenario_id="c"),
    ]
    cfg = rollout.RolloutConfig(agents=agents)
    actor = runner.builtin_sdc_actor("constant_velocity")
    traces = []

    def counted(p, s, k):
        traces.append(1)
        return rollout.rollout(s, actor, cfg, p, k)

    fn = jax.jit(jax.vmap(counted, in_axes=(None, 0, 0)))
    batch = datatypes.stack_states(states[:2])
    keys = jax.random.split(jax.random.key(0), 2)
    out = fn(None, batch, keys)
    out2 = fn(None, datatypes.stack_states(states[1:]), keys)
    assert len(traces) == 1  # same shapes: no retracing
    for i, s in enumerate(states[:2]):
        single = jax.jit(lambda s, k: rollout.rollout(s, actor, cfg, None, k))(
            s, keys[i]
        )
        chex.assert_trees_all_close(
            jax.tree.map(lambda x, i=i: x[i], out.metrics), single.metrics, atol=1e-5
        )
        chex.assert_trees_all_close(
            jax.tree.map(lambda x, i=i: x[i], out.final_state.sim_trajectory),
            single.final_state.sim_trajectory,
            atol=1e-4,
        )
    np.testing.assert_array_equal(out2.metrics.overlap[0], out.metrics.overlap[1])


def test_rollout_config_rejects_bad_values():
    with pytest.raises(ValueError, match="agents"):
        rollout.RolloutConfig(agents="random")
    with pytest.raises(ValueError, match="num_steps"):
        rollout.RolloutConfig(num_steps=0)


def test_evaluate_policy_pads_last_batch_and_aggregates():
    states = [straight_road_scene(scenario_id=f"s{i}") for i in range(3)]
    res = runner.evaluate_policy(
        states,
        runner.builtin_sdc_actor("log"),
        rollout.RolloutConfig(agents="log"),
        batch_size=2,
        progress=False,
    )
    assert res.scenario_ids == ["s0", "s1", "s2"]
    assert res.scenario_steps == 3 * NUM_STEPS
    assert res.summary["CR"] == 0.0 and res.summary["OR"] == 0.0
    assert res.summary["AR[95:75]"] == pytest.approx(100.0)


def test_real_scene_log_oracle_is_clean(womd_example_path):
    from waymax_lite import io

    state = next(io.load_womd(womd_example_path))
    out = _run(state, "log", agents="log")
    m = out.metrics
    assert not bool(m.offroad.any()) and not bool(m.overlap.any())
    assert float(m.progress[-1]) == 1.0
    out_stat = _run(state, "stationary", agents="log")
    assert float(out_stat.metrics.progress[-1]) < 0.2
