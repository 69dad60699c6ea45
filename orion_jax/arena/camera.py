"""The arena's JAX camera: a level, vmappable renderer of the MJX model's static scene.

The scene (upright boxes and horizontal floor planes, their materials and textures) is
read from the MuJoCo model once, in numpy, into a :class:`Scene` pytree; rendering is
pure JAX and exact against ``mujoco.mjx.ray`` (see ``_raycast`` for the column trick
that makes it cheap). Per-episode appearance randomisation lives in
:class:`RenderParams`, a pytree of traced arrays, so one compiled program renders many
worlds under different lighting.

Texture mapping (MuJoCo leaves box texture coordinates to its OpenGL renderer, so the
camera defines its own): every face has metric coordinates ``(u, v)`` from its lower
left corner as seen from outside (side faces: u along the face, v = height above the
box bottom; top / bottom faces and planes: the geom's local x, y). With the material's
``texuniform`` the texture repeats ``texrepeat`` times per metre, otherwise
``texrepeat`` times across the face; planes of infinite extent always repeat per metre.
A cube texture contributes its first face. Sampling is nearest-texel from an atlas of
all the model's textures resampled to ``texture_size`` squared.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from orion_jax.arena import _raycast
from orion_jax.arena.config import ArenaConfig
from orion_jax.arena.lighting import (  # noqa: F401  (public API of the camera)
    N_TINT,
    RenderParams,
    default_render_params,
    random_render_params,
)

_UPRIGHT_TOL = 1e-5


class SceneError(ValueError):
    """A model geom the camera cannot draw (wrong type, tilted, or not static)."""


class Scene(NamedTuple):
    """Static geometry and appearance of one world; leading axis added by stack_scenes."""

    box_center: jax.Array  # [B, 2] footprint centre (world xy)
    box_axes: jax.Array  # [B, 2, 2] rows: footprint unit axes (world xy), right-handed
    box_half: jax.Array  # [B, 2] footprint half sizes along those axes
    box_z: jax.Array  # [B, 2] (z_min, z_max)
    box_geom_id: jax.Array  # [B] int32 MjModel geom id
    box_tex: jax.Array  # [B] int32 atlas index
    box_rgb: jax.Array  # [B, 3] material (or geom) colour
    box_texrepeat: jax.Array  # [B, 2]
    box_texuniform: jax.Array  # [B] bool
    box_valid: jax.Array  # [B] bool, False for padding
    plane_center: jax.Array  # [P, 3]
    plane_axes: jax.Array  # [P, 2, 2]
    plane_half: jax.Array  # [P, 2], 0 for an infinite direction
    plane_geom_id: jax.Array  # [P] int32
    plane_tex: jax.Array  # [P] int32
    plane_rgb: jax.Array  # [P, 3]
    plane_texrepeat: jax.Array  # [P, 2]
    plane_texuniform: jax.Array  # [P] bool
    plane_valid: jax.Array  # [P] bool
    atlas: jax.Array  # [T, S, S, 3] uint8, last entry plain white (untextured geoms)


# ----------------------------------------------------------------------------- scene


def _texture_image(m: mujoco.MjModel, tex_id: int, size: int) -> np.ndarray:
    """One model texture as uint8 [size, size, 3] (nearest resampling)."""
    w, h, c = int(m.tex_width[tex_id]), int(m.tex_height[tex_id]), int(m.tex_nchannel[tex_id])
    adr = int(m.tex_adr[tex_id])
    img = np.asarray(m.tex_data[adr : adr + w * h * c]).reshape(h, w, c)
    if m.tex_type[tex_id] != mujoco.mjtTexture.mjTEXTURE_2D:
        img = img[: min(w, h)]  # cube / skybox textures stack their faces vertically
    img = np.repeat(img, 3, axis=-1) if c == 1 else img[..., :3]
    rows = (np.arange(size) + 0.5) * img.shape[0] / size
    cols = (np.arange(size) + 0.5) * img.shape[1] / size
    return img[rows.astype(int)][:, cols.astype(int)].astype(np.uint8)


def _appearance(m: mujoco.MjModel, g: int) -> tuple[int, np.ndarray, np.ndarray, bool]:
    """(texture id or ntex for none, rgb, texrepeat, texuniform) of geom g."""
    mat = int(m.geom_matid[g])
    if mat < 0:
        return m.ntex, np.asarray(m.geom_rgba[g, :3]), np.ones(2), True
    tex = int(m.mat_texid[mat, mujoco.mjtTextureRole.mjTEXROLE_RGB])
    rgb, rep = np.asarray(m.mat_rgba[mat, :3]), np.asarray(m.mat_texrepeat[mat])
    return (tex if tex >= 0 else m.ntex), rgb, rep, bool(m.mat_texuniform[mat])


def _is_visible(m: mujoco.MjModel, g: int) -> bool:
    """mjx.ray's rule: a fully transparent geom (or its material) is not hit."""
    mat = int(m.geom_matid[g])
    return bool(m.geom_rgba[g, 3] != 0) if mat < 0 else bool(m.mat_rgba[mat, 3] != 0)


def _upright_box(name: str, xpos, xmat, size) -> tuple:
    """(centre, axes [2, 2], half [2], z range) of a box with one local axis vertical."""
    vertical = int(np.argmax(np.abs(xmat[2])))
    if abs(abs(xmat[2, vertical]) - 1.0) > _UPRIGHT_TOL:
        raise SceneError(f"box geom {name!r} is tilted; the level camera needs upright boxes")
    flat = [a for a in range(3) if a != vertical]
    axes = xmat[:2, flat].T  # [2 (axis), 2 (xy)]
    half = np.asarray(size)[flat]
    if axes[0, 0] * axes[1, 1] - axes[0, 1] * axes[1, 0] < 0:  # keep the frame right-handed
        axes, half = axes[::-1], half[::-1]
    h = size[vertical]
    return xpos[:2], axes, half, np.array([xpos[2] - h, xpos[2] + h])


def scene_from_model(
    mj_model: mujoco.MjModel, texture_size: int = 32, groups: Sequence[int] = (0,)
) -> Scene:
    """Read the static boxes, planes, materials and textures of geom groups `groups`."""
    m = mj_model
    d = mujoco.MjData(m)
    mujoco.mj_kinematics(m, d)
    boxes, planes = [], []
    for g in range(m.ngeom):
        if int(m.geom_group[g]) not in groups or not _is_visible(m, g):
            continue
        name = mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, g) or f"#{g}"
        if m.body_weldid[m.geom_bodyid[g]] != 0:
            raise SceneError(f"geom {name!r} is on a moving body; the camera draws static geoms")
        xmat = d.geom_xmat[g].reshape(3, 3)
        kind = m.geom_type[g]
        if kind == mujoco.mjtGeom.mjGEOM_BOX:
            boxes.append((g, *_upright_box(name, d.geom_xpos[g], xmat, m.geom_size[g])))
        elif kind == mujoco.mjtGeom.mjGEOM_PLANE:
            if abs(xmat[2, 2] - 1.0) > _UPRIGHT_TOL:
                raise SceneError(f"plane geom {name!r} does not face +z")
            planes.append((g, d.geom_xpos[g].copy(), xmat[:2, :2].T, m.geom_size[g, :2]))
        else:
            raise SceneError(
                f"geom {name!r} has type {mujoco.mjtGeom(kind).name}; "
                "the camera draws only boxes and planes"
            )
    atlas = [_texture_image(m, t, texture_size) for t in range(m.ntex)]
    atlas.append(np.full((texture_size, texture_size, 3), 255, np.uint8))

    def looks(ids):
        tex, rgb, rep, uni = zip(*[_appearance(m, g) for g in ids], strict=True)
        return np.array(tex, np.int32), np.array(rgb), np.array(rep), np.array(uni)

    # One invalid slot keeps every array non-empty, so shapes never reach zero.
    boxes = boxes or [(-1, np.zeros(2), np.eye(2), np.zeros(2), np.zeros(2))]
    planes = planes or [(-1, np.zeros(3), np.eye(2), np.zeros(2))]
    bt, brgb, brep, buni = looks([max(b[0], 0) for b in boxes])
    pt, prgb, prep, puni = looks([max(p[0], 0) for p in planes])
    f32 = lambda x: jnp.asarray(np.array(x), jnp.float32)  # noqa: E731
    return Scene(
        box_center=f32([b[1] for b in boxes]),
        box_axes=f32([b[2] for b in boxes]),
        box_half=f32([b[3] for b in boxes]),
        box_z=f32([b[4] for b in boxes]),
        box_geom_id=jnp.asarray([b[0] for b in boxes], jnp.int32),
        box_tex=jnp.asarray(bt),
        box_rgb=f32(brgb),
        box_texrepeat=f32(brep),
        box_texuniform=jnp.asarray(buni),
        box_valid=jnp.asarray([b[0] >= 0 for b in boxes]),
        plane_center=f32([p[1] for p in planes]),
        plane_axes=f32([p[2] for p in planes]),
        plane_half=f32([p[3] for p in planes]),
        plane_geom_id=jnp.asarray([p[0] for p in planes], jnp.int32),
        plane_tex=jnp.asarray(pt),
        plane_rgb=f32(prgb),
        plane_texrepeat=f32(prep),
        plane_texuniform=jnp.asarray(puni),
        plane_valid=jnp.asarray([p[0] >= 0 for p in planes]),
        atlas=jnp.asarray(np.stack(atlas)),
    )


def _pad(a: jax.Array, n: int) -> jax.Array:
    """Zero-pad the leading axis of `a` to length n."""
    return jnp.pad(a, [(0, n - a.shape[0])] + [(0, 0)] * (a.ndim - 1))


def stack_scenes(scenes: Sequence[Scene]) -> Scene:
    """Pad scenes to common box / plane / texture counts and stack them on a new axis 0."""
    if not scenes:
        raise ValueError("stack_scenes needs at least one scene")
    n_box = max(s.box_center.shape[0] for s in scenes)
    n_plane = max(s.plane_center.shape[0] for s in scenes)
    n_tex = max(s.atlas.shape[0] for s in scenes)
    padded = []
    for s in scenes:
        # The white texture moves to the common last slot; padding slots are invalid.
        white = s.atlas.shape[0] - 1
        remap = lambda t, w=white: jnp.where(t == w, n_tex - 1, t)  # noqa: E731
        atlas = jnp.concatenate([_pad(s.atlas[:-1], n_tex - 1), s.atlas[-1:]])
        fields = {
            k: _pad(v, n_box if k.startswith("box") else n_plane)
            for k, v in s._asdict().items()
            if k != "atlas"
        }
        fields["box_tex"] = remap(fields["box_tex"])
        fields["plane_tex"] = remap(fields["plane_tex"])
        padded.append(Scene(atlas=atlas, **fields))
    return jax.tree.map(lambda *xs: jnp.stack(xs), *padded)


# ----------------------------------------------------------------------------- rays


class _Frame(NamedTuple):
    """Camera rays split into a column part and a pixel part."""

    origin: jax.Array  # [3]
    col_dirs: jax.Array  # [W, 2] unit horizontal direction of each column
    slope: jax.Array  # [H, W] height gained per metre of horizontal travel
    ray_len: jax.Array  # [H, W] unit-ray length per metre of horizontal travel


def _frame(cfg: ArenaConfig, cam_pose: jax.Array) -> _Frame:
    """Pinhole geometry of the level camera at pose (x, y, yaw) and height cfg.camera_height."""
    n = cfg.image_size
    focal = (n / 2) / math.tan(math.radians(cfg.hfov_deg) / 2)
    # Image-plane coordinates of pixel centres: x to the right, y downwards (square pixels).
    xs = (jnp.arange(n, dtype=jnp.float32) + 0.5 - n / 2) / focal
    x, y, yaw = cam_pose[0], cam_pose[1], cam_pose[2]
    fwd = jnp.stack([jnp.cos(yaw), jnp.sin(yaw)])
    left = jnp.stack([-jnp.sin(yaw), jnp.cos(yaw)])
    norm = jnp.sqrt(1.0 + xs**2)
    col_dirs = (fwd[None] - xs[:, None] * left[None]) / norm[:, None]
    slope = -xs[:, None] / norm[None, :]  # rows use the same offsets as columns
    origin = jnp.stack([x, y, jnp.asarray(cfg.camera_height, jnp.float32)]).astype(jnp.float32)
    return _Frame(origin, col_dirs, slope, jnp.sqrt(1.0 + slope**2))


def camera_rays(cfg: ArenaConfig, cam_pose: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Ray origin [3] and unit directions [H, W, 3] of the camera at pose (x, y, yaw)."""
    f = _frame(cfg, cam_pose)
    h, w = f.slope.shape
    dirs = jnp.concatenate(
        [jnp.broadcast_to(f.col_dirs[None], (h, w, 2)), f.slope[..., None]], axis=-1
    )
    return f.origin, dirs / f.ray_len[..., None]


class _Surface(NamedTuple):
    """What every pixel sees; all fields [H, W] unless noted."""

    dist: jax.Array  # along the unit ray, inf for sky
    geom_id: jax.Array  # MjModel geom id, -1 for sky
    tex: jax.Array  # atlas index
    rgb: jax.Array  # [H, W, 3]
    uv: jax.Array  # [H, W, 2] in texture repeats
    normal: jax.Array  # [H, W, 3]


def _repeat_scale(rep, uniform, width):
    """Texture repeats per metre along one face direction."""
    return jnp.where(uniform, rep, rep / jnp.maximum(width, 1e-6))


def _trace(scene: Scene, cam_pose: jax.Array, cfg: ArenaConfig) -> _Surface:
    """Nearest surface of every pixel: box faces (via column candidates) or floor planes."""
    f = _frame(cfg, cam_pose)
    cols = _raycast.column_hits(
        scene.box_center,
        scene.box_axes,
        scene.box_half,
        scene.box_z,
        scene.box_valid,
        f.origin[:2],
        f.col_dirs,
        cfg.camera_candidates,
    )
    box = _raycast.pixel_box_hits(cols, f.origin[2], f.slope)
    plane = _raycast.pixel_plane_hits(
        scene.plane_center,
        scene.plane_axes,
        scene.plane_half,
        scene.plane_valid,
        f.origin,
        f.col_dirs,
        f.slope,
    )
    col = jnp.arange(f.slope.shape[1])[None, :]
    pick = lambda a: a[col, box.slot]  # noqa: E731  [W, k, ...] -> [H, W, ...]
    b = pick(cols.box)
    # Side faces: u along the face (per column), v height above the box bottom.
    z_min, z_max = pick(cols.z_min), pick(cols.z_max)
    side_uv = jnp.stack([pick(cols.side_u), f.origin[2] + f.slope * box.t - z_min], -1)
    side_wh = jnp.stack([pick(cols.side_width), z_max - z_min], -1)
    # Top and bottom faces: footprint coordinates from the box's corner.
    half = scene.box_half[b]
    cap_uv = pick(cols.local_origin) + box.t[..., None] * pick(cols.local_dir) + half
    is_side = (box.face == _raycast.FACE_SIDE)[..., None]
    box_uv = jnp.where(is_side, side_uv, cap_uv)
    box_wh = jnp.where(is_side, side_wh, 2.0 * half)
    cap_nz = jnp.where(box.face == _raycast.FACE_TOP, 1.0, -1.0)
    box_normal = jnp.where(
        is_side,
        jnp.concatenate([pick(cols.side_normal), jnp.zeros_like(box.t)[..., None]], -1),
        jnp.stack([jnp.zeros_like(box.t), jnp.zeros_like(box.t), cap_nz], -1),
    )
    box_scale = _repeat_scale(scene.box_texrepeat[b], scene.box_texuniform[b, None], box_wh)
    p = plane.plane
    p_half = scene.plane_half[p]
    finite = p_half > 0
    plane_uv = plane.local_xy + jnp.where(finite, p_half, 0.0)
    plane_uniform = scene.plane_texuniform[p, None] | ~finite
    plane_scale = _repeat_scale(scene.plane_texrepeat[p], plane_uniform, 2.0 * p_half)
    # mjx.ray puts planes before boxes, so a plane wins an exact tie.
    use_box = box.t < plane.t
    t = jnp.minimum(box.t, plane.t)
    hit = jnp.isfinite(t)
    sel = lambda a, c: jnp.where(use_box[..., None] if a.ndim > use_box.ndim else use_box, a, c)  # noqa: E731
    geom = sel(scene.box_geom_id[b], scene.plane_geom_id[p])
    return _Surface(
        dist=t * f.ray_len,
        geom_id=jnp.where(hit, geom, -1),
        tex=sel(scene.box_tex[b], scene.plane_tex[p]),
        rgb=sel(scene.box_rgb[b], scene.plane_rgb[p]),
        uv=sel(box_uv * box_scale, plane_uv * plane_scale),
        normal=sel(box_normal, jnp.broadcast_to(jnp.array([0.0, 0.0, 1.0]), box_normal.shape)),
    )


def render_depth(
    scene: Scene, cam_pose: jax.Array, cfg: ArenaConfig
) -> tuple[jax.Array, jax.Array]:
    """Depth [H, W] along each unit ray (-1 for sky, like mjx.ray) and geom ids [H, W]."""
    s = _trace(scene, cam_pose, cfg)
    return jnp.where(jnp.isfinite(s.dist), s.dist, -1.0), s.geom_id


def _sample(atlas: jax.Array, tex: jax.Array, uv: jax.Array) -> jax.Array:
    """Nearest texel [H, W, 3] in [0, 1]; v runs up the image, so rows count from 1 - v."""
    size = atlas.shape[1]
    frac = uv - jnp.floor(uv)
    col = jnp.clip((frac[..., 0] * size).astype(jnp.int32), 0, size - 1)
    row = jnp.clip(((1.0 - frac[..., 1]) * size).astype(jnp.int32), 0, size - 1)
    return atlas[tex, row, col].astype(jnp.float32) / 255.0


def render(scene: Scene, cam_pose: jax.Array, params: RenderParams, cfg: ArenaConfig) -> jax.Array:
    """RGB image uint8 [H, W, 3] of the scene from the level camera at pose (x, y, yaw)."""
    s = _trace(scene, cam_pose, cfg)
    albedo = _sample(scene.atlas, s.tex, s.uv) * s.rgb * params.tint[s.tex % N_TINT]
    lambert = jnp.maximum(s.normal @ params.light_dir, 0.0)
    lit = albedo * (params.ambient + params.light_intensity * lambert)[..., None]
    visible = (s.dist <= cfg.max_depth)[..., None]
    fog = jnp.exp(-params.fog * jnp.where(visible[..., 0], s.dist, 0.0))[..., None]
    surface = lit * fog + params.sky_horizon * (1.0 - fog)
    # Sky brightens from the horizon colour to the zenith colour with elevation.
    _, dirs = camera_rays(cfg, cam_pose)
    up = jnp.clip(dirs[..., 2:], 0.0, 1.0)
    sky = params.sky_horizon + (params.sky_zenith - params.sky_horizon) * up
    color = jnp.where(visible, surface, sky)
    color = ((color - 0.5) * params.contrast + 0.5) * params.brightness
    return jnp.round(jnp.clip(color, 0.0, 1.0) * 255.0).astype(jnp.uint8)


RENDER_CHUNK = 64  # poses per render call: one compiled program whatever the number of poses


@partial(jax.jit, static_argnames="cfg")
def _render_chunk(scene: Scene, poses: jax.Array, params: RenderParams, cfg: ArenaConfig):
    return jax.vmap(render, in_axes=(None, 0, None, None))(scene, poses, params, cfg)


def render_poses(
    scene: Scene, poses: np.ndarray, params: RenderParams, cfg: ArenaConfig
) -> np.ndarray:
    """Images uint8 [n, H, W, 3] of the scene from poses [n, 3], on the host.

    The poses go through in chunks of RENDER_CHUNK (the last padded by repeating its final
    pose), and the scene is an argument, not a constant: every call with scenes of one shape
    (e.g. the maps of :func:`stack_scenes`) and one config reuses one compiled program.
    """
    poses = np.asarray(poses, np.float32)
    if poses.ndim != 2 or poses.shape[1] != 3 or len(poses) == 0:
        raise ValueError(f"render_poses needs poses [n, 3] with n >= 1, got {poses.shape}")
    n = len(poses)
    size = -(-n // RENDER_CHUNK) * RENDER_CHUNK
    padded = np.concatenate([poses, np.repeat(poses[-1:], size - n, axis=0)])
    chunks = [
        np.asarray(_render_chunk(scene, jnp.asarray(padded[i : i + RENDER_CHUNK]), params, cfg))
        for i in range(0, size, RENDER_CHUNK)
    ]
    return np.concatenate(chunks)[:n]
