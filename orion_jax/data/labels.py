"""Labels of one sample from poses: actions, temporal distance, goal-relative angle and class.

One implementation for both sources: every function takes numpy arrays (the disk loader, in
float64 on the host) or jax arrays (the arena source, under jit) and returns the same kind.
The class edges and angle come from ``orion_jax.objectives`` and the action normalisation from
``orion_jax.diffusion`` so that their semantics live in one place.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from orion_jax.arrays import array_module as _xp


def wrap_angle(a: Any) -> Any:
    """Angles wrapped into [-pi, pi)."""
    xp = _xp(a)
    wrapped = xp.mod(a + xp.pi, 2 * xp.pi) - xp.pi
    return xp.where(wrapped >= xp.pi, wrapped - 2 * xp.pi, wrapped)  # mod may round up to 2 pi


def to_local(points: Any, pose: Any) -> Any:
    """World points [..., N, 2] -> the robot frame of ``pose`` [..., 3] (x forward, y left)."""
    xp = _xp(points, pose)
    d = points - pose[..., None, :2]
    c, s = xp.cos(pose[..., 2])[..., None], xp.sin(pose[..., 2])[..., None]
    return xp.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]], axis=-1)


def relative_pose(pose: Any, goal_pose: Any) -> Any:
    """(dx, dy, dtheta) [..., 3] of ``goal_pose`` seen from ``pose`` (both [..., 3] x, y, yaw)."""
    xp = _xp(pose, goal_pose)
    local = to_local(goal_pose[..., None, :2], pose)[..., 0, :]
    return xp.concatenate([local, wrap_angle(goal_pose[..., 2:] - pose[..., 2:])], axis=-1)


def scaled_waypoints(pose: Any, future_xy: Any, scale: Any) -> Any:
    """Future positions [B, N, 2] in the robot frame at ``pose`` [B, 3], divided by ``scale`` [B].

    ``scale`` = metric_waypoint_spacing x waypoint_spacing (REFERENCE sec. 1), so one unit is
    one step of nominal travel.
    """
    return to_local(future_xy, pose) / scale[..., None, None]


def normalized_actions(waypoints: Any, diffusion_cfg: Any = None) -> Any:
    """Scaled waypoints [B, N, 2] -> normalised per-step deltas in [-1, 1] (diffusion module)."""
    from orion_jax import diffusion

    stats = _action_stats(diffusion, diffusion_cfg)
    out = diffusion.normalize_actions(waypoints, stats)
    return out if _xp(waypoints) is not np else np.asarray(out, np.float32)


def _action_stats(diffusion: Any, diffusion_cfg: Any) -> Any:
    if diffusion_cfg is None:
        return diffusion.ActionStats.default()
    return diffusion.action_stats_from_config(diffusion_cfg)


def goal_angle(pose: Any, goal_xy: Any) -> Any:
    """Goal-relative angle alpha [B] in [-pi, pi) from ``pose`` [B, 3] to ``goal_xy`` [B, 2]."""
    from orion_jax.objectives import goal_relative_angle

    xp = _xp(pose, goal_xy)
    # Shift the origin to the robot first: large world coordinates would lose float32 bits.
    rel = goal_xy - pose[..., :2]
    origin = xp.concatenate([xp.zeros_like(pose[..., :2]), pose[..., 2:]], axis=-1)
    if xp is np:  # float32, as on the device
        return goal_relative_angle(origin.astype(np.float32), rel.astype(np.float32))
    return goal_relative_angle(origin, rel)


def action_mask(distance: Any, negative: Any, min_goal_dist: int, max_goal_dist: int) -> Any:
    """Action labels count when min < d < max and the goal is real (REFERENCE sec. 2)."""
    return (distance > min_goal_dist) & (distance < max_goal_dist) & ~negative


def sample_class(
    pose: Any, goal_pose: Any, negative: Any, obj_cfg: Any, edges: Any, angle: Any = None
) -> Any:
    """The class [B] int32 of goals ``goal_pose`` [B, 3] seen from ``pose`` [B, 3]: the
    ordinal bin of the goal-relative angle (K out of view), or the REPO orthant; negatives
    [B] get K (REPO: -1), whatever their goal pose. ``angle`` [B]: the goal angle
    (:func:`goal_angle`) when the caller has it already."""
    xp = _xp(pose, goal_pose, negative)
    from orion_jax.objectives import angle_to_class, repo_class

    if obj_cfg.class_scheme == "repo":
        cls = xp.asarray(repo_class(relative_pose(pose, goal_pose).astype(xp.float32)))
        return xp.where(negative, -1, cls).astype(xp.int32)
    k = len(edges) - 1
    if angle is None:
        angle = goal_angle(pose, goal_pose[..., :2])
    cls = xp.asarray(angle_to_class(angle, edges))
    return xp.where(negative, k, cls).astype(xp.int32)


def sample_labels(
    pose: Any,
    future_xy: Any,
    goal_pose: Any,
    offset: Any,
    negative: Any,
    scale: Any,
    data_cfg: Any,
    obj_cfg: Any,
    edges: Any,
    diffusion_cfg: Any = None,
) -> dict[str, Any]:
    """All labels of B samples.

    pose [B, 3] current pose, future_xy [B, N, 2] positions t+1..t+N, goal_pose [B, 3] the goal
    frame's pose, offset [B] goal offset in steps, negative [B] bool (goal from elsewhere),
    scale [B] metric x waypoint spacing, edges [K+1] class edges (radians).
    Returns actions [B, N, 2], distance [B], angle [B], label [B] int32, action_mask [B].
    Negatives: distance max_goal_dist, angle -pi, class K (out of view), or -1 for REPO.
    """
    xp = _xp(pose, future_xy, goal_pose, offset, negative, scale)
    distance = xp.where(negative, data_cfg.max_goal_dist, offset).astype(xp.float32)
    real = goal_angle(pose, goal_pose[..., :2])
    angle = xp.where(negative, -xp.pi, real)
    label = sample_class(pose, goal_pose, negative, obj_cfg, edges, angle=real)
    mask = action_mask(distance, negative, data_cfg.min_goal_dist, data_cfg.max_goal_dist)
    return {
        "actions": normalized_actions(scaled_waypoints(pose, future_xy, scale), diffusion_cfg),
        "distance": distance,
        "angle": angle.astype(xp.float32),
        "label": label.astype(xp.int32),
        "action_mask": mask,
    }
