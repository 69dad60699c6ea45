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
    dx = waypoint[0]
    v = jnp.where(jnp.abs(dx) < eps, 0.0, dx / dt)
    omega = waypoint_bearing(waypoint, eps) / dt
    return jnp.stack([jnp.clip(v, 0.0, max_v), jnp.clip(omega, -max_omega, max_omega)])


def waypoint_bearing(waypoint: jnp.ndarray, eps: float = _EPS) -> jnp.ndarray:
    """The turn (rad) :func:`pd_control` steers toward a robot-frame waypoint [2]:
    atan2(dy, dx); a quarter turn toward its side when dx ~ 0; 0 at the origin."""
    dx, dy = waypoint[0], waypoint[1]
    beside = jnp.abs(dx) < eps
    at_origin = beside & (jnp.abs(dy) < eps)
    turn = jnp.where(beside, jnp.sign(dy) * jnp.pi / 2.0, jnp.arctan2(dy, dx))
    return jnp.where(at_origin, 0.0, turn)


def retarget(waypoint: jnp.ndarray, decided_at: jnp.ndarray, pose: jnp.ndarray) -> jnp.ndarray:
    """A robot-frame waypoint [2] chosen at pose ``decided_at`` [3], seen from ``pose`` [3].

    The waypoint stays where it was in the world; (x, y, yaw) poses, x forward, y left.
    """
    c0, s0 = jnp.cos(decided_at[2]), jnp.sin(decided_at[2])
    wx = decided_at[0] + c0 * waypoint[0] - s0 * waypoint[1]
    wy = decided_at[1] + s0 * waypoint[0] + c0 * waypoint[1]
    dx, dy = wx - pose[0], wy - pose[1]
    c, s = jnp.cos(pose[2]), jnp.sin(pose[2])
    return jnp.stack([c * dx + s * dy, -s * dx + c * dy])


def tracking_control(
    waypoint: jnp.ndarray,
    decided_at: jnp.ndarray,
    pose: jnp.ndarray,
    elapsed: jnp.ndarray,
    dt: float,
    tick: float,
    max_v: float,
    max_omega: float,
) -> jnp.ndarray:
    """The PD law at a control tick inside a decision of period ``dt``: command [2].

    The decision's waypoint is re-expressed from the current pose (:func:`retarget`) and
    steered to in the time the decision has left (never less than one control ``tick``), so
    in free space a waypoint straight ahead keeps the decision's first command, and drift
    within the decision (a wall contact, a turn) is corrected at the control rate.
    """
    local = retarget(waypoint, decided_at, pose)
    return pd_control(local, jnp.maximum(dt - elapsed, tick), max_v, max_omega)
