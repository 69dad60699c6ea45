"""DDPM for action trajectories: schedule, forward noising, reverse step, jitted sampler.

NoMaD's decoder (REFERENCE sec. 1-3): 10 training steps with the ``squaredcos_cap_v2``
schedule, epsilon prediction, x0 clipping, fixed-small variance, and as many inference steps
as training steps. Trajectories live in a normalised delta space: robot-frame waypoints are
divided by the waypoint spacing, turned into per-step deltas and min-max scaled to [-1, 1]
(the helpers at the bottom of this module).

Everything here is a pure function over arrays; the noise predictor is passed in as
``denoise_fn(x [N, H, A], t [N] int32, cond [N, ...]) -> eps [N, H, A]`` so this module knows
nothing of networks.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from orion_jax.arrays import array_module

DenoiseFn = Callable[[jax.Array, jax.Array, Any], jax.Array]

_MAX_BETA = 0.999  # squaredcos_cap_v2 caps every beta here (the last one hits it)
_MIN_VARIANCE = 1e-20  # fixed_small variance floor


class DDPMSchedule(NamedTuple):
    """Per-step DDPM coefficients, each float32 [T]; a pytree, so it can be a traced argument."""

    betas: jax.Array
    alphas: jax.Array
    alphas_cumprod: jax.Array

    @property
    def num_steps(self) -> int:
        """T, the number of diffusion steps (static: read from the shape)."""
        return self.betas.shape[0]


def make_schedule(num_train_steps: int = 10) -> DDPMSchedule:
    """The squaredcos_cap_v2 schedule of T = ``num_train_steps`` steps (REFERENCE sec. 3)."""
    if num_train_steps < 1:
        raise ValueError(f"diffusion.num_train_steps must be >= 1, got {num_train_steps}")

    def alpha_bar(s: float) -> float:
        return math.cos((s + 0.008) / 1.008 * math.pi / 2) ** 2

    steps = num_train_steps
    # Like the reference: betas from Python floats, then everything downstream in float32.
    betas = np.array(
        [
            min(1.0 - alpha_bar((i + 1) / steps) / alpha_bar(i / steps), _MAX_BETA)
            for i in range(steps)
        ],
        dtype=np.float32,
    )
    alphas = np.float32(1.0) - betas
    alphas_cumprod = np.cumprod(alphas, dtype=np.float32)
    return DDPMSchedule(jnp.asarray(betas), jnp.asarray(alphas), jnp.asarray(alphas_cumprod))


def _per_sample(coef: jax.Array, like: jax.Array) -> jax.Array:
    """Append singleton axes so a per-sample coefficient [*t.shape] broadcasts over ``like``."""
    return coef.reshape(coef.shape + (1,) * (like.ndim - coef.ndim))


def add_noise(sched: DDPMSchedule, x0: jax.Array, noise: jax.Array, t: jax.Array) -> jax.Array:
    """Forward process: x_t = sqrt(abar_t) x0 + sqrt(1 - abar_t) eps; t [...] leads x0's dims."""
    abar = _per_sample(sched.alphas_cumprod[jnp.asarray(t)], x0)
    return jnp.sqrt(abar) * x0 + jnp.sqrt(1.0 - abar) * noise


def ddpm_posterior(
    sched: DDPMSchedule,
    eps_hat: jax.Array,
    t: jax.Array,
    x_t: jax.Array,
    *,
    clip_sample: bool = True,
) -> tuple[jax.Array, jax.Array]:
    """Mean and std of p(x_{t-1} | x_t) (std is 0 at t = 0); t scalar or [...] leading x_t."""
    t = jnp.asarray(t)
    abar_t = _per_sample(sched.alphas_cumprod[t], x_t)
    # abar_prev = 1 after the last step; clamp the index so t = 0 stays in range when traced.
    abar_prev = jnp.where(
        _per_sample(t, x_t) > 0,
        _per_sample(sched.alphas_cumprod[jnp.maximum(t - 1, 0)], x_t),
        1.0,
    )
    alpha_t = abar_t / abar_prev
    beta_t = 1.0 - alpha_t
    x0_hat = (x_t - jnp.sqrt(1.0 - abar_t) * eps_hat) / jnp.sqrt(abar_t)
    if clip_sample:
        x0_hat = jnp.clip(x0_hat, -1.0, 1.0)
    mean = (jnp.sqrt(abar_prev) * beta_t / (1.0 - abar_t)) * x0_hat + (
        jnp.sqrt(alpha_t) * (1.0 - abar_prev) / (1.0 - abar_t)
    ) * x_t
    var = jnp.maximum((1.0 - abar_prev) / (1.0 - abar_t) * beta_t, _MIN_VARIANCE)
    std = jnp.where(_per_sample(t, x_t) > 0, jnp.sqrt(var), 0.0)
    return mean, jnp.broadcast_to(std, mean.shape)


def ddpm_step(
    sched: DDPMSchedule,
    eps_hat: jax.Array,
    t: jax.Array,
    x_t: jax.Array,
    key: jax.Array,
    *,
    clip_sample: bool = True,
) -> jax.Array:
    """One reverse step x_t -> x_{t-1} = mean + std * normal(key, x_t.shape); no noise at t = 0."""
    mean, std = ddpm_posterior(sched, eps_hat, t, x_t, clip_sample=clip_sample)
    z = jax.random.normal(key, x_t.shape, dtype=mean.dtype)
    return mean + std * z


def sample(
    denoise_fn: DenoiseFn,
    sched: DDPMSchedule,
    cond: Any,
    key: jax.Array,
    *,
    num_samples: int = 8,
    horizon: int = 8,
    action_dim: int = 2,
    clip_sample: bool = True,
    unroll: int = 1,
) -> jax.Array:
    """Draw trajectories: cond pytree of [B, ...] -> normalised deltas [B, num_samples, H, A].

    One ``lax.scan`` over t = T-1, ..., 0 with every (observation, sample) pair in one batch of
    N = B * num_samples (sample index fastest), ``unroll`` steps per loop iteration (the
    samples do not depend on it). Deterministic per ``key``. To jit it, close over
    the network so ``denoise_fn`` is static and keep the parameters traced, e.g.::

        @jax.jit
        def act(params, cond, key):
            fn = lambda x, t, c: net.apply(params, x, t, c)
            return sample(fn, sched, cond, key, num_samples=8)

    or ``jax.jit(functools.partial(sample, fn), static_argnames=("num_samples", ...))``.
    """
    leaves = jax.tree_util.tree_leaves(cond)
    if not leaves:
        raise ValueError("diffusion.sample: cond has no arrays, cannot infer the batch size")
    batch = leaves[0].shape[0]
    n = batch * num_samples
    cond_rep = jax.tree_util.tree_map(lambda c: jnp.repeat(c, num_samples, axis=0), cond)
    key_init, key_steps = jax.random.split(key)
    x_init = jax.random.normal(key_init, (n, horizon, action_dim), dtype=jnp.float32)
    steps = sched.num_steps
    timesteps = jnp.arange(steps - 1, -1, -1, dtype=jnp.int32)

    def _denoise_step(x, step_in):
        t, step_key = step_in
        eps_hat = denoise_fn(x, jnp.full((n,), t, dtype=jnp.int32), cond_rep)
        x_prev = ddpm_step(sched, eps_hat.astype(x.dtype), t, x, step_key, clip_sample=clip_sample)
        return x_prev, None

    if unroll < 1:
        raise ValueError(f"diffusion.sampler_unroll must be >= 1, got {unroll}")
    xs = (timesteps, jax.random.split(key_steps, steps))
    x0, _ = jax.lax.scan(_denoise_step, x_init, xs, unroll=min(unroll, steps))
    return x0.reshape(batch, num_samples, horizon, action_dim)


def diffusion_loss_terms(
    denoise_fn: DenoiseFn,
    sched: DDPMSchedule,
    x0: jax.Array,
    cond: Any,
    key: jax.Array,
    weight_mask: jax.Array | None = None,
) -> jax.Array:
    """Noise-prediction MSE for x0 [N, H, A]: t ~ U{0..T-1}, masked mean over valid samples.

    ``weight_mask`` [N] (1 = the sample's action label is valid) weights each sample's mean
    squared error and the sum is divided by the mask sum, so invalid samples neither count nor
    dilute the loss (the reference applied its mask after the mean, which does nothing).
    Returns 0 when the mask is all zero.
    """
    key_t, key_noise = jax.random.split(key)
    n = x0.shape[0]
    t = jax.random.randint(key_t, (n,), 0, sched.num_steps, dtype=jnp.int32)
    noise = jax.random.normal(key_noise, x0.shape, dtype=jnp.float32)
    x_t = add_noise(sched, x0.astype(jnp.float32), noise, t)
    eps_hat = denoise_fn(x_t, t, cond).astype(jnp.float32)
    per_sample = jnp.mean(jnp.square(eps_hat - noise).reshape(n, -1), axis=-1)
    if weight_mask is None:
        return jnp.mean(per_sample)
    mask = jnp.asarray(weight_mask, jnp.float32).reshape(n)
    total = jnp.sum(mask)
    safe_total = jnp.where(total > 0, total, 1.0)
    return jnp.where(total > 0, jnp.sum(per_sample * mask) / safe_total, 0.0)


# --- action representation (REFERENCE sec. 1, last item) ------------------------------------


class ActionStats(NamedTuple):
    """Per-axis min / max [2] of the deltas, mapped to -1 / +1 by the normalisation."""

    min: Any
    max: Any

    @classmethod
    def default(cls) -> ActionStats:
        """NoMaD's stats: min [-2.5, -4], max [5, 4] (in waypoint-spacing units)."""
        return cls(np.array([-2.5, -4.0], np.float32), np.array([5.0, 4.0], np.float32))


def action_stats_from_config(cfg: Any) -> ActionStats:
    """ActionStats from a config with ``action_min`` / ``action_max`` (a DiffusionConfig)."""
    lo = np.asarray(cfg.action_min, np.float32)
    hi = np.asarray(cfg.action_max, np.float32)
    if lo.shape != hi.shape or np.any(hi <= lo):
        raise ValueError(
            f"diffusion.action_min {cfg.action_min} / action_max {cfg.action_max}: "
            "need equal lengths and max > min on every axis"
        )
    return ActionStats(lo, hi)


def waypoints_to_deltas(waypoints: jax.Array) -> jax.Array:
    """[..., H, 2] waypoints -> [..., H, 2] per-step deltas (the first one from the origin)."""
    xp = array_module(waypoints)
    origin = xp.zeros_like(waypoints[..., :1, :])
    return xp.diff(waypoints, axis=-2, prepend=origin)


def deltas_to_waypoints(deltas: jax.Array) -> jax.Array:
    """[..., H, 2] deltas -> [..., H, 2] waypoints (cumulative sum from the origin)."""
    return jnp.cumsum(deltas, axis=-2)


def normalize_deltas(deltas: jax.Array, stats: ActionStats) -> jax.Array:
    """Min-max map deltas [..., 2] to [-1, 1]: 2 (d - min) / (max - min) - 1."""
    xp = array_module(deltas, stats.min, stats.max)
    lo, hi = xp.asarray(stats.min), xp.asarray(stats.max)
    return 2.0 * (deltas - lo) / (hi - lo) - 1.0


def unnormalize_deltas(ndeltas: jax.Array, stats: ActionStats) -> jax.Array:
    """Inverse of :func:`normalize_deltas`: [-1, 1] -> deltas."""
    lo, hi = jnp.asarray(stats.min), jnp.asarray(stats.max)
    return (ndeltas + 1.0) * 0.5 * (hi - lo) + lo


def normalize_actions(waypoints: jax.Array, stats: ActionStats) -> jax.Array:
    """Scaled robot-frame waypoints [..., H, 2] -> the diffusion target [..., H, 2] in [-1, 1]."""
    return normalize_deltas(waypoints_to_deltas(waypoints), stats)


def unnormalize_actions(nactions: jax.Array, stats: ActionStats) -> jax.Array:
    """Sampled normalised deltas [..., H, 2] -> scaled robot-frame waypoints [..., H, 2]."""
    return deltas_to_waypoints(unnormalize_deltas(nactions, stats))


def to_local_frame(positions: jax.Array, origin_xy: jax.Array, yaw: jax.Array) -> jax.Array:
    """World xy [..., N, 2] -> frame of a robot at origin_xy [..., 2], yaw [...] (x fwd, y left)."""
    d = positions - jnp.asarray(origin_xy)[..., None, :]
    c = jnp.cos(jnp.asarray(yaw))[..., None]
    s = jnp.sin(jnp.asarray(yaw))[..., None]
    # R(yaw)^T (p - o): rotate the world offset back by the robot's heading.
    return jnp.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]], axis=-1)


def scale_waypoints(
    waypoints: jax.Array, metric_waypoint_spacing: float, waypoint_spacing: float = 1.0
) -> jax.Array:
    """Metres -> spacing units: divide by ``metric_waypoint_spacing * waypoint_spacing``.

    Applied to robot-frame waypoints before :func:`normalize_actions` (the action stats are in
    these units); :func:`unscale_waypoints` turns decoded waypoints back into metres.
    """
    return waypoints / (metric_waypoint_spacing * waypoint_spacing)


def unscale_waypoints(
    waypoints: jax.Array, metric_waypoint_spacing: float, waypoint_spacing: float = 1.0
) -> jax.Array:
    """Spacing units -> metres: the inverse of :func:`scale_waypoints`."""
    return waypoints * (metric_waypoint_spacing * waypoint_spacing)
