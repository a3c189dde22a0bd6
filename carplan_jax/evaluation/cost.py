"""What one CarPLAN policy costs: parameters, XLA-counted FLOPs, plans/s.

Shared by `bench/bench_model.py` and the ablation runner (`ablate`), so both
report the same figures the same way: FLOPs of one `policy.plan` call at batch 1
from `jit(plan).lower(...).compile().cost_analysis()` (1 MAC = 2 FLOPs; the
paper's figures are likely MACs) and steady-state plans/s on fully populated
inputs (every agent, map and reference-line slot valid).
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from carplan_jax import config as _config
from carplan_jax import features as _features
from carplan_jax import policy

__all__ = ["count_params", "full_features", "policy_cost"]


def full_features(cfg: _config.ExperimentConfig, batch: int, seed: int = 0):
    """Random, fully valid features of the configured caps, `(batch, ...)`."""
    rng = np.random.default_rng(seed)
    f = _features.dummy_features(cfg.features)

    def fill(x):
        if x.dtype == jnp.bool_:
            return jnp.ones(x.shape, bool)
        if jnp.issubdtype(x.dtype, jnp.integer):
            return jnp.asarray(rng.integers(0, 3, x.shape), jnp.int32)
        return jnp.asarray(rng.normal(0.0, 10.0, x.shape), jnp.float32)

    f = jax.tree.map(fill, f)
    f = f.replace(agent_index=jnp.arange(cfg.features.num_agents, dtype=jnp.int32))
    return jax.tree.map(lambda x: jnp.broadcast_to(x, (batch,) + x.shape), f)


def count_params(tree: Any) -> int:
    """Number of scalars in a pytree of arrays or shape structs."""
    return int(sum(math.prod(x.shape) for x in jax.tree.leaves(tree)))


def _throughput(fn, params, feats, seconds: float) -> float:
    jax.block_until_ready(fn(params, feats))
    n, t0 = 0, time.perf_counter()
    while True:
        jax.block_until_ready(fn(params, feats))
        n += 1
        dt = time.perf_counter() - t0
        if dt >= seconds and n >= 3:
            return n * feats.av_state.shape[0] / dt


def policy_cost(
    cfg: _config.ExperimentConfig,
    seconds: float = 3.0,
    batches: Sequence[int] = (1, 32),
    seed: int = 0,
) -> dict[str, Any]:
    """Parameter counts, FLOPs per plan, compile time and plans/s of `cfg`'s policy.

    Args:
      cfg: the experiment config (its model and features are used).
      seconds: timing window per batch size; <= 0 counts parameters only
        (from shapes, nothing compiled).
      batches: batch sizes timed.
      seed: PRNG seed of the random parameters.

    Returns:
      `policy_params`, `train_params`, `disp_head_params`, and unless
      `seconds <= 0`: `gflops_per_plan`, `gmacs_per_plan` (batch 1) and per batch
      size B `compile_s_b{B}`, `plans_per_s_b{B}`.
    """
    shapes = jax.eval_shape(lambda k: policy.init_train(k, cfg), jax.random.key(seed))
    res: dict[str, Any] = {
        "policy_params": count_params(shapes["policy"]),
        "train_params": count_params(shapes),
        "disp_head_params": count_params(shapes["disp_head"]),
    }
    if seconds <= 0:
        return res
    params = jax.jit(lambda k: policy.init_train(k, cfg))(jax.random.key(seed))
    fn = jax.jit(lambda p, f: policy.plan(p, f, cfg))
    for batch in batches:
        feats = full_features(cfg, batch)
        t0 = time.perf_counter()
        compiled = fn.lower(params["policy"], feats).compile()
        res[f"compile_s_b{batch}"] = round(time.perf_counter() - t0, 2)
        if batch == 1:
            cost = compiled.cost_analysis()
            cost = cost[0] if isinstance(cost, list | tuple) else cost
            res["gflops_per_plan"] = round(float(cost["flops"]) / 1e9, 4)
            res["gmacs_per_plan"] = round(float(cost["flops"]) / 2e9, 4)
        res[f"plans_per_s_b{batch}"] = round(
            _throughput(compiled, params["policy"], feats, seconds), 2
        )
    return res
