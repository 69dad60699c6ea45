"""Configuration of closed-loop evaluation."""

from dataclasses import dataclass


@dataclass(frozen=True)
class EvalConfig:
    """Navigator and protocol (paper Sec. 4.1; NoMaD deployment loop)."""

    routes: tuple[str, ...] = (
        "indoor-basic",
        "indoor-intersection",
        "outdoor-basic",
        "outdoor-multi-intersection",
    )
    episodes: int = 100
    time_limit_s: float = 300.0
    window_before: int = 4
    window_after: int = 5
    close_threshold: float = 3.0
    waypoint_index: int = 2
    seed: int = 0
