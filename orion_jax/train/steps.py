"""``train_step(state, batch, hyper) -> (state, metrics)`` for both stages and every method.

Stage 1 (paper Alg. 1) trains the goal encoder f(o_t, g) with an NC objective on the
features at the configured site (at the context site also the observation encoder and the
context transformer, and with ``model.nc_layernorm`` its LayerNorm); stage 2 trains the
whole NoMaD (or ViNT) policy with the diffusion (or regression) loss plus alpha x distance
loss, optionally with the ORION terms added (``nc-joint``).
"""

from __future__ import annotations

import functools
from collections.abc import Callable

import jax
import jax.numpy as jnp

from orion_jax import diffusion, objectives, policy
from orion_jax.config import RunConfig
from orion_jax.optim import ema_update, make_optimizer
from orion_jax.train.methods import Method
from orion_jax.train.state import Hyper, TrainState, program_config


def nc_site_features(params, cfg: RunConfig, batch, key, goal_mask=None):
    """Features h at the NC site (goal-encoder or context output) [B, D]; key None = eval mode."""
    k_goal, k_obs, k_ctx = jax.random.split(key, 3) if key is not None else (None, None, None)
    m = cfg.model
    goal_feat = policy.encode_goal(params, m, batch.obs[:, -1], batch.goal, key=k_goal)
    z = None
    if m.nc_site == "context":
        b, t = batch.obs.shape[:2]
        frames = batch.obs.reshape((b * t,) + batch.obs.shape[2:])
        obs_feat = policy.encode_obs(params, m, frames, key=k_obs).reshape(b, t, -1)
        if goal_mask is None:
            goal_mask = jnp.zeros((b,), bool)
        z = policy.aggregate_context(params, m, obs_feat, goal_feat, goal_mask, key=k_ctx)
    return policy.nc_features(params, m, goal_feat, z), goal_feat, z


def _stage1_loss(params, state: TrainState, batch, hyper: Hyper, key, cfg, method):
    feats, _, _ = nc_site_features(params, cfg, batch, key)
    labels = batch.label
    k = cfg.objective.num_bins
    if method.family == "onc":
        terms, stats = objectives.orion_loss(
            feats,
            labels,
            state.class_stats,
            hyper.onc_weights,
            num_bins=k,
            axis_ema=cfg.objective.axis_ema,
            ord_centre=cfg.objective.ord_centre,
        )
    else:
        # Statistics only (detached, unread by these losses): the same running class means
        # and EMA axis ORION keeps, so `violations` means the same for every method.
        stats = objectives.track_class_stats(
            state.class_stats, feats, labels, num_bins=k, axis_ema=cfg.objective.axis_ema
        )
        if method.family == "nc-etf":
            terms = objectives.nc_etf_loss(
                feats, labels, hyper.etf_weights, num_classes=stats.count.shape[0]
            )
        else:
            terms = objectives.ce_loss(params["ce_head"], feats, labels)
    diag = objectives.nc_diagnostics(jax.lax.stop_gradient(feats), labels, stats, k, with_nc1=False)
    return terms["total"], (terms, stats, diag)


def _denoise_fn(params, cfg: RunConfig) -> Callable:
    def fn(x, t, cond):
        return policy.predict_noise(params, cfg.model, x, t, cond)

    return fn


def _stage2_loss(params, state: TrainState, batch, hyper: Hyper, key, cfg, method):
    k_mask, k_enc, k_diff, k_nc = jax.random.split(key, 4)
    b = batch.goal.shape[0]
    if method.family == "vint":  # ViNT always sees its goal: no goal masking
        goal_mask = jnp.zeros((b,), bool)
    else:
        goal_mask = jax.random.bernoulli(k_mask, hyper.goal_mask_prob, (b,))
    z, goal_feat = policy.encode_context(
        params, cfg.model, batch.obs, batch.goal, goal_mask, key=k_enc
    )
    action_w = batch.action_mask.astype(jnp.float32)
    if method.family == "vint":
        pred = policy.predict_actions(params, cfg.model, z)
        per = jnp.mean((pred - batch.actions) ** 2, axis=(1, 2))
        action_loss = jnp.sum(per * action_w) / jnp.maximum(action_w.sum(), 1.0)
    else:
        sched = diffusion.make_schedule(cfg.diffusion.num_train_steps)
        action_loss = diffusion.diffusion_loss_terms(
            _denoise_fn(params, cfg), sched, batch.actions, z, k_diff, weight_mask=action_w
        )
    # The distance head only learns from goal-conditioned samples (mask applied before the mean).
    dist_w = 1.0 - goal_mask.astype(jnp.float32)
    dist_err = (policy.predict_distance(params, cfg.model, z) - batch.distance) ** 2
    dist_loss = jnp.sum(dist_err * dist_w) / jnp.maximum(dist_w.sum(), 1.0)
    alpha = hyper.distance_alpha
    total = alpha * dist_loss + (1.0 - alpha) * action_loss
    terms = {"action": action_loss, "distance": dist_loss}
    feats = policy.nc_features(params, cfg.model, goal_feat, z)
    k = cfg.objective.num_bins
    # A negative's goal is a frame of another trajectory: its class K says "no direction", not
    # "out of view" (paper Sec. 3.2), so negatives stay out of the NC terms and statistics (as
    # REPO's label -1 keeps them out). At the context site a goal-masked sample's feature holds
    # no goal, so its direction label says nothing about it either; the goal-encoder site
    # always sees the goal.
    nc_mask = ~batch.negative
    if cfg.model.nc_site == "context":
        nc_mask = nc_mask & ~goal_mask
    if method.family == "nc-joint":
        onc, stats = objectives.orion_loss(
            feats,
            batch.label,
            state.class_stats,
            hyper.onc_weights,
            num_bins=k,
            axis_ema=cfg.objective.axis_ema,
            mask=nc_mask,
            ord_centre=cfg.objective.ord_centre,
        )
        total = total + onc["total"]
        terms.update({f"onc_{n}": v for n, v in onc.items() if n != "total"})
    else:
        # Statistics only (detached, unread by the loss): the NC diagnostics of every
        # stage-2 method then come from the same running means and EMA axis.
        stats = objectives.track_class_stats(
            state.class_stats,
            jax.lax.stop_gradient(feats),
            batch.label,
            num_bins=k,
            axis_ema=cfg.objective.axis_ema,
            mask=nc_mask,
        )
    diag = objectives.nc_diagnostics(
        jax.lax.stop_gradient(feats), batch.label, stats, k, with_nc1=False, mask=nc_mask
    )
    terms["total"] = total
    return total, (terms, stats, diag)


def jitted_train_step(cfg: RunConfig, method: Method) -> Callable:
    """``jax.jit(make_train_step(...), donate_argnums=0)`` for the run's program config
    (``state.program_config``), one per process: later runs that differ only in traced or
    bookkeeping values (learning rate, length, output folder) skip tracing it again."""
    return _jitted_step(program_config(cfg), method)


@functools.lru_cache(maxsize=16)
def _jitted_step(cfg: RunConfig, method: Method) -> Callable:
    return jax.jit(make_train_step(cfg, method), donate_argnums=0)


def make_train_step(cfg: RunConfig, method: Method) -> Callable:
    """``step(state, batch, hyper) -> (state, metrics)``: pure; jit / vmap it at the call site."""
    _, opt_update = make_optimizer(cfg.optim, cfg.train.steps)
    loss_fn = _stage1_loss if method.stage == 1 else _stage2_loss

    def step(state: TrainState, batch, hyper: Hyper):
        key, k_loss = jax.random.split(state.key)
        grad_fn = jax.value_and_grad(loss_fn, has_aux=True)
        (_, (terms, stats, diag)), grads = grad_fn(
            state.params, state, batch, hyper, k_loss, cfg, method
        )
        params, opt_state, info = opt_update(
            grads,
            state.opt_state,
            state.params,
            hyper.lr_scale,
            hyper.base_lr,
            hyper.total_steps,
            hyper.warmup_steps,
        )
        ema = ema_update(
            state.ema_params,
            params,
            state.step,
            power=cfg.optim.ema_power,
            max_decay=cfg.optim.ema_max_decay,
        )
        new_state = TrainState(params, ema, opt_state, stats, state.step + 1, key)
        metrics = {**{f"loss/{k}": v for k, v in terms.items()}, **diag, **info}
        return new_state, metrics

    return step
