"""The Husky's differential drive and its footprint's clearance to the world's boxes.

The base is driven kinematically: before every physics step its joint
velocities are set from the commanded (v, omega) and the current yaw
(``planar_qvel``), and MuJoCo's constraint solver then removes any velocity
into a wall. So the robot follows its command exactly in free space and stops
(or slides, contacts are frictionless) against walls.
"""

from __future__ import annotations

import jax.numpy as jnp

from orion_jax.arena.config import ArenaConfig
from orion_jax.arena.mjcf import CAPSULE_HALF, CAPSULE_RADIUS

TRACK = 0.55  # m, Husky (REFERENCE section 7)
WHEEL_RADIUS = 0.165  # m


def clip_action(action: jnp.ndarray, cfg: ArenaConfig) -> jnp.ndarray:
    """(v, omega) [2] clipped to the speed limits |v| <= max_speed, |omega| <= max_omega."""
    v = jnp.clip(action[0], -cfg.max_speed, cfg.max_speed)
    return jnp.stack([v, jnp.clip(action[1], -cfg.max_omega, cfg.max_omega)])


def wheel_speeds_to_twist(left: jnp.ndarray, right: jnp.ndarray) -> jnp.ndarray:
    """Wheel angular speeds (rad/s) -> (v m/s, omega rad/s) [2] of a differential drive."""
    v = WHEEL_RADIUS * (left + right) / 2
    return jnp.stack([v, WHEEL_RADIUS * (right - left) / TRACK])


def twist_to_wheel_speeds(v: jnp.ndarray, omega: jnp.ndarray) -> jnp.ndarray:
    """(v, omega) -> (left, right) wheel angular speeds [2] in rad/s."""
    return jnp.stack([v - omega * TRACK / 2, v + omega * TRACK / 2]) / WHEEL_RADIUS


def planar_qvel(yaw: jnp.ndarray, action: jnp.ndarray) -> jnp.ndarray:
    """Joint velocities [3] (x dot, y dot, yaw dot) that realise body-frame (v, omega)."""
    return jnp.stack([action[0] * jnp.cos(yaw), action[0] * jnp.sin(yaw), action[1]])


def footprint_clearance(pose: jnp.ndarray, boxes: jnp.ndarray) -> jnp.ndarray:
    """Distance (m) from the robot's capsule footprint to the nearest box; < 0 is overlap.

    pose: [3] (x, y, yaw); boxes: [B, 4] (x, y, hx, hy) axis-aligned footprints.
    The capsule's axis is sampled at 5 points (8 cm apart), which can only overstate the
    clearance: exactly against a box side parallel to the axis, and at contact by at most
    2.4 mm (a box corner midway between two samples; up to 2.8 mm within 5 cm of contact).
    """
    t = jnp.linspace(-CAPSULE_HALF, CAPSULE_HALF, 5)
    px = pose[0] + t * jnp.cos(pose[2])
    py = pose[1] + t * jnp.sin(pose[2])
    dx = jnp.abs(px[:, None] - boxes[None, :, 0]) - boxes[None, :, 2]
    dy = jnp.abs(py[:, None] - boxes[None, :, 1]) - boxes[None, :, 3]
    outside = jnp.hypot(jnp.maximum(dx, 0), jnp.maximum(dy, 0))
    inside = jnp.minimum(jnp.maximum(dx, dy), 0)
    return jnp.min(outside + inside) - CAPSULE_RADIUS
