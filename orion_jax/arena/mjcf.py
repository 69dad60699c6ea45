"""Map -> MJCF -> ``mujoco.MjModel`` (-> ``mjx.put_model``).

World: a textured floor plane (no contact), walls and obstacles as static
textured boxes in the worldbody (geom group 0). Wall cells are merged into
maximal rectangles and only walls that touch a drivable cell are kept, so a map
compiles to a few dozen boxes (MJX evaluates every robot-box pair each step).
Robot: the Husky as a planar base (slide x, slide y, hinge yaw) whose collision
shape is one horizontal capsule (0.99 m long, 0.67 m wide; capsule-box is
supported by MJX, cylinder-box is not); its geoms are in group 2, which the
camera skips. Only the robot collides: walls have contype 0 / conaffinity 1, the
robot contype 1 / conaffinity 0, the floor 0 / 0.

Every material uses ``texuniform="true"``, so ``mat_texrepeat`` is repeats per
metre of surface.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import mujoco
import numpy as np

from orion_jax.arena.config import ArenaConfig, physics_step
from orion_jax.arena.maps import GridMap
from orion_jax.arena.textures import THEMES, theme_textures

HUSKY_LENGTH, HUSKY_WIDTH, HUSKY_HEIGHT = 0.99, 0.67, 0.39
HUSKY_MASS = 50.0
CAPSULE_RADIUS = HUSKY_WIDTH / 2
CAPSULE_HALF = HUSKY_LENGTH / 2 - CAPSULE_RADIUS  # half-length of the capsule's axis
HULL_Z = 0.2
_LIGHTS = {  # (direction, diffuse, headlight ambient)
    "day": ((-0.4, -0.3, -1.0), 0.8, 0.35),
    "overcast": ((0.0, 0.0, -1.0), 0.5, 0.5),
    "dusk": ((-1.0, 0.2, -0.35), 0.5, 0.2),
    "indoor": ((0.0, 0.0, -1.0), 0.6, 0.45),
}


@dataclass(frozen=True)
class Box:
    """An axis-aligned box: centre (x, y), half sizes (hx, hy, hz), material name."""

    x: float
    y: float
    hx: float
    hy: float
    hz: float
    material: str


def _wall_rectangles(gmap: GridMap) -> list[tuple[int, int, int, int]]:
    """Greedy maximal rectangles (r0, c0, r1, c1) over wall cells that touch a drivable cell."""
    rows, cols = gmap.shape
    wall = np.array([[ch == "#" for ch in row] for row in gmap.rows])
    open_ = np.pad(~wall, 1)
    touches = np.zeros_like(wall)
    for dr in (-1, 0, 1):
        for dc in (-1, 0, 1):
            touches |= open_[1 + dr : 1 + dr + rows, 1 + dc : 1 + dc + cols]
    todo = wall & touches
    rects = []
    for r in range(rows):
        for c in range(cols):
            if not todo[r, c]:
                continue
            c1 = c
            while c1 + 1 < cols and todo[r, c1 + 1]:
                c1 += 1
            r1 = r
            while r1 + 1 < rows and todo[r1 + 1, c : c1 + 1].all():
                r1 += 1
            todo[r : r1 + 1, c : c1 + 1] = False
            rects.append((r, c, r1, c1))
    return rects


def map_boxes(gmap: GridMap, seed: int = 0) -> tuple[list[Box], list[Box]]:
    """The map's wall boxes and obstacle boxes (obstacle runs in a row merge into one box)."""
    s, (rows, _) = gmap.cell_size, gmap.shape
    theme = THEMES[gmap.theme]
    rng = np.random.default_rng(seed)
    walls = []
    for r0, c0, r1, c1 in _wall_rectangles(gmap):
        material = f"wall{rng.integers(len(theme.walls))}"
        walls.append(
            Box(
                (c0 + c1 + 1) / 2 * s,
                (rows - (r0 + r1 + 1) / 2) * s,
                (c1 - c0 + 1) * s / 2,
                (r1 - r0 + 1) * s / 2,
                gmap.wall_height / 2,
                material,
            )
        )
    obstacles, hz = [], 0.5 if theme.indoor else 0.75
    for r, row in enumerate(gmap.rows):
        c = 0
        while c < len(row):
            if row[c] != "o":
                c += 1
                continue
            c1 = c
            while c1 + 1 < len(row) and row[c1 + 1] == "o":
                c1 += 1
            # a box 0.6 cells deep, leaving 0.2 cells of floor on each side
            x, y = (c + c1 + 1) / 2 * s, (rows - r - 0.5) * s
            obstacles.append(Box(x, y, ((c1 - c + 1) - 0.4) * s / 2, 0.3 * s, hz, "obstacle"))
            c = c1 + 1
    return walls, obstacles


def _png(img: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".png", cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
    if not ok:
        raise ValueError("could not encode a texture as PNG")
    return buf.tobytes()


def _geom_box(name: str, b: Box) -> str:
    return (
        f'<geom name="{name}" type="box" pos="{b.x:.4f} {b.y:.4f} {b.hz:.4f}" '
        f'size="{b.hx:.4f} {b.hy:.4f} {b.hz:.4f}" material="{b.material}" group="0" '
        'contype="0" conaffinity="1"/>'
    )


PAD_XY = -1000.0  # m: where padding boxes sit, far outside every map


def map_to_mjcf(
    gmap: GridMap, cfg: ArenaConfig, seed: int = 0, box_slots: int = 0
) -> tuple[str, dict[str, bytes]]:
    """MJCF text and its texture assets (PNG bytes by file name) for a map.

    ``box_slots`` > 0 pads the walls and obstacles with invisible boxes far outside the map
    (fully transparent, so the camera skips them; nothing comes near them, so physics never
    touches them) up to that many boxes. Maps padded to one count have MJX models of equal
    shapes, which is what lets one compiled program drive all of them
    (:func:`orion_jax.arena.worlds.shared_worlds`).
    """
    theme = THEMES[gmap.theme]
    textures = theme_textures(gmap.theme, cfg.texture_size, seed)
    walls, obstacles = map_boxes(gmap, seed)
    rows, cols = gmap.shape
    w, h = cols * gmap.cell_size, rows * gmap.cell_size
    wall_tile, floor_tile = (2.0, 2.0) if theme.indoor else (5.0, 4.0)  # metres per texture
    repeat = {"floor": 1 / floor_tile, "obstacle": 1 / (1.0 if theme.indoor else 2.0)}
    assets, asset_xml = {}, []
    for name, img in textures.items():
        assets[f"{name}.png"] = _png(img)
        rep = repeat.get(name, 1 / wall_tile)
        asset_xml.append(f'<texture name="{name}" type="2d" file="{name}.png"/>')
        asset_xml.append(
            f'<material name="{name}" texture="{name}" texuniform="true" '
            f'texrepeat="{rep:.4f} {rep:.4f}"/>'
        )
    asset_xml.append('<material name="husky" rgba="0.85 0.7 0.1 1"/>')
    asset_xml.append('<material name="husky_dark" rgba="0.1 0.1 0.1 1"/>')
    light_dir, diffuse, ambient = _LIGHTS[gmap.lighting]
    geoms = [_geom_box(f"wall{i}", b) for i, b in enumerate(walls)]
    geoms += [_geom_box(f"obstacle{i}", b) for i, b in enumerate(obstacles)]
    pads = box_slots - len(walls) - len(obstacles)
    if box_slots and pads < 0:
        raise ValueError(
            f"map {gmap.source}: box_slots={box_slots} is fewer than its "
            f"{len(walls) + len(obstacles)} wall and obstacle boxes"
        )
    for i in range(max(pads, 0)):
        geoms.append(
            f'<geom name="pad{i}" type="box" pos="{PAD_XY - 2 * i:.1f} {PAD_XY:.1f} 0.5" '
            'size="0.5 0.5 0.5" rgba="0 0 0 0" group="0" contype="0" conaffinity="1"/>'
        )
    xml = f"""<mujoco model="{gmap.name}">
  <compiler angle="radian"/>
  <option timestep="{physics_step(cfg)!r}" gravity="0 0 0" iterations="4" ls_iterations="4">
    <flag frictionloss="disable" limit="disable" equality="disable" spring="disable"
          damper="disable"
          gravity="disable" actuation="disable" eulerdamp="disable"/>
  </option>
  <visual><headlight ambient="{ambient} {ambient} {ambient}"/></visual>
  <asset>
    {chr(10).join("    " + a for a in asset_xml).strip()}
  </asset>
  <worldbody>
    <light name="sun" directional="true" dir="{light_dir[0]} {light_dir[1]} {light_dir[2]}"
           diffuse="{diffuse} {diffuse} {diffuse}" pos="0 0 10"/>
    <geom name="floor" type="plane" pos="{w / 2:.3f} {h / 2:.3f} 0"
          size="{w / 2:.3f} {h / 2:.3f} 0.1"
          material="floor" group="0" contype="0" conaffinity="0"/>
    {chr(10).join("    " + g for g in geoms).strip()}
    <body name="husky">
      <joint name="x" type="slide" axis="1 0 0"/>
      <joint name="y" type="slide" axis="0 1 0"/>
      <joint name="yaw" type="hinge" axis="0 0 1"/>
      <geom name="hull" type="capsule" size="{CAPSULE_RADIUS}" mass="{HUSKY_MASS}"
            fromto="{-CAPSULE_HALF:.4f} 0 {HULL_Z} {CAPSULE_HALF:.4f} 0 {HULL_Z}"
            contype="1" conaffinity="0" condim="1" group="2" material="husky"/>
      <geom name="chassis" type="box" size="{HUSKY_LENGTH / 2} {HUSKY_WIDTH / 2 - 0.08} 0.1"
            pos="0 0 0.29" mass="0.001" contype="0" conaffinity="0" group="2" material="husky"/>
      <geom name="wheels" type="box" size="{HUSKY_LENGTH / 2 - 0.15} {HUSKY_WIDTH / 2} 0.165"
            pos="0 0 0.165" mass="0.001" contype="0" conaffinity="0" group="2"
            material="husky_dark"/>
      <!-- where the JAX camera (arena.camera) renders from: over the base centre -->
      <camera name="front" pos="0 0 {cfg.camera_height}" xyaxes="0 -1 0 0 0 1"
              fovy="{cfg.hfov_deg}"/>
    </body>
  </worldbody>
</mujoco>
"""
    return xml, assets


def build_model(
    gmap: GridMap, cfg: ArenaConfig, seed: int = 0, box_slots: int = 0
) -> mujoco.MjModel:
    """Compile a map into a MuJoCo model (textures made from ``seed``; ``box_slots`` as in
    :func:`map_to_mjcf`)."""
    xml, assets = map_to_mjcf(gmap, cfg, seed, box_slots)
    try:
        return mujoco.MjModel.from_xml_string(xml, assets=assets)
    except ValueError as err:
        raise ValueError(f"map {gmap.source}: MuJoCo rejected the generated MJCF: {err}") from err
