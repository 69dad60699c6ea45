"""Topological-map navigator: localise in a node window, pick the subgoal (REFERENCE sec. 6).

Pure per-episode functions; the rollout vmaps them over episodes. The
window is a fixed-size block of node indices so every decision has the same
shapes under jit: [c - before, c + after] around the last closest node c,
clamped to the route, with out-of-route slots masked.
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp


class Localisation(NamedTuple):
    """One decision's localisation result (scalars int32 / float32)."""

    closest: jnp.ndarray  # node index of least predicted distance
    subgoal: jnp.ndarray  # node index the policy is conditioned on
    subgoal_slot: jnp.ndarray  # position of the subgoal in the window
    distance: jnp.ndarray  # predicted distance to the closest node


def window(closest: jnp.ndarray, num_nodes: int, before: int, after: int):
    """Node indices [W] of the window around ``closest`` (W = before + after + 1) and valid [W]."""
    raw = closest - before + jnp.arange(before + after + 1)
    valid = (raw >= 0) & (raw < num_nodes)
    return jnp.clip(raw, 0, num_nodes - 1), valid


def localise(
    distances: jnp.ndarray, nodes: jnp.ndarray, valid: jnp.ndarray, close_threshold: float
) -> Localisation:
    """Window distances [W] -> closest node, and the subgoal: the next node once close.

    As in the reference navigator the subgoal is the slot after the closest
    one when its distance is under ``close_threshold``, capped at the last
    valid slot of the window.
    """
    masked = jnp.where(valid, distances, jnp.inf)
    slot = jnp.argmin(masked)
    last_valid = jnp.max(jnp.where(valid, jnp.arange(valid.shape[0]), 0))
    advance = (masked[slot] < close_threshold).astype(slot.dtype)
    sg_slot = jnp.minimum(slot + advance, last_valid)
    return Localisation(
        closest=nodes[slot].astype(jnp.int32),
        subgoal=nodes[sg_slot].astype(jnp.int32),
        subgoal_slot=sg_slot.astype(jnp.int32),
        distance=masked[slot],
    )


def oracle_distances(pose: jnp.ndarray, node_poses: jnp.ndarray, spacing: float) -> jnp.ndarray:
    """Metric distances of the robot (pose [3]) to nodes [W, 3], in node spacings ([W]).

    Used by policies without a distance head (expert, random), so their traces
    still carry a closest node and subgoal.
    """
    gap = jnp.linalg.norm(node_poses[:, :2] - pose[None, :2], axis=-1)
    return gap / jnp.maximum(spacing, 1e-6)


def model_distances(
    encode_goal, aggregate_context, predict_distance, frame, obs_feats, node_images
) -> tuple[jnp.ndarray, jnp.ndarray, jnp.ndarray]:
    """Predicted temporal distances [W], contexts z [W, D] and goal features [W, D] per node.

    frame [H, W, 3] uint8 newest observation, obs_feats [T, D] ring buffer of
    per-frame features, node_images [W, H, W, 3] uint8. The three callables
    are the policy functions with params and config bound.
    """
    n = node_images.shape[0]
    frames = jnp.broadcast_to(frame[None], (n, *frame.shape))
    goal_feats = encode_goal(frames, node_images)
    ctx = jnp.broadcast_to(obs_feats[None], (n, *obs_feats.shape))
    z = aggregate_context(ctx, goal_feats, jnp.zeros((n,), bool))
    return predict_distance(z), z, goal_feats


def goal_reached(pose: jnp.ndarray, goal_pose: jnp.ndarray, tolerance: jnp.ndarray) -> jnp.ndarray:
    """Paper's success test: robot position within the metric tolerance of the goal (bool)."""
    return jnp.linalg.norm(pose[:2] - goal_pose[:2]) <= tolerance


def robot_to_world(pose: jnp.ndarray, points: jnp.ndarray) -> jnp.ndarray:
    """Robot-frame points [..., 2] -> world xy [..., 2] for pose (x, y, yaw)."""
    c, s = jnp.cos(pose[2]), jnp.sin(pose[2])
    x = pose[0] + c * points[..., 0] - s * points[..., 1]
    y = pose[1] + s * points[..., 0] + c * points[..., 1]
    return jnp.stack([x, y], axis=-1)
