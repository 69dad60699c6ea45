"""Looking at a map: a top-down PNG, a strip of first-person frames, an optional rerun file."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from orion_jax.arena.topomap import TopoMap
from orion_jax.atomic import write_bytes, written_as


def top_down(env, topo: TopoMap | None = None, px_per_m: float = 12.0) -> np.ndarray:
    """Top-down view: walls, obstacles, route, subgoal nodes, start, goal. -> uint8 [H, W, 3] RGB"""
    rows, cols = env.map.shape
    scale = px_per_m
    h, w = int(rows * env.map.cell_size * scale), int(cols * env.map.cell_size * scale)
    img = np.full((h, w, 3), 235, np.uint8)

    def px(x, y):
        return int(round(x * scale)), int(round(h - y * scale))

    m = env.mj_model
    for g in range(m.ngeom):
        if m.geom_type[g] != 6 or m.geom_group[g] != 0:  # 6: mjGEOM_BOX
            continue
        (x, y), (hx, hy) = m.geom_pos[g, :2], m.geom_size[g, :2]
        colour = (
            (70, 70, 70) if m.geom_size[g, 2] * 2 >= env.map.wall_height - 1e-6 else (160, 100, 40)
        )
        cv2.rectangle(img, px(x - hx, y - hy), px(x + hx, y + hy), colour, -1)
    route = np.array([px(*p) for p in env.route.waypoints], np.int32)
    cv2.polylines(img, [route], False, (40, 120, 220), 2)
    if topo is not None:
        for x, y, _ in topo.poses:
            cv2.circle(img, px(x, y), 3, (230, 150, 20), -1)
        cv2.circle(img, px(*topo.goal_pose[:2]), int(topo.goal_tolerance * scale), (200, 40, 40), 1)
    sx, sy, syaw = env.map.start_pose
    cv2.circle(img, px(sx, sy), 6, (30, 170, 60), -1)
    tip = px(sx + 1.2 * np.cos(syaw), sy + 1.2 * np.sin(syaw))
    cv2.arrowedLine(img, px(sx, sy), tip, (30, 170, 60), 2)
    cv2.circle(img, px(*env.map.goal_xy), 6, (200, 40, 40), -1)
    return img


def frame_strip(topo: TopoMap, count: int = 8) -> np.ndarray:
    """``count`` subgoal images evenly along the route side by side. -> uint8 [H, count*W, 3]"""
    if topo.images is None:
        raise ValueError("the topological map has no images (built with render=False)")
    pick = np.linspace(0, len(topo) - 1, min(count, len(topo))).round().astype(int)
    return np.concatenate([topo.images[i] for i in pick], axis=1)


def _write_png(path: Path, rgb: np.ndarray) -> Path:
    ok, png = cv2.imencode(".png", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    if not ok:
        raise ValueError(f"opencv could not encode {path}")
    return write_bytes(path, png.tobytes())


def write_rerun(path: Path, env, topo: TopoMap) -> Path:
    """A rerun recording: the top-down view, the route, and the subgoal images in order."""
    import rerun as rr

    with written_as(path) as tmp:  # a recording cut short leaves none (or the earlier one)
        rec = rr.RecordingStream("orion-arena")
        rec.save(str(tmp))
        rec.log("map/top_down", rr.Image(top_down(env, topo)), static=True)
        rec.log(
            "world/route",
            rr.LineStrips3D([np.c_[env.route.waypoints, np.zeros(len(env.route.waypoints))]]),
            static=True,
        )
        for i, pose in enumerate(topo.poses):
            rec.set_time("node", sequence=i)
            rec.log("world/robot", rr.Points3D([[pose[0], pose[1], 0.0]]))
            if topo.images is not None:
                rec.log("camera/front", rr.Image(topo.images[i]))
        rec.flush()
        rec.disconnect()
    return path


def show_map(
    env,
    out: str | Path,
    spacing_m: float | None = None,
    frames: int = 8,
    render: bool = True,
    rerun: bool = False,
) -> list[Path]:
    """Write ``<map>_top.png`` (and ``<map>_frames.png``, ``<map>.rrd``) under ``out``."""
    from orion_jax.arena.topomap import build_topomap

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    spacing_m = spacing_m or (1.0 if env.map.cell_size <= 1.0 else 5.0)
    topo = build_topomap(env, env.cfg, spacing_m, render=render)
    written = [out / f"{env.map.name}_top.png"]
    _write_png(written[0], top_down(env, topo))
    if render:
        strip = frame_strip(topo, frames)
        written.append(out / f"{env.map.name}_frames.png")
        _write_png(written[-1], strip)
    if rerun:
        written.append(write_rerun(out / f"{env.map.name}.rrd", env, topo))
    return written
