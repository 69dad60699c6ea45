"""Rerun recordings (``.rrd``) of evaluation episodes.

Per decision: the first-person frame with the sampled candidates projected
into it, a top-down view (route, robot path so far, candidates in the world)
and scalar timelines: the metric distance from the robot to its current subgoal
node, the policy's predicted distance to the closest node, heading, collisions.
``rerun`` is imported inside the functions: the GPU machine does not have it.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from orion_jax.atomic import written_as
from orion_jax.viz.overlays import FOLLOWED, OTHERS, project_ground


def _flip(xy: np.ndarray) -> np.ndarray:
    """World xy -> rerun 2D coordinates (y grows downward there)."""
    xy = np.asarray(xy, np.float32)
    return np.stack([xy[..., 0], -xy[..., 1]], -1)


def _world_candidates(pose: np.ndarray, cands: np.ndarray) -> np.ndarray:
    c, s = np.cos(pose[2]), np.sin(pose[2])
    x = pose[0] + c * cands[..., 0] - s * cands[..., 1]
    y = pose[1] + s * cands[..., 0] + c * cands[..., 1]
    return np.stack([x, y], -1)


def record_episode(
    path: str | Path,
    episode: dict[str, Any],
    route: dict[str, Any],
    camera: dict[str, float],
    fps: float,
    walls: np.ndarray | None = None,
) -> Path:
    """Write one episode to ``path`` (.rrd) and return it.

    ``episode``: frames [T, H, W, 3] uint8, poses [T, 3], candidates
    [T, S, 8, 2] (m, robot frame; optional), subgoal_distance [T] (metres from the
    robot to its subgoal node, ``scalars/distance_to_subgoal``), predicted_distance [T]
    (the distance head's output for the closest node, ``scalars/predicted_distance``),
    collisions [T] (cumulative), probe_class [T] (optional: the class probe's label,
    ``scalars/probe_class``, where >= 0). ``route``: node_xy [N, 2], goal_xy [2]. ``camera``:
    hfov_deg, camera_height. ``walls`` [K, 5] (cx, cy, hx, hy, yaw).
    """
    import rerun as rr

    path = Path(path)
    with written_as(path) as tmp:  # a recording cut short leaves none (or the earlier one)
        rec = rr.RecordingStream("orion_eval")
        rec.save(str(tmp))
        _log_episode(rec, rr, episode, route, camera, fps, walls)
        rec.flush()
        rec.disconnect()
    return path


def _log_episode(rec: Any, rr: Any, episode, route, camera, fps: float, walls) -> None:
    """Log :func:`record_episode`'s episode into ``rec``."""
    _log_static(rec, rr, route, walls)
    frames = np.asarray(episode["frames"])
    poses = np.asarray(episode["poses"], np.float64)
    cands = episode.get("candidates")
    for t in range(frames.shape[0]):
        rec.set_time("decision", sequence=t)
        rec.set_time("time", duration=t / fps)
        rec.log("camera", rr.Image(frames[t]))
        if cands is not None:
            _log_candidates(rec, rr, np.asarray(cands[t]), poses[t], frames.shape[1], camera)
        rec.log(
            "topdown/path", rr.LineStrips2D([_flip(poses[: t + 1, :2])], colors=[(40, 170, 60)])
        )
        rec.log("topdown/robot", rr.Points2D(_flip(poses[t : t + 1, :2]), radii=0.3))
        metric = float(episode["subgoal_distance"][t])
        rec.log("scalars/distance_to_subgoal", rr.Scalars(metric))
        rec.log("scalars/predicted_distance", rr.Scalars(float(episode["predicted_distance"][t])))
        rec.log("scalars/heading_deg", rr.Scalars(float(np.degrees(poses[t, 2]))))
        rec.log("scalars/collisions", rr.Scalars(float(episode["collisions"][t])))
        if "probe_class" in episode and episode["probe_class"][t] >= 0:
            rec.log("scalars/probe_class", rr.Scalars(float(episode["probe_class"][t])))


def _log_static(rec: Any, rr: Any, route: dict[str, Any], walls: np.ndarray | None) -> None:
    node_xy = np.asarray(route["node_xy"])
    rec.log(
        "topdown/route", rr.LineStrips2D([_flip(node_xy)], colors=[(110, 110, 200)]), static=True
    )
    rec.log("topdown/nodes", rr.Points2D(_flip(node_xy), radii=0.1), static=True)
    rec.log(
        "topdown/goal",
        rr.Points2D(
            _flip(np.asarray(route["goal_xy"])[None, :2]), radii=0.5, colors=[(220, 20, 20)]
        ),
        static=True,
    )
    if walls is not None and len(walls):
        boxes = np.asarray(walls, np.float32).reshape(-1, 5)
        if np.any(boxes[:, 4] != 0):  # rerun's Boxes2D has no rotation: outline turned boxes
            shape = rr.LineStrips2D(list(_flip(wall_outlines(boxes))), colors=[(90, 90, 90)])
        else:
            shape = rr.Boxes2D(
                centers=_flip(boxes[:, :2]), half_sizes=boxes[:, 2:4], colors=[(90, 90, 90)]
            )
        rec.log("topdown/walls", shape, static=True)


def wall_outlines(walls: np.ndarray) -> np.ndarray:
    """Walls [K, 5] (cx, cy, hx, hy, yaw) -> closed outlines [K, 5, 2] in world xy (the
    first corner repeated last), each box turned by its yaw about its centre."""
    walls = np.asarray(walls, np.float64).reshape(-1, 5)
    unit = np.array([[1, 1], [-1, 1], [-1, -1], [1, -1], [1, 1]], np.float64)
    local = unit[None] * walls[:, None, 2:4]  # [K, 5, 2]
    c, s = np.cos(walls[:, 4])[:, None], np.sin(walls[:, 4])[:, None]
    x = walls[:, None, 0] + c * local[..., 0] - s * local[..., 1]
    y = walls[:, None, 1] + s * local[..., 0] + c * local[..., 1]
    return np.stack([x, y], -1)


def _log_candidates(
    rec: Any, rr: Any, cands: np.ndarray, pose: np.ndarray, size: int, camera: dict[str, float]
) -> None:
    colours = [FOLLOWED] + [OTHERS] * (len(cands) - 1)
    strips = []
    for cand in cands:
        uv, vis = project_ground(cand, size, camera["hfov_deg"], camera["camera_height"])
        strips.append(uv[vis].astype(np.float32))
    rec.log("camera/candidates", rr.LineStrips2D(strips, colors=colours))
    world = _world_candidates(pose, cands)
    rec.log("topdown/candidates", rr.LineStrips2D([_flip(w) for w in world], colors=colours))


def recording_entities(path: str | Path) -> set[str]:
    """Entity paths stored in an ``.rrd`` file (reads it back with rerun's reader)."""
    from rerun.chunk import RrdReader

    return {chunk.entity_path for chunk in RrdReader(str(path)).stream().to_chunks()}


def recording_scalars(path: str | Path, entity: str) -> np.ndarray:
    """The values [T] of one scalar timeline of an ``.rrd`` file, in decision order."""
    from rerun.chunk import RrdReader

    rows = []
    for chunk in RrdReader(str(path)).stream().to_chunks():
        if chunk.entity_path != entity:
            continue
        batch = chunk.to_record_batch()
        steps = batch.column("decision").to_pylist()
        values = batch.column("Scalars:scalars").to_pylist()
        rows += [(t, v[0]) for t, v in zip(steps, values, strict=True) if v]
    rows.sort()
    return np.array([v for _, v in rows], np.float64)
