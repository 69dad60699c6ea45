"""The one training-state pytree and the traced hyperparameters a sweep varies."""

from __future__ import annotations

import dataclasses
import functools
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from orion_jax import objectives, policy
from orion_jax.config import RunConfig
from orion_jax.optim import make_optimizer
from orion_jax.optim_config import OptimConfig
from orion_jax.train.config import TrainConfig
from orion_jax.train.methods import Method


class Hyper(NamedTuple):
    """Scalars that vary across the variants of a sweep: traced, so variants vmap."""

    onc_weights: jax.Array  # [3] lambda_cdnv, lambda_ord, lambda_orth
    etf_weights: jax.Array  # [3] cdnv, std_norm, std_angle
    lr_scale: jax.Array  # [] multiplies the configured learning rate
    distance_alpha: jax.Array  # [] stage-2 weight of the distance loss
    goal_mask_prob: jax.Array  # [] stage-2 probability of hiding the goal
    base_lr: jax.Array  # [] the stage's rate (traced, so a run's length and rate do not recompile)
    total_steps: jax.Array  # [] train.steps, the length of the cosine schedule
    warmup_steps: jax.Array  # [] linear warm-up length (0 = none)


class TrainState(NamedTuple):
    """Everything that changes during training; checkpoints store exactly this."""

    params: Any
    ema_params: Any
    opt_state: Any
    class_stats: objectives.ClassStats  # running class statistics at the NC site (every method)
    step: jax.Array  # [] int32
    key: jax.Array  # PRNG key (raw uint32 pair)


def hyper_for(cfg: RunConfig, method: Method, **changes: float) -> Hyper:
    """The Hyper of one variant: the method's loss weights and the config's scalars."""
    o = cfg.objective
    onc = method.onc_weights
    if method.name == "orion" or method.family == "nc-joint":
        onc = (o.lambda_cdnv, o.lambda_ord, o.lambda_orth)
    values = dict(
        onc_weights=changes.pop("onc_weights", onc),
        etf_weights=changes.pop("etf_weights", (o.etf_cdnv, o.etf_std_norm, o.etf_std_angle)),
        lr_scale=changes.pop("lr_scale", 1.0),
        distance_alpha=changes.pop("distance_alpha", cfg.train.distance_alpha),
        goal_mask_prob=changes.pop("goal_mask_prob", cfg.train.goal_mask_prob),
        base_lr=changes.pop("base_lr", stage_lr(cfg, method)),
        total_steps=changes.pop("total_steps", cfg.train.steps),
        warmup_steps=changes.pop("warmup_steps", stage_warmup_steps(cfg, method)),
    )
    if changes:
        raise ValueError(f"unknown hyperparameters {sorted(changes)}")
    return Hyper(**{k: jnp.asarray(v, jnp.float32) for k, v in values.items()})


def stage_lr(cfg: RunConfig, method: Method) -> float:
    """The base learning rate of the method's stage: ``optim.pretrain_lr`` for stage 1 when set
    (the paper: 1e-5 for pretraining, 1e-4 end to end), else ``optim.lr``."""
    o = cfg.optim
    return o.pretrain_lr if method.stage == 1 and o.pretrain_lr > 0 else o.lr


def stage_warmup_steps(cfg: RunConfig, method: Method) -> int:
    """Warm-up updates of the method's stage (``optim.warmup_steps``; stage 1 none when
    ``optim.pretrain_warmup`` is off). Epoch-based warm-up is resolved into
    ``optim.warmup_steps`` by ``train.sources.resolve_epochs`` before this is read."""
    if method.stage == 1 and not cfg.optim.pretrain_warmup:
        return 0
    return cfg.optim.warmup_steps


def trainable_modules(cfg: RunConfig, method: Method) -> tuple[str, ...]:
    """Top-level policy modules a method trains (stage 1 trains the encoder only)."""
    if method.stage == 2:
        return ()  # everything
    keys = ["goal_encoder"]
    if cfg.model.nc_site == "context":
        keys += ["obs_encoder", "context"]
    if cfg.model.nc_layernorm:
        keys.append("nc_norm")
    return tuple(keys)


def init_state(cfg: RunConfig, method: Method, key: jax.Array) -> TrainState:
    """A fresh TrainState for one variant (pure: vmap it over keys for seed sweeps).

    One jitted program: run op by op, the few hundred parameter draws and optimizer zeros
    each compiled a small program of their own (12 s on a 2-core CPU, every process).
    """
    return _init_program(program_config(cfg), method)(key)


def program_config(cfg: RunConfig) -> RunConfig:
    """``cfg`` as the compiled train step and init see it: the run's bookkeeping (output
    folder, length, logging, seed, stage-1 checkpoint) and the values :func:`hyper_for`
    passes traced (learning rates, warm-up, distance weight, goal masking) at their
    defaults, so runs that differ only there share one traced program in a process.

    The step and init are built from this config, not the run's, so a field read by
    mistake gets the default rather than a stale program's value.
    """
    train = TrainConfig(
        method=cfg.train.method, batch_size=cfg.train.batch_size, sweep_mode=cfg.train.sweep_mode
    )
    d = OptimConfig()
    optim = dataclasses.replace(
        cfg.optim,
        lr=d.lr,
        pretrain_lr=d.pretrain_lr,
        warmup_steps=d.warmup_steps,
        warmup_epochs=d.warmup_epochs,
        pretrain_warmup=d.pretrain_warmup,
    )
    return dataclasses.replace(cfg, train=train, optim=optim, evaluate=type(cfg.evaluate)())


@functools.lru_cache(maxsize=16)
def _init_program(cfg: RunConfig, method: Method):
    return jax.jit(functools.partial(_init_state, cfg, method))


def _init_state(cfg: RunConfig, method: Method, key: jax.Array) -> TrainState:
    k_model, k_head, k_state = jax.random.split(key, 3)
    full = policy.init_policy(k_model, cfg.model)
    keep = trainable_modules(cfg, method)
    params = {k: v for k, v in full.items() if k in keep} if keep else full
    if method.family == "ce":
        params = dict(
            params,
            ce_head=objectives.init_ce_head(
                k_head, cfg.model.encoding_size, objectives.ce_num_classes(cfg.objective)
            ),
        )
    opt_init, _ = make_optimizer(cfg.optim, cfg.train.steps)
    stats = objectives.init_class_stats(
        objectives.num_classes(cfg.objective), cfg.model.encoding_size
    )
    state = TrainState(
        params=params,
        ema_params=params,
        opt_state=opt_init(params),
        class_stats=stats,
        step=jnp.zeros((), jnp.int32),
        key=k_state,
    )
    # Every leaf its own buffer: the jitted step donates the state, and shared leaves
    # (EMA = params at step 0, equal optimizer zeros) cannot be donated twice. (A jitted
    # program's outputs are separate buffers; the copies keep that explicit.)
    return jax.tree.map(jnp.copy, state)
