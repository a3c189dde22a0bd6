"""Scene-specific experts (CMD's MoE FFN) and the expert-balance loss.

Routing (per query token x, after the router produces features u):
  g = W u (no bias), s = softmax(g), (w, idx) = TopK(s, K),
  w <- w / sum(w) (if `norm_topk`),
  F_sa = sum_{i<N_s} S_i(h) + sum_k w_k E_{idx_k}(h)        (paper, eq. F_sa)
where h = LN(q) = Q'_Expert. The N_s shared SwiGLU experts of width I are fused
into one SwiGLU of width N_s * I (identical function, fewer ops).

Experts by vmap-and-gather: the N routed experts are one
`nn.vmap`-ed SwiGLU with params stacked on a leading expert axis; all experts run
on all tokens (static shapes), the top-K outputs are gathered per token and
weighted. Gradients reach the gate only through w (indices are constants).
"""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp

from carplan_jax.model import layers


class RoutedExperts(nn.Module):
    """N SwiGLU experts with stacked params: `(..., D) -> (..., N, D)`."""

    num_experts: int
    hidden: int
    out: int

    @nn.compact
    def __call__(self, x):
        stacked = nn.vmap(
            layers.SwiGLU,
            variable_axes={"params": 0},
            split_rngs={"params": True},
            in_axes=None,
            out_axes=-2,
            axis_size=self.num_experts,
        )
        return stacked(self.hidden, self.out, name="experts")(x)


def route(logits: jax.Array, top_k: int, norm_topk: bool):
    """Softmax router with top-K selection.

    Args:
      logits: `(..., E)` gate logits.
      top_k: K (K = E gives dense routing over all experts).
      norm_topk: renormalise the K selected weights to sum to 1.

    Returns:
      probs `(..., E)` softmax scores, weights `(..., K)`, indices `(..., K)`,
      selected `(..., E)` bool (exactly K True per token).
    """
    probs = jax.nn.softmax(logits, axis=-1)
    weights, idx = jax.lax.top_k(probs, top_k)
    if norm_topk:
        weights = weights / jnp.maximum(weights.sum(-1, keepdims=True), 1e-9)
    selected = jax.nn.one_hot(idx, logits.shape[-1], dtype=bool).any(-2)
    return probs, weights, idx, selected


class MoEFFN(nn.Module):
    """Shared + top-K routed SwiGLU experts on `h (..., D)` given router features.

    `router_norm` applies a LayerNorm to the router features before the gate.

    Returns (F_sa `(..., D)`, probs `(..., E)`, selected `(..., E)` bool), and the
    gate logits `(..., E)` as a 4th output when `return_logits` (for the z-loss).
    """

    dim: int
    num_experts: int
    top_k: int
    num_shared: int
    expert_hidden: int
    norm_topk: bool = True
    router_norm: bool = False
    return_logits: bool = False

    @nn.compact
    def __call__(self, h, router_features):
        if self.router_norm:
            # Un-normalised router features let the gate logits grow until the
            # softmax saturates (top-2 becomes top-1 and experts die).
            router_features = layers.LayerNorm(name="router_norm")(router_features)
        logits = layers.Dense(self.num_experts, use_bias=False, name="gate")(
            router_features
        )
        probs, weights, idx, selected = route(logits, self.top_k, self.norm_topk)
        outs = RoutedExperts(
            self.num_experts, self.expert_hidden, self.dim, name="routed"
        )(h)  # (..., E, D)
        picked = jnp.take_along_axis(outs, idx[..., None], axis=-2)  # (..., K, D)
        y = jnp.einsum("...k,...kd->...d", weights, picked)
        if self.num_shared > 0:
            y = y + layers.SwiGLU(
                self.num_shared * self.expert_hidden, self.dim, name="shared"
            )(h)
        if self.return_logits:
            return y, probs, selected, logits
        return y, probs, selected


def router_z_loss(logits: jax.Array, valid: jax.Array) -> jax.Array:
    """ST-MoE router z-loss: mean over valid tokens of logsumexp(g)^2.

    Args:
      logits: `(..., E)` gate logits.
      valid: `(...)` bool tokens.

    Returns:
      `()` loss (0 without valid tokens).
    """
    z = jax.nn.logsumexp(logits, axis=-1) ** 2
    w = valid.astype(z.dtype)
    return jnp.sum(z * w) / jnp.maximum(w.sum(), 1.0)


def balance_loss(
    probs: jax.Array, selected: jax.Array, valid: jax.Array, top_k: int
) -> jax.Array:
    """DeepSeekMoE expert-level balance loss of one MoE layer (without alpha).

      L = sum_i f_i P_i,  f_i = E / (K T) * sum_t 1[i in TopK(s_t)],
                          P_i = 1 / T * sum_t s_{t,i},
    over the T valid tokens (padded reference lines excluded). L = 1 at perfectly
    uniform routing (s_t = 1/E, balanced selection) and E/K when every token puts
    all its probability on the same K experts. `f` carries no gradient.

    Args:
      probs: `(..., E)` softmax router scores.
      selected: `(..., E)` bool top-K membership.
      valid: `(...)` bool valid tokens (all leading dims are pooled).
      top_k: K.

    Returns:
      `()` loss (0 if no valid token).
    """
    e = probs.shape[-1]
    w = valid.astype(probs.dtype)[..., None]
    t = jnp.maximum(w.sum(), 1.0)
    f = jax.lax.stop_gradient((selected * w).reshape(-1, e).sum(0)) * e / (top_k * t)
    p = (probs * w).reshape(-1, e).sum(0) / t
    return jnp.where(w.sum() > 0, jnp.sum(f * p), 0.0)
