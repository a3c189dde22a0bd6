"""The training state pytree: step, params, optimizer state and base RNG key."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import optax
from flax import struct


@struct.dataclass(kw_only=True)
class TrainState:
    """Everything a train step reads and writes; saved whole in every checkpoint.

    The per-step RNG is `fold_in(base_key, step)`, so no RNG state evolves and a
    restored state continues with exactly the keys an uninterrupted run would use.

    Attributes:
      step: number of optimizer steps taken so far.  # [] int32
      params: model parameters (e.g. `{'policy': ..., 'disp_head': ...}`).
      opt_state: optax state of the optimizer chain.
      rng: raw data of the base PRNG key (`jax.random.key_data`).  # [2] uint32
    """

    step: jax.Array
    params: Any
    opt_state: Any
    rng: jax.Array

    @property
    def base_key(self) -> jax.Array:
        """The base key as a typed `jax.random.key`."""
        return jax.random.wrap_key_data(self.rng)

    def step_key(self) -> jax.Array:
        """The key of the current step: `fold_in(base_key, step)`."""
        return jax.random.fold_in(self.base_key, self.step)


def create(params: Any, tx: optax.GradientTransformation, key: jax.Array) -> TrainState:
    """Builds the initial state from params, an optimizer and a typed base key.

    Args:
      params: freshly initialised parameters.
      tx: the optimizer (see `optim.make_optimizer`).
      key: typed PRNG key; its data becomes `TrainState.rng`.

    Returns:
      A `TrainState` at step 0.
    """
    return TrainState(
        step=jnp.zeros((), jnp.int32),
        params=params,
        opt_state=tx.init(params),
        rng=jax.random.key_data(key),
    )


def init(
    init_params: Callable[[jax.Array], Any],
    tx: optax.GradientTransformation,
    seed: int,
) -> TrainState:
    """Initialises params from `seed` and wraps them into a `TrainState`.

    The params key and the base step key are independent children of
    `jax.random.key(seed)`.

    Args:
      init_params: `init_params(key) -> params` (e.g. `policy.init_train`).
      tx: the optimizer.
      seed: integer seed of the run.

    Returns:
      The initial `TrainState`.
    """
    params_key, step_key = jax.random.split(jax.random.key(seed))
    return create(init_params(params_key), tx, step_key)


def abstract(
    init_params: Callable[[jax.Array], Any],
    tx: optax.GradientTransformation,
    seed: int = 0,
) -> TrainState:
    """Shapes and dtypes of `init(...)` without allocating (for checkpoint restore)."""
    return jax.eval_shape(lambda: init(init_params, tx, seed))
