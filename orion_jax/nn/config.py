"""Configuration of the NoMaD / ViNT networks."""

from dataclasses import dataclass
from typing import ClassVar

POLICIES = ("nomad", "vint")
NC_SITES = ("goal_encoder", "context")
COMPUTE_DTYPES = ("float32", "bfloat16")
DEPTHWISE_GRADS = ("xla", "taps", "grouped")  # nn/depthwise
DEPTHWISE_FORWARDS = ("conv", "taps")
TRUNK_NORMS = ("flax", "fused")  # nn/groupnorm


@dataclass(frozen=True)
class ModelConfig:
    """Sizes of every module of the policy (reference: NoMaD's nomad.yaml)."""

    # the interval of each number field (config.override refuses a value outside it, or
    # one not finite, naming the field; every element of a tuple)
    RANGES: ClassVar[dict[str, str]] = {
        "image_size": "[1, inf)",
        "width_mult": "(0, inf)",
        "depth_mult": "(0, inf)",
        "trunk_stages": "[1, 7]",
        "drop_connect": "[0, 1)",
        "encoder_dropout": "[0, 1)",
        "encoder_norm_eps": "(0, inf)",
        "encoding_size": "[1, inf)",
        "context_size": "[0, inf)",
        "num_layers": "[1, inf)",
        "num_heads": "[1, inf)",
        "ff_dim": "[1, inf)",
        "dropout": "[0, 1)",
        "unet_down_dims": "[1, inf)",
        "unet_kernel": "[1, inf)",
        "unet_groups": "[1, inf)",
        "step_embed_dim": "[1, inf)",
        "horizon": "[1, inf)",
    }

    # the values each text field takes (config.override refuses others, naming the field)
    CHOICES: ClassVar[dict[str, tuple[str, ...]]] = {
        "policy": POLICIES,
        "nc_site": NC_SITES,
        "compute_dtype": COMPUTE_DTYPES,
        "depthwise_grad": DEPTHWISE_GRADS,
        "depthwise_forward": DEPTHWISE_FORWARDS,
        "trunk_norm": TRUNK_NORMS,
    }

    policy: str = "nomad"  # "nomad" (diffusion) | "vint" (regression)
    image_size: int = 96
    width_mult: float = 1.0  # EfficientNet width knob (1.0 = B0)
    depth_mult: float = 1.0  # EfficientNet depth knob (1.0 = B0)
    # how many of B0's seven MBConv stages the trunks keep, in order (7 = B0): a shallower
    # trunk for tests, whose cost on a CPU is compiling the program, about linear in blocks
    trunk_stages: int = 7
    drop_connect: float = 0.2
    # NoMaD keeps EfficientNet-B0's top dropout (rate 0.2) between pooling and the projection.
    encoder_dropout: float = 0.2
    # GroupNorm epsilon of the trunks: NoMaD swaps BatchNorm for torch's GroupNorm default (1e-5).
    encoder_norm_eps: float = 1e-5
    encoding_size: int = 256
    context_size: int = 3  # number of past frames; the context holds context_size + 1
    num_layers: int = 4
    num_heads: int = 4
    ff_dim: int = 1024
    dropout: float = 0.1
    unet_down_dims: tuple[int, ...] = (64, 128, 256)
    unet_kernel: int = 3
    unet_groups: int = 8
    step_embed_dim: int = 256
    horizon: int = 8  # len_traj_pred
    nc_site: str = "goal_encoder"  # "goal_encoder" | "context"
    nc_layernorm: bool = False
    compute_dtype: str = "float32"  # "float32" | "bfloat16"; params stay float32
    # how depthwise-conv filter gradients are computed: "taps" | "grouped" | "xla" (nn/depthwise)
    depthwise_grad: str = "taps"
    # how the depthwise convolutions themselves run: "conv" (one grouped convolution, cuDNN on
    # the GPU) | "taps" (a sum of k*k shifted, scaled copies of the input, one fused loop)
    depthwise_forward: str = "conv"
    # recompute each MBConv block's activations in the backward pass (jax.checkpoint) instead
    # of keeping them: less memory held and written between the passes, more arithmetic;
    # the same values and gradients
    remat: bool = False
    # the trunks' GroupNorm + swish: "flax" (nn.GroupNorm then swish, differentiated by JAX,
    # which keeps float32 intermediates for the backward pass) | "fused" (one function whose
    # backward recomputes them from the normalised input: nn.groupnorm); the same parameters
    trunk_norm: str = "flax"
