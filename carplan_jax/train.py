"""Training: the jitted train step, data parallelism, validation, the `train` command.

`train(config, workdir)` runs (or resumes) a run in `workdir`:

  workdir/config.json     the experiment config of the run
  workdir/log.jsonl       one JSON object per logged train step / validation
  workdir/checkpoints/    orbax checkpoints (last N + best by validation)
  workdir/policy/         policy-only export at the end (`checkpointing.load_policy`)
  workdir/policy_best/    the same for the best checkpoint by validation (closed
                          loop: dev AR[95:75]), see `export_selected_policy`
  workdir/nan_dump_*.npz  written when a loss goes NaN (then the run stops)

The train step is one pure function `train_step(state, batch) -> (state, metrics)`
jitted with `donate_argnums=0`; on several devices the batch is sharded on its
leading axis over a 1-D `('data',)` mesh and the state is replicated (no pmap).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import pathlib
import sys
import time
from collections.abc import Callable, Iterable, Iterator, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import optax
from jax.sharding import NamedSharding
from jax.sharding import PartitionSpec as P

from carplan_jax import checkpointing, data, optim, train_state

DATA_SOURCES = ("synthetic", "shards", "womd")
# With closed-loop validation the best checkpoint has the highest dev AR[95:75]
# (ties: lower OR); see `evaluate.SELECT_KEY`.
CLOSED_LOOP_SELECT = "dev/select"
# Config sections whose change between a checkpoint and the current run breaks the
# restored parameters or their meaning; other sections (train, optim, name) may
# change on resume (e.g. more steps).
_STRICT_SECTIONS = ("model", "features", "loss")


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """The training loop and its data.

    Attributes:
      batch_size: global batch size (all devices and hosts together).
      num_steps: total optimizer steps of the run (the schedule's length).
      seed: run seed (params init, per-step RNG, data order).
      log_every: steps between progress-bar/log updates of averaged metrics.
      eval_every: steps between validations (0: only at the end).
      ckpt_every: steps between periodic checkpoints (a final one is always saved).
      keep_last: most recent checkpoints kept.
      keep_best: best-by-validation checkpoints kept.
      best_metric: validation metric ranking checkpoints (lower is better).
      eval_size: scenes in the fixed held-out validation set.
      eval_batch_size: batch size of validation.
      data_source: 'synthetic' (fresh generated scenes), 'shards' (saved
        `waymax_lite.io` shards) or 'womd' (WOMD TFRecords).
      data_path: glob(s), comma-separated, of shard/WOMD files (train).
      eval_data_path: glob of validation files for 'shards'/'womd' (default:
        the first `eval_size` scenes of `data_path`, which training then skips).
      synthetic_pool: 'synthetic' source: size of the fixed pool of generated
        train-split scenes trained on for many epochs (generated once and
        cached as ready samples); 0 generates fresh scenes every step (exact
        but generation-bound: ~0.3 s per scene on one core).
      cache_dir: where ready sample tables are cached ('' = ~/.cache/carplan_jax).
      shuffle: shuffle finite sources every epoch.
      prefetch: batches prepared ahead on the background thread.
      num_workers: processes generating synthetic scenes (1 = in-process).
      export_policy: write the policy-only params to `workdir/policy` at the end.
      train_samples: 'synthetic' source: distinct training samples written once
        to an on-disk sample store (`data.write_sample_store`) and reused by
        later runs; 0 uses `synthetic_pool` instead.
      windows_per_scene: samples per generated episode (91-step windows).
      window_stride: steps between the windows of one episode.
      scenes_per_shard: generated episodes per store shard.
      closed_loop_every: steps between closed-loop validations on
        `synthetic-dev` (0: none); with it the best checkpoint is the one with
        the highest closed-loop AR[95:75] (ties: lower OR).
      closed_loop_scenes: `synthetic-dev` scenes of each closed-loop validation.
      closed_loop_batch_size: scenes per jitted rollout call.
      closed_loop_agents: 'idm' (reactive) or 'log' (non-reactive) others.
    """

    batch_size: int = 32
    num_steps: int = 5000
    seed: int = 0
    log_every: int = 50
    eval_every: int = 500
    ckpt_every: int = 500
    keep_last: int = 3
    keep_best: int = 1
    best_metric: str = "val/ade"
    eval_size: int = 128
    eval_batch_size: int = 32
    data_source: str = "synthetic"
    data_path: str = ""
    eval_data_path: str = ""
    synthetic_pool: int = 2048
    cache_dir: str = ""
    shuffle: bool = True
    prefetch: int = 4
    num_workers: int = 1
    export_policy: bool = True
    train_samples: int = 0
    windows_per_scene: int = 8
    window_stride: int = 10
    scenes_per_shard: int = 64
    closed_loop_every: int = 0
    closed_loop_scenes: int = 0
    closed_loop_batch_size: int = 16
    closed_loop_agents: str = "idm"

    def __post_init__(self):
        for name in ("batch_size", "num_steps", "log_every", "keep_last"):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise ValueError(
                    f"TrainConfig.{name} must be a positive int, got {value!r}"
                )
        for name in (
            "eval_every",
            "ckpt_every",
            "keep_best",
            "eval_size",
            "synthetic_pool",
            "train_samples",
            "closed_loop_every",
            "closed_loop_scenes",
        ):
            if getattr(self, name) < 0:
                raise ValueError(f"TrainConfig.{name} must be >= 0")
        for name in (
            "windows_per_scene",
            "window_stride",
            "scenes_per_shard",
            "closed_loop_batch_size",
        ):
            if getattr(self, name) < 1:
                raise ValueError(f"TrainConfig.{name} must be >= 1")
        if self.closed_loop_agents not in ("idm", "log"):
            raise ValueError("TrainConfig.closed_loop_agents must be 'idm' or 'log'")
        if self.eval_batch_size < 1 or self.prefetch < 1 or self.num_workers < 1:
            raise ValueError(
                "TrainConfig.eval_batch_size, prefetch and num_workers must be >= 1"
            )
        if self.data_source not in DATA_SOURCES:
            raise ValueError(
                f"TrainConfig.data_source={self.data_source!r} not in {DATA_SOURCES}"
            )


class TrainingError(RuntimeError):
    """A run cannot start or continue (bad data path, config mismatch, NaN)."""


class NonFiniteLossError(TrainingError):
    """A loss term became NaN/inf; a debug dump was written."""


# ----------------------------------------------------------------------------
# Config plumbing (works with the placeholder sections of `config.py` until it
# holds `optim.OptimConfig` and `TrainConfig` itself).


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


def normalize_config(config: Any) -> Any:
    """Returns `config` with its `optim`/`train` sections as the full classes.

    Only possible once `ExperimentConfig`'s fields accept them (they are typed
    loosely by dataclasses, so `dataclasses.replace` works either way).
    """
    return dataclasses.replace(
        config, optim=optim_config(config), train=train_config(config)
    )


def config_to_dict(config: Any) -> dict[str, Any]:
    """JSON-ready dict of a config dataclass (tuples become lists)."""
    return json.loads(json.dumps(dataclasses.asdict(config)))


def config_differences(
    saved: dict[str, Any], current: dict[str, Any], prefix: str = ""
) -> list[tuple[str, Any, Any]]:
    """Dotted keys whose values differ between two config dicts."""
    out = []
    for key in sorted(set(saved) | set(current)):
        a, b = saved.get(key, "<missing>"), current.get(key, "<missing>")
        name = f"{prefix}{key}"
        if isinstance(a, dict) and isinstance(b, dict):
            out.extend(config_differences(a, b, name + "."))
        elif a != b:
            out.append((name, a, b))
    return out


def check_resume_config(saved: dict[str, Any], current: dict[str, Any]) -> list[str]:
    """Raises if a checkpoint's config is incompatible with the current one.

    Returns:
      Human-readable notes about allowed differences (train/optim settings).

    Raises:
      TrainingError: naming every differing key of the model/features/loss.
    """
    diffs = config_differences(saved, current)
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

LossFn = Callable[[Any, Any, jax.Array], tuple[jax.Array, dict[str, jax.Array]]]


def make_train_step(
    loss_fn: LossFn,
    tx: optax.GradientTransformation,
    schedule: Callable[[Any], Any],
) -> Callable[[train_state.TrainState, Any], tuple[train_state.TrainState, dict]]:
    """Builds the pure train step (not jitted; see `jit_train_step`).

    The step takes the key `fold_in(base_key, step)`, differentiates
    `loss_fn(params, batch, key) -> (loss, metrics)`, and applies the optimizer.
    If the loss or the gradient norm is not finite the parameters and optimizer
    state are left unchanged (so the host can dump the pre-step state), the step
    counter still advances.

    Args:
      loss_fn: scalar loss and a dict of scalar metrics (every loss term, and
        optionally MoE expert-load statistics).
      tx: the optimizer.
      schedule: learning-rate schedule (logged as `lr`).

    Returns:
      `train_step(state, batch) -> (new_state, metrics)`; metrics contain the
      loss function's metrics plus `loss`, `grad_norm`, `lr`.
    """

    def train_step(state: train_state.TrainState, batch: Any):
        key = state.step_key()
        (loss, metrics), grads = jax.value_and_grad(loss_fn, has_aux=True)(
            state.params, batch, key
        )
        grad_norm = optax.tree.norm(grads)
        updates, opt_state = tx.update(grads, state.opt_state, state.params)
        params = optax.apply_updates(state.params, updates)
        ok = jnp.isfinite(loss) & jnp.isfinite(grad_norm)
        keep = lambda new, old: jax.tree.map(lambda a, b: jnp.where(ok, a, b), new, old)
        new_state = state.replace(
            step=state.step + 1,
            params=keep(params, state.params),
            opt_state=keep(opt_state, state.opt_state),
        )
        metrics = dict(metrics)
        metrics.update(loss=loss, grad_norm=grad_norm, lr=schedule(state.step))
        return new_state, metrics

    return train_step


# ----------------------------------------------------------------------------
# Devices.


def maybe_initialize_distributed() -> bool:
    """Calls `jax.distributed.initialize()` when multi-host env vars are set.

    Recognised: `JAX_COORDINATOR_ADDRESS` (+ `JAX_NUM_PROCESSES`,
    `JAX_PROCESS_ID`), or a cluster JAX auto-detects (SLURM with several tasks,
    Open MPI). Returns True if initialised.
    """
    env = os.environ
    if env.get("JAX_COORDINATOR_ADDRESS"):
        jax.distributed.initialize(
            coordinator_address=env["JAX_COORDINATOR_ADDRESS"],
            num_processes=int(env["JAX_NUM_PROCESSES"]),
            process_id=int(env["JAX_PROCESS_ID"]),
        )
        return True
    if (
        int(env.get("SLURM_NTASKS", "1")) > 1
        or int(env.get("OMPI_COMM_WORLD_SIZE", "1")) > 1
    ):
        jax.distributed.initialize()
        return True
    return False


def make_mesh(num_devices: int | None = None) -> jax.sharding.Mesh:
    """A 1-D `('data',)` mesh over all (or the first `num_devices`) devices."""
    n = jax.device_count() if num_devices is None else num_devices
    # Auto axes: XLA propagates the batch sharding (no sharding-in-types rules
    # for the model code to satisfy).
    return jax.make_mesh(
        (n,),
        ("data",),
        axis_types=(jax.sharding.AxisType.Auto,),
        devices=jax.devices()[:n],
    )


def batch_sharding(mesh: jax.sharding.Mesh) -> NamedSharding:
    """Leading (batch) axis split over `'data'`; the rest replicated."""
    return NamedSharding(mesh, P("data"))


def replicated(mesh: jax.sharding.Mesh) -> NamedSharding:
    """Fully replicated over the mesh."""
    return NamedSharding(mesh, P())


def shard_batch(local_batch: Any, mesh: jax.sharding.Mesh) -> Any:
    """Assembles this host's slice of the global batch into global sharded arrays."""
    sharding = batch_sharding(mesh)
    pc = jax.process_count()

    def put(x):
        x = np.asarray(x)
        global_shape = (x.shape[0] * pc, *x.shape[1:])
        return jax.make_array_from_process_local_data(sharding, x, global_shape)

    return jax.tree.map(put, local_batch)


def jit_train_step(step_fn: Callable, mesh: jax.sharding.Mesh) -> Callable:
    """`jax.jit` of the step: donated state, replicated state, sharded batch."""
    rep, bat = replicated(mesh), batch_sharding(mesh)
    return jax.jit(
        step_fn,
        in_shardings=(rep, bat),
        out_shardings=(rep, rep),
        donate_argnums=0,
    )


# ----------------------------------------------------------------------------
# The task: what to train on (the CarPLAN model by default; tests swap it).


@dataclasses.dataclass(frozen=True)
class Task:
    """The model- and data-specific parts of a run.

    Attributes:
      init_params: `init_params(key) -> params` (all trainable params).
      loss_fn: `loss_fn(params, batch, key) -> (loss, metrics)`.
      eval_fn: `eval_fn(params, batch) -> {name: [B] per-example values}`,
        pure (jitted by the loop); may be None (no validation).
      train_batches: `train_batches(start_step) -> iterator` of this host's
        batches for steps `start_step, start_step + 1, ...`.
      eval_batches: `eval_batches() -> iterable` of `(batch, valid [B])` pairs
        covering the fixed held-out set.
      export_params: `export_params(params) -> params` written by the export
        (the policy-only part).
      closed_loop_fn: `closed_loop_fn(params) -> {'dev/AR[95:75]', ...}` host
        floats (closed-loop validation on `synthetic-dev`), or None.
    """

    init_params: Callable[[jax.Array], Any]
    loss_fn: LossFn
    eval_fn: Callable[[Any, Any], dict[str, jax.Array]] | None
    train_batches: Callable[[int], Iterator[Any]]
    eval_batches: Callable[[], Iterable[tuple[Any, np.ndarray]]] | None
    export_params: Callable[[Any], Any] = lambda params: params
    closed_loop_fn: Callable[[Any], dict[str, float]] | None = None


def open_loop_metrics(params: Any, batch: Any, config: Any) -> dict[str, Any]:
    """Per-example open-loop validation metrics of the CarPLAN policy.

    Args:
      params: training params `{'policy', 'disp_head', ...}`.
      batch: a `types.Batch` `(B, ...)`.
      config: the experiment config.

    Returns:
      `{name: (value [B], weight [B])}`: `ade` / `fde` of the selected plan vs
      the logged AV future, `min_ade` over all valid candidates (the fallback
      when a scene has no reference line), `score_acc` (the top-scored candidate
      is PLUTO's target mode; weight 0 without a target), every deterministic
      loss term (`disp` = L_disp, ...), and MoE expert-load statistics
      (`moe_load_max` / `moe_load_min`: the busiest / idlest expert's share of
      routed assignments times E, 1 = balanced; `moe_entropy`: mean router
      entropy).
    """
    from carplan_jax import losses, policy  # noqa: PLC0415

    f, tg = batch.features, batch.targets
    out, _ = policy.apply_net(params["policy"], f, config, deterministic=True)
    gt = tg.av_future[..., :2]  # [B, T, 2]
    valid = tg.av_future_valid  # [B, T]
    n_valid = jnp.maximum(valid.sum(-1), 1)
    has_future = valid.any(-1).astype(jnp.float32)
    ones = jnp.ones_like(has_future)

    chosen = policy.select(out)  # [B, T, 5]
    err = jnp.linalg.norm(chosen[..., :2] - gt, axis=-1)
    ade = jnp.sum(err * valid, -1) / n_valid
    last = jnp.argmax(jnp.where(valid, jnp.arange(valid.shape[-1]), -1), -1)
    fde = jnp.take_along_axis(err, last[:, None], -1)[:, 0]

    mode_err = jnp.linalg.norm(out.trajectories[..., :2] - gt[:, None, None], axis=-1)
    mode_ade = jnp.sum(mode_err * valid[:, None, None], -1) / n_valid[:, None, None]
    mode_ade = jnp.where(out.mode_valid, mode_ade, jnp.inf).reshape(ade.shape[0], -1)
    fb_err = jnp.linalg.norm(out.ref_free[..., :2] - gt, axis=-1)
    fb_ade = jnp.sum(fb_err * valid, -1) / n_valid
    min_ade = jnp.where(out.has_reference, mode_ade.min(-1), fb_ade)

    r_star, k_star, has_target = losses.target_mode(tg, f, config)
    r, k = out.logits.shape[-2:]
    best = jnp.argmax(out.logits.reshape(-1, r * k), -1)
    score_acc = (best == r_star * k + k_star).astype(jnp.float32)

    metrics = {
        "ade": (ade, has_future),
        "fde": (fde, has_future),
        "min_ade": (min_ade, has_future),
        "score_acc": (score_acc, has_target.astype(jnp.float32)),
    }
    _, terms = losses.compute_loss(
        params, batch, jax.random.key(0), config, deterministic=True
    )
    for name, value in terms.items():
        if name in ("plan_ade", "mode_acc", "has_reference"):
            continue
        metrics[name] = (jnp.broadcast_to(value, ade.shape), ones)
    metrics.update(_expert_load(out, ones))
    return metrics


def _expert_load(out: Any, ones: jax.Array) -> dict[str, Any]:
    probs, sel = out.router_probs, out.router_selected  # [B, L, R, K, E]
    if probs.ndim < 5 or probs.shape[1] == 0 or probs.shape[-1] == 0:
        return {}
    tok = out.mode_valid[:, None, :, :, None].astype(jnp.float32)  # [B,1,R,K,1]
    e = probs.shape[-1]
    # Batch-level loads (per layer), broadcast per example.
    counts = jnp.sum(sel * tok, axis=(0, 2, 3))  # [L, E]
    share = counts / jnp.maximum(counts.sum(-1, keepdims=True), 1.0) * e
    ent = -jnp.sum(probs * jnp.log(jnp.maximum(probs, 1e-9)), -1)  # [B,L,R,K]
    ent = jnp.sum(ent * tok[..., 0]) / jnp.maximum(tok.sum() * probs.shape[1], 1.0)
    b = ones.shape
    out = {
        "moe_load_max": (jnp.broadcast_to(share.max(-1).mean(), b), ones),
        "moe_load_min": (jnp.broadcast_to(share.min(-1).mean(), b), ones),
        "moe_entropy": (jnp.broadcast_to(ent, b), ones),
    }
    # Per layer: the least-used expert's share of uniform load (1 = uniform).
    for layer in range(share.shape[0]):
        out[f"moe_load_min_l{layer}"] = (
            jnp.broadcast_to(share[layer].min(), b),
            ones,
        )
    return out


def make_task(config: Any, *, cache_dir: str | None = None) -> Task:
    """The CarPLAN task: `policy.init_train` params, `losses.compute_loss`, data.

    Args:
      config: the experiment config.
      cache_dir: overrides `train.cache_dir` (None: use the config's).
    """
    from carplan_jax import augment, losses, policy  # noqa: PLC0415

    tcfg = train_config(config)
    run_data = data.make_run_data(
        tcfg,
        config.features,
        cache_dir=tcfg.cache_dir if cache_dir is None else cache_dir,
    )

    def loss_fn(params, batch, key):
        if config.augment.perturb_prob > 0:
            k_aug, key = jax.random.split(key)
            batch = augment.perturb_batch(batch, k_aug, config)
        loss, metrics = losses.compute_loss(params, batch, key, config)
        return loss, {k: v for k, v in metrics.items() if k != "loss"}

    closed_loop_fn = None
    if tcfg.closed_loop_every > 0 and tcfg.closed_loop_scenes > 0:
        validator = None

        def closed_loop_fn(params):
            # Built on first use (dev scenes cached on disk), not at start-up.
            nonlocal validator
            from carplan_jax import evaluate  # noqa: PLC0415

            if validator is None:
                validator = evaluate.make_closed_loop_validator(
                    config,
                    tcfg.closed_loop_scenes,
                    batch_size=tcfg.closed_loop_batch_size,
                    agents=tcfg.closed_loop_agents,
                    cache_dir=tcfg.cache_dir if cache_dir is None else cache_dir,
                )
            return validator(jax.device_get(params["policy"]))

    return Task(
        closed_loop_fn=closed_loop_fn,
        init_params=lambda key: policy.init_train(key, config),
        loss_fn=loss_fn,
        eval_fn=lambda params, batch: open_loop_metrics(params, batch, config),
        train_batches=run_data.train_batches,
        eval_batches=run_data.eval_batches,
        export_params=lambda params: params["policy"],
    )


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
    `{name: (values [B], weights [B])}`; padded examples (valid False) count 0.
    """
    sums: dict[str, float] = {}
    weights: dict[str, float] = {}
    for batch, valid in batches:
        out = jax.device_get(eval_step(params, shard_batch(batch, mesh)))
        v_mask = np.asarray(valid, np.float64)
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
      config: an `ExperimentConfig` (its `train`/`optim` sections may be the
        placeholder classes of `config.py`; they are converted).
      workdir: run directory; an existing checkpoint there is resumed.
      task: the model/data parts (default: `make_task(config)`).
      progress: show a tqdm progress bar.
      num_devices: use only the first N local devices (default: all).
      stop_after: stop (with a final checkpoint) once this step is reached,
        without changing the schedule's length `train.num_steps`.

    Returns:
      `{'step', 'train': last averaged train metrics, 'val': last validation,
      'input_share', 'samples_per_s', 'resumed_from'}`.

    Raises:
      TrainingError: config/checkpoint mismatch, unreadable data, NaN loss.
    """
    maybe_initialize_distributed()
    tcfg, ocfg = train_config(config), optim_config(config)
    workdir = pathlib.Path(workdir).absolute()
    workdir.mkdir(parents=True, exist_ok=True)
    cfg_dict = config_to_dict(config)
    mesh = make_mesh(num_devices)
    if tcfg.batch_size % mesh.size:
        raise TrainingError(
            f"train.batch_size={tcfg.batch_size} must be divisible by the number "
            f"of devices ({mesh.size})"
        )
    if task is None:
        task = make_task(config)

    tx, schedule = optim.make_optimizer(ocfg, tcfg.num_steps)
    step_fn = jit_train_step(make_train_step(task.loss_fn, tx, schedule), mesh)
    rep = replicated(mesh)
    eval_step = None
    if task.eval_fn is not None and task.eval_batches is not None:
        eval_step = jax.jit(task.eval_fn, in_shardings=(rep, batch_sharding(mesh)))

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
            tx,
            step_fn,
            eval_step,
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
    tx,
    step_fn,
    eval_step,
    mesh,
    manager,
    progress,
    stop_after,
) -> dict[str, Any]:
    rep = replicated(mesh)
    abstract = train_state.abstract(task.init_params, tx, tcfg.seed)
    abstract = jax.tree.map(
        lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=rep), abstract
    )
    latest = checkpointing.latest_step(manager)
    notes: list[str] = []
    if latest is not None:
        saved_cfg = checkpointing.restore_config(manager, latest)
        notes = check_resume_config(saved_cfg, cfg_dict)
        state, _, data_state = checkpointing.restore(manager, latest, abstract)
        start_step = int(data_state.get("step", int(state.step)))
    else:
        state = jax.jit(
            lambda: train_state.init(task.init_params, tx, tcfg.seed),
            out_shardings=rep,
        )()
        start_step = 0
    is_main = jax.process_index() == 0
    if is_main:
        (workdir / "config.json").write_text(json.dumps(cfg_dict, indent=2))
    log = _JsonLog(workdir / "log.jsonl", latest) if is_main else None
    if log is not None and latest is not None:
        log.write({"step": start_step, "event": "resume", "changes": notes})

    def put(batch):
        return shard_batch(batch, mesh)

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
        end = tcfg.num_steps if stop_after is None else min(stop_after, tcfg.num_steps)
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
                host_batch = jax.device_get(batch)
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
    if tcfg.export_policy and is_main:
        checkpointing.export_policy(
            task.export_params(jax.device_get(state.params)),
            workdir / "policy",
            cfg_dict,
        )
        if closed_loop:
            export_selected_policy(workdir)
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


def selection_metric(cfg_dict: dict[str, Any]) -> tuple[str, str]:
    """`(metric, mode)` ranking a run's checkpoints, from its saved config dict."""
    tc = cfg_dict.get("train", {})
    if int(tc.get("closed_loop_every", 0) or 0) > 0 and int(
        tc.get("closed_loop_scenes", 0) or 0
    ):
        return CLOSED_LOOP_SELECT, "max"
    return str(tc.get("best_metric", TrainConfig.best_metric)), "min"


def export_selected_policy(
    workdir: str | os.PathLike, out: str | os.PathLike | None = None
) -> tuple[pathlib.Path, int]:
    """Exports the policy of the run's best kept checkpoint by its validation metric.

    With closed-loop validation that is the highest dev AR[95:75] (the model
    selection of the recipe); otherwise the lowest `train.best_metric`. Falls back
    to the latest checkpoint when none was validated.

    Args:
      workdir: a `train` workdir (with `config.json` and `checkpoints/`).
      out: export directory (default `workdir/policy_best`).

    Returns:
      `(export directory, selected step)`.

    Raises:
      TrainingError: no checkpoint in `workdir`.
    """
    workdir = pathlib.Path(workdir).absolute()
    cfg_dict = json.loads((workdir / "config.json").read_text())
    metric, mode = selection_metric(cfg_dict)
    manager = checkpointing.open_manager(
        workdir / "checkpoints", best_metric=metric, best_mode=mode, read_only=True
    )
    try:
        step = checkpointing.best_step(manager, metric, mode)
        if step is None:
            step = checkpointing.latest_step(manager)
        if step is None:
            raise TrainingError(f"no checkpoint in {workdir / 'checkpoints'}")
        params, saved_cfg = checkpointing.restore_params(manager, step)
    finally:
        manager.close()
    path = checkpointing.export_policy(
        params, out or workdir / "policy_best", saved_cfg
    )
    return path, int(step)


# ----------------------------------------------------------------------------
# CLI.


def _build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="carplan train", description="Train CarPLAN (resumes automatically)."
    )
    p.add_argument(
        "--config",
        default="cpu",
        help="preset name (paper, cpu, tiny) or configs/<name>.py",
    )
    p.add_argument("--workdir", required=True, help="run directory, e.g. runs/cpu")
    p.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="config override, e.g. model.dim=64",
    )
    p.add_argument(
        "--steps",
        type=int,
        default=None,
        help="total training steps (= --set train.num_steps=N)",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    return p


def load_config(spec: str, overrides: Sequence[str]) -> Any:
    """Loads a preset/file config and applies `--set` overrides.

    Overrides of `optim.*`/`train.*` fields that the placeholder sections of
    `config.py` lack are applied after converting the sections to the full
    `optim.OptimConfig` / `TrainConfig`.
    """
    from carplan_jax import config as _config  # noqa: PLC0415

    spec_path = pathlib.Path(spec)
    if (
        spec not in _config.PRESETS
        and spec_path.suffix == ""
        and not spec_path.exists()
    ):
        candidate = pathlib.Path("configs") / f"{spec}.py"
        if candidate.exists():
            spec = str(candidate)
    elif spec_path.suffix == ".py" and spec_path.stem in _config.PRESETS:
        if not spec_path.exists():
            spec = spec_path.stem
    cfg = _config.load_config(spec)
    cfg = normalize_config(cfg)
    return _config.override(cfg, list(overrides))


def main(argv: Sequence[str] | None = None) -> int:
    """`carplan train --config <name|file> --workdir <dir> [--set k=v] [--steps N]`.

    Returns:
      Process exit status: 0 on success, 2 for a bad command line/config,
      1 for a training error (data, checkpoint mismatch, NaN).
    """
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] == "train":
        argv = argv[1:]
    args = _build_parser().parse_args(argv)
    overrides = list(args.overrides)
    if args.steps is not None:
        overrides.append(f"train.num_steps={args.steps}")
    try:
        cfg = load_config(args.config, overrides)
    except (ValueError, TypeError) as e:
        print(f"carplan train: bad config: {e}", file=sys.stderr)
        return 2
    try:
        summary = train(cfg, args.workdir, progress=not args.no_progress)
    except (TrainingError, checkpointing.CheckpointError, data.DataError) as e:
        print(f"carplan train: error: {e}", file=sys.stderr)
        return 1
    print(
        json.dumps(
            {k: summary[k] for k in ("step", "val", "input_share", "samples_per_s")}
        )
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
