"""Context transformer: observation tokens + goal token -> context vector z_t (REFERENCE sec. 1)."""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np


def sinusoidal_positions(length: int, dim: int) -> np.ndarray:
    """Fixed positional encoding [length, dim]: sin on even, cos on odd channels (float32)."""
    pos = np.arange(length, dtype=np.float64)[:, None]
    freq = np.exp(np.arange(0, dim, 2, dtype=np.float64) * (-np.log(10000.0) / dim))
    table = np.zeros((length, dim), np.float64)
    table[:, 0::2] = np.sin(pos * freq)
    table[:, 1::2] = np.cos(pos * freq)[:, : dim // 2]
    return table.astype(np.float32)


def self_attention(
    num_heads: int, dim: int, dropout: float, dtype: jnp.dtype, name: str | None = None
) -> nn.MultiHeadDotProductAttention:
    """The encoder layer's attention: torch's attention dropout (an independent draw per
    sample, head and weight; Flax's default shares one mask across the batch and the heads)
    and the softmax in float32 under bf16 compute (as torch autocast runs it)."""
    return nn.MultiHeadDotProductAttention(
        num_heads=num_heads,
        qkv_features=dim,
        dropout_rate=dropout,
        broadcast_dropout=False,
        force_fp32_for_softmax=True,
        dtype=dtype,
        name=name,
    )


class _EncoderLayer(nn.Module):
    """Pre-LayerNorm transformer encoder layer (self-attention, GELU feed-forward, dropout)."""

    num_heads: int
    ff_dim: int
    dropout: float
    dtype: jnp.dtype = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array, attn_mask: jax.Array, deterministic: bool) -> jax.Array:
        dim = x.shape[-1]
        h = nn.LayerNorm(epsilon=1e-5, dtype=self.dtype, name="norm1")(x)
        attn = self_attention(self.num_heads, dim, self.dropout, self.dtype, name="attn")
        h = attn(h, h, mask=attn_mask, deterministic=deterministic)
        x = x + nn.Dropout(self.dropout)(h, deterministic=deterministic)
        h = nn.LayerNorm(epsilon=1e-5, dtype=self.dtype, name="norm2")(x)
        h = nn.gelu(nn.Dense(self.ff_dim, dtype=self.dtype, name="ff1")(h), approximate=False)
        h = nn.Dropout(self.dropout)(h, deterministic=deterministic)
        h = nn.Dense(dim, dtype=self.dtype, name="ff2")(h)
        return x + nn.Dropout(self.dropout)(h, deterministic=deterministic)


class ContextTransformer(nn.Module):
    """tokens [B, L, D] + valid [B, L] bool -> mean over valid tokens of the encoder output [B, D].

    An invalid token is hidden from every query (key padding) and left out of the mean, so the
    output for a sequence with its last token invalid equals the output for the sequence without
    it: this is NoMaD's goal masking (mask = 1 hides the goal).
    """

    num_layers: int = 4
    num_heads: int = 4
    ff_dim: int = 1024
    dropout: float = 0.1
    dtype: jnp.dtype = jnp.float32

    @nn.compact
    def __call__(
        self, tokens: jax.Array, valid: jax.Array, deterministic: bool = True
    ) -> jax.Array:
        length, dim = tokens.shape[-2:]
        x = tokens + jnp.asarray(sinusoidal_positions(length, dim))
        attn_mask = valid[:, None, None, :]  # [B, heads, queries, keys], broadcast
        for i in range(self.num_layers):
            layer = _EncoderLayer(
                self.num_heads, self.ff_dim, self.dropout, self.dtype, name=f"layer{i}"
            )
            x = layer(x, attn_mask, deterministic)
        weights = valid.astype(x.dtype)[..., None]
        return jnp.sum(x * weights, axis=-2) / jnp.sum(weights, axis=-2)
