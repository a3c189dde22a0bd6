"""Tests of orbax checkpointing: round trip, retention, shape checks, export."""

from __future__ import annotations

import logging

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from carplan_jax import checkpointing
from carplan_jax.training import optim
from carplan_jax.training import state as train_state


def _init(width: int = 4):
    def init_params(key):
        k1, k2 = jax.random.split(key)
        return {
            "policy": {
                "dense": {
                    "kernel": jax.random.normal(k1, (3, width)),
                    "bias": jnp.zeros((width,)),
                }
            },
            "disp_head": {"out": {"kernel": jax.random.normal(k2, (width, 2))}},
        }

    return init_params


def _state(width: int = 4, step: int = 0):
    tx, _ = optim.make_optimizer(optim.OptimConfig(), 100)
    state = train_state.init(_init(width), tx, seed=1)
    # Make the optimizer state non-trivial.
    grads = jax.tree.map(jnp.ones_like, state.params)
    _, opt_state = tx.update(grads, state.opt_state, state.params)
    return state.replace(step=jnp.int32(step), opt_state=opt_state), tx


def _assert_tree_equal(a, b):
    la, lb = jax.tree.leaves(a), jax.tree.leaves(b)
    assert len(la) == len(lb)
    for x, y in zip(la, lb, strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_round_trip_restores_everything(tmp_path, caplog):
    state, tx = _state(step=7)
    cfg = {"name": "t", "model": {"dim": 4}, "tuple": [1, 2]}
    with checkpointing.open_manager(tmp_path) as mngr:
        assert checkpointing.save(mngr, 7, state, cfg, {"step": 7, "seed": 1})
        checkpointing.wait(mngr)
        assert checkpointing.latest_step(mngr) == 7
        # Saving the same step twice is a no-op.
        assert not checkpointing.save(mngr, 7, state, cfg, {"step": 7})
    with checkpointing.open_manager(tmp_path, read_only=True) as mngr:
        abstract = train_state.abstract(_init(), tx, seed=1)
        restored, cfg2, data_state = checkpointing.restore(mngr, 7, abstract)
    assert isinstance(restored, train_state.TrainState)
    _assert_tree_equal(restored, state)
    assert int(restored.step) == 7
    assert cfg2 == cfg and data_state == {"step": 7, "seed": 1}
    # Opening read-only (the resume and export paths) prints no orbax warning.
    with caplog.at_level(logging.WARNING):
        checkpointing.open_manager(tmp_path, read_only=True).close()
    assert not [r for r in caplog.records if "read only" in r.getMessage()]
    # The restored base key gives the same per-step keys.
    np.testing.assert_array_equal(
        jax.random.key_data(restored.step_key()), jax.random.key_data(state.step_key())
    )


def test_keeps_last_n_plus_best(tmp_path):
    state, _ = _state()
    ades = {1: 5.0, 2: 1.0, 3: 4.0, 4: None, 5: 3.0, 6: None}
    with checkpointing.open_manager(tmp_path, keep_last=2, keep_best=1) as mngr:
        for step, ade in ades.items():
            metrics = None if ade is None else {"val/ade": ade, "val/fde": 2 * ade}
            checkpointing.save(mngr, step, state, {}, {"step": step}, metrics)
        checkpointing.wait(mngr)
        assert checkpointing.all_steps(mngr) == [2, 5, 6]
        assert checkpointing.best_step(mngr) == 2
    # Metrics persist: a fresh manager still knows the best step.
    with checkpointing.open_manager(tmp_path, read_only=True) as mngr:
        assert checkpointing.best_step(mngr) == 2
        assert checkpointing.best_step(mngr, "val/fde") == 2


def test_best_by_max_mode(tmp_path):
    state, _ = _state()
    with checkpointing.open_manager(
        tmp_path, keep_last=1, keep_best=1, best_metric="val/acc", best_mode="max"
    ) as mngr:
        for step, acc in ((1, 0.2), (2, 0.9), (3, 0.5), (4, 0.1)):
            checkpointing.save(mngr, step, state, {}, {}, {"val/acc": acc})
        checkpointing.wait(mngr)
        assert checkpointing.all_steps(mngr) == [2, 4]


def test_restore_into_other_sizes_raises(tmp_path):
    state, tx = _state(width=4)
    with checkpointing.open_manager(tmp_path) as mngr:
        checkpointing.save(mngr, 1, state, {}, {"step": 1})
        checkpointing.wait(mngr)
        abstract = train_state.abstract(_init(width=6), tx, seed=1)
        with pytest.raises(
            checkpointing.CheckpointError,
            match=r"params/policy/dense/kernel: checkpoint \(3, 4\), current config "
            r"\(3, 6\)",
        ):
            checkpointing.restore(mngr, 1, abstract)
        # A different tree structure is named too.
        tx2, _ = optim.make_optimizer(optim.OptimConfig(grad_clip=0.0), 100)
        other = train_state.abstract(_init(), tx2, seed=1)
        with pytest.raises(
            checkpointing.CheckpointError, match="only in the checkpoint"
        ):
            checkpointing.restore(mngr, 1, other)


def test_restore_config_only(tmp_path):
    state, _ = _state()
    with checkpointing.open_manager(tmp_path) as mngr:
        checkpointing.save(mngr, 3, state, {"model": {"dim": 9}}, {"step": 3})
        checkpointing.wait(mngr)
        assert checkpointing.restore_config(mngr, 3) == {"model": {"dim": 9}}
        with pytest.raises(checkpointing.CheckpointError):
            checkpointing.restore_config(mngr, 99)


def test_export_writes_policy_only(tmp_path):
    state, _ = _state()
    cfg = {"name": "t", "model": {"dim": 4}}
    out = checkpointing.export_policy(state.params, tmp_path / "export", cfg)
    params, cfg2 = checkpointing.load_policy(out)
    assert set(params) == {"dense"}  # no DispHead
    _assert_tree_equal(params, state.params["policy"])
    assert cfg2 == cfg
    # Re-export over an existing directory replaces it.
    checkpointing.export_policy(state.params["policy"], out, cfg)
    params2, _ = checkpointing.load_policy(out)
    _assert_tree_equal(params2, params)


def test_export_keeps_the_prediction_head_beside_the_policy(tmp_path):
    state, _ = _state()
    params = dict(state.params)
    params["predictor"] = {"mlp": {"kernel": jnp.arange(6.0).reshape(2, 3)}}
    out = checkpointing.export_policy(params, tmp_path / "export", {})
    policy_params, _ = checkpointing.load_policy(out)
    _assert_tree_equal(policy_params, state.params["policy"])
    _assert_tree_equal(checkpointing.load_predictor(out), params["predictor"])
    # A later export without a head (an empty one, as training writes when the
    # head is off) removes the stale one instead of pairing it with new params.
    checkpointing.export_policy({**params, "predictor": {}}, out, {})
    assert checkpointing.load_predictor(out) is None


def test_load_policy_rejects_other_directories(tmp_path):
    with pytest.raises(checkpointing.CheckpointError, match="not a policy export"):
        checkpointing.load_policy(tmp_path)


def test_open_manager_validates_options(tmp_path):
    with pytest.raises(ValueError, match="keep_last"):
        checkpointing.open_manager(tmp_path, keep_last=0)
    with pytest.raises(ValueError, match="best_mode"):
        checkpointing.open_manager(tmp_path, best_mode="lowest")


def test_resume_in_a_fresh_manager_prints_no_orbax_item_warnings(tmp_path, caplog):
    state, tx = _state(step=3)
    with checkpointing.open_manager(tmp_path) as mngr:
        checkpointing.save(mngr, 3, state, {"name": "t"}, {"step": 3})
        checkpointing.wait(mngr)
    abstract = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype), state)
    caplog.clear()
    with caplog.at_level("WARNING"):
        # What `train` does on resume: a new manager, config, pre-check, restore.
        with checkpointing.open_manager(tmp_path) as mngr:
            step = checkpointing.latest_step(mngr)
            assert checkpointing.restore_config(mngr, step) == {"name": "t"}
            restored, _, data_state = checkpointing.restore(mngr, step, abstract)
    assert data_state == {"step": 3}
    _assert_tree_equal(restored, state)
    bad = [r.getMessage() for r in caplog.records if "could not" in r.getMessage()]
    assert not bad, bad
