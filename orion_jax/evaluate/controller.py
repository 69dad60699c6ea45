"""The PD-style waypoint controller of the NoMaD deployment loop (REFERENCE sec. 6)."""

from __future__ import annotations

import jax.numpy as jnp

# Below this forward distance (metres) a waypoint counts as beside the robot: turn in place.
_EPS = 1e-3


def pd_control(
    waypoint: jnp.ndarray, dt: float, max_v: float, max_omega: float, eps: float = _EPS
) -> jnp.ndarray:
    """Robot-frame waypoint [2] (metres, x forward, y left) -> command [2] = (v, omega).

    v = dx / dt and omega = atan2(dy, dx) / dt, clipped to [0, max_v] and
    [-max_omega, max_omega]; a waypoint with dx ~ 0 turns in place by a
    quarter turn per step toward its side, and one at the origin stops.
    """
    dx, dy = waypoint[0], waypoint[1]
    beside = jnp.abs(dx) < eps
    at_origin = beside & (jnp.abs(dy) < eps)
    v = jnp.where(beside, 0.0, dx / dt)
    omega = jnp.where(beside, jnp.sign(dy) * jnp.pi / (2.0 * dt), jnp.arctan2(dy, dx) / dt)
    omega = jnp.where(at_origin, 0.0, omega)
    return jnp.stack([jnp.clip(v, 0.0, max_v), jnp.clip(omega, -max_omega, max_omega)])
