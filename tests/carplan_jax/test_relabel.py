"""Relabelled samples of visited states: hand-built rollouts with known targets."""

from __future__ import annotations

import dataclasses

import jax
import numpy as np
import pytest
import scenes

from carplan_jax import features, policy
from carplan_jax.features import reference_lines
from carplan_jax.training import relabel as rl
from waymax_lite import datatypes, synthetic

T = 80
V = 10.0  # the hand-built scene's AV speed [m/s], along +x


def _rolled_out(shift_y=0.0, lag_steps=0, from_step=20, yaw_offset=0.0):
    """The hand-built scene as if a policy had driven the AV: from `from_step`
    on, `shift_y` m to the left of its log and `lag_steps` behind it."""
    state = scenes.make_scene(speed=V)
    log = state.log_trajectory
    sim = jax.tree.map(np.array, log)
    steps = np.arange(datatypes.NUM_TIMESTEPS)
    late = steps >= from_step
    sim.x[0, late] = log.x[0, late] - V * datatypes.DT * lag_steps
    sim.y[0, late] = log.y[0, late] + shift_y
    sim.yaw[0, late] = log.yaw[0, late] + yaw_offset
    # Another object did something else than logged (a reactive agent).
    sim.y[2, late] = log.y[2, late] + 0.5
    return dataclasses.replace(state, sim_trajectory=sim, timestep=np.int32(90))


def test_target_starts_at_the_visited_state_and_rejoins_the_log():
    state = _rolled_out(shift_y=1.5)
    t = 30
    out, info = rl.relabel(state, t, T)
    assert bool(info["keep"]) and int(info["aligned_step"]) == t
    assert float(info["offset_m"]) == pytest.approx(1.5, abs=1e-4)
    log, sim = state.log_trajectory, state.sim_trajectory
    new = out.log_trajectory
    fut = np.arange(t + 1, datatypes.NUM_TIMESTEPS)
    y = np.asarray(new.y[0, fut])
    # One step ahead it is still beside the log (C1 start at the visited pose),
    # from the blend horizon (3 s = 30 steps) on it is the log itself.
    assert y[0] == pytest.approx(1.5, abs=0.02)
    np.testing.assert_allclose(y[29:], log.y[0, fut][29:], atol=1e-5)
    np.testing.assert_allclose(new.x[0, fut][29:], log.x[0, fut][29:], atol=1e-4)
    assert np.all(np.diff(y) <= 1e-6)  # monotone return, no overshoot
    # History = what was simulated; other objects' "log" = their simulation.
    np.testing.assert_array_equal(new.y[0, : t + 1], sim.y[0, : t + 1])
    np.testing.assert_array_equal(new.y[2], sim.y[2])
    assert int(out.timestep) == t
    # The sample: the target in the visited AV frame starts at the AV (0, 0).
    lines = reference_lines.build_reference_lines(out, _cfg().features)
    item = features.build_batch_item(out, lines, _cfg().features)
    av = np.asarray(item.targets.av_future)
    assert np.abs(av[0, :2] - [V * datatypes.DT, 0.0]).max() < 0.05
    assert av[40, 1] == pytest.approx(-1.5, abs=1e-3)  # back on the log's lane


def test_a_lagging_policy_is_aligned_to_its_own_place_on_the_log():
    state = _rolled_out(lag_steps=6)
    t = 40
    out, info = rl.relabel(state, t, T)
    assert int(info["aligned_step"]) == t - 6
    # On the log, only later: the target is the log from t - 6, not a jump.
    log = state.log_trajectory
    # 56 logged steps after t - 6, of which the state's arrays hold 50.
    n = datatypes.NUM_TIMESTEPS - t - 1
    np.testing.assert_allclose(
        out.log_trajectory.x[0, t + 1 : t + 1 + n],
        log.x[0, t - 5 : t - 5 + n],
        atol=1e-4,
    )
    assert int(info["future_steps"]) == n == 50
    assert bool(out.log_trajectory.valid[0, t + 1 :].all())


def test_states_far_from_the_log_or_near_its_end_are_not_kept():
    assert not bool(rl.relabel(_rolled_out(shift_y=5.0), 30, T)[1]["keep"])
    assert not bool(rl.relabel(_rolled_out(yaw_offset=1.0), 30, T)[1]["keep"])
    # 70 -> 20 future steps left < min_future_steps.
    assert not bool(rl.relabel(_rolled_out(), 70, T)[1]["keep"])
    assert bool(
        rl.relabel(_rolled_out(), 70, T, rl.RelabelConfig(min_future_steps=20))[1][
            "keep"
        ]
    )
    with pytest.raises(ValueError, match="first_step <= last_step"):
        rl.RelabelConfig(first_step=50, last_step=40)


def test_relabel_jit_matches_eager():
    state = _rolled_out(shift_y=1.0, lag_steps=3)
    eager = rl.relabel(state, 35, T)
    jitted = jax.jit(rl.relabel, static_argnums=(2, 3))(
        state, 35, T, rl.RelabelConfig()
    )
    for a, b in zip(jax.tree.leaves(eager), jax.tree.leaves(jitted), strict=True):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-6, atol=1e-5)


def _cfg():
    from carplan_jax import config  # noqa: PLC0415

    return config.load_config("tiny")


def test_visited_samples_roll_the_policy_out_and_keep_valid_states(tiny_cfg):
    params = policy.init(jax.random.key(0), tiny_cfg)
    scenes_ = [
        synthetic.generate_scenario("synthetic-train", 10_000 + i)[0] for i in range(3)
    ]
    cfg = rl.RelabelConfig(first_step=12, last_step=30, stride=9, max_offset_m=50.0)
    batch, stats = rl.visited_samples(
        params, tiny_cfg, scenes_, agents="log", relabel_config=cfg, batch_size=2
    )
    assert stats["keep"].shape == (3 * len(cfg.steps),)
    np.testing.assert_array_equal(stats["visited_step"][:3], [12, 21, 30])
    np.testing.assert_array_equal(stats["scene"], np.repeat(np.arange(3), 3))
    n = int(stats["keep"].sum())
    assert n >= 1 and batch.targets.av_future.shape == (
        n,
        tiny_cfg.features.num_future,
        5,
    )
    assert all(
        np.isfinite(np.asarray(x, np.float64)).all() for x in jax.tree.leaves(batch)
    )
    # Step 12 is two steps into the rollout: the AV is near its log there.
    first = stats["visited_step"] == 12
    assert np.all(stats["offset_m"][first] < 3.0)


@pytest.mark.parametrize("side", [1.0, -1.0])
def test_training_on_an_off_road_visited_state_steers_the_plan_back_on(tiny_cfg, side):
    """A policy that drove 6 m beside its log (0.75 m past the road edge at
    |y| = 5.25) is trained on the relabelled target with the training loss:
    the plan it executes from there turns back toward its lane (y = 0 is
    -6 * side in the visited AV frame), on the side the target says."""
    import optax  # noqa: PLC0415

    from carplan_jax.training import losses  # noqa: PLC0415

    cfg = rl.RelabelConfig(max_offset_m=8.0)
    out, info = rl.relabel(_rolled_out(shift_y=6.0 * side), 30, T, cfg)
    assert bool(info["keep"])
    lines = reference_lines.build_reference_lines(out, tiny_cfg.features)
    item = features.build_batch_item(out, lines, tiny_cfg.features)
    batch = jax.tree.map(lambda x: np.asarray(x)[None], item)
    target_y = float(batch.targets.av_future[0, 40, 1])
    assert target_y == pytest.approx(-6.0 * side, abs=1e-3)  # back on the lane
    params = policy.init_train(jax.random.key(0), tiny_cfg)
    key, opt = jax.random.key(1), optax.adam(3e-3)

    def loss(p):
        return losses.compute_loss(p, batch, key, tiny_cfg, deterministic=True)[0]

    @jax.jit
    def step(p, s):
        value, grad = jax.value_and_grad(loss)(p)
        updates, s = opt.update(grad, s, p)
        return optax.apply_updates(p, updates), s, value

    def plan_y(p):  # the executed plan's lateral position at 4 s
        o, _ = policy.apply_net(p["policy"], batch.features, tiny_cfg)
        return float(policy.select(o)[0, 40, 1])

    y0, state, first = plan_y(params), opt.init(params), None
    for _ in range(30):
        params, state, value = step(params, state)
        first = value if first is None else first
    y = plan_y(params)
    assert abs(y0) < 0.1 and float(value) < float(first)
    assert y * side < -0.5  # turned toward the lane, not away from it
    assert abs(y - target_y) < abs(y0 - target_y)
