"""Scene encoder: AV state, agent histories and map pieces -> scene tokens S'.

Token order: [AV (1) | agents (N_a) | map pieces (M)]. Every token gets a type
embedding and a Fourier embedding of its pose (x, y, heading); then a pre-LN
transformer with key padding and a final LayerNorm (PLUTO).

Agent-history encoder (documented deviation from PLUTO's neighbourhood-attention
net): three 'SAME' temporal convolutions (kernel 3) over the 11 history frames with
LayerNorm + GELU, then a Dense over [masked max over time ; current frame]. WOMD
gives 11 frames (1.1 s), too short for PLUTO's three-level NAT/FPN pyramid.
"""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from carplan_jax import types
from carplan_jax.config import ModelConfig
from carplan_jax.model import layers


def cos_sin(vec: jax.Array) -> tuple[jax.Array, jax.Array]:
    norm = jnp.linalg.norm(vec, axis=-1)
    ok = norm > 1e-6
    safe = jnp.where(ok, norm, 1.0)
    return jnp.where(ok, vec[..., 0] / safe, 1.0), jnp.where(ok, vec[..., 1] / safe, 0)


class AgentHistoryEncoder(nn.Module):
    """Temporal conv encoder of `(N_a, H, C)` per-frame features -> `(N_a, D)`."""

    dim: int

    @nn.compact
    def __call__(self, x, mask):  # (..., H, C), (..., H)
        h = x
        for i, width in enumerate((self.dim // 2, self.dim, self.dim)):
            h = nn.Conv(width, (3,), padding="SAME", name=f"conv{i}")(h)
            h = nn.gelu(layers.LayerNorm()(h))
        pooled = layers.masked_max(h, mask)
        out = layers.Dense(self.dim)(jnp.concatenate([pooled, h[..., -1, :]], -1))
        return jnp.where(mask.any(-1, keepdims=True), out, 0.0)


class AVStateEncoder(nn.Module):
    """PLUTO's state attention: one learned query over 6 state tokens.

    In training (not deterministic) each of the speed, acceleration and yaw-rate
    tokens is key-masked independently with probability `state_dropout`; the
    x, y, yaw tokens (constant 0 in the AV frame) are always visible.
    """

    dim: int
    num_heads: int
    state_dropout: float

    @nn.compact
    def __call__(self, state, deterministic: bool):  # (..., 6) -> (..., D)
        n = state.shape[-1]
        w = self.param("w", layers.embed_init, (n, self.dim))
        b = self.param("b", nn.initializers.zeros, (n, self.dim))
        pos = self.param("pos", layers.embed_init, (n, self.dim))
        query = self.param("query", layers.embed_init, (1, self.dim))
        tokens = state[..., None] * w + b + pos  # (..., 6, D)
        mask = jnp.ones(state.shape, bool)
        if not deterministic and self.state_dropout > 0:
            drop = jax.random.bernoulli(
                self.make_rng("dropout"), self.state_dropout, state.shape
            )
            mask = mask & ~(drop & (jnp.arange(n) >= 3))
        q = jnp.broadcast_to(query, state.shape[:-1] + (1, self.dim))
        out = layers.Attention(self.num_heads)(q, tokens, mask, deterministic)
        return out[..., 0, :]


class SceneEncoder(nn.Module):
    """Features -> (scene tokens `(1 + N_a + M, D)`, mask `(1 + N_a + M,)`)."""

    config: ModelConfig

    @nn.compact
    def __call__(self, f: types.Features, deterministic: bool):
        cfg = self.config
        d = cfg.dim
        # Agents.
        cur = f.agent_pos[..., -1:, :]
        rel = jnp.where(f.agent_valid[..., None], f.agent_pos - cur, 0.0)
        step = jnp.concatenate(
            [jnp.zeros_like(f.agent_pos[..., :1, :]), jnp.diff(f.agent_pos, axis=-2)],
            -2,
        )
        pair_ok = jnp.concatenate(
            [
                jnp.zeros_like(f.agent_valid[..., :1]),
                f.agent_valid[..., 1:] & f.agent_valid[..., :-1],
            ],
            -1,
        )
        step = jnp.where(pair_ok[..., None], step, 0.0)
        a_in = jnp.concatenate(
            [
                rel,
                step,
                f.agent_vel,
                jnp.cos(f.agent_heading)[..., None],
                jnp.sin(f.agent_heading)[..., None],
                f.agent_size,
                f.agent_valid[..., None].astype(jnp.float32),
            ],
            -1,
        )
        a_in = jnp.where(f.agent_valid[..., None], a_in, 0.0)
        agent_mask = f.agent_mask
        a_tok = AgentHistoryEncoder(d, name="agent_history")(a_in, f.agent_valid)
        type_embed = nn.Embed(
            types.NUM_AGENT_TYPES,
            d,
            embedding_init=layers.embed_init,
            name="agent_type",
        )
        a_tok = a_tok + type_embed(f.agent_type)
        av_tok = AVStateEncoder(d, cfg.num_heads, cfg.state_dropout, name="av_state")(
            f.av_state, deterministic
        )
        av_tok = av_tok + type_embed(jnp.zeros(av_tok.shape[:-1], jnp.int32))

        # Map pieces.
        mc, ms = cos_sin(f.map_vec)
        m_in = jnp.concatenate(
            [
                f.map_pos - f.map_center[..., None, :2],
                f.map_vec,
                mc[..., None],
                ms[..., None],
            ],
            -1,
        )
        m_in = jnp.where(f.map_valid[..., None], m_in, 0.0)
        m_tok = layers.PointsEncoder(
            d, cfg.points_hidden, cfg.points_fill_padding, name="map_points"
        )(m_in, f.map_valid)
        m_tok = m_tok + nn.Embed(
            types.NUM_MAP_TYPES, d, embedding_init=layers.embed_init, name="map_type"
        )(f.map_type)
        m_tok = m_tok + nn.Embed(
            types.NUM_TL_STATES, d, embedding_init=layers.embed_init, name="map_tl"
        )(f.map_tl)
        if cfg.route_embedding:
            m_tok = m_tok + nn.Embed(
                2, d, embedding_init=layers.embed_init, name="map_route"
            )(f.map_on_route.astype(jnp.int32))
        map_mask = f.map_mask

        # Positional embedding of each token's pose.
        av_pose = jnp.zeros(av_tok.shape[:-1] + (1, 3))
        a_pose = jnp.concatenate(
            [f.agent_pos[..., -1, :], f.agent_heading[..., -1:]], -1
        )
        pose = jnp.concatenate([av_pose, a_pose, f.map_center], -2)
        pose = pose.at[..., 2].set((pose[..., 2] + np.pi) % (2 * np.pi) - np.pi)
        tokens = jnp.concatenate([av_tok[..., None, :], a_tok, m_tok], -2)
        mask = jnp.concatenate(
            [jnp.ones(agent_mask.shape[:-1] + (1,), bool), agent_mask, map_mask], -1
        )
        pose = jnp.where(mask[..., None], pose, 0.0)
        tokens = tokens + layers.FourierEmbedding(d, cfg.fourier_bands, name="pos")(
            pose
        )
        tokens = jnp.where(mask[..., None], tokens, 0.0)
        rates = np.linspace(0.0, cfg.drop_path, cfg.encoder_layers)
        for i in range(cfg.encoder_layers):
            tokens = layers.TransformerEncoderLayer(
                d, cfg.num_heads, cfg.ffn_ratio, float(rates[i]), name=f"layer{i}"
            )(tokens, mask, deterministic)
        tokens = layers.LayerNorm(name="final_norm")(tokens)
        tokens = jnp.where(mask[..., None], tokens, 0.0)
        return tokens, mask
