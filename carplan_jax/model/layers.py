"""Shared Linen building blocks (unbatched or batched; masks are True = valid).

Deviations from PLUTO, on purpose: LayerNorm instead of BatchNorm in the PointNet
encoders (no mutable batch statistics, so the policy stays a pure function of its
params); masked max-pooling ignores padded points (PLUTO pools padded points as 0).
"""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp

LN_EPS = 1e-5
NEG = -1e9

dense_init = nn.initializers.xavier_uniform()
embed_init = nn.initializers.normal(0.02)


def Dense(features: int, use_bias: bool = True, name: str | None = None) -> nn.Dense:
    return nn.Dense(features, use_bias=use_bias, kernel_init=dense_init, name=name)


def LayerNorm(name: str | None = None) -> nn.LayerNorm:
    return nn.LayerNorm(epsilon=LN_EPS, name=name)


def masked_max(x: jax.Array, mask: jax.Array, axis: int = -2) -> jax.Array:
    """Max over `axis` of `x (..., P, C)` where `mask (..., P)`; 0 if none valid."""
    m = jnp.expand_dims(mask, -1)
    out = jnp.max(jnp.where(m, x, NEG), axis=axis)
    return jnp.where(jnp.any(m, axis=axis), out, 0.0)


class MLP(nn.Module):
    """Dense -> LayerNorm -> ReLU -> Dense (PLUTO's MLPLayer)."""

    hidden: int
    out: int

    @nn.compact
    def __call__(self, x):
        x = Dense(self.hidden)(x)
        x = nn.relu(LayerNorm()(x))
        return Dense(self.out)(x)


class FourierEmbedding(nn.Module):
    """Fourier features of each input scalar, summed, then an MLP.

    For every input x_i: [cos 2pi x_i f_i, sin 2pi x_i f_i, x_i] -> MLP_i -> D,
    summed over i, then LN -> ReLU -> Dense. Learnable frequencies f_i (bands,).
    """

    dim: int
    num_bands: int = 64

    @nn.compact
    def __call__(self, x):  # (..., n_in) -> (..., D)
        n_in = x.shape[-1]
        freqs = self.param("freqs", embed_init, (n_in, self.num_bands))
        ang = 2 * jnp.pi * x[..., None] * freqs  # (..., n_in, bands)
        z = jnp.concatenate([jnp.cos(ang), jnp.sin(ang), x[..., None]], -1)
        # One small MLP per input scalar, by stacked weights.
        w1 = self.param("w1", dense_init, (n_in, z.shape[-1], self.dim))
        b1 = self.param("b1", nn.initializers.zeros, (n_in, self.dim))
        w2 = self.param("w2", dense_init, (n_in, self.dim, self.dim))
        b2 = self.param("b2", nn.initializers.zeros, (n_in, self.dim))
        h = jnp.einsum("...ib,ibd->...id", z, w1) + b1
        h = nn.relu(LayerNorm()(h))
        h = jnp.einsum("...id,ide->...ie", h, w2) + b2
        h = h.sum(-2)
        return Dense(self.dim)(nn.relu(LayerNorm()(h)))


class _ComposedDense(nn.Module):
    """`Dense(features)` applied to `a @ w_in + b_in`, computed as one matmul of `a`.

    Holds the params of a plain `Dense(features)` over `w_in`'s output width (same
    names, shapes and init, so checkpoints are unchanged) and returns
    `(a @ w_in + b_in) @ kernel + bias` as `a @ (w_in @ kernel) + (b_in @ kernel +
    bias)`: the same function, with the per-row matmul over `a`'s narrower width.
    """

    features: int

    @nn.compact
    def __call__(self, a, w_in, b_in):
        kernel = self.param("kernel", dense_init, (w_in.shape[-1], self.features))
        bias = self.param("bias", nn.initializers.zeros, (self.features,))
        return a @ (w_in @ kernel) + (b_in @ kernel + bias)


class PointsEncoder(nn.Module):
    """PointNet over a set of points with masked max-pooling (LN for BN).

    Per point: Dense(h) -> LN -> ReLU -> Dense(2h); pool; Dense(2h) of the
    concat [per-point ; pooled] -> LN -> ReLU -> Dense(D); pool (PLUTO: h = 128).
    Padded points are ignored; an all-padded set gives 0.

    With `fill_padding`, padded points take the first valid point's input
    instead of being masked at each pool: every per-point layer then maps them
    to that point's values, so a plain max over all points equals the masked
    max, and the per-point selects (with their transposes in the gradient) over
    the widest activations drop out of the program.
    """

    dim: int
    hidden: int = 128
    fill_padding: bool = False

    @nn.compact
    def __call__(self, x, mask):  # (..., P, C), (..., P) -> (..., D)
        h1 = self.hidden
        if self.fill_padding:
            first = jnp.argmax(mask, axis=-1)[..., None, None]
            x = jnp.where(mask[..., None], x, jnp.take_along_axis(x, first, axis=-2))
            pool = lambda v: jnp.max(v, axis=-2)
        else:
            pool = lambda v: masked_max(v, mask)
        a = nn.relu(LayerNorm()(Dense(h1)(x)))
        expand = Dense(2 * h1)
        h = expand(a)
        pooled = pool(h)
        # Dense([h ; pooled]) computed as Dense(h) + Dense'(pooled): the same
        # function, but the pooled half runs once per set instead of per point.
        # Dense(h) follows the linear `expand` directly, so it is applied to `a`
        # through the product of the two kernels: half the per-point multiply-adds
        # of the most expensive layer of the train step (it encodes every map point).
        w = expand.variables["params"]
        h = _ComposedDense(2 * h1, name="point_proj")(a, w["kernel"], w["bias"])
        h = h + Dense(2 * h1, use_bias=False, name="pool_proj")(pooled)[..., None, :]
        out = pool(Dense(self.dim)(nn.relu(LayerNorm()(h))))
        if self.fill_padding:
            out = jnp.where(mask.any(-1, keepdims=True), out, 0.0)
        return out


class DropPath(nn.Module):
    """Stochastic depth: drops the whole residual branch per sample."""

    rate: float

    @nn.compact
    def __call__(self, x, deterministic: bool):
        if deterministic or self.rate == 0.0:
            return x
        keep = 1.0 - self.rate
        rng = self.make_rng("dropout")
        flag = jax.random.bernoulli(rng, keep, ())
        return jnp.where(flag, x / keep, 0.0)


def attention_mask(q_mask: jax.Array | None, k_mask: jax.Array) -> jax.Array:
    """`(..., 1, Q, K)` attention mask from key (and query) padding masks."""
    m = k_mask[..., None, :]
    if q_mask is not None:
        m = m & q_mask[..., :, None]
    return m[..., None, :, :]


class Attention(nn.Module):
    """Multi-head attention with a key-padding mask; fully masked rows -> 0.

    Masked logits use a large negative constant (never -inf), so a query with no
    valid key attends uniformly and stays finite; its output is then zeroed.
    """

    num_heads: int
    dropout: float = 0.0

    @nn.compact
    def __call__(self, q, kv, k_mask, deterministic: bool, v=None):
        mha = nn.MultiHeadDotProductAttention(
            num_heads=self.num_heads,
            kernel_init=dense_init,
            dropout_rate=self.dropout,
            deterministic=deterministic,
            name="mha",
        )
        v = kv if v is None else v
        out = mha(q, kv, v, mask=attention_mask(None, k_mask))
        any_key = jnp.any(k_mask, -1)[..., None, None]
        return jnp.where(any_key, out, 0.0)


class TransformerEncoderLayer(nn.Module):
    """Pre-LN self-attention + GELU MLP with drop path and key padding."""

    dim: int
    num_heads: int
    ffn_ratio: int = 4
    drop_path: float = 0.0

    @nn.compact
    def __call__(self, x, mask, deterministic: bool):
        h = LayerNorm()(x)
        h = Attention(self.num_heads)(h, h, mask, deterministic)
        x = x + DropPath(self.drop_path)(h, deterministic)
        h = LayerNorm()(x)
        h = Dense(self.dim * self.ffn_ratio)(h)
        h = Dense(self.dim)(nn.gelu(h))
        x = x + DropPath(self.drop_path)(h, deterministic)
        return x


class SwiGLU(nn.Module):
    """SiLU(x W_g) * (x W_u) -> W_d, no biases (a CarPLAN expert)."""

    hidden: int
    out: int

    @nn.compact
    def __call__(self, x):
        g = Dense(self.hidden, use_bias=False, name="gate")(x)
        u = Dense(self.hidden, use_bias=False, name="up")(x)
        return Dense(self.out, use_bias=False, name="down")(nn.silu(g) * u)
