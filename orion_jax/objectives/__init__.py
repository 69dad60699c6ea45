"""Control classes, running statistics and pretraining objectives (ORION, NC-ETF, CE)."""

from orion_jax.objectives.ce import ce_loss, ce_num_classes, init_ce_head
from orion_jax.objectives.classes import (
    ObjectiveError,
    angle_to_class,
    class_edges,
    equal_angle_edges,
    goal_relative_angle,
    kmeans_bin_edges,
    num_classes,
    repo_class,
    wrap_angle,
)
from orion_jax.objectives.config import ObjectiveConfig
from orion_jax.objectives.diagnostics import (
    class_mean_cosines,
    class_projections,
    feature_norm,
    nc1_trace_ratio,
    nc_diagnostics,
    ordinal_violations,
    within_class_variance_split,
)
from orion_jax.objectives.etf import cdnv, nc_etf_loss, std_angle, std_norm
from orion_jax.objectives.onc import (
    ordinal_targets,
    orion_loss,
    orth_compactness,
    track_class_stats,
    update_ordinal_axis,
)
from orion_jax.objectives.stats import (
    ClassStats,
    class_means_centre,
    class_variances,
    global_mean,
    init_class_stats,
    update_class_stats,
)

__all__ = [
    "ClassStats",
    "ObjectiveConfig",
    "ObjectiveError",
    "angle_to_class",
    "cdnv",
    "ce_loss",
    "ce_num_classes",
    "class_edges",
    "class_mean_cosines",
    "class_means_centre",
    "class_projections",
    "class_variances",
    "equal_angle_edges",
    "feature_norm",
    "global_mean",
    "goal_relative_angle",
    "init_ce_head",
    "init_class_stats",
    "kmeans_bin_edges",
    "nc1_trace_ratio",
    "nc_diagnostics",
    "nc_etf_loss",
    "num_classes",
    "ordinal_targets",
    "ordinal_violations",
    "orth_compactness",
    "orion_loss",
    "repo_class",
    "std_angle",
    "std_norm",
    "track_class_stats",
    "update_class_stats",
    "update_ordinal_axis",
    "within_class_variance_split",
    "wrap_angle",
]
