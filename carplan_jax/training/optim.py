"""Optimizer: global-norm clipping + AdamW with warmup-cosine decay and a decay mask.

PLUTO trains with AdamW (beta 0.9/0.999, lr 1e-3, weight decay
1e-4 on Linear/Conv/attention weights only), gradient clipping at global norm 5, and a
per-epoch schedule of 3 warmup epochs followed by cosine decay to 1e-6 over 22 epochs.
Here the schedule is the smooth per-step version: linear warmup over
`warmup_fraction` (3/25 = 12 %) of the run, then cosine decay to `end_learning_rate`.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import optax
from jax.flatten_util import ravel_pytree

from carplan_jax.config import OptimConfig

__all__ = [
    "OptimConfig",
    "decay_mask",
    "make_optimizer",
    "make_schedule",
    "num_warmup_steps",
]


def num_warmup_steps(config: OptimConfig, total_steps: int) -> int:
    """Warmup length in steps for a run of `total_steps` steps."""
    if config.warmup_steps >= 0:
        return min(config.warmup_steps, max(total_steps - 1, 0))
    return int(round(config.warmup_fraction * total_steps))


def make_schedule(config: OptimConfig, total_steps: int) -> optax.Schedule:
    """Linear warmup from 0 to the peak, then cosine decay to the end value.

    Args:
      config: optimizer settings.
      total_steps: number of optimizer steps of the whole run (>= 1).

    Returns:
      `schedule(step) -> learning rate`, a pure jittable function.
    """
    if total_steps < 1:
        raise ValueError(f"total_steps must be >= 1, got {total_steps}")
    warmup = num_warmup_steps(config, total_steps)
    return optax.warmup_cosine_decay_schedule(
        init_value=0.0,
        peak_value=config.learning_rate,
        warmup_steps=warmup,
        decay_steps=max(total_steps, warmup + 1),
        end_value=config.end_learning_rate,
    )


def decay_mask(params: Any, names: tuple[str, ...] = ("kernel",)) -> Any:
    """Boolean pytree: True for the leaves that receive weight decay.

    A leaf decays when its last path key is in `names` and it has at least two
    dimensions (matrices and stacked expert kernels). Everything else (biases,
    LayerNorm `scale`, `embedding` tables, learned queries/positions) does not.

    Args:
      params: parameter pytree (nested dicts as produced by Flax Linen).
      names: leaf names that decay.

    Returns:
      A pytree of Python bools with the structure of `params`.
    """

    def _leaf(path, leaf) -> bool:
        last = path[-1] if path else None
        key = getattr(last, "key", getattr(last, "name", None))
        return key in names and getattr(leaf, "ndim", 0) >= 2

    return jax.tree_util.tree_map_with_path(_leaf, params)


def make_optimizer(
    config: OptimConfig, total_steps: int
) -> tuple[optax.GradientTransformation, Callable[[Any], Any]]:
    """Builds the optax chain and returns it with its learning-rate schedule.

    Args:
      config: optimizer settings.
      total_steps: number of optimizer steps of the whole run.

    Returns:
      `(tx, schedule)`: `tx = chain(clip_by_global_norm, adamw(schedule, mask))`,
      over the parameter tree, or over the raveled parameters with
      `config.flat` (`_flat_clip_adamw`: the same update up to rounding).
    """
    schedule = make_schedule(config, total_steps)
    names = tuple(config.decay_param_names)
    if config.flat:
        return _flat_clip_adamw(config, schedule, names), schedule
    parts = []
    if config.grad_clip > 0:
        parts.append(optax.clip_by_global_norm(config.grad_clip))
    parts.append(
        optax.adamw(
            learning_rate=schedule,
            b1=config.b1,
            b2=config.b2,
            eps=config.eps,
            weight_decay=config.weight_decay,
            mask=lambda p: decay_mask(p, names),
        )
    )
    return optax.chain(*parts), schedule


def _flat_clip_adamw(
    config: OptimConfig, schedule: optax.Schedule, names: tuple[str, ...]
) -> optax.GradientTransformation:
    """Clip + AdamW on the parameters raveled into one vector.

    optax's `adamw` is `chain(scale_by_adam, add_decayed_weights(wd, mask),
    scale_by_learning_rate)`; here the same chain runs on one vector, the
    decay mask a constant 0 / 1 vector multiplying the weight decay (masked-out
    entries get `+ 0 * param`, i.e. nothing). The state holds one vector per
    moment instead of one tree.
    """

    def chain(decay: Any) -> optax.GradientTransformation:
        parts = []
        if config.grad_clip > 0:
            parts.append(optax.clip_by_global_norm(config.grad_clip))
        parts += [
            optax.scale_by_adam(b1=config.b1, b2=config.b2, eps=config.eps),
            optax.add_decayed_weights(decay),
            optax.scale_by_learning_rate(schedule),
        ]
        return optax.chain(*parts)

    def init(params):
        return chain(0.0).init(ravel_pytree(params)[0])

    def update(updates, state, params=None):
        if params is None:
            raise ValueError("the flat AdamW needs the params (weight decay)")
        flat_updates, unravel = ravel_pytree(updates)
        flat_params, _ = ravel_pytree(params)
        mask = jax.tree.map(
            lambda p, keep: jnp.full(jnp.shape(p), keep, flat_params.dtype),
            params,
            decay_mask(params, names),
        )
        decay = config.weight_decay * ravel_pytree(mask)[0]
        flat_updates, state = chain(decay).update(flat_updates, state, flat_params)
        return unravel(flat_updates), state

    return optax.GradientTransformation(init, update)
