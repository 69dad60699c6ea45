"""The expert: a clearance-aware shortest route, smoothed, and a pure-JAX pursuit follower.

Planning (numpy, once per map): Dijkstra over a fine grid (cells split into
~0.35 m sub-cells, 8-connected) whose step cost grows as the clearance to the
nearest wall falls below 1.5 m, so routes keep to corridor centres; cells the
Husky cannot occupy (clearance < half-width + 0.1 m) are removed. The path is
smoothed by repeated moving averages (kept only where the clearance stays
safe) and resampled every ``spacing`` metres.

Following (JAX, per decision): pursuit of a look-ahead point whose distance
grows with the local clearance, turning in place when the heading error is
large. Perturbations (traced ``ExpertParams``) make demonstrations cover
off-path states: a slowly varying lateral offset of the pursued point (bounded
by the local clearance), heading noise, and recovery "kicks" (a short burst of
turning, cut short near walls) after which the follower steers back.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct
from scipy import ndimage, sparse
from scipy.sparse import csgraph

from orion_jax.arena.config import ArenaConfig
from orion_jax.arena.maps import GridMap, MapError
from orion_jax.arena.mjcf import CAPSULE_RADIUS

_SUBCELL = 0.35  # m, planning resolution
_SAFE = CAPSULE_RADIUS + 0.1  # m, least clearance a planned point may have
_PREFERRED = 1.5  # m, clearance above which a cell costs no extra
_WINDOW = 24  # waypoints searched ahead of the last closest one


@dataclass(frozen=True)
class Route:
    """A planned route: waypoints [P, 2] every ``spacing`` m and their wall clearance [P]."""

    waypoints: np.ndarray
    clearance: np.ndarray
    spacing: float

    @property
    def length(self) -> float:
        """Route length in metres."""
        return float(np.linalg.norm(np.diff(self.waypoints, axis=0), axis=1).sum())

    def headings(self) -> np.ndarray:
        """Tangent yaw [P] of the route in radians."""
        d = np.gradient(self.waypoints, axis=0)
        return np.arctan2(d[:, 1], d[:, 0])

    def arrays(self, size: int | None = None) -> RoutePath:
        """The route as the follower's arrays, padded to ``size`` waypoints by repeating the
        last one (default: the route's own count), so routes of one program share shapes."""
        n = len(self.waypoints)
        size = n if size is None else size
        if size < n:
            raise ValueError(f"cannot pad a route of {n} waypoints to {size}")
        pad = lambda x: np.concatenate([x, np.repeat(x[-1:], size - n, axis=0)])  # noqa: E731
        return RoutePath(
            waypoints=jnp.asarray(pad(self.waypoints), jnp.float32),
            clearance=jnp.asarray(pad(self.clearance), jnp.float32),
            length=jnp.int32(n),
            spacing=jnp.float32(self.spacing),
        )


class RoutePath(NamedTuple):
    """A planned route as the follower reads it (a pytree, so it may be traced: maps sharing
    one program pass their own)."""

    waypoints: jnp.ndarray  # [P, 2], padded past ``length`` with the last waypoint
    clearance: jnp.ndarray  # [P] m to the nearest wall
    length: jnp.ndarray  # int32 waypoints of the route itself
    spacing: jnp.ndarray  # m between consecutive waypoints


def _clearance_grid(gmap: GridMap) -> tuple[np.ndarray, float]:
    """Clearance (m) of every sub-cell centre to the nearest blocked cell. -> ([R*u, C*u], h)"""
    u = max(1, math.ceil(gmap.cell_size / _SUBCELL))
    h = gmap.cell_size / u
    blocked = np.kron(np.array(gmap.blocked(), dtype=np.uint8), np.ones((u, u), np.uint8))
    return ndimage.distance_transform_edt(blocked == 0) * h - h / 2, h


def _shortest_path(clear: np.ndarray, h: float, src: tuple, dst: tuple, source: str) -> np.ndarray:
    """Sub-cell indices [K, 2] of the cheapest 8-connected path from src to dst."""
    rows, cols = clear.shape
    ok = clear >= _SAFE
    cost = 1 + 3 * np.maximum(0, _PREFERRED - clear) / _PREFERRED
    idx = np.arange(rows * cols).reshape(rows, cols)
    heads, tails, weights = [], [], []
    for dr, dc in ((0, 1), (1, 0), (1, 1), (1, -1)):
        a = (slice(0, rows - dr), slice(max(0, -dc), cols - max(0, dc)))
        b = (slice(dr, rows), slice(max(0, dc), cols + min(0, dc)))
        both = ok[a] & ok[b]
        heads.append(idx[a][both])
        tails.append(idx[b][both])
        weights.append(math.hypot(dr, dc) * h * (cost[a][both] + cost[b][both]) / 2)
    graph = sparse.coo_matrix(
        (np.concatenate(weights), (np.concatenate(heads), np.concatenate(tails))),
        shape=(rows * cols, rows * cols),
    ).tocsr()
    s, t = idx[src], idx[dst]
    if not (ok[src] and ok[dst]):
        raise MapError(f"{source}: the Husky does not fit at the start or goal")
    dist, pred = csgraph.dijkstra(graph, directed=False, indices=s, return_predecessors=True)
    if not np.isfinite(dist[t]):
        raise MapError(f"{source}: goal is unreachable for a 0.67 m wide robot")
    path = [t]
    while path[-1] != s:
        path.append(pred[path[-1]])
    return np.stack(np.unravel_index(np.array(path[::-1]), clear.shape), axis=1)


def _resample(points: np.ndarray, spacing: float) -> np.ndarray:
    """Points [K, 2] -> points every ``spacing`` metres of arc length (both ends kept)."""
    seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    n = max(2, int(round(s[-1] / spacing)) + 1)
    q = np.linspace(0, s[-1], n)
    return np.stack([np.interp(q, s, points[:, 0]), np.interp(q, s, points[:, 1])], axis=1)


def _smooth(points: np.ndarray, window: int, passes: int = 3) -> np.ndarray:
    """Repeated moving averages with the end points pinned."""
    out = points.copy()
    kernel = np.ones(window) / window
    for _ in range(passes):
        pad = np.concatenate([np.repeat(out[:1], window, 0), out, np.repeat(out[-1:], window, 0)])
        sm = np.stack([np.convolve(pad[:, k], kernel, mode="same") for k in range(2)], axis=1)
        out = sm[window:-window]
        out[0], out[-1] = points[0], points[-1]
    return out


def plan_route(gmap: GridMap, spacing: float = 0.25) -> Route:
    """The expert's smoothed shortest route from the map's start to its goal."""
    clear, h = _clearance_grid(gmap)
    rows_fine = clear.shape[0]
    u = clear.shape[1] // gmap.shape[1]
    src = (gmap.start[0] * u + u // 2, gmap.start[1] * u + u // 2)
    dst = (gmap.goal[0] * u + u // 2, gmap.goal[1] * u + u // 2)
    cells = _shortest_path(clear, h, src, dst, gmap.source)
    xy = np.stack([(cells[:, 1] + 0.5) * h, (rows_fine - cells[:, 0] - 0.5) * h], axis=1)
    xy[0], xy[-1] = gmap.start_pose[:2], gmap.goal_xy  # exact ends, not sub-cell centres
    dense = _resample(xy, spacing / 2)

    def lookup(p: np.ndarray) -> np.ndarray:
        r = np.clip((rows_fine - p[:, 1] / h).astype(int), 0, rows_fine - 1)
        c = np.clip((p[:, 0] / h).astype(int), 0, clear.shape[1] - 1)
        return clear[r, c]

    for window_m in (2.0, 1.0, 0.5, 0.0):  # the widest smoothing that keeps clearance safe
        window = max(1, int(window_m / (spacing / 2)))
        cand = _smooth(dense, window) if window > 1 else dense
        if lookup(cand).min() >= _SAFE - 0.05:
            break
    way = _resample(cand, spacing)
    return Route(way.astype(np.float32), lookup(way).astype(np.float32), spacing)


@struct.dataclass
class ExpertParams:
    """Traced perturbation settings of the expert (zeros: the clean expert)."""

    speed: jnp.ndarray = 0.8  # m/s cruise speed
    lateral_offset: jnp.ndarray = 0.0  # m, largest lateral offset of the pursued point
    offset_rate: jnp.ndarray = 0.1  # per decision, chance to pick a new offset
    heading_noise: jnp.ndarray = 0.0  # rad/s, std of noise added to omega
    recovery_prob: jnp.ndarray = 0.0  # per decision, chance to start a turning kick
    kick_omega: jnp.ndarray = 0.8  # rad/s of a kick


def perturbed_params() -> ExpertParams:
    """The perturbation mix used for demonstrations (``orion collect``)."""
    return ExpertParams(0.8, 0.5, 0.1, 0.15, 0.03, 0.8)


@struct.dataclass
class ExpertState:
    """Follower progress and perturbation state of one episode."""

    index: jnp.ndarray  # int32, closest waypoint so far
    offset: jnp.ndarray  # m, current lateral offset
    offset_target: jnp.ndarray
    kick_left: jnp.ndarray  # int32, decisions left in a kick
    kick_omega: jnp.ndarray
    key: jnp.ndarray


def expert_init(key: jnp.ndarray) -> ExpertState:
    """A fresh follower state."""
    z = jnp.zeros((), jnp.float32)
    return ExpertState(jnp.zeros((), jnp.int32), z, z, jnp.zeros((), jnp.int32), z, key)


def _wrap(a: jnp.ndarray) -> jnp.ndarray:
    return (a + jnp.pi) % (2 * jnp.pi) - jnp.pi


def expert_action(
    path: RoutePath,
    pose: jnp.ndarray,
    clearance_now: jnp.ndarray,
    es: ExpertState,
    params: ExpertParams,
    cfg: ArenaConfig,
    stop_radius: float = 0.4,
) -> tuple[jnp.ndarray, ExpertState]:
    """One decision of the follower along ``path`` (:meth:`Route.arrays`; may be traced):
    pose [3] and the clearance at it -> ((v, omega) [2], the follower's next state)."""
    waypoints, clearance, n = path.waypoints, path.clearance, path.length
    window = jnp.minimum(es.index + jnp.arange(_WINDOW), n - 1)
    near = window[jnp.argmin(jnp.linalg.norm(waypoints[window] - pose[:2], axis=1))]
    ahead = jnp.clip(clearance[near], 0.6, 1.5) / path.spacing
    look = jnp.minimum(near + jnp.round(ahead).astype(jnp.int32), n - 1)
    tangent = waypoints[jnp.minimum(look + 1, n - 1)] - waypoints[jnp.maximum(look - 1, 0)]
    tangent = tangent / (jnp.linalg.norm(tangent) + 1e-6)
    bound = jnp.maximum(clearance[look] - CAPSULE_RADIUS - 0.25, 0.0)
    target = waypoints[look] + jnp.clip(es.offset, -bound, bound) * jnp.array(
        [-tangent[1], tangent[0]]
    )
    delta = target - pose[:2]
    err = _wrap(jnp.arctan2(delta[1], delta[0]) - pose[2])
    to_goal = jnp.linalg.norm(waypoints[n - 1] - pose[:2])

    key, k_off, k_new, k_noise, k_kick, k_sign, k_len = jax.random.split(es.key, 7)
    omega = 2.0 * err + params.heading_noise * jax.random.normal(k_noise)
    v = params.speed * jnp.clip(jnp.cos(err), 0, 1) ** 2 * (jnp.abs(err) < 1.0)
    v = v * jnp.clip(to_goal / 2.0, 0.4, 1.0)
    # recovery kicks: a short burst of turning, never pressed on near a wall
    kicking = (es.kick_left > 0) & (clearance_now > 0.35)
    omega = jnp.where(kicking, es.kick_omega, omega)
    v = jnp.where(kicking, 0.5 * params.speed, v)
    start = (~kicking) & (jax.random.uniform(k_kick) < params.recovery_prob)
    kick_left = jnp.where(kicking, es.kick_left - 1, 0)
    kick_left = jnp.where(start, jax.random.randint(k_len, (), 2, 5), kick_left)
    sign = jnp.where(jax.random.bernoulli(k_sign), 1.0, -1.0)
    kick_omega = jnp.where(start, sign * params.kick_omega, es.kick_omega)
    # a slowly wandering lateral offset
    new = jax.random.uniform(k_new) < params.offset_rate
    goal_off = jnp.where(new, jax.random.uniform(k_off, (), minval=-1, maxval=1), es.offset_target)
    goal_off = goal_off * jnp.where(new, params.lateral_offset, 1.0)
    offset = es.offset + 0.3 * (goal_off - es.offset)

    at_goal = to_goal < stop_radius
    action = jnp.where(at_goal, 0.0, jnp.stack([v, jnp.clip(omega, -cfg.max_omega, cfg.max_omega)]))
    es = ExpertState(
        near.astype(jnp.int32), offset, goal_off, kick_left.astype(jnp.int32), kick_omega, key
    )
    return action, es
