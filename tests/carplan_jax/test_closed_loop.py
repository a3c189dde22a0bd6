"""Closed-loop validation on synthetic-dev, the log_plan policy, failure breakdown."""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from carplan_jax import checkpointing, config, evaluation, policy
from carplan_jax.evaluation import failures
from carplan_jax.training import loop as train
from waymax_lite import synthetic

TINY = config.load_config("tiny", [])


@functools.cache
def _params():
    return jax.device_get(policy.init_train(jax.random.key(0), TINY)["policy"])


@functools.cache
def _dev(n=2):
    return evaluation.dev_scenarios(TINY, n, cache_dir=None)


def _unstack(batched, n):
    return [jax.tree.map(lambda x, i=i: np.asarray(x)[i], batched) for i in range(n)]


def test_log_plan_drives_like_the_log():
    scenes = [synthetic.generate_scenario("synthetic-val", k)[0] for k in range(2)]
    res = evaluation.evaluate_baseline("log_plan", scenes, batch_size=2, progress=False)
    # The logged future tracked by the controller: no offroad, no collision.
    assert res.summary["OR"] == 0.0 and res.summary["CR"] == 0.0
    assert res.summary["AR[95:75]"] > 50.0
    stationary = evaluation.evaluate_baseline(
        "stationary", scenes, batch_size=2, progress=False
    )
    assert res.summary["PR"] > stationary.summary["PR"] + 50.0


def test_closed_loop_validator_matches_the_eval_harness():
    dev = _dev()
    val = evaluation.ClosedLoopValidator(TINY, dev, batch_size=4)
    out = val(_params())
    keys = {"dev/AR[95:75]", "dev/OR", "dev/CR", "dev/PR", "dev/mAR[95:75]"}
    assert keys | {evaluation.SELECT_KEY} == set(out)
    # The same numbers as `carplan eval`'s harness on the same scenes.
    ref = evaluation.evaluate_carplan(
        _params(),
        TINY,
        _unstack(dev.states, 2),
        batch_size=2,
        progress=False,
        nuplan_score=False,  # not compared here; its compile is a minute
    )
    for k in keys:
        assert out[k] == pytest.approx(ref.summary[k[len("dev/") :]], abs=1e-6), k
    assert out[evaluation.SELECT_KEY] == pytest.approx(
        out["dev/AR[95:75]"] - 1e-5 * out["dev/OR"]
    )


def test_dev_scenes_are_cached_and_from_the_dev_split(tmp_path, monkeypatch):
    a = evaluation.dev_scenarios(TINY, 2, cache_dir=str(tmp_path))
    ids = [
        bytes(np.asarray(s)).rstrip(b"\0").decode()
        for s in np.asarray(a.states.scenario_id)
    ]
    assert all(i.startswith("sd-") for i in ids), ids

    def boom(*args, **kwargs):
        raise AssertionError("dev scenes regenerated instead of read from the cache")

    monkeypatch.setattr(synthetic, "generate_scenario", boom)
    b = evaluation.dev_scenarios(TINY, 2, cache_dir=str(tmp_path))
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        np.testing.assert_array_equal(x, y)


def test_plan_check_flags_a_plan_that_leaves_the_road():
    state = synthetic.generate_scenario("synthetic-val", 0)[0]
    log = state.log_trajectory
    sdc = int(np.argmax(state.object_metadata.is_sdc))
    xy = jnp.stack([log.x[sdc, 11:91], log.y[sdc, 11:91]], -1)
    yaw = log.yaw[sdc, 11:91]
    fn = failures._plan_offroad_fn(evaluation.PLAN_CHECK_STEPS)
    args = (log.length[sdc, 10], log.width[sdc, 10], state.roadgraph_points)
    assert not np.asarray(fn(xy, yaw, *args)).any()  # the expert stays on the road
    far = xy + jnp.array([300.0, 300.0])  # far outside the map
    assert np.asarray(fn(far, yaw, *args)).all()


def test_failure_breakdown_rows_match_the_failed_episodes():
    dev = _dev()
    scenes = _unstack(dev.states, 2)
    res = evaluation.evaluate_carplan(
        _params(), TINY, scenes, batch_size=2, progress=False
    )
    rows = evaluation.failure_breakdown(_params(), TINY, scenes, res, batch_size=2)
    failed = [i for i in range(2) if res.episodes["OR"][i] or res.episodes["CR"][i]]
    assert [r["index"] for r in rows] == failed
    for r in rows:
        steps = [s for s in (r["offroad_step"], r["overlap_step"]) if s is not None]
        assert r["onset_step"] == min(steps) and 10 <= r["onset_step"] < 90
        assert r["speed"] >= 0 and isinstance(r["plan_offroad"], bool)
    table = evaluation.failure_table(rows, 2, "tiny")
    assert "| any |" in table and "offroad" in table


def test_training_keeps_the_best_closed_loop_checkpoint(tmp_path):
    from test_train import ToyConfig, toy_task  # noqa: PLC0415

    # A fake closed-loop score that peaks at step 4 (then gets worse).
    ar = {4: 80.0, 8: 60.0, 12: 60.0}
    calls = []

    def closed_loop_fn(params):
        step = 4 * (len(calls) + 1)
        calls.append(step)
        return {
            "dev/AR[95:75]": ar[step],
            "dev/OR": 1.0,
            evaluation.SELECT_KEY: ar[step] - 1e-5,
        }

    cfg = ToyConfig()
    cfg = dataclasses.replace(
        cfg,
        train=dataclasses.replace(
            cfg.train, closed_loop_every=4, eval_every=0, ckpt_every=0, keep_last=1
        ),
    )
    task = dataclasses.replace(toy_task(cfg), closed_loop_fn=closed_loop_fn)
    train.train(cfg, tmp_path, task=task, progress=False)
    assert calls == [4, 8, 12]
    with checkpointing.open_manager(tmp_path / "checkpoints", read_only=True) as m:
        steps = checkpointing.all_steps(m)
        assert 4 in steps  # kept: the best closed-loop AR, though not the latest
        assert checkpointing.best_step(m, evaluation.SELECT_KEY, "max") == 4


def test_post_processing_runs_inside_the_closed_loop():
    from carplan_jax.evaluation import postprocess
    from waymax_lite import rollout

    dev = _dev()
    scenes = _unstack(dev.states, 2)
    pp = postprocess.PostProcessConfig(top_n=3, horizon=20)
    res = evaluation.evaluate_carplan(
        _params(), TINY, scenes, batch_size=2, progress=False, post_process=pp
    )
    assert 0.0 <= res.summary["AR[95:75]"] <= 100.0 and "CLS" in res.summary
    # The actor records the rule score of what it chose, every step.
    actor = evaluation.carplan_actor(TINY, post_process=pp)
    cfg = rollout.RolloutConfig(agents="idm", record_actor_state=True, num_steps=5)
    inputs = evaluation.scenario_inputs(scenes[0], TINY, road_edges=True)
    params = jax.tree.map(jnp.asarray, _params())
    out = jax.jit(lambda s, p: rollout.rollout(s, actor, cfg, p))(
        scenes[0], (params, inputs)
    )
    extra = jax.device_get(out.actor_states.extra)
    assert extra["pp_rule"].shape == (5,)
    assert np.all((extra["pp_rule"] >= 0.0) & (extra["pp_rule"] <= 1.0))
    scored = (2 + len(pp.speed_factors)) * pp.top_n  # candidates, snapped, sped up
    assert np.all(extra["pp_num_safe"] <= scored)
    # A safe plan is collision-free; collision-free ones may still fail a rule.
    assert np.all(extra["pp_num_safe"] <= extra["pp_num_no_collision"])
    assert np.all(extra["pp_num_no_collision"] <= scored)
    # With the prediction head beside the policy params the other agents follow
    # its forecast: the same rollout runs, and the choice can only change.
    full = jax.tree.map(
        jnp.asarray, policy.init_train(jax.random.key(0), TINY)
    )  # same key: the same policy params as _params()
    with_head = {"policy": full["policy"], "predictor": full["predictor"]}
    fc = jax.jit(lambda s, p: rollout.rollout(s, actor, cfg, p))(
        scenes[0], (with_head, inputs)
    )
    fc_extra = jax.device_get(fc.actor_states.extra)
    assert np.all((fc_extra["pp_rule"] >= 0.0) & (fc_extra["pp_rule"] <= 1.0))
    # agent_forecast='constant_velocity' ignores the head: bit-equal to no head.
    cv_actor = evaluation.carplan_actor(
        TINY, post_process=dataclasses.replace(pp, agent_forecast="constant_velocity")
    )
    cv = jax.jit(lambda s, p: rollout.rollout(s, cv_actor, cfg, p))(
        scenes[0], (with_head, inputs)
    )
    np.testing.assert_array_equal(
        np.asarray(cv.final_state.sim_trajectory.x),
        np.asarray(out.final_state.sim_trajectory.x),
    )
    # Without road edges in the inputs, the post-processing actor cannot run.
    with pytest.raises(ValueError, match="road_edges=True"):
        plain = evaluation.scenario_inputs(scenes[0], TINY)
        jax.jit(lambda s, p: rollout.rollout(s, actor, cfg, p))(
            scenes[0], (params, plain)
        )
