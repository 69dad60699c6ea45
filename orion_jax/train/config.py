"""Configuration of stage-1 / stage-2 training runs."""

from dataclasses import dataclass
from typing import ClassVar

SWEEP_MODES = ("vmap", "map")  # train/sweep.py


@dataclass(frozen=True)
class TrainConfig:
    """One training run: method, length, logging, checkpoints."""

    # the interval of each number field (config.override refuses a value outside it, or
    # one not finite, naming the field; every element of a tuple)
    RANGES: ClassVar[dict[str, str]] = {
        "batch_size": "[1, inf)",
        "seed": "[0, inf)",
        "steps": "[0, inf)",
        "epochs": "[0, inf)",
        "log_every": "[1, inf)",
        "ckpt_every": "[1, inf)",
        "distance_alpha": "[0, inf)",
        "goal_mask_prob": "[0, 1]",
    }

    # train.method is checked against train.methods.METHODS by config.override
    CHOICES: ClassVar[dict[str, tuple[str, ...]]] = {"sweep_mode": SWEEP_MODES}

    method: str = "orion"
    batch_size: int = 256
    steps: int = 1000
    epochs: float = 0.0  # > 0: the run length in epochs of the training data (replaces steps)
    log_every: int = 10
    ckpt_every: int = 200
    out_dir: str = "runs/default"
    seed: int = 0
    distance_alpha: float = 1e-4
    goal_mask_prob: float = 0.5
    init_encoder: str = ""  # stage-1 checkpoint to start the modules it trained from
    # how a sweep group's variants share one compiled step: "vmap" batches them (each
    # convolution becomes a grouped one over the variants), "map" runs them one after another
    # inside the same program (lax.map: ordinary convolutions, sequential speed)
    sweep_mode: str = "vmap"
    # draw curves.png from metrics.jsonl at the end of a run (matplotlib); off where it is
    # not installed, e.g. the GPU benchmarks' machine
    curves: bool = True
