"""Configuration of the training-sample sources."""

from dataclasses import dataclass


@dataclass(frozen=True)
class DataConfig:
    """Where samples come from and how goals and labels are drawn."""

    source: str = "arena"  # "arena" (rendered on device) | "disk" (NoMaD/GNM layout)
    paths: tuple[str, ...] = ()
    image_size: int = 96
    aspect: float = 4.0 / 3.0  # centre-crop aspect before resizing (disk source)
    context_size: int = 3
    len_traj_pred: int = 8
    waypoint_spacing: int = 1
    goal_rule: str = "nomad"  # "nomad" (stage 2) | "orion" (stage 1)
    min_goal_dist: int = 3
    max_goal_dist: int = 20
    balanced: bool = False
    split_ratio: float = 0.9
    split_file: str = ""
    num_threads: int = 2
    prefetch: int = 2
    skip_bad: bool = False
    seed: int = 0
