"""Tests of the train step, the loop, resume, NaN handling, multi-device and CLI.

Most tests use a tiny stand-in task (a linear model on seeded data) so they are
fast; the CarPLAN `tiny` config is exercised at the end of the file.
"""

from __future__ import annotations

import dataclasses
import json
import os
import pathlib
import signal
import subprocess
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from carplan_jax import checkpointing, data
from carplan_jax import config as _config
from carplan_jax.cli import train as train_cli
from carplan_jax.training import loop as train
from carplan_jax.training import optim, parallel, provenance, xla_options
from carplan_jax.training import state as train_state
from carplan_jax.training import step as train_step
from carplan_jax.training import task as task_lib

ROOT = pathlib.Path(__file__).resolve().parents[2]
THIS = pathlib.Path(__file__).resolve()


# ----------------------------------------------------------------------------
# A stand-in task.

_W_TRUE = np.array([[1.0, -2.0], [0.5, 0.0], [0.0, 1.5], [-1.0, 0.3]], np.float32)
_NUM_EXAMPLES = 40


def _example(i: int) -> dict[str, np.ndarray]:
    x = np.random.default_rng(int(i)).normal(size=4).astype(np.float32)
    return {"x": x, "y": (x @ _W_TRUE).astype(np.float32)}


@dataclasses.dataclass(frozen=True)
class ToyModel:
    width: int = 4


@dataclasses.dataclass(frozen=True)
class ToyConfig:
    name: str = "toy"
    model: ToyModel = ToyModel()
    optim: optim.OptimConfig = optim.OptimConfig(learning_rate=0.05, warmup_steps=2)
    train: train.TrainConfig = train.TrainConfig(
        batch_size=8,
        num_steps=12,
        log_every=1,
        eval_every=4,
        ckpt_every=4,
        eval_size=8,
        eval_batch_size=4,
        prefetch=2,
    )


def toy_task(config: ToyConfig, sleep: float = 0.0, nan_at: int = -1) -> task_lib.Task:
    tcfg = config.train
    width = config.model.width

    def init_params(key):
        return {
            "dense": {
                "kernel": 0.1 * jax.random.normal(key, (width, 2)),
                "bias": jnp.zeros((2,)),
            },
            "norm": {"scale": jnp.ones((2,))},
        }

    def predict(params, x):
        d = params["dense"]
        return (x @ d["kernel"] + d["bias"]) * params["norm"]["scale"]

    def loss_fn(params, batch, key):
        err = predict(params, batch["x"]) - batch["y"]
        # The per-step key matters: a tiny key-dependent term.
        err = err + 1e-3 * jax.random.normal(key, err.shape)
        mse = jnp.mean(err**2)
        l1 = jnp.mean(jnp.abs(err))
        bad = jnp.any(batch["poison"])
        mse = jnp.where(bad, jnp.nan, mse)
        return mse + 0.1 * l1, {"mse": mse, "l1": l1}

    def eval_fn(params, batch):
        err = predict(params, batch["x"]) - batch["y"]
        return {"ade": jnp.sqrt(jnp.sum(err**2, -1))}

    def make_batch(step):
        idx = data.host_slice(
            data.global_indices(
                step, tcfg.batch_size, seed=tcfg.seed, num_examples=_NUM_EXAMPLES
            )
        )
        batch = data.stack([_example(i) for i in idx])
        batch["poison"] = np.full((len(idx),), step == nan_at)
        return batch

    def train_batches(start):
        step = start
        while True:
            if sleep:
                time.sleep(sleep)
            yield make_batch(step)
            step += 1

    def eval_batches():
        for s in range(0, tcfg.eval_size, tcfg.eval_batch_size):
            samples = [_example(10_000 + i) for i in range(s, s + tcfg.eval_batch_size)]
            yield data.stack(samples), np.ones(len(samples), bool)

    return task_lib.Task(
        init_params=init_params,
        loss_fn=loss_fn,
        eval_fn=eval_fn,
        train_batches=train_batches,
        eval_batches=eval_batches,
        export_params=lambda p: {"policy": p["dense"]},
    )


def _state_and_step(config=ToyConfig(), task=None):
    task = task or toy_task(config)
    tx, sched = optim.make_optimizer(config.optim, config.train.num_steps)
    state = train_state.init(task.init_params, tx, 0)
    return state, train_step.make_train_step(task.loss_fn, tx, sched), task


def _read_log(workdir) -> list[dict]:
    path = pathlib.Path(workdir) / "log.jsonl"
    return [json.loads(line) for line in path.read_text().splitlines()]


def _train_losses(workdir) -> dict[int, float]:
    return {
        e["step"]: e["loss"] for e in _read_log(workdir) if e.get("event") == "train"
    }


# ----------------------------------------------------------------------------
# Optimizer.


def _final_state(workdir, init_params, config) -> tuple[int, train_state.TrainState]:
    """The latest checkpointed training state of a run (params, opt state, rng)."""
    tx, _ = optim.make_optimizer(
        train.optim_config(config), train.train_config(config).num_steps
    )
    abstract = train_state.abstract(init_params, tx, train.train_config(config).seed)
    manager = checkpointing.open_manager(
        pathlib.Path(workdir) / "checkpoints", read_only=True
    )
    try:
        step = checkpointing.latest_step(manager)
        state, _, _ = checkpointing.restore(manager, step, abstract)
    finally:
        manager.close()
    return step, state


def _assert_same_state(a, b, atol=0.0) -> None:
    """Every leaf (step, params, optimizer moments and counts, rng) is equal."""
    assert jax.tree.structure(a) == jax.tree.structure(b)
    paths = jax.tree_util.tree_leaves_with_path(a)
    assert len(paths) > 4
    for (path, x), y in zip(paths, jax.tree.leaves(b), strict=True):
        x, y = np.asarray(x), np.asarray(y)
        assert x.shape == y.shape, path
        np.testing.assert_allclose(x, y, rtol=0, atol=atol, err_msg=str(path))


def test_decay_mask_excludes_biases_norms_embeddings():
    params = {
        "dense": {"kernel": jnp.ones((3, 4)), "bias": jnp.ones(4)},
        "ln": {"scale": jnp.ones(4), "bias": jnp.ones(4)},
        "embed": {"embedding": jnp.ones((5, 4))},
        "experts": {"kernel": jnp.ones((2, 4, 8))},
        "query": jnp.ones((3, 4)),
    }
    mask = optim.decay_mask(params)
    assert mask["dense"] == {"kernel": True, "bias": False}
    assert mask["ln"] == {"scale": False, "bias": False}
    assert mask["embed"] == {"embedding": False}
    assert mask["experts"] == {"kernel": True}
    assert mask["query"] is False


@pytest.mark.parametrize("flat", [False, True])
def test_weight_decay_only_touches_masked_leaves(flat):
    cfg = optim.OptimConfig(
        learning_rate=0.1, weight_decay=0.5, warmup_steps=0, flat=flat
    )
    tx, _ = optim.make_optimizer(cfg, 10)
    params = {"d": {"kernel": jnp.ones((2, 2)), "bias": jnp.ones(2)}}
    zeros = jax.tree.map(jnp.zeros_like, params)
    updates, _ = tx.update(zeros, tx.init(params), params)
    assert float(jnp.abs(updates["d"]["bias"]).max()) == 0.0
    assert float(updates["d"]["kernel"][0, 0]) < 0.0


def test_the_flat_optimizer_makes_the_tree_optimizers_updates():
    params = {
        "dense": {"kernel": jnp.full((3, 4), 0.5), "bias": jnp.full(4, -0.2)},
        "ln": {"scale": jnp.ones(4)},
        "embed": {"embedding": jnp.full((5, 4), 0.3)},
        "experts": {"kernel": jnp.full((2, 4, 8), -0.4)},
    }
    # Decay strong enough to show, clipping active on the large steps.
    base = dict(learning_rate=0.05, weight_decay=0.3, warmup_steps=2, grad_clip=2.0)
    trees, flats = [], []
    for flat, out in ((False, trees), (True, flats)):
        tx, _ = optim.make_optimizer(optim.OptimConfig(**base, flat=flat), 20)
        p, state = params, tx.init(params)
        rng = np.random.default_rng(0)
        update = jax.jit(tx.update)
        for step in range(8):
            scale = 100.0 if step % 3 == 0 else 0.1
            grads = jax.tree.map(
                lambda x, s=scale, g=rng: jnp.asarray(s * g.normal(size=x.shape)), p
            )
            updates, state = update(grads, state, p)
            p = optax.apply_updates(p, updates)
            out.append(p)
        if flat:  # one vector per moment, not one tree
            assert len(jax.tree.leaves(state)) <= 4
    for step, (a, b) in enumerate(zip(trees, flats, strict=True)):
        assert jax.tree.structure(a) == jax.tree.structure(b)
        for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
            np.testing.assert_allclose(y, x, rtol=1e-5, atol=1e-6, err_msg=str(step))
    moved = jax.tree.map(lambda x, y: float(jnp.abs(x - y).max()), params, trees[-1])
    assert min(jax.tree.leaves(moved)) > 1e-3  # every leaf took real steps


def test_schedule_warmup_then_cosine():
    cfg = optim.OptimConfig(learning_rate=1e-3, end_learning_rate=1e-6)
    sched = optim.make_schedule(cfg, 100)
    assert optim.num_warmup_steps(cfg, 100) == 12
    assert float(sched(0)) == 0.0
    assert float(sched(12)) == pytest.approx(1e-3)
    assert float(sched(6)) == pytest.approx(0.5e-3)
    assert float(sched(100)) == pytest.approx(1e-6)
    vals = [float(sched(s)) for s in range(12, 101)]
    assert all(a >= b for a, b in zip(vals, vals[1:], strict=False))


def test_grad_clip_bounds_the_update():
    cfg = optim.OptimConfig(learning_rate=1.0, weight_decay=0.0, grad_clip=1.0)
    tx, _ = optim.make_optimizer(cfg, 10)
    params = {"w": jnp.zeros(3)}
    state = tx.init(params)
    clipped = tx.update({"w": jnp.array([300.0, 400.0, 0.0])}, state, params)
    unclipped_cfg = dataclasses.replace(cfg, grad_clip=0.0)
    tx2, _ = optim.make_optimizer(unclipped_cfg, 10)
    other = tx2.update({"w": jnp.array([300.0, 400.0, 0.0])}, tx2.init(params), params)
    # Adam normalises the first step anyway; the clipped moments are smaller.
    mu_clip = clipped[1][1][0].mu["w"]
    mu_raw = other[1][0][0].mu["w"]
    assert float(jnp.linalg.norm(mu_clip)) == pytest.approx(0.1, rel=1e-5)
    assert float(jnp.linalg.norm(mu_raw)) == pytest.approx(50.0, rel=1e-5)


# ----------------------------------------------------------------------------
# The train step.


def test_train_step_decreases_loss_on_a_repeated_batch():
    state, step_fn, task = _state_and_step()
    batch = next(task.train_batches(0))
    jitted = jax.jit(step_fn, donate_argnums=0)
    losses = []
    for _ in range(12):
        state, metrics = jitted(state, batch)
        losses.append(float(metrics["loss"]))
    assert losses[-1] < 0.6 * losses[1]
    assert int(state.step) == 12
    assert {"loss", "mse", "l1", "grad_norm", "lr"} <= set(metrics)


def test_train_step_jit_matches_no_jit_and_reports_lr():
    state, step_fn, task = _state_and_step()
    batch = next(task.train_batches(0))
    s1, m1 = step_fn(state, batch)
    s2, m2 = jax.jit(step_fn)(state, batch)
    np.testing.assert_allclose(m1["loss"], m2["loss"], rtol=1e-6)
    jax.tree.map(
        lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-7),
        s1.params,
        s2.params,
    )
    # lr at step 0 of a 2-step warmup is 0; at step 1 it is half the peak.
    assert float(m1["lr"]) == 0.0
    _, m3 = step_fn(s1, batch)
    assert float(m3["lr"]) == pytest.approx(0.025)


def test_train_step_uses_fold_in_step_keys():
    state, step_fn, task = _state_and_step()
    batch = next(task.train_batches(0))
    _, m_a = step_fn(state, batch)
    _, m_b = step_fn(state.replace(step=state.step + 3), batch)
    # Same params and batch, different step -> different noise key -> loss differs.
    assert float(m_a["mse"]) != float(m_b["mse"])
    assert jnp.array_equal(
        jax.random.key_data(state.step_key()),
        jax.random.key_data(jax.random.fold_in(state.base_key, 0)),
    )


def test_donation_invalidates_the_old_state():
    state, step_fn, task = _state_and_step()
    batch = next(task.train_batches(0))
    kernel = state.params["dense"]["kernel"]
    new_state, _ = jax.jit(step_fn, donate_argnums=0)(state, batch)
    assert kernel.is_deleted()
    assert not new_state.params["dense"]["kernel"].is_deleted()


def test_nonfinite_loss_leaves_params_unchanged():
    config = ToyConfig()
    state, step_fn, task = _state_and_step(config, toy_task(config, nan_at=0))
    batch = next(task.train_batches(0))
    new, metrics = jax.jit(step_fn)(state, batch)
    assert not np.isfinite(float(metrics["loss"]))
    jax.tree.map(np.testing.assert_array_equal, new.params, state.params)
    assert int(new.step) == 1


# ----------------------------------------------------------------------------
# The loop: logs, checkpoints, validation, export, resume, errors.


def test_train_loop_logs_checkpoints_validates_and_exports(tmp_path):
    config = ToyConfig()
    summary = train.train(config, tmp_path, task=toy_task(config), progress=False)
    assert summary["step"] == 12 and summary["resumed_from"] is None
    log = _read_log(tmp_path)
    assert [e["step"] for e in log if e["event"] == "train"] == list(range(1, 13))
    vals = [e for e in log if e["event"] == "val"]
    assert [e["step"] for e in vals] == [4, 8, 12]
    assert vals[-1]["val/ade"] < vals[0]["val/ade"]
    mngr = checkpointing.open_manager(tmp_path / "checkpoints", read_only=True)
    # keep_last=3 of {4, 8, 12}; every one of them carries a validation metric.
    assert checkpointing.all_steps(mngr) == [4, 8, 12]
    assert checkpointing.best_step(mngr) == 12
    assert checkpointing.restore_config(mngr, 12) == _config.to_dict(config)
    mngr.close()
    params, cfg = checkpointing.load_policy(tmp_path / "policy")
    assert set(params) == {"kernel", "bias"}
    assert cfg["train"]["batch_size"] == 8
    assert json.loads((tmp_path / "config.json").read_text())["name"] == "toy"
    assert 0.0 <= summary["input_share"] < 1.0 and summary["samples_per_s"] > 0


def test_export_command_exports_the_selected_or_a_given_step_of_a_stopped_run(
    tmp_path, capsys
):
    from carplan_jax.cli import commands as cli  # noqa: PLC0415

    config = ToyConfig()
    run = tmp_path / "run"
    # Stopped part-way (as a killed run is): checkpoints 4 and 8, no export yet.
    train.train(config, run, task=toy_task(config), progress=False, stop_after=8)
    assert not (run / "policy_best").exists()
    mngr = checkpointing.open_manager(run / "checkpoints", read_only=True)
    assert checkpointing.all_steps(mngr) == [4, 8]
    best = checkpointing.best_step(mngr)
    by_step = {k: checkpointing.restore_params(mngr, k)[0] for k in (4, 8)}
    mngr.close()
    assert cli.main(["export", str(run)]) == 0
    out = capsys.readouterr().out
    assert f"exported step {best} (selected: val/ade " in out
    assert str(run / "policy_best") in out
    params, cfg = checkpointing.load_policy(run / "policy_best")
    # (the toy's training params are exported as they are; CarPLAN's lose the
    # train-only heads in `export_policy`)
    np.testing.assert_array_equal(
        params["dense"]["kernel"], by_step[best]["dense"]["kernel"]
    )
    assert cfg["train"]["num_steps"] == 12
    # A given kept step, to a given directory.
    assert (
        cli.main(["export", str(run), "--step", "4", "--out", str(tmp_path / "p4")])
        == 0
    )
    assert "exported step 4 (requested: val/ade " in capsys.readouterr().out
    params4, _ = checkpointing.load_policy(tmp_path / "p4")
    kernel4 = params4["dense"]["kernel"]
    np.testing.assert_array_equal(kernel4, by_step[4]["dense"]["kernel"])
    assert not np.array_equal(kernel4, by_step[8]["dense"]["kernel"])
    # Clear errors: a step that is not kept, a directory that is not a run.
    assert cli.main(["export", str(run), "--step", "5"]) == 1
    err = capsys.readouterr().err
    assert "step 5 is not a kept checkpoint" in err and "[4, 8]" in err
    assert cli.main(["export", str(tmp_path / "p4")]) == 1
    assert "is not a train workdir" in capsys.readouterr().err
    assert not (tmp_path / "p4" / "checkpoints").exists()


def test_resume_continues_exactly(tmp_path):
    config = ToyConfig()
    full, part = tmp_path / "full", tmp_path / "part"
    train.train(config, full, task=toy_task(config), progress=False)
    first = train.train(
        config, part, task=toy_task(config), progress=False, stop_after=6
    )
    assert first["step"] == 6
    summary = train.train(config, part, task=toy_task(config), progress=False)
    assert summary["resumed_from"] == 6 and summary["step"] == 12
    log = _read_log(part)
    assert [e["event"] for e in log].count("resume") == 1
    # Each part of the run records the code, libraries and machine that ran it.
    starts = [e for e in log if e["event"] == "start"]
    assert [e["step"] for e in starts] == [0, 6]
    record = starts[-1]["provenance"]
    assert record == provenance.collect()
    assert record["versions"]["jax"] == jax.__version__
    assert record["backend"] == "cpu" and record["device_count"] == jax.device_count()
    assert record["cpu"] and record["platform"]
    cpuinfo = pathlib.Path("/proc/cpuinfo")
    flags = cpuinfo.read_text() if cpuinfo.exists() else ""
    assert ("avx512f" in record["cpu_features"]) == (" avx512f" in flags)
    assert ("avx2" in record["cpu_features"]) == (" avx2" in flags)
    if record["commit"] is not None:  # a git checkout (CI clones one)
        assert len(record["commit"]) == 40 and isinstance(record["dirty"], bool)
    a, b = _train_losses(full), _train_losses(part)
    assert sorted(b) == list(range(1, 13))
    assert a == b
    # Not only the losses: the final params and optimizer state are identical.
    init = toy_task(config).init_params
    step_a, state_a = _final_state(full, init, config)
    step_b, state_b = _final_state(part, init, config)
    assert step_a == step_b == 12
    _assert_same_state(state_a, state_b)
    # A finished run resumes to a no-op.
    again = train.train(config, part, task=toy_task(config), progress=False)
    assert again["step"] == 12 and again["resumed_from"] == 12


def test_runs_of_the_same_task_reuse_the_compiled_programs(tmp_path):
    config = ToyConfig()
    base = toy_task(config)
    traces = []

    def loss_fn(params, batch, key):
        traces.append(1)  # once per trace of the train step
        return base.loss_fn(params, batch, key)

    task = dataclasses.replace(base, loss_fn=loss_fn)
    train.train(config, tmp_path / "a", task=task, progress=False, stop_after=6)
    train.train(config, tmp_path / "a", task=task, progress=False)  # resumed
    train.train(config, tmp_path / "b", task=task, progress=False)  # another run
    assert len(traces) == 1
    # Other optimizer settings or another length: a new program.
    faster = dataclasses.replace(
        config, optim=dataclasses.replace(config.optim, learning_rate=0.01)
    )
    train.train(faster, tmp_path / "c", task=task, progress=False)
    assert len(traces) == 2
    # Reuse changes nothing: the repeated run equals the first one.
    assert _train_losses(tmp_path / "a") == _train_losses(tmp_path / "b")


def test_fast_compile_reaches_the_programs_of_a_run(tmp_path, monkeypatch):
    # A bogus option makes any compile that receives it fail.
    bogus = (("xla_no_such_option_for_this_test", True),)
    config = ToyConfig()
    task = toy_task(config)
    mesh = parallel.make_mesh()
    args = (task, config.optim, config.train.num_steps, config.train.seed, mesh)
    good = train._programs(*args)
    state = good.init_state()
    batch = parallel.shard_batch(next(task.train_batches(0)), mesh)
    bad = train._programs(*args, dict(bogus))
    assert bad is not good  # other options: other programs
    with pytest.raises(Exception, match="No such compile option"):
        bad.init_state()
    with pytest.raises(Exception, match="No such compile option"):
        bad.step_fn(state, batch)
    with pytest.raises(Exception, match="No such compile option"):
        bad.eval_step(state.params, batch)
    # `train` passes the config's choice: on, the options; off, none.
    monkeypatch.setattr(xla_options, "fast_compile_options", lambda: bogus)
    fast = dataclasses.replace(
        config, train=dataclasses.replace(config.train, fast_compile=True)
    )
    with pytest.raises(Exception, match="No such compile option"):
        train.train(fast, tmp_path / "fast", task=toy_task(fast), progress=False)
    off = train.train(config, tmp_path / "off", task=toy_task(config), progress=False)
    assert off["step"] == config.train.num_steps


def test_a_sample_store_written_at_start_shows_a_progress_bar(
    tmp_path, capsys, monkeypatch
):
    sets = ["train.train_samples=8", "train.eval_size=0", f"train.cache_dir={tmp_path}"]
    cfg = _config.load_config("tiny", sets)
    task_lib.make_task(cfg, progress=True)  # writes the store: one episode
    assert "samples: 100%" in capsys.readouterr().err
    task_lib.make_task(cfg, progress=True)  # written already: nothing to show
    assert "samples" not in capsys.readouterr().err
    # `train` asks for the bars when it shows its own.
    asked = []

    def spy(config, **kwargs):
        asked.append(kwargs.get("progress"))
        return toy_task(ToyConfig())

    monkeypatch.setattr(train, "make_task", spy)
    toy = ToyConfig()
    for progress in (True, False):
        train.train(toy, tmp_path / f"run{progress}", progress=progress)
    assert asked == [True, False]


def test_the_train_step_compiles_before_the_data_is_needed(tmp_path):
    config = ToyConfig()
    base = toy_task(config)
    traces, traces_when_data_asked = [], []

    def loss_fn(params, batch, key):
        traces.append(1)  # once per trace of the train step
        return base.loss_fn(params, batch, key)

    def train_batches(start_step):
        traces_when_data_asked.append(len(traces))
        return base.train_batches(start_step)

    def example_batch():  # the tree, shapes and dtypes of a batch; values unused
        return jax.tree.map(np.zeros_like, next(base.train_batches(0)))

    task = dataclasses.replace(
        base, loss_fn=loss_fn, train_batches=train_batches, example_batch=example_batch
    )
    train.train(config, tmp_path / "a", task=task, progress=False, stop_after=6)
    train.train(config, tmp_path / "a", task=task, progress=False)  # resumed
    # Compiled on the example before the data was asked for, in both runs;
    # the real batches found that program (no second trace).
    assert traces_when_data_asked == [1, 1]
    assert len(traces) == 1
    # The same losses as a run that compiles on its first real batch.
    train.train(config, tmp_path / "b", task=base, progress=False)
    assert _train_losses(tmp_path / "a") == _train_losses(tmp_path / "b")


def test_background_data_errors_reach_the_loop(tmp_path, monkeypatch):
    started = []

    def broken(*args, **kwargs):
        started.append(1)
        raise data.DataError("broken generator")

    monkeypatch.setattr(data, "make_run_data", broken)
    sets = [f"train.cache_dir={tmp_path}"]
    task = task_lib.make_task(_config.load_config("tiny", sets), background=True)
    with pytest.raises(data.DataError, match="broken generator"):
        task.train_batches(0)
    assert started == [1]
    with pytest.raises(data.DataError, match="broken generator"):
        task.eval_batches()
    assert started == [1]  # built (here: failed) once
    # In a run: the loop's error, after the step compiled on the example batch.
    toy = toy_task(ToyConfig())
    late = dataclasses.replace(
        toy,
        train_batches=task.train_batches,
        example_batch=lambda: next(toy.train_batches(0)),
    )
    with pytest.raises(train.TrainingError, match="cannot read the training data"):
        train.train(ToyConfig(), tmp_path / "run", task=late, progress=False)
    # Data read from files is never deferred: a bad path fails at once.
    files = [*sets, "train.data_source=shards", "train.data_path=/nonexistent/x"]
    with pytest.raises(data.DataError, match="broken generator"):
        task_lib.make_task(_config.load_config("tiny", files), background=True)


def test_the_carplan_example_batch_is_shaped_like_its_training_batches(tmp_path):
    sets = ["train.train_samples=8", "train.eval_size=0", f"train.cache_dir={tmp_path}"]
    task = task_lib.make_task(_config.load_config("tiny", sets), background=True)
    example = task.example_batch()  # before the data is there
    real = next(task.train_batches(0))

    def signature(batch):
        return [(np.shape(x), np.asarray(x).dtype) for x in jax.tree.leaves(batch)]

    assert jax.tree.structure(example) == jax.tree.structure(real)
    assert signature(example) == signature(real)
    assert len(signature(real)) > 20


def test_make_task_hands_out_one_set_of_functions_per_config(tmp_path):
    sets = ["train.train_samples=0", "train.synthetic_pool=2", "train.eval_size=0"]
    sets.append(f"train.cache_dir={tmp_path}")
    a = task_lib.make_task(_config.load_config("tiny", sets))
    b = task_lib.make_task(_config.load_config("tiny", sets))
    c = task_lib.make_task(_config.load_config("tiny", [*sets, "model.dim=8"]))
    for name in ("init_params", "loss_fn", "eval_fn", "export_params"):
        assert getattr(a, name) is getattr(b, name), name
        assert getattr(a, name) is not getattr(c, name), name


def test_config_mismatch_with_checkpoint_is_an_error(tmp_path):
    config = ToyConfig()
    short = dataclasses.replace(
        config, train=dataclasses.replace(config.train, num_steps=4)
    )
    train.train(short, tmp_path, task=toy_task(short), progress=False)
    other = dataclasses.replace(short, model=ToyModel(width=5))
    with pytest.raises(train.TrainingError, match=r"model\.width: checkpoint 4"):
        train.train(other, tmp_path, task=toy_task(other), progress=False)
    # train/optim changes are allowed (and noted in the log).
    longer = dataclasses.replace(
        config, optim=dataclasses.replace(config.optim, learning_rate=0.01)
    )
    train.train(longer, tmp_path, task=toy_task(longer), progress=False)
    notes = [e for e in _read_log(tmp_path) if e["event"] == "resume"][0]["changes"]
    assert any(n.startswith("optim.learning_rate") for n in notes)


def test_nan_loss_stops_names_the_term_and_dumps(tmp_path):
    config = ToyConfig()
    with pytest.raises(train.NonFiniteLossError, match="mse") as info:
        train.train(config, tmp_path, task=toy_task(config, nan_at=5), progress=False)
    assert "step 5" in str(info.value)
    dump = np.load(tmp_path / "nan_dump_step5.npz")
    assert "params['dense']['kernel']" in dump.files
    assert "batch['x']" in dump.files
    assert not np.isfinite(dump["metrics/mse"])
    assert "l1" not in str(info.value).split(":")[1].split("(")[0]


def test_batch_must_divide_by_devices(tmp_path):
    # Two simulated devices in a child process (this process has one).
    out = tmp_path / "out.json"
    env = _child_env(XLA_FLAGS="--xla_force_host_platform_device_count=2")
    subprocess.run(
        [sys.executable, str(THIS), "divisible", str(tmp_path / "run"), str(out)],
        env=env,
        cwd=ROOT,
        check=True,
        timeout=300,
    )
    res = json.loads(out.read_text())
    assert res["devices"] == 2
    assert res["error"] == "TrainingError", res
    assert "batch_size=3 must be divisible" in res["message"], res
    assert "(2)" in res["message"], res
    assert res["even_steps"] == 2  # batch 4 on 2 devices trains


def test_train_config_validation():
    with pytest.raises(ValueError, match="data_source"):
        train.TrainConfig(data_source="tfds")
    with pytest.raises(ValueError, match="batch_size"):
        train.TrainConfig(batch_size=0)


# ----------------------------------------------------------------------------
# Subprocess children (multi-device and kill-and-resume).


def _child_env(**extra) -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = f"{ROOT}{os.pathsep}{env.get('PYTHONPATH', '')}"
    env["JAX_PLATFORMS"] = "cpu"
    if "XLA_FLAGS" in extra:  # added to the suite's flags (conftest), not instead
        extra["XLA_FLAGS"] = f"{env.get('XLA_FLAGS', '')} {extra['XLA_FLAGS']}"
    env.update(extra)
    return env


def _child_devices(out: str) -> None:
    """Loss and gradients of one global batch on 1 device and on 2 devices."""
    assert jax.device_count() == 2, jax.devices()
    config = ToyConfig()
    results = {}
    for n in (1, 2):
        state, step_fn, task = _state_and_step(config)
        batch = next(task.train_batches(0))
        mesh = parallel.make_mesh(n)
        state = jax.device_put(state, parallel.replicated(mesh))
        jitted = train_step.jit_train_step(step_fn, mesh)
        sharded = parallel.shard_batch(batch, mesh)
        assert len(sharded["x"].sharding.device_set) == n
        losses = []
        for _ in range(3):
            state, m = jitted(state, sharded)
            losses.append(float(m["loss"]))
        results[n] = {
            "losses": losses,
            "kernel": np.asarray(state.params["dense"]["kernel"]).tolist(),
        }
    pathlib.Path(out).write_text(json.dumps(results))


def _child_train(workdir: str, sleep: str) -> None:
    config = ToyConfig()
    config = dataclasses.replace(
        config,
        train=dataclasses.replace(
            config.train, num_steps=40, ckpt_every=5, eval_every=0
        ),
    )
    train.train(
        config, workdir, task=toy_task(config, sleep=float(sleep)), progress=False
    )


def _child_divisible(workdir: str, out: str) -> None:
    """batch_size 3 on 2 devices is refused before training; 4 trains."""
    config = ToyConfig()
    res = {"devices": jax.device_count(), "error": None, "message": ""}
    bad = dataclasses.replace(
        config, train=dataclasses.replace(config.train, batch_size=3)
    )
    try:
        train.train(bad, workdir + "-bad", task=toy_task(bad), progress=False)
    except Exception as e:  # reported to the parent test
        res["error"], res["message"] = type(e).__name__, str(e)
    good = dataclasses.replace(
        config, train=dataclasses.replace(config.train, batch_size=4)
    )
    summary = train.train(
        good, workdir, task=toy_task(good), progress=False, stop_after=2
    )
    res["even_steps"] = summary["step"]
    pathlib.Path(out).write_text(json.dumps(res))


def test_two_fake_devices_match_one_device(tmp_path):
    out = tmp_path / "out.json"
    env = _child_env(XLA_FLAGS="--xla_force_host_platform_device_count=2")
    subprocess.run(
        [sys.executable, str(THIS), "devices", str(out)],
        env=env,
        cwd=ROOT,
        check=True,
        timeout=300,
    )
    res = json.loads(out.read_text())
    np.testing.assert_allclose(res["1"]["losses"], res["2"]["losses"], rtol=1e-5)
    np.testing.assert_allclose(
        res["1"]["kernel"], res["2"]["kernel"], rtol=1e-5, atol=1e-7
    )


@pytest.mark.slow
def test_sigkill_then_resume_matches_uninterrupted_run(tmp_path):
    env = _child_env()
    full, killed = tmp_path / "full", tmp_path / "killed"
    ref = subprocess.Popen(
        [sys.executable, str(THIS), "train", str(full), "0"], env=env, cwd=ROOT
    )
    proc = subprocess.Popen(
        [sys.executable, str(THIS), "train", str(killed), "0.1"], env=env, cwd=ROOT
    )
    log = killed / "log.jsonl"
    # Generous: a busy machine may take long to start the child (not a timing test).
    deadline = time.time() + 600
    while time.time() < deadline:
        steps = [e["step"] for e in _safe_log(log) if e.get("event") == "train"]
        # Past step 13 and the (asynchronous) step-10 save finished: on a busy
        # machine it can still be in flight three steps later.
        if steps and max(steps) >= 13 and (killed / "checkpoints" / "10").is_dir():
            break
        time.sleep(0.05)
    else:
        proc.kill()
        pytest.fail("the training child never reached step 13 with step 10 saved")
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    assert proc.returncode == -signal.SIGKILL
    ckpts = checkpointing.open_manager(killed / "checkpoints", read_only=True)
    last = checkpointing.latest_step(ckpts)
    ckpts.close()
    assert last is not None and last >= 10  # nothing lost beyond the last checkpoint
    subprocess.run(
        [sys.executable, str(THIS), "train", str(killed), "0"],
        env=env,
        cwd=ROOT,
        check=True,
        timeout=300,
    )
    assert ref.wait(timeout=300) == 0
    a, b = _train_losses(full), _train_losses(killed)
    assert sorted(a) == sorted(b) == list(range(1, 41))
    resume = [e for e in _read_log(killed) if e["event"] == "resume"]
    assert resume and resume[0]["step"] == last
    for step in range(1, 41):
        assert a[step] == b[step], (step, a[step], b[step])


def _safe_log(path: pathlib.Path) -> list[dict]:
    if not path.exists():
        return []
    out = []
    for line in path.read_text().splitlines():
        try:
            out.append(json.loads(line))
        except json.JSONDecodeError:
            pass
    return out


# ----------------------------------------------------------------------------
# The CarPLAN `tiny` config end to end (real model, features, synthetic data).

_TINY_SET = [
    # A pool as large as the batch, unshuffled: every step sees the same batch.
    "train.train_samples=0",
    "train.closed_loop_every=0",
    "train.synthetic_pool=4",
    "train.shuffle=false",
    "train.batch_size=4",
    "train.eval_size=4",
    "train.eval_batch_size=4",
    "train.eval_every=0",
    "train.ckpt_every=2",
    "train.num_steps=5",
    "train.log_every=1",
]


def _child_carplan(workdir: str, out: str) -> None:
    """Tiny CarPLAN: 3 steps, then resume to 5 via the CLI."""
    sets = _TINY_SET + [f"train.cache_dir={workdir}/cache"]
    cfg = _config.load_config("tiny", sets)
    run = pathlib.Path(workdir) / "run"
    t0 = time.perf_counter()
    first = train.train(cfg, run, progress=False, stop_after=3)
    t1 = time.perf_counter()
    argv = ["train", "--config", "tiny", "--workdir", str(run), "--no-progress"]
    for item in sets:
        argv += ["--set", item]
    rc = train_cli.main(argv)
    t2 = time.perf_counter()
    # The same 5 steps without interruption: the same final state, bit for bit.
    full = pathlib.Path(workdir) / "full"
    train.train(cfg, full, progress=False)
    from carplan_jax import policy  # noqa: PLC0415

    init = lambda key: policy.init_train(key, cfg)
    step_a, state_a = _final_state(run, init, cfg)
    step_b, state_b = _final_state(full, init, cfg)
    diff = max(
        float(np.max(np.abs(np.asarray(x) - np.asarray(y)), initial=0.0))
        for x, y in zip(jax.tree.leaves(state_a), jax.tree.leaves(state_b), strict=True)
    )
    same_tree = jax.tree.structure(state_a) == jax.tree.structure(state_b)
    opt_leaves = len(jax.tree.leaves(state_a.opt_state))
    pathlib.Path(out).write_text(
        json.dumps(
            {
                "first": first["step"],
                "rc": rc,
                "times": [t1 - t0, t2 - t1],
                "final_steps": [step_a, step_b],
                "same_tree": same_tree,
                "opt_leaves": opt_leaves,
                "max_state_diff": diff,
            }
        )
    )


@pytest.mark.slow
def test_tiny_carplan_trains_resumes_and_exports(tmp_path):
    out = tmp_path / "out.json"
    env = _child_env(JAX_COMPILATION_CACHE_DIR=str(tmp_path / "xla_cache"))
    env["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] = "0"
    env["JAX_DISABLE_MOST_OPTIMIZATIONS"] = "1"
    subprocess.run(
        [sys.executable, str(THIS), "carplan", str(tmp_path), str(out)],
        env=env,
        cwd=ROOT,
        check=True,
        timeout=1800,
    )
    res = json.loads(out.read_text())
    assert res["first"] == 3 and res["rc"] == 0
    # Resumed (3 + 2 steps) == uninterrupted (5): params and optimizer state.
    assert res["final_steps"] == [5, 5] and res["same_tree"]
    assert res["opt_leaves"] > 0
    assert res["max_state_diff"] == 0.0, res
    run = tmp_path / "run"
    log = _read_log(run)
    resume = [e for e in log if e["event"] == "resume"]
    assert len(resume) == 1 and resume[0]["step"] == 3
    train_steps = [e for e in log if e["event"] == "train"]
    assert [e["step"] for e in train_steps] == [1, 2, 3, 4, 5]
    for e in train_steps:
        for term in ("loss", "reg", "cls", "disp", "bal", "grad_norm", "lr"):
            assert np.isfinite(e[term]), (term, e)
    # The same batch every step: the loss goes down.
    losses = [e["loss"] for e in train_steps]
    assert losses[-1] < losses[0], losses
    val = [e for e in log if e["event"] == "val"]
    assert val and {
        "val/ade",
        "val/fde",
        "val/min_ade",
        "val/score_acc",
        "val/disp",
        "val/moe_load_max",
    } <= set(val[-1])
    assert val[-1]["val/min_ade"] <= val[-1]["val/ade"] + 1e-6
    params, cfg = checkpointing.load_policy(run / "policy")
    assert "disp_head" not in params and set(params) >= {"encoder", "decoder"}
    assert cfg["model"]["dim"] == 16
    print("child times (first run, resumed run):", res["times"])


def test_cli_rejects_a_bad_config_key(tmp_path, capsys):
    rc = train_cli.main(
        [
            "train",
            "--config",
            "tiny",
            "--workdir",
            str(tmp_path),
            "--set",
            "model.no_such_key=3",
        ]
    )
    assert rc == 2
    assert "model.no_such_key" in capsys.readouterr().err


def test_cli_reports_an_unreadable_data_path(tmp_path, capsys):
    rc = train_cli.main(
        [
            "--config",
            "tiny",
            "--workdir",
            str(tmp_path),
            "--set",
            "train.data_source=womd",
            "--set",
            f"train.data_path={tmp_path}/missing-*.tfrecord",
        ]
    )
    assert rc == 1
    err = capsys.readouterr().err
    assert "missing-*.tfrecord" in err and "no readable data files" in err


def test_cli_config_mismatch_message_names_keys():
    from carplan_jax import config as _config

    saved = _config.to_dict(_config.load_config("tiny", []))
    current = _config.to_dict(
        _config.load_config("tiny", ["model.dim=32", "train.num_steps=99"])
    )
    with pytest.raises(
        train.TrainingError, match=r"model\.dim: checkpoint 16 != config 32"
    ):
        train.check_resume_config(saved, current)
    notes = train.check_resume_config(
        saved, _config.to_dict(_config.load_config("tiny", ["train.num_steps=99"]))
    )
    assert notes == ["train.num_steps: 10 -> 99"]
    assert _config.PRESETS


def test_load_config_accepts_names_and_paths():
    a = _config.load_config("tiny", [])
    b = _config.load_config("configs/tiny.py", [])
    c = _config.load_config(str(ROOT / "configs" / "tiny.py"), ["train.seed=3"])
    assert a == b and c.train.seed == 3
    assert isinstance(a.train, train.TrainConfig)
    assert isinstance(a.optim, optim.OptimConfig)


if __name__ == "__main__":
    os.environ.setdefault("JAX_PLATFORMS", "cpu")
    if sys.argv[1] == "devices":
        _child_devices(sys.argv[2])
    elif sys.argv[1] == "train":
        _child_train(sys.argv[2], sys.argv[3])
    elif sys.argv[1] == "carplan":
        _child_carplan(sys.argv[2], sys.argv[3])
    elif sys.argv[1] == "divisible":
        _child_divisible(sys.argv[2], sys.argv[3])
