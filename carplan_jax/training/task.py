"""The training task: what a run trains (the CarPLAN model by default; tests swap
in stand-ins): parameter init, the loss with its augmentation, open-loop and
closed-loop validation, the data streams and the export.
"""

from __future__ import annotations

import dataclasses
import functools
import threading
from collections.abc import Callable, Iterable, Iterator
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from carplan_jax import data
from carplan_jax.training.step import LossFn

__all__ = ["Task", "example_batch", "make_task", "open_loop_metrics"]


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
      example_batch: `example_batch() -> batch` with the tree, shapes and dtypes
        of this host's training batches (values unused), available before the
        data is: the loop compiles the train step on it while the data is
        still being built. None: the first real batch compiles it.
    """

    init_params: Callable[[jax.Array], Any]
    loss_fn: LossFn
    eval_fn: Callable[[Any, Any], dict[str, jax.Array]] | None
    train_batches: Callable[[int], Iterator[Any]]
    eval_batches: Callable[[], Iterable[tuple[Any, np.ndarray]]] | None
    export_params: Callable[[Any], Any] = lambda params: params
    closed_loop_fn: Callable[[Any], dict[str, float]] | None = None
    example_batch: Callable[[], Any] | None = None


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
    from carplan_jax import policy  # noqa: PLC0415
    from carplan_jax.training import losses  # noqa: PLC0415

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


@functools.lru_cache(maxsize=8)
def _carplan_functions(config: Any) -> tuple[Callable, LossFn, Callable, Callable]:
    """`(init_params, loss_fn, eval_fn, export_params)`: pure functions of `config`.

    Cached per (hashable) config so that every run of the same config in a
    process hands `train` the same function objects, and `train` reuses the
    programs it compiled for them (a resumed or repeated run in one process does
    not trace and compile the model again).
    """
    from carplan_jax import policy  # noqa: PLC0415
    from carplan_jax.training import (
        augment,  # noqa: PLC0415
        losses,  # noqa: PLC0415
    )

    def loss_fn(params, batch, key):
        if config.augment.perturb_prob > 0:
            k_aug, key = jax.random.split(key)
            batch = augment.perturb_batch(batch, k_aug, config)
        loss, metrics = losses.compute_loss(params, batch, key, config)
        return loss, {k: v for k, v in metrics.items() if k != "loss"}

    def init_params(key):
        return policy.init_train(key, config)

    def eval_fn(params, batch):
        return open_loop_metrics(params, batch, config)

    def export_params(params):
        # The prediction head rides along for the post-processing forecasts.
        return {"policy": params["policy"], "predictor": params["predictor"]}

    return init_params, loss_fn, eval_fn, export_params


def in_background(build: Callable[[], Any], name: str) -> Callable[[], Any]:
    """Starts `build()` in a daemon thread; the returned `get()` waits for its
    result (or re-raises its exception)."""
    result: dict[str, Any] = {}

    def run():
        try:
            result["value"] = build()
        except BaseException as e:  # noqa: BLE001 (re-raised by `get`)
            result["error"] = e

    # A daemon: a failed run does not wait at exit for a store build of hours.
    thread = threading.Thread(target=run, name=name, daemon=True)
    thread.start()

    def get():
        thread.join()
        if "error" in result:
            raise result["error"]
        return result["value"]

    return get


def example_batch(config: Any) -> Any:
    """An all-invalid `types.Batch` `(B, ...)` shaped like this host's training
    batches (`B = train.batch_size / process count`), numpy."""
    from carplan_jax import features, types  # noqa: PLC0415

    b = config.train.batch_size // jax.process_count()
    one = types.Batch(
        features=features.dummy_features(config.features),
        targets=features.dummy_targets(config.features),
    )
    return data.stack([one] * b)


def make_task(
    config: Any,
    *,
    cache_dir: str | None = None,
    progress: bool = False,
    background: bool = False,
) -> Task:
    """The CarPLAN task: `policy.init_train` params, `losses.compute_loss`, data.

    Args:
      config: the experiment config.
      cache_dir: overrides `train.cache_dir` (None: use the config's).
      progress: progress bars while the data is built (a sample store written).
      background: build synthetic data in a background thread (the task's data
        functions wait for it, and raise its errors), so that the caller can
        compile meanwhile. Data read from files (`shards`, `womd`) is always
        read here, so that a bad path fails at once.
    """
    tcfg = config.train

    def build():
        return data.make_run_data(
            tcfg,
            config.features,
            cache_dir=tcfg.cache_dir if cache_dir is None else cache_dir,
            progress=progress,
        )

    if background and tcfg.data_source == "synthetic":
        get_data = in_background(build, "carplan-data")
    else:
        built = build()
        get_data = lambda: built  # noqa: E731
    init_params, loss_fn, eval_fn, export_params = _carplan_functions(config)

    closed_loop_fn = None
    if tcfg.closed_loop_every > 0 and tcfg.closed_loop_scenes > 0:
        validator = None

        def closed_loop_fn(params):
            # Built on first use (dev scenes cached on disk), not at start-up.
            nonlocal validator
            from carplan_jax import evaluation  # noqa: PLC0415

            if validator is None:
                validator = evaluation.make_closed_loop_validator(
                    config,
                    tcfg.closed_loop_scenes,
                    batch_size=tcfg.closed_loop_batch_size,
                    agents=tcfg.closed_loop_agents,
                    cache_dir=tcfg.cache_dir if cache_dir is None else cache_dir,
                )
            return validator(jax.device_get(params["policy"]))

    return Task(
        closed_loop_fn=closed_loop_fn,
        init_params=init_params,
        loss_fn=loss_fn,
        eval_fn=eval_fn,
        train_batches=lambda start_step: get_data().train_batches(start_step),
        eval_batches=lambda: get_data().eval_batches(),
        export_params=export_params,
        example_batch=lambda: example_batch(config),
    )
