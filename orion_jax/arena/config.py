"""Configuration of the MJX arena, its robot and camera, and the decision / control timing."""

from dataclasses import dataclass
from typing import ClassVar

import numpy as np


@dataclass(frozen=True)
class ArenaConfig:
    """World, Husky and camera settings shared by data collection and evaluation."""

    # the interval of each number field (config.override refuses a value outside it, or
    # one not finite, naming the field; every element of a tuple)
    RANGES: ClassVar[dict[str, str]] = {
        "image_size": "[1, inf)",
        "hfov_deg": "(0, 180)",
        "physics_dt": "(0, inf)",
        "decision_hz": "(0, inf)",
        "control_hz": "[0, inf)",
        "max_speed": "(0, inf)",
        "max_omega": "(0, inf)",
        "camera_height": "(0, inf)",
        "max_depth": "(0, inf)",
        "texture_size": "[1, inf)",
        "camera_candidates": "[1, inf)",
    }

    image_size: int = 96
    hfov_deg: float = 100.0  # ZED-like wide horizontal view, square crop for the policy
    # nominal physics step (50 Hz); the MJX timestep is this rounded so that a whole number
    # of steps lasts exactly one decision (physics_step: 0.25 s / 12 at the defaults)
    physics_dt: float = 0.02
    decision_hz: float = 4.0  # policy / camera rate (paper robot: 3 Hz)
    # Low-level controller rate (Hz): how often, within a decision, the command is worked out
    # again from the current pose; a whole multiple of decision_hz. 0: the decision rate, so
    # one command is held for the whole decision.
    control_hz: float = 0.0
    max_speed: float = 1.0  # m/s
    max_omega: float = 1.5  # rad/s
    camera_height: float = 0.6
    max_depth: float = 30.0
    texture_size: int = 32
    # Boxes kept per image column by the camera; depth is exact when a column ray hits no more.
    camera_candidates: int = 8


def decision_substeps(cfg: ArenaConfig) -> int:
    """Physics steps per decision: ``round(1 / (decision_hz * physics_dt))``, at least 1."""
    if cfg.decision_hz <= 0 or cfg.physics_dt <= 0:
        raise ValueError(
            f"arena.decision_hz ({cfg.decision_hz}) and arena.physics_dt ({cfg.physics_dt}) "
            "must be positive"
        )
    return max(1, round(1 / (cfg.decision_hz * cfg.physics_dt)))


def physics_step(cfg: ArenaConfig) -> float:
    """The MJX timestep (s): one decision period split into :func:`decision_substeps` equal
    steps, so simulated time advances by exactly 1 / decision_hz per decision (at 4 Hz and a
    nominal 0.02 s, 12 steps of 0.25 / 12 = 0.0208 s, not 12 of 0.02 = 0.24 s)."""
    return 1.0 / (cfg.decision_hz * decision_substeps(cfg))


def control_ticks(cfg: ArenaConfig) -> int:
    """Control ticks per decision (1 when control_hz is 0); a clear error for a bad rate."""
    if cfg.control_hz == 0:
        return 1
    ratio = cfg.control_hz / cfg.decision_hz if cfg.decision_hz > 0 else float("nan")
    ticks = round(ratio) if np.isfinite(ratio) else 0
    if cfg.control_hz < 0 or ticks < 1 or abs(ratio - ticks) > 1e-6:
        raise ValueError(
            f"arena.control_hz ({cfg.control_hz}) must be 0 or a whole multiple of "
            f"arena.decision_hz ({cfg.decision_hz})"
        )
    substeps = decision_substeps(cfg)
    if ticks > substeps:
        raise ValueError(
            f"arena.control_hz ({cfg.control_hz}) is faster than the physics: a decision has "
            f"{substeps} physics steps of {physics_step(cfg):.4g} s, so at most "
            f"{substeps * cfg.decision_hz:g} Hz"
        )
    return ticks


def control_schedule(cfg: ArenaConfig) -> tuple[np.ndarray, np.ndarray]:
    """Per physics step of a decision: (starts [S] bool, elapsed [S] float32 s).

    ``starts`` marks the first physics step of each control tick (tick i starts at step
    floor(i * S / ticks)); ``elapsed`` is the time since the decision began at each step.
    """
    substeps, ticks = decision_substeps(cfg), control_ticks(cfg)
    starts = np.zeros(substeps, bool)
    starts[(np.arange(ticks) * substeps) // ticks] = True
    return starts, (np.arange(substeps) * physics_step(cfg)).astype(np.float32)
