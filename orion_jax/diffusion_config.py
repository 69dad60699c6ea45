"""Configuration of DDPM and the action representation."""

from dataclasses import dataclass
from typing import ClassVar


@dataclass(frozen=True)
class DiffusionConfig:
    """DDPM (squaredcos_cap_v2, epsilon prediction) and action normalisation."""

    # the interval of each number field (config.override refuses a value outside it, or
    # one not finite, naming the field; every element of a tuple)
    RANGES: ClassVar[dict[str, str]] = {
        "num_train_steps": "[1, inf)",
        "num_samples": "[1, inf)",
        "sampler_unroll": "[1, inf)",
        "action_min": "(-inf, inf)",
        "action_max": "(-inf, inf)",
    }

    num_train_steps: int = 10
    num_samples: int = 8
    clip_sample: bool = True
    # denoising steps per iteration of the sampler's lax.scan (1 = a rolled loop; 10 = one
    # straight-line program, which XLA can launch as fewer, larger GPU graphs; same samples)
    sampler_unroll: int = 1
    action_min: tuple[float, float] = (-2.5, -4.0)
    action_max: tuple[float, float] = (5.0, 4.0)
