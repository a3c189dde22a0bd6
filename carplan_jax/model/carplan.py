"""The CarPLAN policy network (encoder + decoder + fallback head), unbatched.

`CarPlanNet(features, deterministic)` maps one sample's `types.Features` to a
`types.PlannerOutput` and the `types.TrainExtras` the losses need. Batching is done
outside by `jax.vmap` (see `carplan_jax.policy`).
"""

from __future__ import annotations

import flax.linen as nn
import jax.numpy as jnp

from carplan_jax import types
from carplan_jax.config import ModelConfig
from carplan_jax.model import decoder as _decoder
from carplan_jax.model import encoder as _encoder
from carplan_jax.model import layers

NEG_LOGIT = -1e9


def raw_to_trajectory(raw):
    """(x, y, cos, sin, vx, vy) `(..., 6)` -> (x, y, yaw, vx, vy) `(..., 5)`."""
    c, s = raw[..., 2], raw[..., 3]
    # Guard (0, 0): atan2's gradient there is NaN (zeroed invalid queries).
    zero = (jnp.abs(c) + jnp.abs(s)) < 1e-12
    yaw = jnp.arctan2(jnp.where(zero, 0.0, s), jnp.where(zero, 1.0, c))
    return jnp.concatenate([raw[..., :2], yaw[..., None], raw[..., 4:6]], -1)


class CarPlanNet(nn.Module):
    """Scene encoder -> CMD decoder + reference-free fallback head."""

    config: ModelConfig

    @nn.compact
    def __call__(self, features: types.Features, deterministic: bool = True):
        cfg = self.config
        scene, scene_mask = _encoder.SceneEncoder(cfg, name="encoder")(
            features, deterministic
        )
        traj_raw, logits, probs, sel, gates = _decoder.Decoder(cfg, name="decoder")(
            features.ref_pos,
            features.ref_vec,
            features.ref_valid,
            features.ref_on_route,
            scene,
            scene_mask,
            deterministic,
        )
        ref_free_raw = layers.MLP(2 * cfg.dim, 6 * cfg.num_future, name="ref_free")(
            scene[..., 0, :]
        ).reshape(scene.shape[:-2] + (cfg.num_future, 6))
        ref_mask = features.ref_mask
        mode_valid = jnp.broadcast_to(ref_mask[..., None], logits.shape)
        out = types.PlannerOutput(
            trajectories=raw_to_trajectory(traj_raw),
            logits=jnp.where(mode_valid, logits, NEG_LOGIT),
            mode_valid=mode_valid,
            ref_free=raw_to_trajectory(ref_free_raw),
            has_reference=ref_mask.any(-1),
            router_probs=probs,
            router_selected=sel,
        )
        extras = types.TrainExtras(
            scene=scene,
            scene_mask=scene_mask,
            traj_raw=traj_raw,
            ref_free_raw=ref_free_raw,
            router_logits=gates,
        )
        return out, extras
