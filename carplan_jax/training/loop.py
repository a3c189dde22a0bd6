"""Training: the loop of `train(config, workdir)`, validation, checkpoints, exports.

`train(config, workdir)` runs (or resumes) a run in `workdir`:

  workdir/config.json     the experiment config of the run
  workdir/log.jsonl       one JSON object per logged train step / validation,
                          and a `start` entry per started or resumed part: the
                          code commit, library versions, machine (`provenance`)
  workdir/checkpoints/    orbax checkpoints (last N + best by validation)
  workdir/policy/         policy-only export at the end (`checkpointing.load_policy`)
  workdir/policy_best/    the same for the best checkpoint by validation (closed
                          loop: dev AR[95:75]), see `export_selected_policy`
  workdir/nan_dump_*.npz  written when a loss goes NaN (then the run stops)

Runs of the same task in one process (a resume after `stop_after`, a repeated
run) reuse its traced and compiled programs (`_programs`); `train.fast_compile`
compiles them for compile speed (`xla_options`).

The parts live in their own modules of `carplan_jax.training`: the pure, jitted
step in `step`, devices and sharding in `parallel`, what is trained (model,
loss, data, validation) in `task`; the `carplan train` command is
`carplan_jax.cli.train`, the config schema (`TrainConfig`, `OptimConfig`) is
`carplan_jax.config`.
"""

from __future__ import annotations

import collections
import dataclasses
import json
import math
import os
import pathlib
import time
from collections.abc import Callable, Iterable
from typing import Any, NamedTuple

import jax
import numpy as np

from carplan_jax import checkpointing, data
from carplan_jax import config as _config
from carplan_jax.config import TrainConfig
from carplan_jax.training import optim, parallel, provenance, xla_options
from carplan_jax.training import state as train_state
from carplan_jax.training.step import jit_train_step, make_train_step
from carplan_jax.training.task import Task, in_background, make_task

__all__ = [
    "CLOSED_LOOP_SELECT",
    "NonFiniteLossError",
    "Task",
    "TrainConfig",
    "TrainingError",
    "check_resume_config",
    "export_selected_policy",
    "logged_validation",
    "make_task",
    "restore_selected",
    "selection_metric",
    "train",
]

# With closed-loop validation the best checkpoint has the highest dev AR[95:75]
# (ties: lower OR); see `evaluation.SELECT_KEY`.
CLOSED_LOOP_SELECT = "dev/select"
# Config sections whose change between a checkpoint and the current run breaks the
# restored parameters or their meaning (the sections a saved policy plans with);
# other sections (train, optim, name) may change on resume (e.g. more steps).
_STRICT_SECTIONS = _config.PLANNING_SECTIONS


class TrainingError(RuntimeError):
    """A run cannot start or continue (bad data path, config mismatch, NaN)."""


class NonFiniteLossError(TrainingError):
    """A loss term became NaN/inf; a debug dump was written."""


# ----------------------------------------------------------------------------
# Config plumbing (a config's `optim`/`train` may also be plain dicts or other
# dataclasses with the same fields, e.g. a stand-in config in tests).


def _coerce(section: Any, cls: type) -> Any:
    if isinstance(section, cls):
        return section
    if section is None:
        return cls()
    if dataclasses.is_dataclass(section):
        values = dataclasses.asdict(section)
    else:
        values = dict(section)
    names = {f.name for f in dataclasses.fields(cls)}
    renamed = {"grad_clip_norm": "grad_clip"}
    kwargs = {renamed.get(k, k): v for k, v in values.items()}
    return cls(**{k: v for k, v in kwargs.items() if k in names})


def optim_config(config: Any) -> optim.OptimConfig:
    """The `optim.OptimConfig` of an experiment config (converted if needed)."""
    return _coerce(getattr(config, "optim", None), optim.OptimConfig)


def train_config(config: Any) -> TrainConfig:
    """The `TrainConfig` of an experiment config (converted if needed)."""
    return _coerce(getattr(config, "train", None), TrainConfig)


def check_resume_config(saved: dict[str, Any], current: dict[str, Any]) -> list[str]:
    """Raises if a checkpoint's config is incompatible with the current one.

    Returns:
      Human-readable notes about allowed differences (train/optim settings).

    Raises:
      TrainingError: naming every differing key of the model/features/loss.
    """
    diffs = _config.differences(saved, current)
    strict = [d for d in diffs if d[0].split(".")[0] in _STRICT_SECTIONS]
    if strict:
        lines = "\n".join(
            f"  {k}: checkpoint {a!r} != config {b!r}" for k, a, b in strict
        )
        raise TrainingError(
            "the config does not match the checkpoint in this workdir:\n"
            f"{lines}\nuse a new --workdir, or the checkpoint's config "
            "(workdir/config.json)"
        )
    return [f"{k}: {a!r} -> {b!r}" for k, a, b in diffs]


# ----------------------------------------------------------------------------
# The train step.

# ----------------------------------------------------------------------------
# Logging helpers.


def _to_float(x: Any) -> float:
    return float(np.asarray(x))


def _nonfinite_terms(metrics: dict[str, float]) -> list[str]:
    return sorted(k for k, v in metrics.items() if not math.isfinite(v))


class _JsonLog:
    """Appends JSON lines; on resume drops entries past the restored step."""

    def __init__(self, path: pathlib.Path, resume_step: int | None):
        self.path = path
        if resume_step is not None and path.exists():
            kept = []
            for line in path.read_text().splitlines():
                try:
                    entry = json.loads(line)
                except json.JSONDecodeError:
                    continue  # a line cut by a kill
                if entry.get("step", 0) <= resume_step:
                    kept.append(line)
            path.write_text("".join(k + "\n" for k in kept))
        elif resume_step is None and path.exists():
            path.unlink()
        self._file = open(path, "a")  # noqa: SIM115

    def write(self, entry: dict[str, Any]) -> None:
        self._file.write(json.dumps(entry) + "\n")
        self._file.flush()

    def close(self) -> None:
        self._file.close()


def _dump_nonfinite(
    workdir: pathlib.Path, step: int, params: Any, batch: Any, metrics: dict
) -> pathlib.Path:
    path = workdir / f"nan_dump_step{step}.npz"
    arrays: dict[str, np.ndarray] = {}
    for prefix, tree in (("params", params), ("batch", batch)):
        for kp, leaf in jax.tree_util.tree_leaves_with_path(tree):
            arrays[prefix + jax.tree_util.keystr(kp)] = np.asarray(leaf)
    for k, v in metrics.items():
        arrays[f"metrics/{k}"] = np.asarray(v)
    np.savez(path, **arrays)
    return path


def evaluate(
    eval_step: Callable, params: Any, batches: Iterable[tuple[Any, np.ndarray]], mesh
) -> dict[str, float]:
    """Weighted means of per-example validation metrics over the held-out set.

    `eval_step(params, batch)` returns `{name: values [B]}` or
    `{name: (values [B], weights [B])}` for the global batch (replicated);
    `valid` is this host's slice of the padding mask (padded examples count 0).
    """
    sums: dict[str, float] = {}
    weights: dict[str, float] = {}
    for batch, valid in batches:
        out = jax.device_get(eval_step(params, parallel.shard_batch(batch, mesh)))
        v_mask = parallel.gather_hosts(np.asarray(valid, np.float64))
        for k, v in out.items():
            values, w = v if isinstance(v, tuple) else (v, 1.0)
            w = np.broadcast_to(np.asarray(w, np.float64), v_mask.shape) * v_mask
            values = np.asarray(values, np.float64)
            sums[k] = sums.get(k, 0.0) + float(np.sum(np.where(w > 0, values, 0) * w))
            weights[k] = weights.get(k, 0.0) + float(w.sum())
    return {
        f"val/{k}": (sums[k] / weights[k]) if weights[k] > 0 else float("nan")
        for k in sums
    }


# ----------------------------------------------------------------------------
# The compiled programs of a run, reused by later runs of the same task.


class _Programs(NamedTuple):
    tx: Any  # optax.GradientTransformation
    step_fn: Callable  # jitted `train_step(state, batch)`, state donated
    eval_step: Callable | None  # jitted `eval_fn(params, batch)`, or None
    init_state: Callable[[], train_state.TrainState]  # jitted, replicated


_PROGRAMS: collections.OrderedDict = collections.OrderedDict()
_PROGRAMS_KEPT = 2


def _programs(
    task: Task,
    ocfg: optim.OptimConfig,
    num_steps: int,
    seed: int,
    mesh,
    compiler_options: dict[str, Any] | None = None,
) -> _Programs:
    """The optimizer and the jitted step / validation / init of a run.

    The same task functions (`make_task` hands out one set per config), optimizer
    settings, length, seed and devices give the same jitted functions, so a run
    resumed or repeated in the same process (a resume after `stop_after`, an
    ablation's second call, the tests) reuses the traced and compiled programs.
    The last two sets are kept. `compiler_options` go to every `jax.jit`
    (`xla_options.compiler_options`).
    """
    has_eval = task.eval_fn is not None and task.eval_batches is not None
    key = (
        task.loss_fn,
        task.eval_fn if has_eval else None,
        task.init_params,
        ocfg,
        num_steps,
        seed,
        mesh.axis_names,
        tuple(d.id for d in mesh.devices.flat),
        tuple(sorted((compiler_options or {}).items())),
    )
    if key in _PROGRAMS:
        _PROGRAMS.move_to_end(key)
        return _PROGRAMS[key]
    tx, schedule = optim.make_optimizer(ocfg, num_steps)
    rep = parallel.replicated(mesh)
    eval_step = None
    if has_eval:
        # Replicated outputs: every host sees the whole batch's values (a
        # batch-sharded output could not be fetched across hosts).
        eval_step = jax.jit(
            task.eval_fn,
            in_shardings=(rep, parallel.batch_sharding(mesh)),
            out_shardings=rep,
            compiler_options=compiler_options,
        )
    programs = _Programs(
        tx=tx,
        step_fn=jit_train_step(
            make_train_step(task.loss_fn, tx, schedule), mesh, compiler_options
        ),
        eval_step=eval_step,
        init_state=jax.jit(
            lambda: train_state.init(task.init_params, tx, seed),
            out_shardings=rep,
            compiler_options=compiler_options,
        ),
    )
    _PROGRAMS[key] = programs
    while len(_PROGRAMS) > _PROGRAMS_KEPT:
        _PROGRAMS.popitem(last=False)
    return programs


# ----------------------------------------------------------------------------
# The loop.


def train(
    config: Any,
    workdir: str | os.PathLike,
    *,
    task: Task | None = None,
    progress: bool = True,
    num_devices: int | None = None,
    stop_after: int | None = None,
) -> dict[str, Any]:
    """Trains (or resumes training) and returns a summary.

    Args:
      config: an `ExperimentConfig` (or any config whose `train` / `optim`
        sections carry the fields of `config.TrainConfig` / `OptimConfig`).
      workdir: run directory; an existing checkpoint there is resumed.
      task: the model/data parts (default: `make_task(config)`, its synthetic
        data built in a background thread while the programs compile).
      progress: show a tqdm progress bar.
      num_devices: use only the first N local devices (default: all).
      stop_after: stop (with a final checkpoint) once this step is reached,
        without changing the schedule's length `train.num_steps`.

    Returns:
      `{'step', 'train': last averaged train metrics, 'val': last validation,
      'input_share', 'samples_per_s', 'resumed_from'}`, and `selected_step`
      (the checkpoint exported to `policy_best/`) when validating closed loop.

    Raises:
      TrainingError: config/checkpoint mismatch, unreadable data, NaN loss.
    """
    parallel.maybe_initialize_distributed()
    tcfg, ocfg = train_config(config), optim_config(config)
    workdir = pathlib.Path(workdir).absolute()
    workdir.mkdir(parents=True, exist_ok=True)
    cfg_dict = _config.to_dict(config)
    mesh = parallel.make_mesh(num_devices)
    if tcfg.batch_size % mesh.size:
        raise TrainingError(
            f"train.batch_size={tcfg.batch_size} must be divisible by the number "
            f"of devices ({mesh.size})"
        )
    if task is None:
        # A sample store written on first use takes minutes to hours: a bar.
        # Synthetic data is built in a thread while the programs compile.
        task = make_task(
            config, progress=progress and jax.process_index() == 0, background=True
        )

    programs = _programs(
        task,
        ocfg,
        tcfg.num_steps,
        tcfg.seed,
        mesh,
        xla_options.compiler_options(getattr(tcfg, "fast_compile", False)),
    )

    best_metric, best_mode = tcfg.best_metric, "min"
    if task.closed_loop_fn is not None and tcfg.closed_loop_every > 0:
        best_metric, best_mode = CLOSED_LOOP_SELECT, "max"
    manager = checkpointing.open_manager(
        workdir / "checkpoints",
        keep_last=tcfg.keep_last,
        keep_best=tcfg.keep_best,
        best_metric=best_metric,
        best_mode=best_mode,
    )
    try:
        return _run(
            config,
            cfg_dict,
            tcfg,
            workdir,
            task,
            programs,
            mesh,
            manager,
            progress,
            stop_after,
        )
    finally:
        checkpointing.wait(manager)
        manager.close()


def _run(
    config,
    cfg_dict,
    tcfg,
    workdir,
    task,
    programs,
    mesh,
    manager,
    progress,
    stop_after,
) -> dict[str, Any]:
    step_fn, eval_step = programs.step_fn, programs.eval_step
    rep = parallel.replicated(mesh)
    abstract = train_state.abstract(task.init_params, programs.tx, tcfg.seed)
    abstract = jax.tree.map(
        lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=rep), abstract
    )
    latest = checkpointing.latest_step(manager)
    notes: list[str] = []
    if latest is not None:
        saved_cfg = checkpointing.restore_config(manager, latest)
        notes = check_resume_config(saved_cfg, cfg_dict)

    def put(batch):
        return parallel.shard_batch(batch, mesh)

    end = tcfg.num_steps if stop_after is None else min(stop_after, tcfg.num_steps)
    step_compiled = None
    if task.example_batch is not None and (latest or 0) < end:
        # The step compiles in a thread, on an example batch, while the state
        # is initialised or restored and the data may still be being built:
        # the first real batch then finds the program compiled.
        step_compiled = in_background(
            lambda: step_fn.lower(abstract, put(task.example_batch())).compile(),
            "carplan-compile",
        )
    if latest is not None:
        state, _, data_state = checkpointing.restore(manager, latest, abstract)
        start_step = int(data_state.get("step", int(state.step)))
    else:
        state = programs.init_state()
        start_step = 0
    is_main = jax.process_index() == 0
    if is_main:
        (workdir / "config.json").write_text(json.dumps(cfg_dict, indent=2))
    log = _JsonLog(workdir / "log.jsonl", latest) if is_main else None
    if log is not None:
        # Which code, libraries and machine train this part of the run.
        log.write(
            {"step": start_step, "event": "start", "provenance": provenance.collect()}
        )
    if log is not None and latest is not None:
        log.write({"step": start_step, "event": "resume", "changes": notes})
    if step_compiled is not None:
        step_compiled()  # a failed compile raises here

    try:
        source = task.train_batches(start_step)
    except (OSError, ValueError) as e:
        raise TrainingError(f"cannot read the training data: {e}") from e
    prefetcher = data.Prefetcher(source, size=tcfg.prefetch, transform=put)

    bar = None
    if progress and is_main:
        from tqdm import tqdm  # noqa: PLC0415

        bar = tqdm(
            total=tcfg.num_steps,
            initial=start_step,
            desc="train",
            unit="step",
            dynamic_ncols=True,
        )

    last_val: dict[str, float] = {}
    window: dict[str, float] = {}
    window_n, window_t0 = 0, time.perf_counter()
    wait_total, step_total, timed_steps = 0.0, 0.0, 0
    last_train: dict[str, float] = {}
    step = start_step
    t_start = time.perf_counter()
    last_saved = latest

    def save(step_no: int, metrics: dict[str, float] | None) -> None:
        nonlocal last_saved
        if last_saved == step_no:
            return
        checkpointing.save(
            manager,
            step_no,
            state,
            cfg_dict,
            {"step": step_no, "seed": tcfg.seed},
            metrics=metrics,
        )
        last_saved = step_no

    closed_loop = task.closed_loop_fn is not None and tcfg.closed_loop_every > 0

    def validate(step_no: int, with_closed_loop: bool = False) -> dict[str, float]:
        if eval_step is None and not with_closed_loop:
            return {}
        t0 = time.perf_counter()
        val = {}
        if eval_step is not None:
            val = evaluate(eval_step, state.params, task.eval_batches(), mesh)
        if with_closed_loop:
            t1 = time.perf_counter()
            val.update(task.closed_loop_fn(state.params))
            val["dev/time_s"] = time.perf_counter() - t1
            if bar is not None:
                bar.write(
                    f"step {step_no}: dev AR[95:75] {val['dev/AR[95:75]']:.2f} "
                    f"OR {val['dev/OR']:.1f} CR {val['dev/CR']:.1f} "
                    f"PR {val['dev/PR']:.1f}"
                )
        if log is not None:
            log.write(
                {
                    "step": step_no,
                    "event": "val",
                    **val,
                    "time_s": time.perf_counter() - t0,
                }
            )
        return val

    try:
        while step < end:
            t0 = time.perf_counter()
            try:
                batch = next(prefetcher)
            except StopIteration:
                raise TrainingError(
                    f"the training data ran out at step {step}"
                ) from None
            except (OSError, data.DataError) as e:
                raise TrainingError(f"cannot read the training data: {e}") from e
            t1 = time.perf_counter()
            state, metrics = step_fn(state, batch)
            metrics = {k: _to_float(v) for k, v in jax.device_get(metrics).items()}
            t2 = time.perf_counter()
            step += 1
            if step > start_step + 1:  # the first step includes compilation
                wait_total += t1 - t0
                step_total += t2 - t0
                timed_steps += 1
            bad = _nonfinite_terms(metrics)
            if bad:
                host_batch = parallel.local_data(batch)
                dump = _dump_nonfinite(
                    workdir, step - 1, state.params, host_batch, metrics
                )
                if log is not None:
                    log.write({"step": step, "event": "nonfinite", "terms": bad})
                raise NonFiniteLossError(
                    f"non-finite loss at step {step - 1}: {', '.join(bad)} "
                    f"(loss={metrics.get('loss')}); parameters before the step, "
                    f"the batch and the metrics were saved to {dump}"
                )
            for k, v in metrics.items():
                window[k] = window.get(k, 0.0) + v
            window_n += 1
            if step % tcfg.log_every == 0 or step == end:
                dt = time.perf_counter() - window_t0
                last_train = {k: v / window_n for k, v in window.items()}
                entry = {
                    "step": step,
                    "event": "train",
                    **last_train,
                    "steps_per_s": window_n / max(dt, 1e-9),
                    "input_wait_s": prefetcher.stats.wait_s,
                }
                if log is not None:
                    log.write(entry)
                if bar is not None:
                    bar.set_postfix(
                        {
                            k: f"{last_train[k]:.3g}"
                            for k in ("loss", "reg", "cls", "disp")
                            if k in last_train
                        },
                        refresh=False,
                    )
                window, window_n, window_t0 = {}, 0, time.perf_counter()
            if bar is not None:
                bar.update(1)
            cl_now = closed_loop and step % tcfg.closed_loop_every == 0
            val_now = (tcfg.eval_every and step % tcfg.eval_every == 0) or cl_now
            if val_now and step < end:
                last_val = validate(step, cl_now)
            ckpt_now = tcfg.ckpt_every and step % tcfg.ckpt_every == 0
            if (ckpt_now or cl_now) and step < end:
                save(step, last_val if val_now else None)
        if step > start_step or last_saved != step:
            last_val = validate(step, closed_loop) or last_val
            save(step, last_val or None)
    finally:
        prefetcher.close()
        if bar is not None:
            bar.close()
    checkpointing.wait(manager)
    selected_step = None
    # Every process takes part (orbax's writes synchronise the hosts; the
    # primary one writes the files).
    if tcfg.export_policy:
        checkpointing.export_policy(
            task.export_params(jax.device_get(state.params)),
            workdir / "policy",
            cfg_dict,
        )
        if closed_loop:
            _, selected_step = export_selected_policy(workdir)
    input_share = wait_total / step_total if step_total > 0 else 0.0
    summary = {
        "step": step,
        "train": last_train,
        "val": last_val,
        "resumed_from": latest,
        "input_share": input_share,
        "step_time_s": step_total / timed_steps if timed_steps else None,
        "samples_per_s": (timed_steps * tcfg.batch_size / step_total)
        if step_total > 0
        else None,
        "producer_s_per_batch": prefetcher.stats.produce_s
        / max(prefetcher.stats.batches, 1),
        "wall_s": time.perf_counter() - t_start,
    }
    if selected_step is not None:
        summary["selected_step"] = selected_step
    if log is not None:
        log.write(
            {
                "step": step,
                "event": "done",
                **{k: v for k, v in summary.items() if k not in ("train", "val")},
            }
        )
        log.close()
    return summary


def logged_validation(workdir: str | os.PathLike, step: int | None) -> dict[str, Any]:
    """The `val` entry of `workdir/log.jsonl` at `step` ({} when there is none).

    The last one when a resumed run logged the step twice; lines cut by a kill
    are skipped.
    """
    log = pathlib.Path(workdir) / "log.jsonl"
    found: dict[str, Any] = {}
    if step is None or not log.exists():
        return found
    for line in log.read_text().splitlines():
        try:
            entry = json.loads(line)
        except json.JSONDecodeError:
            continue
        if entry.get("event") == "val" and entry.get("step") == step:
            found = entry
    return found


def selection_metric(cfg_dict: dict[str, Any]) -> tuple[str, str]:
    """`(metric, mode)` ranking a run's checkpoints, from its saved config dict."""
    tc = cfg_dict.get("train", {})
    if int(tc.get("closed_loop_every", 0) or 0) > 0 and int(
        tc.get("closed_loop_scenes", 0) or 0
    ):
        return CLOSED_LOOP_SELECT, "max"
    return str(tc.get("best_metric", TrainConfig.best_metric)), "min"


def restore_selected(
    workdir: str | os.PathLike, step: int | None = None
) -> tuple[Any, dict[str, Any], int]:
    """`(training params, saved config dict, step)` of a run's selected checkpoint.

    The selection is `export_selected_policy`'s: the best kept checkpoint by the
    run's validation metric, else the latest; `step` picks a kept one instead.
    The checkpoints are opened read-only (the run may still be going).

    Raises:
      TrainingError: `workdir` is no train workdir, it has no checkpoint, or
        `step` is not kept there.
    """
    workdir = pathlib.Path(workdir).absolute()
    if not ((workdir / "config.json").is_file() and (workdir / "checkpoints").is_dir()):
        raise TrainingError(
            f"{workdir} is not a train workdir (it has no config.json and checkpoints/)"
        )
    cfg_dict = json.loads((workdir / "config.json").read_text())
    metric, mode = selection_metric(cfg_dict)
    manager = checkpointing.open_manager(
        workdir / "checkpoints", best_metric=metric, best_mode=mode, read_only=True
    )
    try:
        kept = checkpointing.all_steps(manager)
        if step is not None and int(step) not in kept:
            raise TrainingError(
                f"step {step} is not a kept checkpoint of {workdir / 'checkpoints'} "
                f"(kept: {kept or 'none'})"
            )
        if step is None:
            step = checkpointing.best_step(manager, metric, mode)
        if step is None:
            step = checkpointing.latest_step(manager)
        if step is None:
            raise TrainingError(f"no checkpoint in {workdir / 'checkpoints'}")
        params, saved_cfg = checkpointing.restore_params(manager, step)
    finally:
        manager.close()
    return params, saved_cfg, int(step)


def export_selected_policy(
    workdir: str | os.PathLike,
    out: str | os.PathLike | None = None,
    step: int | None = None,
) -> tuple[pathlib.Path, int]:
    """Exports the policy of the run's best kept checkpoint by its validation metric.

    With closed-loop validation that is the highest dev AR[95:75] (the model
    selection of the recipe); otherwise the lowest `train.best_metric`. Falls back
    to the latest checkpoint when none was validated. Works on a finished run and
    on one stopped part-way (killed, or still running: the checkpoints are opened
    read-only).

    Args:
      workdir: a `train` workdir (with `config.json` and `checkpoints/`).
      out: export directory (default `workdir/policy_best`).
      step: export this kept checkpoint instead of the selected one.

    Returns:
      `(export directory, exported step)`.

    Raises:
      TrainingError: no checkpoint in `workdir`, or `step` is not kept there.
    """
    workdir = pathlib.Path(workdir).absolute()
    params, saved_cfg, step = restore_selected(workdir, step)
    path = checkpointing.export_policy(
        params, out or workdir / "policy_best", saved_cfg
    )
    return path, int(step)
