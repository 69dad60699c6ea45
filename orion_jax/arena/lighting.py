"""Per-episode appearance of the arena camera: a pytree of traced lighting parameters.

Kept apart from :mod:`orion_jax.arena.camera` so the renderer module stays about the
geometry; ``camera`` re-exports everything here.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

N_TINT = 16  # per-texture colour jitter slots; texture i uses slot i % N_TINT


class RenderParams(NamedTuple):
    """Per-episode appearance: lighting, colour grading, texture tints, sky and fog."""

    light_dir: jax.Array  # [3] unit vector towards the light
    light_intensity: jax.Array  # [] Lambert term gain
    ambient: jax.Array  # []
    brightness: jax.Array  # [] global gain
    contrast: jax.Array  # [] around mid grey
    tint: jax.Array  # [N_TINT, 3] per-texture colour factors
    sky_horizon: jax.Array  # [3] also the fog colour
    sky_zenith: jax.Array  # [3]
    fog: jax.Array  # [] extinction per metre of ray distance (distance shading)


def default_render_params() -> RenderParams:
    """Neutral appearance: sun from the upper front left, light fog, no jitter."""
    light = np.array([0.4, 0.25, 0.88])
    return RenderParams(
        light_dir=jnp.asarray(light / np.linalg.norm(light), jnp.float32),
        light_intensity=jnp.float32(0.65),
        ambient=jnp.float32(0.45),
        brightness=jnp.float32(1.0),
        contrast=jnp.float32(1.0),
        tint=jnp.ones((N_TINT, 3), jnp.float32),
        sky_horizon=jnp.asarray([0.80, 0.85, 0.92], jnp.float32),
        sky_zenith=jnp.asarray([0.38, 0.56, 0.86], jnp.float32),
        fog=jnp.float32(0.03),
    )


def random_render_params(key: jax.Array, strength: float | jax.Array = 1.0) -> RenderParams:
    """Randomised lighting, grading, tints, sky and fog; strength 0 gives the defaults."""
    base = default_render_params()
    keys = jax.random.split(key, 10)
    jitter = lambda k, scale, shape=(): jnp.exp(strength * scale * jax.random.normal(k, shape))  # noqa: E731
    azimuth = jnp.arctan2(base.light_dir[1], base.light_dir[0])
    azimuth = azimuth + strength * jax.random.uniform(keys[0], (), minval=-np.pi, maxval=np.pi)
    elevation = jnp.arcsin(base.light_dir[2]) + strength * jax.random.uniform(
        keys[1], (), minval=-0.6, maxval=0.4
    )
    elevation = jnp.clip(elevation, 0.15, 1.5)
    light = jnp.stack(
        [
            jnp.cos(elevation) * jnp.cos(azimuth),
            jnp.cos(elevation) * jnp.sin(azimuth),
            jnp.sin(elevation),
        ]
    )
    return RenderParams(
        light_dir=light,
        light_intensity=base.light_intensity * jitter(keys[2], 0.3),
        ambient=base.ambient * jitter(keys[3], 0.3),
        brightness=base.brightness * jitter(keys[4], 0.15),
        contrast=base.contrast * jitter(keys[5], 0.15),
        tint=jitter(keys[6], 0.15, (N_TINT, 3)),
        sky_horizon=jnp.clip(base.sky_horizon * jitter(keys[7], 0.1, (3,)), 0.0, 1.0),
        sky_zenith=jnp.clip(base.sky_zenith * jitter(keys[8], 0.2, (3,)), 0.0, 1.0),
        fog=base.fog * jitter(keys[9], 0.5),
    )
