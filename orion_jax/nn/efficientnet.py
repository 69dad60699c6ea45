"""EfficientNet-B0 trunk with GroupNorm, and the image encoders built on it (REFERENCE sec. 1, 4).

Layout: NHWC throughout. The trunk is stem conv -> MBConv stages -> 1x1 head conv, each followed
by GroupNorm and swish, with no classifier. The encoders add ImageNet normalisation of uint8
input, global average pooling, dropout and a linear projection to the encoding size.
"""

from __future__ import annotations

import math

import flax.linen as nn
import jax
import jax.numpy as jnp

from orion_jax.choices import check_choice
from orion_jax.nn.config import TRUNK_NORMS
from orion_jax.nn.depthwise import DepthwiseConv
from orion_jax.nn.groupnorm import GroupNormAct

# (repeats, kernel, stride of the first block, expand ratio, in filters, out filters) of B0.
B0_STAGES: tuple[tuple[int, int, int, int, int, int], ...] = (
    (1, 3, 1, 1, 32, 16),
    (2, 3, 2, 6, 16, 24),
    (2, 5, 2, 6, 24, 40),
    (3, 3, 2, 6, 40, 80),
    (3, 5, 1, 6, 80, 112),
    (4, 5, 2, 6, 112, 192),
    (1, 3, 1, 6, 192, 320),
)
STEM_FILTERS = 32
HEAD_FILTERS = 1280
SE_RATIO = 0.25
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


def round_filters(filters: int, width_mult: float, divisor: int = 8) -> int:
    """Channels scaled by ``width_mult``, rounded to a multiple of ``divisor`` (>= divisor)."""
    scaled = filters * width_mult
    rounded = max(divisor, int(scaled + divisor / 2) // divisor * divisor)
    if rounded < 0.9 * scaled:  # never round down by more than 10%
        rounded += divisor
    return int(rounded)


def round_repeats(repeats: int, depth_mult: float) -> int:
    """Number of blocks of a stage scaled by ``depth_mult`` (ceil, so every stage keeps >= 1)."""
    return int(math.ceil(depth_mult * repeats))


def norm_groups(channels: int, per_group: int = 16) -> int:
    """GroupNorm groups ``channels // per_group``, lowered until they divide ``channels``, >= 1."""
    groups = max(1, channels // per_group)
    while channels % groups:
        groups -= 1
    return groups


def block_specs(
    width_mult: float, depth_mult: float, stages: int = len(B0_STAGES)
) -> list[tuple[int, int, int, int, int]]:
    """Per MBConv block: (in filters, out filters, kernel, stride, expand ratio), in order,
    of B0's first ``stages`` MBConv stages (all seven by default)."""
    if not 1 <= stages <= len(B0_STAGES):
        raise ValueError(f"EfficientNet stages must be 1..{len(B0_STAGES)}, got {stages}")
    specs = []
    for repeats, kernel, stride, expand, f_in, f_out in B0_STAGES[:stages]:
        c_in, c_out = round_filters(f_in, width_mult), round_filters(f_out, width_mult)
        for i in range(round_repeats(repeats, depth_mult)):
            specs.append(
                (c_in if i == 0 else c_out, c_out, kernel, stride if i == 0 else 1, expand)
            )
    return specs


def normalize_images(images: jax.Array) -> jax.Array:
    """uint8 [..., H, W, 3k] -> float32 ImageNet-normalised (mean/std repeated per RGB frame)."""
    channels = images.shape[-1]
    if channels % 3:
        raise ValueError(f"image channels must be a multiple of 3 (RGB frames), got {channels}")
    mean = jnp.tile(jnp.asarray(IMAGENET_MEAN, jnp.float32), channels // 3)
    std = jnp.tile(jnp.asarray(IMAGENET_STD, jnp.float32), channels // 3)
    return (images.astype(jnp.float32) / 255.0 - mean) / std


def drop_connect(x: jax.Array, rate: float, key: jax.Array) -> jax.Array:
    """Drop whole residual branches per sample with probability ``rate``; rescale the kept ones."""
    keep = 1.0 - rate
    mask = jax.random.bernoulli(key, keep, (x.shape[0],) + (1,) * (x.ndim - 1))
    return jnp.where(mask, x / keep, 0.0).astype(x.dtype)


class _ConvNorm(nn.Module):
    """Bias-free conv (TF "SAME" padding) + GroupNorm, optionally followed by swish."""

    features: int
    kernel: int = 1
    stride: int = 1
    depthwise: bool = False
    activate: bool = True
    norm_eps: float = 1e-5
    dtype: jnp.dtype = jnp.float32
    depthwise_grad: str = "taps"
    depthwise_forward: str = "conv"
    trunk_norm: str = "flax"  # "flax": nn.GroupNorm then swish | "fused": nn.groupnorm

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        check_choice("model.trunk_norm", self.trunk_norm, TRUNK_NORMS)
        if self.depthwise:
            if self.features != x.shape[-1]:
                raise ValueError(
                    f"depthwise conv keeps {x.shape[-1]} channels, not {self.features}"
                )
            conv = DepthwiseConv(
                self.kernel,
                self.stride,
                self.depthwise_grad,
                self.dtype,
                self.depthwise_forward,
                name="conv",
            )
        else:
            conv = nn.Conv(
                self.features,
                (self.kernel, self.kernel),
                strides=(self.stride, self.stride),
                padding="SAME",
                use_bias=False,
                dtype=self.dtype,
                name="conv",
            )
        x = conv(x)
        if self.trunk_norm == "fused":
            return GroupNormAct(
                norm_groups(self.features),
                self.norm_eps,
                self.activate,
                self.dtype,
                name="norm",
            )(x)
        x = nn.GroupNorm(
            num_groups=norm_groups(self.features),
            epsilon=self.norm_eps,
            dtype=self.dtype,
            name="norm",
        )(x)
        return nn.swish(x) if self.activate else x


class _MBConv(nn.Module):
    """Mobile inverted bottleneck: expand -> depthwise -> squeeze-excite -> project (+ skip)."""

    c_in: int
    c_out: int
    kernel: int
    stride: int
    expand: int
    drop_rate: float
    norm_eps: float = 1e-5
    dtype: jnp.dtype = jnp.float32
    depthwise_grad: str = "taps"
    depthwise_forward: str = "conv"
    trunk_norm: str = "flax"

    @nn.compact
    def __call__(self, x: jax.Array, deterministic: bool) -> jax.Array:
        inputs = x
        wide = self.c_in * self.expand
        common = dict(norm_eps=self.norm_eps, dtype=self.dtype, trunk_norm=self.trunk_norm)
        if self.expand != 1:
            x = _ConvNorm(wide, name="expand", **common)(x)
        x = _ConvNorm(
            wide,
            self.kernel,
            self.stride,
            depthwise=True,
            depthwise_grad=self.depthwise_grad,
            depthwise_forward=self.depthwise_forward,
            name="depthwise",
            **common,
        )(x)
        # The squeeze width follows the block's input width, not its expanded width.
        squeeze = max(1, int(self.c_in * SE_RATIO))
        s = jnp.mean(x, axis=(1, 2), keepdims=True)
        s = nn.swish(nn.Conv(squeeze, (1, 1), dtype=self.dtype, name="se_reduce")(s))
        s = nn.Conv(wide, (1, 1), dtype=self.dtype, name="se_expand")(s)
        x = x * nn.sigmoid(s)
        x = _ConvNorm(self.c_out, activate=False, name="project", **common)(x)
        if self.stride == 1 and self.c_in == self.c_out:
            if not deterministic and self.drop_rate > 0.0:
                x = drop_connect(x, self.drop_rate, self.make_rng("dropout"))
            x = x + inputs
        return x


class EfficientNetTrunk(nn.Module):
    """EfficientNet-B0 features [B, H, W, C] -> [B, H/32, W/32, round_filters(1280)], no top."""

    width_mult: float = 1.0
    depth_mult: float = 1.0
    drop_connect: float = 0.2
    norm_eps: float = 1e-5
    dtype: jnp.dtype = jnp.float32
    depthwise_grad: str = "taps"
    depthwise_forward: str = "conv"
    stages: int = len(B0_STAGES)  # B0's first `stages` MBConv stages (7 = all)
    remat: bool = False  # recompute each block in the backward pass (same parameter names)
    trunk_norm: str = "flax"

    @nn.compact
    def __call__(self, x: jax.Array, deterministic: bool = True) -> jax.Array:
        common = dict(norm_eps=self.norm_eps, dtype=self.dtype, trunk_norm=self.trunk_norm)
        x = _ConvNorm(round_filters(STEM_FILTERS, self.width_mult), 3, 2, name="stem", **common)(x)
        specs = block_specs(self.width_mult, self.depth_mult, self.stages)
        # static_argnums counts the module as 0: `deterministic` (2) selects the code path
        mbconv = nn.remat(_MBConv, static_argnums=(2,)) if self.remat else _MBConv
        for idx, (c_in, c_out, kernel, stride, expand) in enumerate(specs):
            # Drop-connect rate grows linearly with depth: 0.2 * block_index / num_blocks.
            rate = self.drop_connect * idx / len(specs)
            block = mbconv(
                c_in,
                c_out,
                kernel,
                stride,
                expand,
                rate,
                depthwise_grad=self.depthwise_grad,
                depthwise_forward=self.depthwise_forward,
                name=f"block{idx}",
                **common,
            )
            x = block(x, deterministic)
        return _ConvNorm(round_filters(HEAD_FILTERS, self.width_mult), name="head", **common)(x)


class ImageEncoder(nn.Module):
    """uint8 images [B, H, W, 3k] -> [B, encoding_size]: trunk, mean pool, dropout, Dense."""

    encoding_size: int = 256
    width_mult: float = 1.0
    depth_mult: float = 1.0
    drop_connect: float = 0.2
    dropout: float = 0.2
    norm_eps: float = 1e-5
    dtype: jnp.dtype = jnp.float32
    depthwise_grad: str = "taps"
    depthwise_forward: str = "conv"
    stages: int = len(B0_STAGES)
    remat: bool = False
    trunk_norm: str = "flax"

    @nn.compact
    def __call__(self, images: jax.Array, deterministic: bool = True) -> jax.Array:
        x = normalize_images(images)
        trunk = EfficientNetTrunk(
            self.width_mult,
            self.depth_mult,
            self.drop_connect,
            self.norm_eps,
            self.dtype,
            depthwise_grad=self.depthwise_grad,
            depthwise_forward=self.depthwise_forward,
            stages=self.stages,
            remat=self.remat,
            trunk_norm=self.trunk_norm,
            name="trunk",
        )
        x = jnp.mean(trunk(x, deterministic), axis=(1, 2))
        x = nn.Dropout(self.dropout)(x, deterministic=deterministic)
        return nn.Dense(self.encoding_size, dtype=self.dtype, name="project")(x)
