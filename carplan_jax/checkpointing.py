"""Checkpoints with orbax (the only module in the project that imports orbax).

A training checkpoint is one orbax step directory holding three items:
`state` (the whole `TrainState`: step, params, optimizer state, base key),
`config` (the experiment config as JSON) and `data` (the data iterator position
as JSON). Retention keeps the last N checkpoints plus the best N by a validation
metric. `export_policy` writes the policy params (no DispHead) plus the config
for embedding, and the auxiliary prediction head beside them when there is one;
`load_policy` / `load_predictor` read them back; `restore_params` reads a kept
checkpoint's params without building the model.
"""

from __future__ import annotations

import contextlib
import json
import logging
import math
import pathlib
import shutil
from typing import Any

import jax
import numpy as np
import orbax.checkpoint as ocp

_POLICY_ITEM = "params"
_POLICY_CONFIG = "config.json"
_PREDICTOR_ITEM = "predictor"


class CheckpointError(RuntimeError):
    """A checkpoint cannot be read, or does not fit the current run."""


def open_manager(
    directory: str | pathlib.Path,
    *,
    keep_last: int = 3,
    keep_best: int = 1,
    best_metric: str = "val/ade",
    best_mode: str = "min",
    read_only: bool = False,
) -> ocp.CheckpointManager:
    """Opens (creating if needed) a checkpoint directory.

    The caller decides when to save (periodic, best, final); every `save` call
    writes. Retention: a step is kept while it is among the `keep_last` newest or
    among the `keep_best` best by `metrics[best_metric]` (steps saved without that
    metric only count as "latest").

    Args:
      directory: where step directories live (absolute or relative path).
      keep_last: number of most recent checkpoints kept (>= 1).
      keep_best: number of best-by-validation checkpoints kept (>= 0).
      best_metric: key of the metrics dict passed to `save` used for ranking.
      best_mode: 'min' (lower is better, e.g. ADE) or 'max'.
      read_only: open without creating or deleting anything.

    Returns:
      An orbax `CheckpointManager`; close it (or use it as a context manager).
    """
    if keep_last < 1:
        raise ValueError(f"keep_last must be >= 1, got {keep_last}")
    if best_mode not in ("min", "max"):
        raise ValueError(f"best_mode must be 'min' or 'max', got {best_mode!r}")
    policies: list[Any] = [ocp.checkpoint_managers.LatestN(n=keep_last)]
    if keep_best > 0:
        policies.append(
            ocp.checkpoint_managers.BestN(
                get_metric_fn=lambda m: _metric_value(m, best_metric, best_mode),
                reverse=best_mode == "min",
                n=keep_best,
                keep_checkpoints_without_metrics=False,
            )
        )
    options = ocp.CheckpointManagerOptions(
        save_interval_steps=0 if read_only else 1,
        # best_fn makes orbax persist the metrics of each step beside it, so the
        # BestN policy still knows them after a restart.
        best_fn=lambda m: _metric_value(m, best_metric, best_mode),
        best_mode=best_mode,
        preservation_policy=ocp.checkpoint_managers.AnyPreservationPolicy(policies),
        create=not read_only,
        read_only=read_only,
        enable_async_checkpointing=True,
    )
    path = pathlib.Path(directory).absolute()
    # Handlers registered up front: reading metadata (the resume pre-check)
    # before any save/restore would otherwise warn, for every item, that it
    # "was found in the checkpoint, but could not be restored".
    registry = ocp.handlers.DefaultCheckpointHandlerRegistry()
    for name, handler in (
        ("state", ocp.StandardCheckpointHandler),
        ("config", ocp.JsonCheckpointHandler),
        ("data", ocp.JsonCheckpointHandler),
    ):
        for args_cls in _ARGS[name]:
            registry.add(name, args_cls, handler)
    with _without_read_only_warning():
        return ocp.CheckpointManager(path, options=options, handler_registry=registry)


class _DropReadOnlyWarning(logging.Filter):
    def filter(self, record: logging.LogRecord) -> bool:
        return not str(record.msg).startswith("Given directory is read only")


@contextlib.contextmanager
def _without_read_only_warning():
    """Orbax warns on every read-only open (the mode asked for: not news)."""
    logger, drop = logging.getLogger("absl"), _DropReadOnlyWarning()
    logger.addFilter(drop)
    try:
        yield
    finally:
        logger.removeFilter(drop)


_ARGS = {
    "state": (ocp.args.StandardSave, ocp.args.StandardRestore),
    "config": (ocp.args.JsonSave, ocp.args.JsonRestore),
    "data": (ocp.args.JsonSave, ocp.args.JsonRestore),
}


def _metric_value(metrics: Any, name: str, mode: str) -> float:
    worst = math.inf if mode == "min" else -math.inf
    if not metrics or name not in metrics:
        return worst
    value = float(metrics[name])
    return value if math.isfinite(value) else worst


def save(
    manager: ocp.CheckpointManager,
    step: int,
    state: Any,
    config: dict[str, Any],
    data_state: dict[str, Any],
    metrics: dict[str, float] | None = None,
) -> bool:
    """Writes one checkpoint (asynchronously; see `wait`).

    Args:
      manager: from `open_manager`.
      step: the step number of the directory (usually `state.step`).
      state: the `TrainState` pytree (may be sharded/replicated jax arrays).
      config: JSON-serialisable experiment config.
      data_state: JSON-serialisable data iterator position (e.g. `{'step': 10}`).
      metrics: scalar metrics of this step (validation ones rank `best`).

    Returns:
      True if a checkpoint was started (False when `step` already exists).
    """
    if step in manager.all_steps():
        return False
    # An empty dict (not None) for steps without validation: ranked last by the
    # best-N policy, and orbax does not warn about a missing tracked metric.
    clean_metrics = {k: float(v) for k, v in (metrics or {}).items()}
    return manager.save(
        step,
        args=ocp.args.Composite(
            state=ocp.args.StandardSave(state),
            config=ocp.args.JsonSave(config),
            data=ocp.args.JsonSave(data_state),
        ),
        metrics=clean_metrics,
        force=True,
    )


def latest_step(manager: ocp.CheckpointManager) -> int | None:
    """The newest complete checkpoint step, or None."""
    return manager.latest_step()


def all_steps(manager: ocp.CheckpointManager) -> list[int]:
    """All complete checkpoint steps, ascending."""
    return sorted(manager.all_steps())


def best_step(
    manager: ocp.CheckpointManager, best_metric: str = "val/ade", best_mode: str = "min"
) -> int | None:
    """The kept step with the best `best_metric`, or None if none has it."""
    best, best_value = None, None
    for step in all_steps(manager):
        metrics = manager.metrics(step)
        if not metrics or best_metric not in metrics:
            continue
        value = _metric_value(metrics, best_metric, best_mode)
        better = best_value is None or (
            value < best_value if best_mode == "min" else value > best_value
        )
        if better:
            best, best_value = step, value
    return best


def restore_config(manager: ocp.CheckpointManager, step: int) -> dict[str, Any]:
    """Reads only the config JSON of checkpoint `step`."""
    try:
        out = manager.restore(
            step, args=ocp.args.Composite(config=ocp.args.JsonRestore())
        )
    except Exception as e:  # orbax raises several types for missing/corrupt items
        raise CheckpointError(
            f"cannot read the config of checkpoint {step} in {manager.directory}: {e}"
        ) from e
    return dict(out["config"])


def restore(
    manager: ocp.CheckpointManager, step: int, abstract_state: Any
) -> tuple[Any, dict[str, Any], dict[str, Any]]:
    """Restores `(state, config, data_state)` of checkpoint `step`.

    Args:
      manager: from `open_manager`.
      step: the checkpoint step.
      abstract_state: pytree of `jax.ShapeDtypeStruct` (optionally with
        `sharding`) giving the structure, shapes and placement to restore into;
        e.g. `train_state.abstract(...)`.

    Returns:
      The restored state, config dict and data-iterator position.

    Raises:
      CheckpointError: when the saved state does not fit `abstract_state`
        (different model sizes or optimizer structure) or cannot be read.
    """
    _precheck(manager, step, abstract_state)
    try:
        out = manager.restore(
            step,
            args=ocp.args.Composite(
                state=ocp.args.StandardRestore(abstract_state),
                config=ocp.args.JsonRestore(),
                data=ocp.args.JsonRestore(),
            ),
        )
    except Exception as e:
        raise CheckpointError(
            f"checkpoint {step} in {manager.directory} does not match the current "
            f"model/optimizer structure or cannot be read: {type(e).__name__}: {e}"
        ) from e
    _check_shapes(out["state"], abstract_state, step)
    return out["state"], dict(out["config"]), dict(out["data"])


def restore_params(manager: ocp.CheckpointManager, step: int) -> tuple[Any, dict]:
    """`(params, config)` of checkpoint `step` as saved, without a target structure.

    For exporting a kept checkpoint (e.g. the best by validation) where the model
    need not be built: the params come back as nested dicts of host arrays, the
    structure `export_policy` writes and `load_policy` reads.

    Raises:
      CheckpointError: when the step cannot be read.
    """
    try:
        out = manager.restore(
            step,
            args=ocp.args.Composite(
                state=ocp.args.StandardRestore(), config=ocp.args.JsonRestore()
            ),
        )
    except Exception as e:
        raise CheckpointError(
            f"cannot read checkpoint {step} in {manager.directory}: "
            f"{type(e).__name__}: {e}"
        ) from e
    return out["state"]["params"], dict(out["config"])


def _path_str(path: tuple) -> str:
    parts = []
    for p in path:
        for attr in ("key", "name", "idx"):
            if hasattr(p, attr):
                parts.append(str(getattr(p, attr)))
                break
    return "/".join(parts)


def _precheck(manager: ocp.CheckpointManager, step: int, abstract_state: Any) -> None:
    """Compares saved array shapes with the target before orbax reads anything."""
    try:
        meta = manager.item_metadata(step)["state"]
        tree = getattr(meta, "tree", meta)
    except Exception:  # noqa: BLE001 (no metadata: let restore decide)
        return
    saved = {
        _path_str(kp): tuple(leaf.shape)
        for kp, leaf in jax.tree_util.tree_leaves_with_path(
            tree, is_leaf=lambda x: hasattr(x, "shape")
        )
        if hasattr(leaf, "shape")
    }
    if not saved:  # metadata not readable here (e.g. read-only manager)
        return
    want = {
        _path_str(kp): tuple(leaf.shape)
        for kp, leaf in jax.tree_util.tree_leaves_with_path(abstract_state)
    }
    problems = [
        f"  {k}: checkpoint {saved[k]}, current config {want[k]}"
        for k in sorted(set(saved) & set(want))
        if saved[k] != want[k]
    ]
    problems += [
        f"  {k}: only in the checkpoint" for k in sorted(set(saved) - set(want))
    ]
    problems += [
        f"  {k}: missing in the checkpoint" for k in sorted(set(want) - set(saved))
    ]
    if problems:
        shown = "\n".join(problems[:12])
        more = f"\n  ... and {len(problems) - 12} more" if len(problems) > 12 else ""
        raise CheckpointError(
            f"checkpoint {step} in {manager.directory} does not match the current "
            f"model/optimizer:\n{shown}{more}"
        )


def _check_shapes(restored: Any, abstract_state: Any, step: int) -> None:
    want = jax.tree_util.tree_leaves_with_path(abstract_state)
    got = jax.tree_util.tree_leaves(restored)
    for (path, w), g in zip(want, got, strict=True):
        if tuple(w.shape) != tuple(np.shape(g)):
            raise CheckpointError(
                f"checkpoint {step}: {jax.tree_util.keystr(path)} has shape "
                f"{tuple(np.shape(g))}, the current config needs {tuple(w.shape)}"
            )


def wait(manager: ocp.CheckpointManager) -> None:
    """Blocks until pending asynchronous saves are committed."""
    manager.wait_until_finished()


def export_policy(
    params: Any, path: str | pathlib.Path, config: dict[str, Any] | None = None
) -> pathlib.Path:
    """Writes the policy params (no DispHead) and the config for embedding.

    Args:
      params: either the training params `{'policy': ..., 'disp_head': ...,
        'predictor': ...}` (`'policy'` is written, and a non-empty
        `'predictor'`, the auxiliary agent-prediction head, beside it, for the
        post-processing's agent forecasts; see `load_predictor`) or the policy
        params themselves.
      path: output directory (created; an existing export is replaced).
      config: JSON-serialisable experiment config saved as `config.json`.

    With several processes every one must call it (orbax synchronises them);
    process 0 writes.

    Returns:
      The absolute export directory.
    """
    path = pathlib.Path(path).absolute()
    policy = params["policy"] if _has_key(params, "policy") else params
    policy = jax.tree.map(np.asarray, policy)
    predictor = params.get("predictor") if _has_key(params, "policy") else None
    path.mkdir(parents=True, exist_ok=True)
    with ocp.StandardCheckpointer() as ckptr:
        ckptr.save(path / _POLICY_ITEM, policy, force=True)
        if predictor:
            predictor = jax.tree.map(np.asarray, predictor)
            ckptr.save(path / _PREDICTOR_ITEM, predictor, force=True)
        elif jax.process_index() == 0 and (path / _PREDICTOR_ITEM).exists():
            shutil.rmtree(path / _PREDICTOR_ITEM)  # a stale head of an older export
        ckptr.wait_until_finished()
    if jax.process_index() == 0:
        (path / _POLICY_CONFIG).write_text(json.dumps(config or {}, indent=2))
    return path


def load_policy(path: str | pathlib.Path) -> tuple[Any, dict[str, Any]]:
    """Reads an `export_policy` directory.

    Args:
      path: the export directory.

    Returns:
      `(policy_params, config_dict)`; params are host (numpy-backed) arrays.

    Raises:
      CheckpointError: when the directory is not a policy export.
    """
    path = pathlib.Path(path).absolute()
    if not (path / _POLICY_ITEM).exists():
        raise CheckpointError(f"{path} is not a policy export (no {_POLICY_ITEM}/)")
    with ocp.StandardCheckpointer() as ckptr:
        params = ckptr.restore(path / _POLICY_ITEM)
    config_file = path / _POLICY_CONFIG
    config = json.loads(config_file.read_text()) if config_file.exists() else {}
    return params, config


def load_predictor(path: str | pathlib.Path) -> Any | None:
    """The agent-prediction head's params of an `export_policy` directory, or
    None when the export has none (a model trained without
    `model.use_aux_prediction`, or an export written before heads were kept)."""
    path = pathlib.Path(path).absolute() / _PREDICTOR_ITEM
    if not path.exists():
        return None
    with ocp.StandardCheckpointer() as ckptr:
        return ckptr.restore(path)


def _has_key(tree: Any, key: str) -> bool:
    try:
        return key in tree
    except TypeError:
        return False
