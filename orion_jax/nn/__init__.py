"""nn: the NoMaD / ViNT networks as Flax Linen modules (GroupNorm / LayerNorm only)."""

from orion_jax.nn.config import TRUNK_NORMS, ModelConfig
from orion_jax.nn.depthwise import FILTER_GRADS, FORWARDS, DepthwiseConv, depthwise_conv
from orion_jax.nn.efficientnet import (
    B0_STAGES,
    EfficientNetTrunk,
    ImageEncoder,
    block_specs,
    norm_groups,
    normalize_images,
    round_filters,
    round_repeats,
)
from orion_jax.nn.groupnorm import GroupNormAct, group_norm_act
from orion_jax.nn.heads import ActionHead, DistanceHead
from orion_jax.nn.transformer import ContextTransformer, sinusoidal_positions
from orion_jax.nn.unet1d import ConditionalUnet1D, mish, sinusoidal_step_embedding

__all__ = [
    "B0_STAGES",
    "FILTER_GRADS",
    "FORWARDS",
    "TRUNK_NORMS",
    "ActionHead",
    "ConditionalUnet1D",
    "ContextTransformer",
    "DepthwiseConv",
    "DistanceHead",
    "EfficientNetTrunk",
    "GroupNormAct",
    "ImageEncoder",
    "ModelConfig",
    "block_specs",
    "depthwise_conv",
    "group_norm_act",
    "mish",
    "norm_groups",
    "normalize_images",
    "round_filters",
    "round_repeats",
    "sinusoidal_positions",
    "sinusoidal_step_embedding",
]
