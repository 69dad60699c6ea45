"""Episode metrics of the paper's simulation protocol (Sec. 4.2).

All functions work on host numpy arrays of one episode (or a batch with a
leading episode axis where named so); they are the only place the four
Table 1 numbers are defined:

- success: the robot came within the goal tolerance before the time limit;
- progress: visited subgoal nodes / all subgoal nodes of the route;
- collisions: physical contact events with obstacles in the episode;
- heading jerk: median |heading change| between consecutive decisions, degrees.

The paper does not say whose heading: ``heading_jerk`` is the robot's (its yaw after each
decision, so at most max_omega / decision_hz per decision: 21.5 deg at 4 Hz), ``aim_jerk`` the
direction each decision steered at (yaw + the followed waypoint's bearing), which a policy
flickering between candidate directions moves by more than the robot can turn; the paper's
values (34.49 deg for NoMaD on Multi-Intersection, 147.95 for NC-Joint) are of that kind.
``evaluate.jerk_heading`` picks which one Table 1's column shows; results.json has both.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from orion_jax.choices import check_choice
from orion_jax.evaluate.config import JERK_HEADINGS

METRICS = ("success", "progress", "collisions", "heading_jerk")  # Table 1's columns
EXTRA_METRICS = ("aim_jerk",)  # scored and summarised alike, shown in the table on request
# the metric Table 1's H-Jerk column shows for each evaluate.jerk_heading
JERK_METRICS = dict(zip(JERK_HEADINGS, ("heading_jerk", "aim_jerk"), strict=True))


def jerk_metric(jerk_heading: str) -> str:
    """The metric Table 1's H-Jerk column shows for ``evaluate.jerk_heading``."""
    check_choice("evaluate.jerk_heading", jerk_heading, JERK_HEADINGS)
    return JERK_METRICS[jerk_heading]


def wrap_degrees(angle_deg: np.ndarray) -> np.ndarray:
    """Angles in degrees wrapped to [-180, 180)."""
    return (np.asarray(angle_deg, np.float64) + 180.0) % 360.0 - 180.0


def heading_jerk(heading_rad: np.ndarray, active: np.ndarray | None = None) -> float:
    """Median absolute heading change between consecutive decisions, degrees ([T] radians).

    ``active`` [T] marks the decisions that belong to the episode (it ends at
    success); a change counts when both of its decisions are active. An
    episode with fewer than two active decisions has jerk 0.
    """
    heading = np.asarray(heading_rad, np.float64)
    if heading.ndim != 1:
        raise ValueError(f"heading_jerk: heading must be [T], got shape {heading.shape}")
    keep = np.ones_like(heading, bool) if active is None else np.asarray(active, bool)
    change = np.abs(wrap_degrees(np.degrees(np.diff(heading))))
    pair_ok = keep[1:] & keep[:-1]
    if not pair_ok.any():
        return 0.0
    return float(np.median(change[pair_ok]))


def contact_events(in_contact: np.ndarray) -> int:
    """Number of contact onsets in a [T] bool sequence (a touch that lasts counts once)."""
    touching = np.asarray(in_contact, bool)
    if touching.ndim != 1:
        raise ValueError(f"contact_events: expected a [T] sequence, got shape {touching.shape}")
    before = np.concatenate([[False], touching[:-1]])
    return int(np.sum(touching & ~before))


def visited_nodes(path_xy: np.ndarray, node_xy: np.ndarray, radius: float) -> np.ndarray:
    """[N] bool: node i was visited when the path ([T, 2] metres) came within ``radius`` of it."""
    path = np.asarray(path_xy, np.float64).reshape(-1, 2)
    nodes = np.asarray(node_xy, np.float64).reshape(-1, 2)
    if len(path) == 0:
        return np.zeros(len(nodes), bool)
    gap = np.linalg.norm(path[:, None, :] - nodes[None, :, :], axis=-1)
    return gap.min(axis=0) <= radius


def progress(visited: np.ndarray, success: bool = False) -> float:
    """Visited subgoal nodes / all subgoal nodes; a successful episode completed the route."""
    seen = np.asarray(visited, bool)
    if seen.size == 0:
        raise ValueError("progress: the route has no subgoal nodes")
    return 1.0 if success else float(seen.mean())


def success(
    path_xy: np.ndarray, goal_xy: np.ndarray, tolerance: float, active: np.ndarray | None = None
) -> bool:
    """Whether any active position of the path ([T, 2]) lies within ``tolerance`` of the goal."""
    path = np.asarray(path_xy, np.float64).reshape(-1, 2)
    keep = np.ones(len(path), bool) if active is None else np.asarray(active, bool)
    gap = np.linalg.norm(path - np.asarray(goal_xy, np.float64)[None, :2], axis=-1)
    return bool(np.any((gap <= tolerance) & keep))


def episode_metrics(
    poses: np.ndarray,
    active: np.ndarray,
    collisions: float,
    node_xy: np.ndarray,
    goal_xy: np.ndarray,
    tolerance: float,
    visit_radius: float,
    start_xy: np.ndarray | None = None,
    aim: np.ndarray | None = None,
    reached: bool | None = None,
) -> dict[str, float]:
    """The four Table 1 numbers of one episode (poses [T, 3] after each decision, active [T]),
    and with ``aim`` [T] (the world heading each decision steered at, radians) ``aim_jerk``.

    ``start_xy`` (the pose before the first decision) joins the path so the start node
    counts as visited; success is decided at the decisions only (as the rollout's own
    ``Trace.success``), so a start within the tolerance of the goal does not count.
    ``reached`` is the rollout's own verdict when given (the test that ended the episode,
    in float32); without it success is judged here from the active poses.
    """
    poses = np.asarray(poses, np.float64)
    active = np.asarray(active, bool)
    path = poses[active, :2]
    if reached is None:
        reached = success(path, goal_xy, tolerance)
    reached = bool(reached)
    if start_xy is not None:
        path = np.concatenate([np.asarray(start_xy, np.float64).reshape(1, 2), path])
    seen = visited_nodes(path, node_xy, visit_radius)
    row = {
        "success": float(reached),
        "progress": progress(seen, reached),
        "collisions": float(collisions),
        "heading_jerk": heading_jerk(poses[:, 2], active),
    }
    if aim is not None:
        row["aim_jerk"] = heading_jerk(aim, active)
    return row


def batch_metrics(trace: Any, route: Any, visit_radius: float) -> dict[str, np.ndarray]:
    """Per-episode metric arrays [E] from a batched rollout trace and its route.

    ``trace`` needs ``poses [E, T, 3]``, ``active [E, T]``, ``collisions [E]``,
    ``start_pose [E, 3]`` and ``aim [E, T]``, and may hold ``success [E]`` (the rollout's
    verdict, which then decides success: an episode the rollout ended at the goal is a
    success even where float64 would put its last pose a rounding step outside the
    tolerance); ``route`` needs ``node_poses [N, 3]``, ``goal_pose [3]`` and
    ``goal_tolerance``.
    """
    poses = np.asarray(trace.poses)
    active = np.asarray(trace.active)
    collisions = np.asarray(trace.collisions)
    starts = np.asarray(trace.start_pose)
    aims = np.asarray(trace.aim)
    verdicts = getattr(trace, "success", None)
    verdicts = [None] * poses.shape[0] if verdicts is None else np.asarray(verdicts, bool)
    node_xy = np.asarray(route.node_poses)[:, :2]
    goal_xy = np.asarray(route.goal_pose)[:2]
    tol = float(np.asarray(route.goal_tolerance))
    rows = [
        episode_metrics(
            poses[e],
            active[e],
            collisions[e],
            node_xy,
            goal_xy,
            tol,
            visit_radius,
            starts[e, :2],
            aims[e],
            verdicts[e],
        )
        for e in range(poses.shape[0])
    ]
    return {name: np.array([r[name] for r in rows]) for name in METRICS + EXTRA_METRICS}
