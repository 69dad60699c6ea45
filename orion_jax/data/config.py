"""Configuration of the training-sample sources."""

from dataclasses import dataclass
from typing import ClassVar

SOURCES = ("arena", "disk")
GOAL_RULES = ("nomad", "orion")


@dataclass(frozen=True)
class DataConfig:
    """Where samples come from and how goals and labels are drawn."""

    # the interval of each number field (config.override refuses a value outside it, or
    # one not finite, naming the field; every element of a tuple)
    RANGES: ClassVar[dict[str, str]] = {
        "image_size": "[1, inf)",
        "aspect": "(0, inf)",
        "context_size": "[0, inf)",
        "len_traj_pred": "[1, inf)",
        "waypoint_spacing": "[1, inf)",
        # the goal distances' own rules (1 <= min <= max) are gnm.build_index's, with both named
        "min_goal_dist": "[0, inf)",
        "max_goal_dist": "[0, inf)",
        "split_seed": "[0, inf)",
        "seed": "[0, inf)",
        "split_ratio": "[0, 1]",
        "num_threads": "[0, inf)",  # 0: decode in the calling thread
        "prefetch": "[0, inf)",
        "render_strength": "[0, inf)",
    }

    CHOICES: ClassVar[dict[str, tuple[str, ...]]] = {"source": SOURCES, "goal_rule": GOAL_RULES}

    source: str = "arena"  # "arena" (rendered on device) | "disk" (NoMaD/GNM layout)
    paths: tuple[str, ...] = ()
    # Metres between consecutive frames, one per path; empty = read each folder's dataset.json.
    metric_spacing: tuple[float, ...] = ()
    image_size: int = 96
    aspect: float = 4.0 / 3.0  # centre-crop aspect (width / height) before resizing (disk source)
    context_size: int = 3
    len_traj_pred: int = 8
    waypoint_spacing: int = 1  # frames between context frames, waypoints and goal steps
    goal_rule: str = "nomad"  # "nomad" (stage 2) | "orion" (stage 1)
    min_goal_dist: int = 3  # ORION rule: nearest goal; both rules: actions valid above it
    max_goal_dist: int = 20  # farthest goal; NoMaD negatives get this distance label
    # class-balanced batches (NC-ETF's, REFERENCE sec. 5): every class a real goal can have
    # in every batch with at least that many slots besides the negatives, which keep the
    # NoMaD rule's share (disk: per-epoch plans cycling each class's pairs; arena: drawn per
    # batch from every pair of each class)
    balanced: bool = False
    split_ratio: float = 0.9
    split_file: str = ""  # text file naming the train trajectories (see data/gnm.py)
    split_seed: int = 0
    num_threads: int = 2
    prefetch: int = 2
    skip_bad: bool = False
    # decode every image while building the sample index (on num_threads threads; once per
    # trajectory and file list, marked in the cache's decoded/ folder): an image whose
    # JPEG markers are intact but which does not decode is then a bad trajectory (an error
    # naming it, or skipped with skip_bad) instead of stopping training when a loader
    # thread reaches it
    decode_check: bool = False
    # sample-index cache (and decode_check markers); empty = $ORION_CACHE/index, else
    # ~/.cache/orion_jax/index
    cache_dir: str = ""
    render_strength: float = 1.0  # arena source: texture/lighting randomisation strength
    seed: int = 0
