"""Training samples: one batch structure, from datasets on disk (NoMaD/GNM) or the arena."""

from orion_jax.data.batch import Batch, batch_spec, check_batch
from orion_jax.data.config import DataConfig
from orion_jax.data.gnm import DatasetError, SampleIndex, build_index, goal_pairs
from orion_jax.data.labels import relative_pose, sample_labels, scaled_waypoints, to_local
from orion_jax.data.loader import (
    DiskSource,
    assemble_batch,
    disk_source,
    epoch_plan,
    iterate_batches,
    iterate_epoch,
    load_frame,
    plan_labels,
)
from orion_jax.data.samplers import SamplePlan, balanced_plan, uniform_plan
from orion_jax.data.stats import DataStats, dataset_stats, format_stats, plot_stats

__all__ = [
    "Batch",
    "DataConfig",
    "DataStats",
    "DatasetError",
    "DiskSource",
    "SampleIndex",
    "SamplePlan",
    "assemble_batch",
    "balanced_plan",
    "batch_spec",
    "build_index",
    "check_batch",
    "dataset_stats",
    "disk_source",
    "epoch_plan",
    "format_stats",
    "goal_pairs",
    "iterate_batches",
    "iterate_epoch",
    "load_frame",
    "plan_labels",
    "plot_stats",
    "relative_pose",
    "sample_labels",
    "scaled_waypoints",
    "to_local",
    "uniform_plan",
]
