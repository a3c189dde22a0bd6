"""CMD decoder: PLUTO queries (reference lines x longitudinal modes) refined by
lateral SA, longitudinal SA and cross-attention to the scene, with a dense FFN in
layer 0 and scene-specific experts routed by the Scene-Aware Router in layers
1..L-1 (docs/carplan.md, CMD). Without SSE every layer is PLUTO's (ReLU FFN).

Queries are `(R, K, D)` per sample. Heads: trajectories (x, y, cos, sin, vx, vy)
over T steps per query and a score per query.
"""

from __future__ import annotations

import flax.linen as nn
import jax.numpy as jnp
import numpy as np

from carplan_jax.config import ModelConfig
from carplan_jax.model import encoder as _encoder
from carplan_jax.model import layers, moe


class RefLineEncoder(nn.Module):
    """`(R, Q, 2)` reference lines -> `(R, D)` (PointNet + Fourier of the start,
    + an on-route embedding when `route_embedding`)."""

    dim: int
    fourier_bands: int
    route_embedding: bool = False
    points_hidden: int = 128
    points_fill_padding: bool = False

    @nn.compact
    def __call__(self, pos, vec, valid, on_route):
        c, s = _encoder.cos_sin(vec)
        start = pos[..., :1, :]
        x = jnp.concatenate([pos - start, vec, c[..., None], s[..., None]], -1)
        x = jnp.where(valid[..., None], x, 0.0)
        r = layers.PointsEncoder(
            self.dim, self.points_hidden, self.points_fill_padding, name="points"
        )(x, valid)
        head0 = jnp.arctan2(s[..., 0], c[..., 0])
        pose0 = jnp.concatenate([pos[..., 0, :], head0[..., None]], -1)
        r = r + layers.FourierEmbedding(self.dim, self.fourier_bands, name="pos")(pose0)
        if self.route_embedding:
            r = r + nn.Embed(
                2, self.dim, embedding_init=layers.embed_init, name="route"
            )(on_route.astype(jnp.int32))
        return jnp.where(valid.any(-1, keepdims=True), r, 0.0)


class AttentionBlock(nn.Module):
    """Lateral SA (over R per mode), longitudinal SA (over K per line, with the
    shared mode position `m_pos`), cross-attention to the scene; all pre-LN with
    residual dropout. `(R, K, D) -> (R, K, D)`; queries of invalid lines are 0.
    """

    dim: int
    num_heads: int
    dropout: float

    @nn.compact
    def __call__(self, q, scene, scene_mask, ref_mask, m_pos, deterministic):
        drop = nn.Dropout(self.dropout, deterministic=deterministic)
        k = q.shape[-2]
        # Lateral: (..., K, R, D) attention over reference lines.
        x = jnp.swapaxes(q, -2, -3)
        h = layers.LayerNorm()(x)
        lat_mask = jnp.broadcast_to(ref_mask[..., None, :], x.shape[:-1])
        h = layers.Attention(self.num_heads, self.dropout, name="lateral")(
            h, h, lat_mask, deterministic
        )
        x = jnp.swapaxes(x + drop(h), -2, -3)
        # Longitudinal: (..., R, K, D) attention over modes.
        h = layers.LayerNorm()(x)
        hp = h + m_pos
        lon_mask = jnp.ones(x.shape[:-1], bool)
        h = layers.Attention(self.num_heads, self.dropout, name="longitudinal")(
            hp, hp, lon_mask, deterministic, v=h
        )
        x = x + drop(h)
        x = jnp.where(ref_mask[..., None, None], x, 0.0)
        # Cross-attention to the scene tokens.
        flat = x.reshape(x.shape[:-3] + (-1, self.dim))
        h = layers.LayerNorm()(flat)
        h = layers.Attention(self.num_heads, self.dropout, name="cross")(
            h, scene, scene_mask, deterministic
        )
        flat = flat + drop(h)
        del k
        return flat.reshape(x.shape)


class ReluFFN(nn.Module):
    """Dense(4D) -> ReLU -> Dropout -> Dense(D)."""

    dim: int
    ratio: int
    dropout: float

    @nn.compact
    def __call__(self, x, deterministic):
        h = nn.relu(layers.Dense(self.dim * self.ratio)(x))
        h = nn.Dropout(self.dropout, deterministic=deterministic)(h)
        return layers.Dense(self.dim)(h)


class PlutoLayer(nn.Module):
    """A PLUTO decoder layer: AttentionBlock + pre-LN ReLU FFN."""

    config: ModelConfig

    @nn.compact
    def __call__(self, q, scene, scene_mask, ref_mask, m_pos, deterministic):
        cfg = self.config
        x = AttentionBlock(cfg.dim, cfg.num_heads, cfg.dropout, name="attn")(
            q, scene, scene_mask, ref_mask, m_pos, deterministic
        )
        h = ReluFFN(cfg.dim, cfg.ffn_ratio, cfg.dropout, name="ffn")(
            layers.LayerNorm()(x), deterministic
        )
        return x + nn.Dropout(cfg.dropout, deterministic=deterministic)(h)


class DenseSwiGLULayer(nn.Module):
    """Decoder layer 0 with SSE: AttentionBlock + pre-LN SwiGLU FFN."""

    config: ModelConfig

    @nn.compact
    def __call__(self, q, scene, scene_mask, ref_mask, m_pos, deterministic):
        cfg = self.config
        x = AttentionBlock(cfg.dim, cfg.num_heads, cfg.dropout, name="attn")(
            q, scene, scene_mask, ref_mask, m_pos, deterministic
        )
        h = layers.SwiGLU(cfg.dense_swiglu_hidden, cfg.dim, name="ffn")(
            layers.LayerNorm()(x)
        )
        return x + nn.Dropout(cfg.dropout, deterministic=deterministic)(h)


class MoELayer(nn.Module):
    """A CMD layer: AttentionBlock -> h = LN(q3) = Q'_Expert; router features
    u = RouterBlock(q_in) (scene-aware: its own PLUTO layer, SA + CA to the scene,
    paper eq. 1) or u = h (plain MLP gate); F_sa = shared(h) + top-K routed(h).

    Returns (q_out, probs `(R, K, E)`, selected `(R, K, E)`, gate logits
    `(R, K, E)`).
    """

    config: ModelConfig

    @nn.compact
    def __call__(self, q, scene, scene_mask, ref_mask, m_pos, deterministic):
        cfg = self.config
        x = AttentionBlock(cfg.dim, cfg.num_heads, cfg.dropout, name="attn")(
            q, scene, scene_mask, ref_mask, m_pos, deterministic
        )
        h = layers.LayerNorm()(x)
        if cfg.router == "scene_aware":
            u = PlutoLayer(cfg, name="router_block")(
                q, scene, scene_mask, ref_mask, m_pos, deterministic
            )
        else:
            u = h
        y, probs, selected, logits = moe.MoEFFN(
            cfg.dim,
            cfg.num_experts,
            cfg.num_routed_active,
            cfg.num_shared_experts,
            cfg.expert_hidden,
            cfg.norm_topk,
            cfg.router_norm,
            return_logits=True,
            name="moe",
        )(h, u)
        out = x + nn.Dropout(cfg.dropout, deterministic=deterministic)(y)
        return out, probs, selected, logits


def smoothing_matrix(num: int, sigma: float) -> np.ndarray:
    """`(T, T)` row-normalised Gaussian smoothing over time (sigma in steps).

    Row t averages the raw outputs around step t; rows are renormalised at the
    ends so that a constant (or, away from the ends, linear) signal passes
    unchanged. sigma = 0 gives the identity.
    """
    if sigma <= 0:
        return np.eye(num, dtype=np.float32)
    idx = np.arange(num)
    w = np.exp(-0.5 * ((idx[:, None] - idx[None, :]) / sigma) ** 2)
    return (w / w.sum(-1, keepdims=True)).astype(np.float32)


class TrajectoryHead(nn.Module):
    """Queries `(..., D)` -> trajectories `(..., T, 6)` and logits `(...)`.

    With `smoothing > 0` every output channel passes through a fixed Gaussian
    filter over time (`smoothing_matrix`), in training and inference alike: the
    MLP's per-step outputs are independent, and their step-to-step noise
    inflates the plan's arc length (the tracking controller then speeds up,
    most at low speed) and its jerk.
    """

    dim: int
    num_future: int
    smoothing: float = 0.0

    @nn.compact
    def __call__(self, q):
        t = self.num_future
        loc = layers.MLP(2 * self.dim, 2 * t, name="loc")(q)
        yaw = layers.MLP(2 * self.dim, 2 * t, name="yaw")(q)
        vel = layers.MLP(2 * self.dim, 2 * t, name="vel")(q)
        shape = q.shape[:-1] + (t, 2)
        traj = jnp.concatenate(
            [loc.reshape(shape), yaw.reshape(shape), vel.reshape(shape)], -1
        )
        if self.smoothing > 0:
            smooth = jnp.asarray(smoothing_matrix(t, self.smoothing))
            traj = jnp.einsum("ts,...sc->...tc", smooth, traj)
        logits = layers.MLP(self.dim, 1, name="score")(q)[..., 0]
        return traj, logits


class Decoder(nn.Module):
    """Reference lines + scene -> (traj `(R, K, T, 6)`, logits `(R, K)`,
    router probs `(L, R, K, E)`, selected `(L, R, K, E)`, gate logits
    `(L, R, K, E)`)."""

    config: ModelConfig

    @nn.compact
    def __call__(
        self,
        ref_pos,
        ref_vec,
        ref_valid,
        ref_on_route,
        scene,
        scene_mask,
        deterministic,
    ):
        cfg = self.config
        d, k = cfg.dim, cfg.num_modes
        ref_mask = ref_valid.any(-1)
        r = RefLineEncoder(
            d,
            cfg.fourier_bands,
            cfg.route_embedding,
            cfg.points_hidden,
            cfg.points_fill_padding,
            name="ref_encoder",
        )(ref_pos, ref_vec, ref_valid, ref_on_route)  # (R, D)
        m_emb = self.param("m_emb", nn.initializers.normal(0.01), (k, d))
        m_pos = self.param("m_pos", nn.initializers.normal(0.01), (k, d))
        n_r = r.shape[-2]
        rk = jnp.broadcast_to(r[..., :, None, :], r.shape[:-1] + (k, d))
        mk = jnp.broadcast_to(m_emb, r.shape[:-2] + (n_r, k, d))
        q = layers.Dense(d, name="query")(jnp.concatenate([rk, mk], -1))
        q = jnp.where(ref_mask[..., None, None], q, 0.0)
        all_probs, all_sel, all_logits = [], [], []
        for i in range(cfg.decoder_layers):
            args = (q, scene, scene_mask, ref_mask, m_pos, deterministic)
            if not cfg.use_sse:
                q = PlutoLayer(cfg, name=f"layer{i}")(*args)
            elif i == 0:
                q = DenseSwiGLULayer(cfg, name=f"layer{i}")(*args)
            else:
                q, probs, sel, gate = MoELayer(cfg, name=f"layer{i}")(*args)
                all_probs.append(probs)
                all_sel.append(sel)
                all_logits.append(gate)
        q = jnp.where(ref_mask[..., None, None], q, 0.0)
        traj, logits = TrajectoryHead(
            d, cfg.num_future, cfg.traj_smoothing, name="head"
        )(q)
        e = cfg.num_experts
        if all_probs:
            probs = jnp.stack(all_probs, -4)
            sel = jnp.stack(all_sel, -4)
            gates = jnp.stack(all_logits, -4)
        else:
            probs = jnp.zeros(q.shape[:-3] + (0, n_r, k, e))
            sel = jnp.zeros(q.shape[:-3] + (0, n_r, k, e), bool)
            gates = probs
        return traj, logits, probs, sel, gates
