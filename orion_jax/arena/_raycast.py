"""Exact ray casting for a level camera against upright boxes and horizontal planes.

A level camera (no pitch, no roll) has one horizontal direction per image column, so
the work splits in two. Per column: a 2-D slab test of the column's horizontal ray
against every box footprint gives the horizontal entry / exit distances ``[t_in,
t_out]``, and the ``k`` nearest boxes hit are kept. Per pixel: with the vertical
slope ``s`` (metres of height per metre of horizontal travel), a candidate is hit
through its side face at ``t_in`` when the ray's height there lies in the box's z
range, else through its top (or bottom) face when the ray crosses that height before
``t_out``; the nearest candidate wins against the floor planes. All distances here
are horizontal; multiply by ``sqrt(1 + s^2)`` for the distance along a unit ray.
The result is exact whenever ``k`` is at least the number of boxes a column ray hits.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

# Keeps slab divisions finite for a column ray parallel to a box face; any |d| below
# it behaves like an exactly parallel ray (the slab is all-or-nothing).
_PARALLEL_EPS = 1e-12
# MuJoCo's mjMINVAL: a ray must point down by at least this to hit a plane (mjx.ray).
_MINVAL = 1e-15

FACE_SIDE, FACE_TOP, FACE_BOTTOM = 0, 1, 2


class ColumnHits(NamedTuple):
    """The k nearest boxes along each column's horizontal ray; every field is [W, k]."""

    box: jax.Array  # int32 index into the scene's box arrays
    hit: jax.Array  # bool, False for padding slots when fewer than k boxes are hit
    t_in: jax.Array  # horizontal entry distance (negative when the camera is inside)
    t_out: jax.Array  # horizontal exit distance
    z_min: jax.Array
    z_max: jax.Array
    side_u: jax.Array  # metres along the entered side face, from its left edge
    side_width: jax.Array  # width of the entered side face (m)
    side_normal: jax.Array  # [W, k, 2] outward horizontal normal of the entered face
    local_origin: jax.Array  # [W, k, 2] camera position in the box's footprint frame
    local_dir: jax.Array  # [W, k, 2] column direction in the box's footprint frame


def _safe_div(num: jax.Array, den: jax.Array) -> jax.Array:
    """num / den with den pushed away from zero, keeping its sign."""
    den = jnp.where(
        jnp.abs(den) < _PARALLEL_EPS, jnp.where(den < 0, -1.0, 1.0) * _PARALLEL_EPS, den
    )
    return num / den


def column_hits(
    box_center: jax.Array,
    box_axes: jax.Array,
    box_half: jax.Array,
    box_z: jax.Array,
    box_valid: jax.Array,
    origin_xy: jax.Array,
    col_dirs: jax.Array,
    k: int,
) -> ColumnHits:
    """Slab-test every column ray [W, 2] against every footprint [B] and keep the k nearest."""
    k = min(k, box_center.shape[0])
    # Footprint frame: rows of box_axes are the box's horizontal unit axes in the world.
    p = jnp.einsum("bij,bj->bi", box_axes, origin_xy[None, :] - box_center)  # [B, 2]
    d = jnp.einsum("bij,wj->wbi", box_axes, col_dirs)  # [W, B, 2]
    t_pos = _safe_div(box_half - p, d)
    t_neg = _safe_div(-box_half - p, d)
    t_near = jnp.minimum(t_pos, t_neg)
    t_far = jnp.maximum(t_pos, t_neg)
    t_in = jnp.max(t_near, axis=-1)
    t_out = jnp.min(t_far, axis=-1)
    hit = box_valid[None, :] & (t_in <= t_out) & (t_out >= 0.0)
    key = jnp.where(hit, jnp.maximum(t_in, 0.0), jnp.inf)
    neg_key, box = jax.lax.top_k(-key, k)  # [W, k], nearest first

    def pick(a: jax.Array) -> jax.Array:
        return jnp.take_along_axis(a, box.reshape(box.shape + (1,) * (a.ndim - 2)), axis=1)

    d_k = pick(d)  # [W, k, 2]
    p_k = p[box]  # [W, k, 2]
    half_k = box_half[box]
    t_in_k = pick(t_in)
    # The slab that is entered last is the face the ray comes in through.
    enter_y = pick(t_near[..., 1] > t_near[..., 0])
    enter = jnp.stack([~enter_y, enter_y], axis=-1)
    d_enter = jnp.sum(jnp.where(enter, d_k, 0.0), axis=-1)
    axes_k = box_axes[box]  # [W, k, 2 (axis), 2 (xy)]
    axis_enter = jnp.sum(jnp.where(enter[..., None], axes_k, 0.0), axis=-2)
    # Along the other axis the face is measured from its negative edge; the sign flip
    # keeps u running left to right as seen from outside the face.
    other = ~enter
    along = jnp.sum(jnp.where(other, p_k + t_in_k[..., None] * d_k + half_k, 0.0), axis=-1)
    width = jnp.sum(jnp.where(other, 2.0 * half_k, 0.0), axis=-1)
    flip = jnp.where(enter_y, d_enter < 0, d_enter > 0)
    side_u = jnp.where(flip, width - along, along)
    return ColumnHits(
        box=box,
        hit=jnp.isfinite(neg_key),
        t_in=t_in_k,
        t_out=pick(t_out),
        z_min=box_z[box, 0],
        z_max=box_z[box, 1],
        side_u=side_u,
        side_width=width,
        side_normal=-jnp.sign(d_enter)[..., None] * axis_enter,
        local_origin=p_k,
        local_dir=d_k,
    )


class PixelHit(NamedTuple):
    """Nearest box hit of every pixel; every field is [H, W]."""

    t: jax.Array  # horizontal distance, inf where no box is hit
    slot: jax.Array  # int32 index into the column's k candidates
    face: jax.Array  # FACE_SIDE, FACE_TOP or FACE_BOTTOM


def pixel_box_hits(cols: ColumnHits, cam_z: jax.Array, slope: jax.Array) -> PixelHit:
    """Nearest candidate box of every pixel, given per-pixel slopes [H, W]."""
    s = slope[..., None]  # [H, W, 1]
    t_start = jnp.maximum(cols.t_in, 0.0)
    z_start = cam_z + s * t_start
    side = (cols.t_in >= 0.0) & (z_start >= cols.z_min) & (z_start <= cols.z_max)
    t_top = _safe_div(cols.z_max - cam_z, s)
    top = (z_start > cols.z_max) & (s < 0.0) & (t_top <= cols.t_out)
    t_bottom = _safe_div(cols.z_min - cam_z, s)
    bottom = (z_start < cols.z_min) & (s > 0.0) & (t_bottom <= cols.t_out)
    t = jnp.where(side, t_start, jnp.where(top, t_top, jnp.where(bottom, t_bottom, jnp.inf)))
    t = jnp.where(cols.hit, t, jnp.inf)
    face = jnp.where(side, FACE_SIDE, jnp.where(top, FACE_TOP, FACE_BOTTOM))
    # Overlapping footprints (wall corners) can make a later entry the nearer hit.
    slot = jnp.argmin(t, axis=-1)
    t_best = jnp.take_along_axis(t, slot[..., None], axis=-1)[..., 0]
    face_best = jnp.take_along_axis(face, slot[..., None], axis=-1)[..., 0]
    return PixelHit(t=t_best, slot=slot.astype(jnp.int32), face=face_best)


class PlaneHit(NamedTuple):
    """Nearest floor-plane hit of every pixel; every field is [H, W]."""

    t: jax.Array  # horizontal distance, inf where no plane is hit
    plane: jax.Array  # int32 index into the scene's plane arrays
    local_xy: jax.Array  # [H, W, 2] hit point in the plane's frame


def pixel_plane_hits(
    plane_center: jax.Array,
    plane_axes: jax.Array,
    plane_half: jax.Array,
    plane_valid: jax.Array,
    origin: jax.Array,
    col_dirs: jax.Array,
    slope: jax.Array,
) -> PlaneHit:
    """Hit of every pixel with upward-facing horizontal planes [P] (one-sided, like mjx.ray)."""
    height = origin[2] - plane_center[:, 2]  # [P]
    s = slope[..., None]  # [H, W, 1]
    t = _safe_div(height, -s)  # [H, W, P]
    hit_xy = origin[:2] + t[..., None] * col_dirs[None, :, None, :]  # [H, W, P, 2]
    local = jnp.einsum("pij,hwpj->hwpi", plane_axes, hit_xy - plane_center[:, :2])
    inside = jnp.all((plane_half <= 0.0) | (jnp.abs(local) <= plane_half), axis=-1)
    ok = plane_valid & (s <= -_MINVAL) & (t >= 0.0) & inside
    t = jnp.where(ok, t, jnp.inf)
    plane = jnp.argmin(t, axis=-1)
    t_best = jnp.take_along_axis(t, plane[..., None], axis=-1)[..., 0]
    local_best = jnp.take_along_axis(local, plane[..., None, None], axis=-2)[..., 0, :]
    return PlaneHit(t=t_best, plane=plane.astype(jnp.int32), local_xy=local_best)
