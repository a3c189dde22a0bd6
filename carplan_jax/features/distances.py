"""Squared distances that are exact, but mostly computed the fast way.

The feature definitions compare or rank squared distances written as
`jnp.sum((a - b) ** 2, -1)`; these helpers give the same answers at a fraction
of the cost (see the comment below).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

BIG = 1e9


# Squared distances: exact, but mostly computed the fast way.
#
# The feature definitions compare or rank squared distances written as
# `jnp.sum((a - b) ** 2, -1)`. XLA evaluates that reduction over the size-2
# axis without fusing a multiply into the add (bit for bit numpy's dx*dx + dy*dy),
# but slowly (tens of ns per pair on CPU, most of the feature time). The same sum
# written elementwise runs 30x faster, yet XLA contracts it into a fused
# multiply-add, which rounds once instead of twice: the two differ by at most a
# few units in the last place (relative 2**-22). So every comparison uses the
# fast value where it lies clearly (relative `SURE`) on one side of the
# threshold, and the few others are recomputed with the exact expression: the
# results equal those of the exact expression everywhere.
SURE = 1e-5
_REFINE_CHUNK = 64


def sq_dist_exact(a: jax.Array, b: jax.Array) -> jax.Array:
    """`(...)` squared distance of `(..., 2)` points, as the features define it."""
    return jnp.sum((a - b) ** 2, -1)


def sq_dist_fast(a: jax.Array, b: jax.Array) -> jax.Array:
    """`sq_dist_exact` elementwise: within a relative 2**-22 of it."""
    dx, dy = a[..., 0] - b[..., 0], a[..., 1] - b[..., 1]
    return dx * dx + dy * dy


def min_sq_dist_fast(
    points: jax.Array, targets: jax.Array, target_valid: jax.Array
) -> jax.Array:
    """`(N,)` nearest squared distance of `(N, 2)` points to valid `(T, 2)` targets.

    Within a relative 2**-22 of the exact value (`BIG` exactly when no target
    is valid); one pass over the points per target instead of an `(N, T, 2)` array.
    """

    def closer(t, best):
        d2 = sq_dist_fast(points, targets[t])
        return jnp.minimum(best, jnp.where(target_valid[t], d2, BIG))

    init = jnp.full(points.shape[:1], BIG, points.dtype)
    return jax.lax.fori_loop(0, targets.shape[0], closer, init, unroll=8)


def min_sq_dist_exact(
    points: jax.Array, targets: jax.Array, target_valid: jax.Array
) -> jax.Array:
    """`min_sq_dist_fast` with the exact expression (`(N, T, 2)` at once)."""
    d2 = sq_dist_exact(points[:, None, :], targets[None])
    return jnp.where(target_valid[None], d2, BIG).min(-1)


def refine(values: jax.Array, todo: jax.Array, exact, chunk: int = _REFINE_CHUNK):
    """`values` with the entries flagged in `todo` replaced by `exact(indices)`.

    Args:
      values: `(N,)` fast values.
      todo: `(N,)` bool, the entries to recompute (usually none or a few).
      exact: `(K,) int indices -> (K,)` exact values (indices < N).
      chunk: entries recomputed per loop iteration.
    """
    n = values.shape[0]

    def pending(carry):
        return carry[1].any()

    def recompute(carry):
        vals, left = carry
        # The first `chunk` flagged entries (top_k: lowest index first among
        # equals; much cheaper than `jnp.nonzero` on CPU).
        idx = jax.lax.top_k(left.astype(jnp.float32), min(chunk, n))[1]
        idx = jnp.where(left[idx], idx, n)
        vals = vals.at[idx].set(exact(jnp.minimum(idx, n - 1)), mode="drop")
        return vals, left.at[idx].set(False, mode="drop")

    return jax.lax.while_loop(pending, recompute, (values, todo))[0]


def near_any(
    points: jax.Array, targets: jax.Array, target_valid: jax.Array, radius2: float
) -> jax.Array:
    """`(N,)` exact `min_t sq_dist(points, targets[valid]) <= radius2`."""
    fast = min_sq_dist_fast(points, targets, target_valid)
    unsure = jnp.abs(fast - radius2) <= SURE * radius2
    d2 = refine(
        fast,
        unsure,
        lambda i: min_sq_dist_exact(points[i], targets, target_valid),
    )
    return d2 <= radius2


def exact_where_ranked(fast: jax.Array, k: int, exact) -> jax.Array:
    """`fast` with exact values wherever they can decide the `k` smallest.

    The `k` smallest entries (ties: lowest index first, as `lax.top_k`) of the
    result are those of the exact values, and so are their values; entries that
    cannot be among them keep their fast value. `BIG` entries are exact.

    Args:
      fast: `(N,)` values within a relative 2**-22 of the exact ones.
      k: how many of the smallest matter.
      exact: `(K,) int indices -> (K,)` exact values.
    """
    padded = fast
    if fast.shape[0] < k:
        padded = jnp.concatenate([fast, jnp.full((k - fast.shape[0],), BIG)])
    kth = -jax.lax.top_k(-padded, k)[0][-1]
    contender = (fast < BIG) & (fast <= kth * (1 + SURE) + 1e-12)
    return refine(fast, contender, exact, chunk=k)
