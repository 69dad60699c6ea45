"""OpenCV pictures of what the policy did: candidates in the camera view, top-down maps, mp4.

Paper Fig. 1 (the sampled trajectories drawn on the first-person image) and
Fig. 3 (top-down paths of two methods on one route). Images here are RGB
uint8 [H, W, 3]; conversion to BGR happens only when writing video.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np

from orion_jax.atomic import written_as

# RGB colours: the followed candidate, the others, and per-method paths (NoMaD green, ORION red).
FOLLOWED = (255, 60, 40)
OTHERS = (255, 220, 0)
PATH_COLOURS = ((40, 170, 60), (220, 40, 40), (40, 90, 220), (200, 120, 20), (140, 40, 200))


def project_ground(
    points: np.ndarray, image_size: int, hfov_deg: float, camera_height: float
) -> tuple[np.ndarray, np.ndarray]:
    """Robot-frame ground points [..., 2] (m; x forward, y left) -> pixels [..., 2] (u, v), visible.

    Pinhole camera, level, at ``camera_height`` above the ground over the
    robot origin, square image with horizontal field of view ``hfov_deg``;
    pixel centres sit at integer + 0.5 (u right, v down).
    """
    pts = np.asarray(points, np.float64)
    focal = 0.5 * image_size / np.tan(np.radians(hfov_deg) / 2.0)
    ahead = pts[..., 0]
    safe = np.where(ahead > 1e-3, ahead, 1e-3)
    u = 0.5 * image_size - focal * pts[..., 1] / safe
    v = 0.5 * image_size + focal * camera_height / safe
    visible = ahead > 0.05
    return np.stack([u, v], axis=-1), visible


def draw_candidates(
    frame: np.ndarray,
    candidates: np.ndarray,
    hfov_deg: float,
    camera_height: float,
    followed: int = 0,
    scale: int = 4,
) -> np.ndarray:
    """First-person frame [H, W, 3] with candidates [S, 8, 2] (m, robot frame) drawn, upscaled."""
    img = np.ascontiguousarray(np.asarray(frame, np.uint8))
    size = img.shape[0]
    big = cv2.resize(img, (size * scale, size * scale), interpolation=cv2.INTER_NEAREST)
    cands = np.asarray(candidates, np.float64)
    order = [i for i in range(cands.shape[0]) if i != followed] + [followed]
    for i in order:
        # Start every trajectory at the robot (origin) so it leaves the image bottom.
        path = np.concatenate([np.zeros((1, 2)), cands[i]], axis=0)
        path[0, 0] = 0.3
        uv, vis = project_ground(path, size, hfov_deg, camera_height)
        uv = uv[vis] * scale
        if len(uv) < 2:
            continue
        colour = FOLLOWED if i == followed else OTHERS
        pts = np.round(uv).astype(np.int32).reshape(-1, 1, 2)
        cv2.polylines(big, [pts], False, colour, thickness=2 if i == followed else 1)
    return big


def draw_label(img: np.ndarray, text: str) -> np.ndarray:
    """``text`` in a dark box at the top-left corner of an RGB picture (drawn in place)."""
    (w, h), base = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, 0.45, 1)
    cv2.rectangle(img, (2, 2), (8 + w, 8 + h + base), (20, 20, 20), -1)
    cv2.putText(img, text, (5, 5 + h), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1)
    return img


class TopDown:
    """World-to-pixel transform of a top-down map covering ``bounds`` (xmin, ymin, xmax, ymax)."""

    def __init__(self, bounds: Sequence[float], size: int = 480, margin: float = 1.0):
        xmin, ymin, xmax, ymax = (float(b) for b in bounds)
        self.origin = np.array([xmin - margin, ymin - margin])
        span = max(xmax - xmin, ymax - ymin) + 2 * margin
        self.ppm = size / span  # pixels per metre
        self.size = size

    def pixels(self, xy: np.ndarray) -> np.ndarray:
        """World xy [..., 2] (m) -> integer pixels [..., 2]; y grows up in the picture."""
        rel = (np.asarray(xy, np.float64) - self.origin) * self.ppm
        return np.round(np.stack([rel[..., 0], self.size - rel[..., 1]], -1)).astype(np.int32)

    def canvas(self) -> np.ndarray:
        """An empty light-grey picture."""
        return np.full((self.size, self.size, 3), 235, np.uint8)


def draw_topdown(
    view: TopDown,
    walls: np.ndarray | None,
    node_xy: np.ndarray,
    paths: dict[str, np.ndarray],
    candidates_world: np.ndarray | None = None,
    goal_xy: np.ndarray | None = None,
    goal_tolerance: float | None = None,
) -> np.ndarray:
    """Top-down map: walls [K, 5] (cx, cy, hx, hy, yaw), route nodes, paths {name: [T, 2]}.

    Start (first node) is a green dot and the goal a red dot with its
    tolerance circle, as in the paper's Fig. 3; ``candidates_world`` [S, 8, 2]
    are drawn from the end of the first path.
    """
    img = view.canvas()
    for box in np.asarray(walls if walls is not None else np.zeros((0, 5))).reshape(-1, 5):
        rect = ((*view.pixels(box[:2]).tolist(),), (2 * box[2] * view.ppm, 2 * box[3] * view.ppm))
        corners = cv2.boxPoints((rect[0], rect[1], -np.degrees(box[4])))
        cv2.fillPoly(img, [np.round(corners).astype(np.int32)], (90, 90, 90))
    nodes = view.pixels(node_xy)
    cv2.polylines(img, [nodes.reshape(-1, 1, 2)], False, (150, 150, 210), 1)
    for p in nodes:
        cv2.circle(img, tuple(int(c) for c in p), 2, (110, 110, 200), -1)
    for i, (_, path) in enumerate(paths.items()):
        pts = view.pixels(np.asarray(path)[:, :2]).reshape(-1, 1, 2)
        cv2.polylines(img, [pts], False, PATH_COLOURS[i % len(PATH_COLOURS)], 2)
    if candidates_world is not None:
        for j, cand in enumerate(np.asarray(candidates_world)):
            colour = FOLLOWED if j == 0 else OTHERS
            cv2.polylines(img, [view.pixels(cand).reshape(-1, 1, 2)], False, colour, 1)
    cv2.circle(img, tuple(int(c) for c in nodes[0]), 6, (20, 180, 20), -1)
    if goal_xy is not None:
        goal = tuple(int(c) for c in view.pixels(goal_xy))
        cv2.circle(img, goal, 6, (220, 20, 20), -1)
        if goal_tolerance:
            cv2.circle(img, goal, max(1, int(goal_tolerance * view.ppm)), (220, 20, 20), 1)
    _legend(img, list(paths))
    return img


def _legend(img: np.ndarray, names: list[str]) -> None:
    for i, name in enumerate(names):
        colour = PATH_COLOURS[i % len(PATH_COLOURS)]
        y = 18 + 16 * i
        cv2.line(img, (8, y - 4), (28, y - 4), colour, 2)
        cv2.putText(img, name, (34, y), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (30, 30, 30), 1)


def side_by_side(left: np.ndarray, right: np.ndarray) -> np.ndarray:
    """Two RGB pictures next to each other, the left one resized to the right one's height."""
    h = right.shape[0]
    scale = h / left.shape[0]
    left = cv2.resize(left, (int(round(left.shape[1] * scale)), h), interpolation=cv2.INTER_NEAREST)
    return np.concatenate([left, right], axis=1)


def write_mp4(frames: Sequence[np.ndarray], path: str | Path, fps: float) -> Path:
    """Write RGB uint8 frames (equal shapes) to an mp4 (codec mp4v); returns the path."""
    if len(frames) == 0:
        raise ValueError(f"write_mp4: no frames for {path}")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    h, w = frames[0].shape[:2]
    for i, frame in enumerate(frames):  # before anything is written
        frame = np.asarray(frame)
        if frame.shape != (h, w, 3) or frame.dtype != np.uint8:
            raise ValueError(
                f"write_mp4: frame {i} for {path} is {frame.dtype} {frame.shape}; every frame "
                f"must be uint8 RGB of the first one's shape {(h, w, 3)}"
            )
    with written_as(path) as tmp:  # a video cut short leaves none (or the earlier one)
        writer = cv2.VideoWriter(str(tmp), cv2.VideoWriter_fourcc(*"mp4v"), float(fps), (w, h))
        if not writer.isOpened():
            raise ValueError(f"write_mp4: opencv cannot open a video writer for {path}")
        try:
            for frame in frames:
                writer.write(cv2.cvtColor(np.ascontiguousarray(frame), cv2.COLOR_RGB2BGR))
        finally:
            writer.release()
        # VideoWriter.write reports nothing: read the file back (a full disk, a codec that
        # dropped frames) before it replaces anything
        written = video_frame_count(tmp)
        if written != len(frames):
            raise OSError(f"write_mp4: {path} holds {written} frames of the {len(frames)} written")
    return path


def video_frame_count(path: str | Path) -> int:
    """Frames opencv decodes from the video at ``path`` (0 when it cannot open it)."""
    cap = cv2.VideoCapture(str(path))
    try:
        count = 0
        while cap.isOpened() and cap.grab():
            count += 1
        return count
    finally:
        cap.release()
