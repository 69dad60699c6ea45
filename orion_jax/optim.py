"""The optimiser as pure functions over pytrees: AdamW, warm-up + cosine, clipping, EMA weights.

No optax: each piece is a few lines of ``tree_map`` so that the learning rate and weight decay
can be traced scalars (a sweep vmaps ``adamw_update`` over a stack of them) and the state is a
plain pytree that checkpoints as arrays. Semantics follow PyTorch's ``AdamW`` (NoMaD's
optimiser, REFERENCE sec. 2): decoupled decay ``p -= lr * wd * p`` and bias-corrected moments
with ``eps`` added after the square root.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from orion_jax.choices import check_choice
from orion_jax.optim_config import SCHEDULES

Params = Any


class AdamWState(NamedTuple):
    """Optimiser state: ``step`` (int32 scalar, updates applied so far) and the two moments."""

    step: jax.Array
    mu: Params
    nu: Params


def _f32(tree: Params) -> Params:
    return jax.tree_util.tree_map(lambda x: jnp.asarray(x, jnp.float32), tree)


def adamw_init(params: Params) -> AdamWState:
    """Zero moments (float32, shaped like ``params``) and step 0."""
    zeros = jax.tree_util.tree_map(lambda p: jnp.zeros(jnp.shape(p), jnp.float32), params)
    return AdamWState(jnp.zeros((), jnp.int32), zeros, zeros)


def adamw_update(
    grads: Params,
    state: AdamWState,
    params: Params,
    *,
    lr: jax.Array | float,
    weight_decay: jax.Array | float = 1e-2,
    b1: float = 0.9,
    b2: float = 0.999,
    eps: float = 1e-8,
) -> tuple[Params, AdamWState]:
    """One AdamW step -> (new_params, new_state); grads may be bf16, the math is float32.

    With t = step + 1: m = b1 m + (1-b1) g, v = b2 v + (1-b2) g^2,
    p <- p (1 - lr wd) - lr / (1 - b1^t) * m / (sqrt(v) / sqrt(1 - b2^t) + eps).
    """
    lr = jnp.asarray(lr, jnp.float32)
    weight_decay = jnp.asarray(weight_decay, jnp.float32)
    step = state.step + 1
    t = step.astype(jnp.float32)
    grads = _f32(grads)
    mu = jax.tree_util.tree_map(lambda m, g: b1 * m + (1.0 - b1) * g, state.mu, grads)
    nu = jax.tree_util.tree_map(lambda v, g: b2 * v + (1.0 - b2) * g * g, state.nu, grads)
    step_size = lr / (1.0 - b1**t)
    sqrt_bc2 = jnp.sqrt(1.0 - b2**t)

    def _apply(p, m, v):
        p32 = jnp.asarray(p, jnp.float32)
        decayed = p32 * (1.0 - lr * weight_decay)
        new = decayed - step_size * m / (jnp.sqrt(v) / sqrt_bc2 + eps)
        return new.astype(jnp.result_type(p, jnp.float32))

    new_params = jax.tree_util.tree_map(_apply, params, mu, nu)
    return new_params, AdamWState(step, mu, nu)


def lr_at(
    step: jax.Array | int,
    *,
    base_lr: jax.Array | float,
    warmup_steps: jax.Array | int,
    total_steps: jax.Array | int,
    schedule: str = "cosine",
    final_lr_frac: float = 0.0,
) -> jax.Array:
    """Learning rate of update number ``step`` (0-based): linear warm-up, then cosine or constant.

    Warm-up: base_lr * step / warmup_steps for step < warmup_steps. Cosine: from base_lr at
    step = warmup_steps down to final_lr_frac * base_lr at step = total_steps (held after).
    """
    check_choice("optim.schedule", schedule, SCHEDULES)
    step = jnp.asarray(step, jnp.float32)
    base_lr = jnp.asarray(base_lr, jnp.float32)
    # jnp (not Python) arithmetic, so warm-up and length may be traced: one compiled step
    # then serves runs of any length and learning rate.
    warm = step / jnp.maximum(warmup_steps, 1)
    if schedule == "constant":
        shape = jnp.ones_like(step)
    else:
        span = jnp.maximum(jnp.asarray(total_steps, jnp.float32) - warmup_steps, 1.0)
        progress = jnp.clip((step - warmup_steps) / span, 0.0, 1.0)
        cosine = 0.5 * (1.0 + jnp.cos(jnp.pi * progress))
        shape = final_lr_frac + (1.0 - final_lr_frac) * cosine
    return base_lr * jnp.where(step < warmup_steps, warm, shape)


def global_norm(tree: Params) -> jax.Array:
    """sqrt of the sum of squares of every leaf (float32 scalar)."""
    leaves = jax.tree_util.tree_leaves(tree)
    return jnp.sqrt(sum(jnp.sum(jnp.square(jnp.asarray(x, jnp.float32))) for x in leaves))


def clip_by_global_norm(grads: Params, max_norm: jax.Array | float) -> tuple[Params, jax.Array]:
    """Scale ``grads`` so their global norm is at most ``max_norm`` -> (clipped, norm before)."""
    norm = global_norm(grads)
    scale = jnp.where(norm > max_norm, max_norm / jnp.where(norm > 0, norm, 1.0), 1.0)
    clipped = jax.tree_util.tree_map(lambda g: (g * scale).astype(jnp.asarray(g).dtype), grads)
    return clipped, norm


def ema_decay(step: jax.Array | int, power: float = 0.75, max_decay: float = 0.9999) -> jax.Array:
    """EMA decay min(1 - (1 + step)^-power, max_decay), at least 0.

    ``step`` counts the EMA updates applied before this one, as the reference's EMAModel
    counts them (its k-th update uses step k - 1): the first update (step 0) has decay 0 and
    copies the weights, the second 1 - 2^-0.75 = 0.405.
    """
    step = jnp.asarray(step, jnp.float32)
    decay = 1.0 - (1.0 + step) ** (-power)
    return jnp.clip(decay, 0.0, max_decay)


def ema_update(
    ema_params: Params,
    params: Params,
    step: jax.Array | int,
    *,
    power: float = 0.75,
    max_decay: float = 0.9999,
) -> Params:
    """ema <- d ema + (1 - d) params with d = ema_decay(step) (step as in :func:`ema_decay`)."""
    d = ema_decay(step, power, max_decay)
    return jax.tree_util.tree_map(
        lambda e, p: (d * e + (1.0 - d) * jnp.asarray(p, jnp.float32)).astype(jnp.asarray(e).dtype),
        ema_params,
        params,
    )


def make_optimizer(
    cfg: Any, total_steps: int
) -> tuple[Callable[[Params], AdamWState], Callable[..., tuple[Params, AdamWState, dict]]]:
    """(init_fn, update_fn) for an OptimConfig: clip, schedule, AdamW in one call.

    ``update_fn(grads, opt_state, params, lr_scale=1.0, base_lr=None, total_steps=None,
    warmup_steps=None) -> (params, opt_state, info)`` with info = {"lr", "grad_norm"};
    ``lr_scale``, and ``base_lr`` / ``total_steps`` / ``warmup_steps`` when given (else
    ``cfg.lr`` / ``total_steps`` / ``cfg.warmup_steps``), may be traced. Clipping is off when
    ``cfg.clip_norm`` is 0.
    """
    if total_steps < 1:
        raise ValueError(f"make_optimizer: total_steps must be >= 1, got {total_steps}")
    # fail at construction, not at the first traced step
    check_choice("optim.schedule", cfg.schedule, SCHEDULES)

    def update_fn(
        grads,
        opt_state,
        params,
        lr_scale=1.0,
        base_lr=None,
        total_steps=total_steps,
        warmup_steps=None,
    ):
        grads = _f32(grads)
        if cfg.clip_norm > 0:
            grads, norm = clip_by_global_norm(grads, cfg.clip_norm)
        else:
            norm = global_norm(grads)
        lr = lr_at(
            opt_state.step,
            base_lr=(cfg.lr if base_lr is None else base_lr) * jnp.asarray(lr_scale, jnp.float32),
            warmup_steps=cfg.warmup_steps if warmup_steps is None else warmup_steps,
            total_steps=total_steps,
            schedule=cfg.schedule,
            final_lr_frac=cfg.final_lr_frac,
        )
        params, opt_state = adamw_update(
            grads,
            opt_state,
            params,
            lr=lr,
            weight_decay=cfg.weight_decay,
            b1=cfg.b1,
            b2=cfg.b2,
            eps=cfg.eps,
        )
        return params, opt_state, {"lr": lr, "grad_norm": norm}

    return adamw_init, update_fn
