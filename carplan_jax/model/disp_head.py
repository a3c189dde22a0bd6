"""DPE's DispHead and PLUTO's auxiliary agent predictor (training only).

Neither module is part of the policy: their params live beside the policy params
(`policy.init_train`) and are only applied in `losses.compute_loss`, so the
inference FLOPs of "baseline + DPE" equal the baseline's.
"""

from __future__ import annotations

import flax.linen as nn
import jax.numpy as jnp

from carplan_jax.model import layers


class DispHead(nn.Module):
    """Paper eq. 1: D_hat_j = DispHead([F_av ; F_j]) for every non-AV token j.

    "Two MLP layers": Dense(2D) -> LN -> ReLU -> Dense(T * 2).

    Args (call):
      scene: `(..., 1 + N, D)` scene tokens S' = F^D, token 0 = the AV.

    Returns:
      `(..., N, T, 2)` displacements (element - AV) at the T future steps.
    """

    dim: int
    num_future: int

    @nn.compact
    def __call__(self, scene):
        av = scene[..., :1, :]
        rest = scene[..., 1:, :]
        u = jnp.concatenate([jnp.broadcast_to(av, rest.shape), rest], -1)
        out = layers.MLP(2 * self.dim, 2 * self.num_future, name="mlp")(u)
        return out.reshape(rest.shape[:-1] + (self.num_future, 2))


class AgentPredictor(nn.Module):
    """PLUTO's auxiliary prediction: agent tokens `(..., N_a, D)` ->
    `(..., N_a, T, 6)` (dx, dy, cos, sin, vx, vy) relative to each agent's
    current position (AV-frame axes)."""

    dim: int
    num_future: int

    @nn.compact
    def __call__(self, agents):
        out = layers.MLP(2 * self.dim, 6 * self.num_future, name="mlp")(agents)
        return out.reshape(agents.shape[:-1] + (self.num_future, 6))
