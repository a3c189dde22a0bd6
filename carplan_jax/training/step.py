"""The pure train step `train_step(state, batch) -> (state, metrics)` and its jit.

Differentiates a task's loss, applies the optimizer, and skips the update (but
still counts the step) when the loss or the gradient norm is not finite, so the
loop can dump the pre-step state. `jit_train_step` jits it for a 1-D data mesh:
the state is replicated and donated, the batch is sharded on its leading axis.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import optax

from carplan_jax.training import parallel
from carplan_jax.training import state as train_state

__all__ = ["LossFn", "jit_train_step", "make_train_step"]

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


def jit_train_step(
    step_fn: Callable,
    mesh: jax.sharding.Mesh,
    compiler_options: dict[str, Any] | None = None,
) -> Callable:
    """`jax.jit` of the step: donated state, replicated state, sharded batch."""
    rep, bat = parallel.replicated(mesh), parallel.batch_sharding(mesh)
    return jax.jit(
        step_fn,
        in_shardings=(rep, bat),
        out_shardings=(rep, rep),
        donate_argnums=0,
        compiler_options=compiler_options,
    )
