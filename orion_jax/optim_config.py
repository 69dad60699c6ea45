"""Configuration of the optax-free optimiser."""

from dataclasses import dataclass
from typing import ClassVar

SCHEDULES = ("cosine", "constant")


@dataclass(frozen=True)
class OptimConfig:
    """AdamW + linear warm-up + cosine decay + global-norm clipping + EMA weights."""

    # the interval of each number field (config.override refuses a value outside it, or
    # one not finite, naming the field; every element of a tuple)
    RANGES: ClassVar[dict[str, str]] = {
        "lr": "[0, inf)",
        "pretrain_lr": "[0, inf)",
        "weight_decay": "[0, inf)",
        "b1": "[0, 1)",
        "b2": "[0, 1)",
        "eps": "(0, inf)",
        "warmup_steps": "[0, inf)",
        "warmup_epochs": "[0, inf)",
        "final_lr_frac": "[0, 1]",
        "clip_norm": "[0, inf)",
        "ema_power": "(0, inf)",
        "ema_max_decay": "[0, 1]",
    }

    CHOICES: ClassVar[dict[str, tuple[str, ...]]] = {"schedule": SCHEDULES}

    lr: float = 1e-4  # base learning rate (stage 2, and stage 1 unless pretrain_lr is set)
    pretrain_lr: float = 0.0  # stage-1 base rate; 0 = the same as lr
    weight_decay: float = 1e-2
    b1: float = 0.9
    b2: float = 0.999
    eps: float = 1e-8
    warmup_steps: int = 0
    warmup_epochs: float = 0.0  # > 0: the warm-up in epochs of the training data (replaces steps)
    pretrain_warmup: bool = True  # False: stage 1 has no warm-up (the paper's stage 1: cosine only)
    schedule: str = "cosine"  # "cosine" | "constant"
    final_lr_frac: float = 0.0
    clip_norm: float = 1.0  # global-norm clip; 0: none (the paper preset: NoMaD has none)
    ema_power: float = 0.75
    ema_max_decay: float = 0.9999
