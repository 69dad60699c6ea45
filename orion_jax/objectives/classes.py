"""Goal-relative control classes (paper Sec. 3.2, supplement Sec. on bins and REPO).

Ordinal classes: the goal-relative angle ``alpha`` is cut into ``K`` bins over
the front field of view; class 0 is the far right (most negative ``alpha``),
class ``K - 1`` the far left, and class ``K`` is out of view (OOV).
"""

from __future__ import annotations

import numpy as np

from orion_jax.arrays import array_module
from orion_jax.choices import check_choice
from orion_jax.objectives.config import BIN_SCHEMES, CLASS_SCHEMES, ObjectiveConfig

NUM_REPO_CLASSES = 8


class ObjectiveError(ValueError):
    """A bad argument to an objective, class or statistics function."""


def wrap_angle(angle):
    """Any angle (radians) -> the same direction in [-pi, pi) (numpy in, numpy out; jax in,
    jax out, as every function here: ``arrays.array_module``)."""
    xp = array_module(angle)
    wrapped = xp.mod(angle + np.pi, 2.0 * np.pi) - np.pi
    # mod may round a tiny negative input up to exactly 2 pi.
    return xp.where(wrapped >= np.pi, wrapped - 2.0 * np.pi, wrapped)


def goal_relative_angle(pose, goal_xy):
    """pose [..., 3] (x, y, yaw), goal_xy [..., 2] -> alpha [...] in [-pi, pi), + = left."""
    xp = array_module(pose, goal_xy)
    pose, goal_xy = xp.asarray(pose), xp.asarray(goal_xy)
    if pose.shape[-1] != 3 or goal_xy.shape[-1] != 2:
        raise ObjectiveError(
            f"goal_relative_angle: pose must end in 3 (x, y, yaw) and goal_xy in 2, "
            f"got {pose.shape} and {goal_xy.shape}"
        )
    bearing = xp.arctan2(goal_xy[..., 1] - pose[..., 1], goal_xy[..., 0] - pose[..., 0])
    return wrap_angle(bearing - pose[..., 2])


def equal_angle_edges(num_bins: int, fov_deg=(-90.0, 90.0)) -> np.ndarray:
    """K equal angular bins over the field of view -> edges [K+1] float32 radians (Sec. 4.1)."""
    lo, hi = _check_fov(num_bins, fov_deg)
    return np.linspace(lo, hi, num_bins + 1).astype(np.float32)


def angle_to_class(alpha, edges):
    """alpha [...] radians -> int32 class [...]: k for edges[k] <= alpha < edges[k+1], K outside."""
    xp = array_module(alpha, edges)
    edges = xp.asarray(edges, xp.float32)  # as on the device, for host and device alike
    num_bins = edges.shape[0] - 1
    # Number of edges at or below alpha; NaN compares False everywhere and lands in OOV.
    above = xp.sum(xp.asarray(alpha)[..., None] >= edges, axis=-1)
    in_view = (above >= 1) & (above <= num_bins)
    return xp.where(in_view, above - 1, num_bins).astype(xp.int32)


def kmeans_bin_edges(angles, num_bins: int, fov_deg=(-90.0, 90.0), iters: int = 50) -> np.ndarray:
    """1-D k-means over the in-view angles [N] (radians) -> edges [K+1] float32 (supplement)."""
    lo, hi = _check_fov(num_bins, fov_deg)
    x = np.asarray(angles, dtype=np.float64).reshape(-1)
    x = x[(x >= lo) & (x < hi)]
    if x.size < num_bins:
        raise ObjectiveError(
            f"kmeans_bin_edges: {x.size} in-view angles cannot fill {num_bins} bins "
            f"over fov_deg={tuple(fov_deg)}"
        )
    # Start from the equal-angle bin centres so the result is deterministic.
    start = np.linspace(lo, hi, num_bins + 1)
    centres = 0.5 * (start[:-1] + start[1:])
    for _ in range(iters):
        nearest = np.argmin(np.abs(x[:, None] - centres[None, :]), axis=1)
        sums = np.bincount(nearest, weights=x, minlength=num_bins)
        counts = np.bincount(nearest, minlength=num_bins)
        moved = np.where(counts > 0, sums / np.maximum(counts, 1), centres)  # empty: stay
        if np.allclose(moved, centres, rtol=0.0, atol=1e-12):
            break
        centres = moved
    centres = np.sort(centres)
    inner = 0.5 * (centres[:-1] + centres[1:])
    return np.concatenate([[lo], inner, [hi]]).astype(np.float32)


def repo_class(rel_pose):
    """rel_pose [..., 3] (dx, dy, dtheta) -> int32 REPO class in [0, 8) (Qi et al.'s orthants).

    Bit order: class = [dx > 0] + 2 [dy > 0] + 4 [dtheta > 0]; a zero component
    counts as negative (bit clear).
    """
    xp = array_module(rel_pose)
    rel_pose = xp.asarray(rel_pose)
    if rel_pose.shape[-1] != 3:
        raise ObjectiveError(
            f"repo_class: rel_pose must end in 3 (dx, dy, dtheta), got {rel_pose.shape}"
        )
    bits = (rel_pose > 0).astype(xp.int32)
    return bits[..., 0] + 2 * bits[..., 1] + 4 * bits[..., 2]


def class_edges(cfg: ObjectiveConfig, train_angles=None) -> np.ndarray:
    """Bin edges [K+1] from ``objective.bin_scheme`` (k-means needs the training angles)."""
    check_choice("objective.bin_scheme", cfg.bin_scheme, BIN_SCHEMES, ObjectiveError)
    if cfg.bin_scheme == "equal":
        return equal_angle_edges(cfg.num_bins, cfg.fov_deg)
    if train_angles is None:
        raise ObjectiveError("objective.bin_scheme='kmeans' needs train_angles (radians)")
    return kmeans_bin_edges(train_angles, cfg.num_bins, cfg.fov_deg)


def num_classes(cfg: ObjectiveConfig) -> int:
    """Number of classes C of ``objective.class_scheme``: K + 1 (OOV included) or 8 (REPO)."""
    check_choice("objective.class_scheme", cfg.class_scheme, CLASS_SCHEMES, ObjectiveError)
    return cfg.num_bins + 1 if cfg.class_scheme == "ordinal" else NUM_REPO_CLASSES


def _check_fov(num_bins, fov_deg) -> tuple[float, float]:
    if int(num_bins) != num_bins or num_bins < 1:
        raise ObjectiveError(f"num_bins must be a positive integer, got {num_bins!r}")
    if len(fov_deg) != 2 or not -180.0 <= fov_deg[0] < fov_deg[1] <= 180.0:
        raise ObjectiveError(
            f"fov_deg must be (lo, hi) with -180 <= lo < hi <= 180, got {fov_deg!r}"
        )
    return float(np.deg2rad(fov_deg[0])), float(np.deg2rad(fov_deg[1]))
