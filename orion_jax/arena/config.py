"""Configuration of the MJX arena, its robot and camera."""

from dataclasses import dataclass


@dataclass(frozen=True)
class ArenaConfig:
    """World, Husky and camera settings shared by data collection and evaluation."""

    image_size: int = 96
    hfov_deg: float = 100.0  # ZED-like wide horizontal view, square crop for the policy
    physics_dt: float = 0.02  # 50 Hz
    decision_hz: float = 4.0  # policy / camera rate (paper robot: 3 Hz)
    max_speed: float = 1.0  # m/s
    max_omega: float = 1.5  # rad/s
    camera_height: float = 0.6
    max_depth: float = 30.0
    texture_size: int = 32
    # Boxes kept per image column by the camera; depth is exact when a column ray hits no more.
    camera_candidates: int = 8
