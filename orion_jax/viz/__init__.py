"""Pictures of evaluation: opencv overlays and mp4, matplotlib figures, rerun recordings.

``rerun`` is imported inside :mod:`orion_jax.viz.recording`'s functions only.
"""

from orion_jax.viz.figures import (
    episode_recording,
    episode_video,
    route_comparison,
    subgoal_distances,
    walls_from_boxes,
)
from orion_jax.viz.overlays import (
    TopDown,
    draw_candidates,
    draw_topdown,
    project_ground,
    side_by_side,
    write_mp4,
)

__all__ = [
    "TopDown",
    "draw_candidates",
    "draw_topdown",
    "episode_recording",
    "episode_video",
    "project_ground",
    "route_comparison",
    "side_by_side",
    "subgoal_distances",
    "walls_from_boxes",
    "write_mp4",
]
