"""Figures and media of evaluation episodes: paper Fig. 3 (top-down paths), mp4 and rerun files.

Inputs are host arrays (a batched rollout trace and the route's arrays), so
these functions work from a live evaluation or from saved ``.npz`` traces.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from orion_jax.atomic import save_figure
from orion_jax.viz import overlays


def walls_from_boxes(boxes: np.ndarray) -> np.ndarray:
    """Axis-aligned footprints [K, 4] (x, y, hx, hy) -> walls [K, 5] with yaw 0."""
    boxes = np.asarray(boxes, np.float64).reshape(-1, 4)
    return np.concatenate([boxes, np.zeros((len(boxes), 1))], axis=1)


def _bounds(walls: np.ndarray | None, node_xy: np.ndarray) -> tuple[float, ...]:
    if walls is not None and len(walls):
        lo = (walls[:, :2] - walls[:, 2:4]).min(0)
        hi = (walls[:, :2] + walls[:, 2:4]).max(0)
    else:
        lo, hi = node_xy.min(0) - 2.0, node_xy.max(0) + 2.0
    return float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1])


def route_comparison(
    path: str | Path,
    node_xy: np.ndarray,
    goal_xy: np.ndarray,
    goal_tolerance: float,
    paths: dict[str, np.ndarray],
    walls: np.ndarray | None = None,
    title: str = "",
) -> Path:
    """Fig. 3 style PNG: route nodes, start (green) and goal (red), one path [T, 2] per method."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Circle, Rectangle

    fig, ax = plt.subplots(figsize=(7, 7))
    for box in np.asarray(walls if walls is not None else np.zeros((0, 5))).reshape(-1, 5):
        ax.add_patch(Rectangle(box[:2] - box[2:4], 2 * box[2], 2 * box[3], color="0.45", lw=0))
    node_xy = np.asarray(node_xy)
    ax.plot(node_xy[:, 0], node_xy[:, 1], ".", color="0.6", ms=3, label="route nodes")
    colours = ["tab:green", "tab:red", "tab:blue", "tab:orange", "tab:purple"]
    for i, (name, xy) in enumerate(paths.items()):
        xy = np.asarray(xy)
        ax.plot(xy[:, 0], xy[:, 1], "-", color=colours[i % len(colours)], lw=1.6, label=name)
    ax.plot(*node_xy[0], "o", color="green", ms=9)
    ax.plot(*np.asarray(goal_xy)[:2], "o", color="red", ms=9)
    ax.add_patch(Circle(np.asarray(goal_xy)[:2], goal_tolerance, fill=False, color="red", lw=1))
    lo_x, lo_y, hi_x, hi_y = _bounds(walls, node_xy)
    ax.set_xlim(lo_x, hi_x)
    ax.set_ylim(lo_y, hi_y)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title(title)
    ax.legend(loc="best", fontsize=8)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    save_figure(fig, path, dpi=120, bbox_inches="tight")
    plt.close(fig)
    return path


def episode_video(
    path: str | Path,
    trace: Any,
    episode: int,
    route: dict[str, Any],
    camera: dict[str, float],
    fps: float,
    walls: np.ndarray | None = None,
    class_names: list[str] | None = None,
) -> Path:
    """An mp4 of one episode: first-person frame with candidates | top-down view, per decision.

    ``trace`` is a host batched trace with ``frames`` and ``candidates`` kept;
    ``route``: node_xy [N, 2], goal_xy [2], goal_tolerance. With ``class_names`` each frame
    also shows the decision's class probe label (``trace.probe_class``, where >= 0), as the
    supplement's linear-probe figure overlays it on the observation.
    """
    probe = getattr(trace, "probe_class", None)
    probe = None if probe is None or class_names is None else np.asarray(probe[episode])
    frames = np.asarray(trace.frames[episode])
    # poses[t] is the pose after decision t; decision t saw (and sampled from) the one before
    before = np.concatenate([np.asarray(trace.start_pose[episode])[None], trace.poses[episode]])
    cands = np.asarray(trace.candidates[episode])
    steps = int(np.asarray(trace.active[episode]).sum()) or 1
    node_xy = np.asarray(route["node_xy"])
    view = overlays.TopDown(_bounds(walls, node_xy), size=max(240, 4 * frames.shape[1]))
    pictures = []
    for t in range(steps):
        fp = overlays.draw_candidates(
            frames[t], cands[t], camera["hfov_deg"], camera["camera_height"], scale=4
        )
        world = _to_world(before[t], cands[t])
        top = overlays.draw_topdown(  # the path up to the pose the candidates start from
            view,
            walls,
            node_xy,
            {"robot": before[: t + 1, :2]},
            world,
            route["goal_xy"],
            route["goal_tolerance"],
        )
        picture = overlays.side_by_side(fp, top)
        if probe is not None and 0 <= probe[t] < len(class_names):  # at the video's scale
            overlays.draw_label(picture, f"probe: {int(probe[t])} {class_names[int(probe[t])]}")
        pictures.append(picture)
    return overlays.write_mp4(pictures, path, fps)


def _to_world(pose: np.ndarray, cands: np.ndarray) -> np.ndarray:
    c, s = np.cos(pose[2]), np.sin(pose[2])
    return np.stack(
        [
            pose[0] + c * cands[..., 0] - s * cands[..., 1],
            pose[1] + s * cands[..., 0] + c * cands[..., 1],
        ],
        -1,
    )


def episode_recording(
    path: str | Path,
    trace: Any,
    episode: int,
    route: dict[str, Any],
    camera: dict[str, float],
    fps: float,
    walls: np.ndarray | None = None,
) -> Path:
    """A rerun ``.rrd`` of one episode (see :func:`orion_jax.viz.recording.record_episode`)."""
    from orion_jax.viz.recording import record_episode

    steps = int(np.asarray(trace.active[episode]).sum()) or 1
    # The candidates of decision t were drawn at the pose before it.
    before = np.concatenate(
        [np.asarray(trace.start_pose[episode])[None], np.asarray(trace.poses[episode])[:-1]]
    )
    subgoal = np.asarray(trace.subgoal[episode])[:steps]
    data = {
        "frames": np.asarray(trace.frames[episode])[:steps],
        "poses": before[:steps],
        "candidates": np.asarray(trace.candidates[episode])[:steps],
        # the subgoal of decision t was chosen at the pose before it, as the candidates were
        "subgoal_distance": subgoal_distances(before[:steps], subgoal, route["node_xy"]),
        "predicted_distance": np.asarray(trace.distance[episode])[:steps],
        "collisions": np.asarray(trace.collisions_t[episode])[:steps],
    }
    if getattr(trace, "probe_class", None) is not None:
        data["probe_class"] = np.asarray(trace.probe_class[episode])[:steps]
    return record_episode(path, data, route, camera, fps, walls)


def subgoal_distances(poses: np.ndarray, subgoal: np.ndarray, node_xy: np.ndarray) -> np.ndarray:
    """Metres from the robot to its subgoal node: poses [T, 3], subgoal [T] int, node_xy
    [N, 2] -> [T] (world distances, not the distance head's temporal prediction)."""
    nodes = np.asarray(node_xy, np.float64)[np.asarray(subgoal, np.int64)]
    return np.linalg.norm(np.asarray(poses, np.float64)[:, :2] - nodes, axis=-1)
