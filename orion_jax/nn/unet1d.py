"""1-D conditional U-Net noise predictor (NoMaD's decoder, REFERENCE sec. 1).

Layout NWC: a trajectory is [B, horizon, input_dim]. The condition vector is the diffusion-step
embedding followed by the context z_t; every residual block adds a FiLM bias computed from it.
"""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp


def mish(x: jax.Array) -> jax.Array:
    """Mish activation x * tanh(softplus(x))."""
    return x * jnp.tanh(jax.nn.softplus(x))


def sinusoidal_step_embedding(steps: jax.Array, dim: int) -> jax.Array:
    """Diffusion steps [B] -> [B, dim]: sin of dim/2 log-spaced frequencies, then cos (float32)."""
    half = dim // 2
    freq = jnp.exp(jnp.arange(half, dtype=jnp.float32) * -(jnp.log(10000.0) / (half - 1)))
    angles = steps.astype(jnp.float32)[:, None] * freq[None, :]
    return jnp.concatenate([jnp.sin(angles), jnp.cos(angles)], axis=-1)


def _groups(channels: int, wanted: int) -> int:
    """``wanted`` groups where they divide ``channels``, else the largest divisor below it."""
    groups = max(1, min(wanted, channels))
    while channels % groups:
        groups -= 1
    return groups


class _ConvBlock(nn.Module):
    """Conv1d (same length) -> GroupNorm -> Mish."""

    features: int
    kernel: int
    groups: int
    dtype: jnp.dtype = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        pad = self.kernel // 2
        x = nn.Conv(self.features, (self.kernel,), padding=((pad, pad),), dtype=self.dtype)(x)
        x = nn.GroupNorm(
            num_groups=_groups(self.features, self.groups), epsilon=1e-5, dtype=self.dtype
        )(x)
        return mish(x)


class _ResBlock(nn.Module):
    """Two conv blocks with a FiLM bias from the condition between them, plus a residual path."""

    features: int
    kernel: int
    groups: int
    dtype: jnp.dtype = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array, cond: jax.Array) -> jax.Array:
        h = _ConvBlock(self.features, self.kernel, self.groups, self.dtype, name="block1")(x)
        # Bias-only FiLM (cond_predict_scale = False in NoMaD).
        bias = nn.Dense(self.features, dtype=self.dtype, name="film")(mish(cond))
        h = h + bias[:, None, :]
        h = _ConvBlock(self.features, self.kernel, self.groups, self.dtype, name="block2")(h)
        if x.shape[-1] != self.features:
            x = nn.Conv(self.features, (1,), dtype=self.dtype, name="residual")(x)
        return h + x


class ConditionalUnet1D(nn.Module):
    """(noisy [B, T, input_dim], steps [B], global_cond [B, C]) -> noise [B, T, input_dim]."""

    input_dim: int = 2
    down_dims: tuple[int, ...] = (64, 128, 256)
    kernel: int = 3
    groups: int = 8
    step_embed_dim: int = 256
    dtype: jnp.dtype = jnp.float32

    @nn.compact
    def __call__(self, sample: jax.Array, steps: jax.Array, global_cond: jax.Array) -> jax.Array:
        blk = dict(kernel=self.kernel, groups=self.groups, dtype=self.dtype)
        emb = sinusoidal_step_embedding(steps, self.step_embed_dim)
        emb = nn.Dense(4 * self.step_embed_dim, dtype=self.dtype, name="step_fc1")(emb)
        emb = nn.Dense(self.step_embed_dim, dtype=self.dtype, name="step_fc2")(mish(emb))
        cond = jnp.concatenate([emb, global_cond.astype(emb.dtype)], axis=-1)

        x, skips, levels = sample, [], len(self.down_dims)
        for i, dim in enumerate(self.down_dims):
            x = _ResBlock(dim, name=f"down{i}_res1", **blk)(x, cond)
            x = _ResBlock(dim, name=f"down{i}_res2", **blk)(x, cond)
            skips.append(x)
            if i < levels - 1:  # stride-2 downsample except at the last level
                x = nn.Conv(
                    dim,
                    (3,),
                    strides=(2,),
                    padding=((1, 1),),
                    dtype=self.dtype,
                    name=f"down{i}_pool",
                )(x)
        for i in range(2):
            x = _ResBlock(self.down_dims[-1], name=f"mid{i}", **blk)(x, cond)
        # Up path: levels-1 steps; the skip of the first (full-length) level is never re-read.
        for j, dim in enumerate(reversed(self.down_dims[:-1])):
            x = jnp.concatenate([x, skips.pop()], axis=-1)
            x = _ResBlock(dim, name=f"up{j}_res1", **blk)(x, cond)
            x = _ResBlock(dim, name=f"up{j}_res2", **blk)(x, cond)
            # Transposed conv k4 s2 doubles the length (torch padding 1 == 2 on the dilated input).
            x = nn.ConvTranspose(
                dim, (4,), strides=(2,), padding=((2, 2),), dtype=self.dtype, name=f"up{j}_unpool"
            )(x)
        x = _ConvBlock(self.down_dims[0], name="final_block", **blk)(x)
        return nn.Conv(self.input_dim, (1,), dtype=self.dtype, name="final_conv")(x)
