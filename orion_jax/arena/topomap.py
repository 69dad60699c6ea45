"""Topological maps of the evaluation routes: subgoal poses and images along the expert route.

Nodes are placed every ``spacing_m`` metres of arc length along the expert's
planned route (facing along the route), the last node at the goal. The goal
tolerance is the map's own (paper Sec. 4.1: 1.0 m indoor, 5.0 m outdoor; our
outdoor streets are 5 m wide instead of Citysim's ~10 m, so outdoor maps use
3.0 m, which still cannot be met from a wrong branch).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from orion_jax.arena.config import ArenaConfig


@dataclass(frozen=True)
class TopoMap:
    """Subgoal node poses [N, 3], their images [N, H, W, 3] (or None), goal pose, tolerance."""

    poses: np.ndarray
    images: np.ndarray | None
    goal_pose: np.ndarray
    goal_tolerance: float
    spacing_m: float

    def __len__(self) -> int:
        return len(self.poses)


def node_poses(waypoints: np.ndarray, spacing_m: float) -> np.ndarray:
    """Poses (x, y, yaw) [N, 3] every ``spacing_m`` metres along a polyline [P, 2], goal last."""
    seg = np.linalg.norm(np.diff(waypoints, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    q = np.arange(0.0, s[-1], spacing_m)
    q = np.append(q[s[-1] - q > 0.25 * spacing_m], s[-1])  # no sliver before the goal
    x, y = np.interp(q, s, waypoints[:, 0]), np.interp(q, s, waypoints[:, 1])
    ahead = np.minimum(q + 0.5, s[-1])  # heading of the route half a metre ahead
    dx = np.interp(ahead, s, waypoints[:, 0]) - np.interp(
        np.maximum(ahead - 1.0, 0), s, waypoints[:, 0]
    )
    dy = np.interp(ahead, s, waypoints[:, 1]) - np.interp(
        np.maximum(ahead - 1.0, 0), s, waypoints[:, 1]
    )
    return np.stack([x, y, np.arctan2(dy, dx)], axis=1).astype(np.float32)


def build_topomap(
    env,
    cfg: ArenaConfig | None = None,
    spacing_m: float = 1.0,
    render: bool = True,
    scene=None,
) -> TopoMap:
    """The route's topological map; images come from the camera (default lighting).

    ``scene`` is the camera scene to render (default: the env's own); the maps of one call
    pass their scenes padded to one shape (``camera.stack_scenes``), so that every map's
    images come from one compiled program.
    """
    cfg = cfg or env.cfg
    poses = node_poses(env.route.waypoints, spacing_m)
    images = None
    if render:
        from orion_jax.arena import camera

        scene = env.scene if scene is None else scene
        images = camera.render_poses(scene, poses, camera.default_render_params(), cfg)
    return TopoMap(poses, images, poses[-1].copy(), float(env.map.goal_tolerance), spacing_m)
