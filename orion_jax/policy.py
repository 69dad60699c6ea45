"""NoMaD / ViNT policies as pure functions over one parameter pytree (REFERENCE sec. 1).

``params`` is a plain dict: ``obs_encoder``, ``goal_encoder``, ``context``, ``dist_head``, then
``noise_pred`` (NoMaD) or ``action_head`` (ViNT), and ``nc_norm`` when ``cfg.nc_layernorm``.
Every function is jittable with ``cfg`` static. Passing ``key`` switches a function to training
mode (dropout and drop-connect on); without it the function is deterministic. With
``cfg.compute_dtype == "bfloat16"`` the layers compute in bf16 on float32 parameters
(convolutions, matmuls, activations and the normalisations' outputs; GroupNorm and LayerNorm
reduce in float32), except the attention softmax, the distance and ViNT heads' last layers and
the NC-site LayerNorm, which compute in float32; every output is returned in float32.
"""

from __future__ import annotations

import functools
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from orion_jax.choices import choice_problems
from orion_jax.nn import (
    B0_STAGES,
    ActionHead,
    ConditionalUnet1D,
    ContextTransformer,
    DistanceHead,
    ImageEncoder,
    ModelConfig,
)
from orion_jax.nn.config import COMPUTE_DTYPES

_DTYPES = dict(zip(COMPUTE_DTYPES, (jnp.float32, jnp.bfloat16), strict=True))
ACTION_DIM = 2  # (x, y) waypoint deltas


def check_config(cfg: ModelConfig) -> None:
    """Raise ValueError naming the ``model.*`` field when ``cfg`` cannot build a policy."""
    problems = choice_problems(cfg, "model")
    if not 1 <= cfg.trunk_stages <= len(B0_STAGES):
        problems.append(f"model.trunk_stages={cfg.trunk_stages} (choose 1..{len(B0_STAGES)})")
    if cfg.encoding_size % cfg.num_heads:
        problems.append(
            f"model.encoding_size={cfg.encoding_size} is not divisible by "
            f"model.num_heads={cfg.num_heads}"
        )
    if cfg.horizon % 2 ** (len(cfg.unet_down_dims) - 1):
        problems.append(
            f"model.horizon={cfg.horizon} must be divisible by 2**(len(model.unet_down_dims) - 1)"
        )
    if cfg.step_embed_dim < 4 or cfg.step_embed_dim % 2:
        problems.append(f"model.step_embed_dim={cfg.step_embed_dim} must be even and >= 4")
    if problems:
        raise ValueError("invalid model config: " + "; ".join(problems))


def _modules(cfg: ModelConfig) -> dict[str, nn.Module]:
    """The Flax modules of the policy named by ``cfg``, keyed like the parameter dict."""
    check_config(cfg)
    dtype = _DTYPES[cfg.compute_dtype]
    encoder = functools.partial(
        ImageEncoder,
        encoding_size=cfg.encoding_size,
        width_mult=cfg.width_mult,
        depth_mult=cfg.depth_mult,
        drop_connect=cfg.drop_connect,
        dropout=cfg.encoder_dropout,
        norm_eps=cfg.encoder_norm_eps,
        dtype=dtype,
        depthwise_grad=cfg.depthwise_grad,
        depthwise_forward=cfg.depthwise_forward,
        stages=cfg.trunk_stages,
        remat=cfg.remat,
        trunk_norm=cfg.trunk_norm,
    )
    mods = {
        "obs_encoder": encoder(),
        "goal_encoder": encoder(),
        "context": ContextTransformer(
            cfg.num_layers, cfg.num_heads, cfg.ff_dim, cfg.dropout, dtype=dtype
        ),
        "dist_head": DistanceHead(dtype=dtype),
    }
    if cfg.policy == "nomad":
        mods["noise_pred"] = ConditionalUnet1D(
            ACTION_DIM,
            tuple(cfg.unet_down_dims),
            cfg.unet_kernel,
            cfg.unet_groups,
            cfg.step_embed_dim,
            dtype=dtype,
        )
    else:
        mods["action_head"] = ActionHead(cfg.horizon, ACTION_DIM, dtype=dtype)
    if cfg.nc_layernorm:
        mods["nc_norm"] = nn.LayerNorm(epsilon=1e-5, dtype=jnp.float32)  # NC features in f32
    return mods


def _apply(module: nn.Module, p, *args, key: jax.Array | None = None) -> jax.Array:
    """Run a stochastic module: deterministic without ``key``, training with it; float32 out."""
    if key is None:
        out = module.apply({"params": p}, *args, deterministic=True)
    else:
        out = module.apply({"params": p}, *args, deterministic=False, rngs={"dropout": key})
    return out.astype(jnp.float32)


def _run(module: nn.Module, p, *args) -> jax.Array:
    """Run a module that has no stochastic layers; float32 out."""
    return module.apply({"params": p}, *args).astype(jnp.float32)


def init_policy(key: jax.Array, cfg: ModelConfig) -> dict:
    """Fresh float32 parameters of the policy named by ``cfg`` (see the module docstring).

    Flax's own initialisers would each draw their own random numbers, and on a CPU the compile
    time of a few hundred separate draws runs into minutes; so only the shapes come from Flax
    and every kernel is cut from one truncated-normal draw with Flax's default LeCun fan-in
    scaling (biases 0, norm scales 1): the same distribution, one draw.
    """
    shapes = jax.eval_shape(lambda k: _flax_init(k, cfg), key)
    return _draw_params(key, shapes)


def _flax_init(key: jax.Array, cfg: ModelConfig) -> dict:
    """Parameters as the modules' own Flax initialisers make them (used shape-only)."""
    mods = _modules(cfg)
    s, d, t = cfg.image_size, cfg.encoding_size, cfg.context_size + 1
    feat = jnp.zeros((1, d), jnp.float32)
    dummy = {
        "obs_encoder": (jnp.zeros((1, s, s, 3), jnp.uint8),),
        "goal_encoder": (jnp.zeros((1, s, s, 6), jnp.uint8),),
        "context": (jnp.zeros((1, t + 1, d), jnp.float32), jnp.ones((1, t + 1), bool)),
        "dist_head": (feat,),
        "noise_pred": (
            jnp.zeros((1, cfg.horizon, ACTION_DIM), jnp.float32),
            jnp.zeros((1,), jnp.int32),
            feat,
        ),
        "action_head": (feat,),
        "nc_norm": (feat,),
    }
    keys = dict(zip(mods, jax.random.split(key, len(mods))))
    return {name: mod.init(keys[name], *dummy[name])["params"] for name, mod in mods.items()}


# Standard deviation of a unit normal truncated to [-2, 2] (Flax's variance_scaling divides by it).
_TRUNCATED_STD = 0.87962566103423978


def _fan_in(names: list[str], shape: tuple[int, ...]) -> int:
    """Fan-in of a kernel as Flax computes it: all but the output axis, except attention's
    q/k/v projections, whose kernel [D, heads, head_dim] contracts only the first axis."""
    if len(names) >= 2 and names[-2] in ("query", "key", "value"):
        return shape[0]
    return int(np.prod(shape[:-1]))


def _draw_params(key: jax.Array, shapes: dict) -> dict:
    """Fill a shape tree: kernels LeCun-normal (truncated) from one draw, biases 0, scales 1.

    Outside a trace the draw is cut up in numpy, so no per-leaf XLA programs are compiled;
    under jit / vmap (e.g. a sweep over seeds) the same cuts are traced ops.
    """
    leaves, treedef = jax.tree_util.tree_flatten_with_path(shapes)
    total = sum(leaf.size for path, leaf in leaves if path[-1].key == "kernel")
    draw = jax.random.truncated_normal(key, -2.0, 2.0, (total,), jnp.float32)
    traced = isinstance(draw, jax.core.Tracer)
    xp = jnp if traced else np
    draw = draw if traced else np.asarray(draw)
    out, offset = [], 0
    for path, leaf in leaves:
        names = [entry.key for entry in path]
        if names[-1] == "kernel":
            std = np.float32(np.sqrt(1.0 / _fan_in(names, leaf.shape)) / _TRUNCATED_STD)
            out.append(draw[offset : offset + leaf.size].reshape(leaf.shape) * std)
            offset += leaf.size
        elif names[-1] in ("bias", "scale"):
            fill = xp.zeros if names[-1] == "bias" else xp.ones
            out.append(fill(leaf.shape, xp.float32))
        else:
            raise ValueError(f"init_policy: no initialiser for parameter {'/'.join(names)}")
    if not traced:
        out = [jnp.asarray(leaf) for leaf in out]
    return jax.tree_util.tree_unflatten(treedef, out)


def _check_images(name: str, images: jax.Array, ndim: int) -> None:
    if images.ndim != ndim or images.shape[-1] != 3 or images.dtype != jnp.uint8:
        raise ValueError(
            f"{name}: expected uint8 images of rank {ndim} ending in 3 channels, "
            f"got {images.dtype} {tuple(images.shape)}"
        )


def encode_obs(params: dict, cfg: ModelConfig, frames: jax.Array, *, key=None) -> jax.Array:
    """Observation encoder: frames [B, H, W, 3] uint8 -> features [B, D]."""
    _check_images("encode_obs frames", frames, 4)
    return _apply(_modules(cfg)["obs_encoder"], params["obs_encoder"], frames, key=key)


def encode_goal(
    params: dict, cfg: ModelConfig, obs: jax.Array, goal: jax.Array, *, key=None
) -> jax.Array:
    """Goal encoder on newest observation (+) goal, both [B, H, W, 3] uint8 -> h_g [B, D]."""
    _check_images("encode_goal obs", obs, 4)
    _check_images("encode_goal goal", goal, 4)
    stacked = jnp.concatenate([obs, goal], axis=-1)
    return _apply(_modules(cfg)["goal_encoder"], params["goal_encoder"], stacked, key=key)


def aggregate_context(
    params: dict,
    cfg: ModelConfig,
    obs_feats: jax.Array,
    goal_feat: jax.Array,
    goal_mask: jax.Array,
    *,
    key=None,
) -> jax.Array:
    """Context transformer: obs_feats [B, T, D], goal_feat [B, D], goal_mask [B] (True hides the
    goal) -> z [B, D]."""
    if obs_feats.ndim != 3 or obs_feats.shape[1] != cfg.context_size + 1:
        raise ValueError(
            f"aggregate_context obs_feats: expected [B, {cfg.context_size + 1}, D] "
            f"(model.context_size + 1 frames), got {tuple(obs_feats.shape)}"
        )
    tokens = jnp.concatenate([obs_feats, goal_feat[:, None, :]], axis=1)
    obs_valid = jnp.ones(obs_feats.shape[:2], bool)
    valid = jnp.concatenate([obs_valid, ~goal_mask.astype(bool)[:, None]], axis=1)
    return _apply(_modules(cfg)["context"], params["context"], tokens, valid, key=key)


def encode_context(
    params: dict,
    cfg: ModelConfig,
    obs_ctx: jax.Array,
    goal: jax.Array,
    goal_mask: jax.Array,
    *,
    key=None,
) -> tuple[jax.Array, jax.Array]:
    """obs_ctx [B, T, H, W, 3] uint8 (oldest first), goal [B, H, W, 3], goal_mask [B]
    -> (z [B, D], goal_feat [B, D])."""
    _check_images("encode_context obs_ctx", obs_ctx, 5)
    k_obs, k_goal, k_ctx = jax.random.split(key, 3) if key is not None else (None, None, None)
    b, t = obs_ctx.shape[:2]
    feats = encode_obs(params, cfg, obs_ctx.reshape((b * t,) + obs_ctx.shape[2:]), key=k_obs)
    goal_feat = encode_goal(params, cfg, obs_ctx[:, -1], goal, key=k_goal)
    z = aggregate_context(params, cfg, feats.reshape(b, t, -1), goal_feat, goal_mask, key=k_ctx)
    return z, goal_feat


def predict_noise(
    params: dict, cfg: ModelConfig, noisy: jax.Array, timestep: jax.Array, z: jax.Array
) -> jax.Array:
    """Noise prediction: noisy [B, horizon, 2], timestep [B] int32, z [B, D] -> [B, horizon, 2]."""
    if "noise_pred" not in params:
        raise ValueError(f"predict_noise needs a nomad policy, got model.policy={cfg.policy!r}")
    steps = jnp.broadcast_to(jnp.asarray(timestep), noisy.shape[:1])
    return _run(_modules(cfg)["noise_pred"], params["noise_pred"], noisy, steps, z)


def sample_actions(
    params: dict, cfg: ModelConfig, diff_cfg: Any, z: jax.Array, key: jax.Array
) -> jax.Array:
    """NoMaD's DDPM samples for contexts z [B, D] -> normalised deltas [B, S, horizon, 2].

    ``diff_cfg`` is the run's DiffusionConfig: S = ``num_samples`` samples of
    ``num_train_steps`` denoising steps, ``clip_sample``, ``sampler_unroll``.
    """
    from orion_jax import diffusion

    def eps(x, t, cond):
        return predict_noise(params, cfg, x, t, cond)

    return diffusion.sample(
        eps,
        diffusion.make_schedule(diff_cfg.num_train_steps),
        z,
        key,
        num_samples=diff_cfg.num_samples,
        horizon=cfg.horizon,
        clip_sample=diff_cfg.clip_sample,
        unroll=diff_cfg.sampler_unroll,
    )


def predict_distance(params: dict, cfg: ModelConfig, z: jax.Array) -> jax.Array:
    """Temporal distance head: z [B, D] -> predicted distance in frames [B]."""
    return _run(_modules(cfg)["dist_head"], params["dist_head"], z)


def predict_actions(params: dict, cfg: ModelConfig, z: jax.Array) -> jax.Array:
    """ViNT regression head: z [B, D] -> normalised waypoint deltas [B, horizon, 2]."""
    if "action_head" not in params:
        raise ValueError(f"predict_actions needs a vint policy, got model.policy={cfg.policy!r}")
    return _run(_modules(cfg)["action_head"], params["action_head"], z)


def nc_features(params: dict, cfg: ModelConfig, goal_feat: jax.Array, z: jax.Array) -> jax.Array:
    """Features the NC/ONC losses act on: h_g (``nc_site="goal_encoder"``, ours) or z_t
    (``"context"``), then LayerNorm if ``cfg.nc_layernorm`` (supplement ablation) -> [B, D]."""
    check_config(cfg)
    feats = goal_feat if cfg.nc_site == "goal_encoder" else z
    if cfg.nc_layernorm:
        feats = _run(_modules(cfg)["nc_norm"], params["nc_norm"], feats)
    return feats.astype(jnp.float32)


def goal_encoder_params(params: dict) -> dict:
    """The goal-encoder subtree (what stage 1 pretrains and stage 2 loads)."""
    return params["goal_encoder"]


def with_goal_encoder(params: dict, enc_params: dict) -> dict:
    """A copy of ``params`` with the goal encoder replaced; structure and shapes must match."""
    old, new = params["goal_encoder"], enc_params
    same_tree = jax.tree.structure(old) == jax.tree.structure(new)
    if not same_tree or any(
        jnp.shape(a) != jnp.shape(b) for a, b in zip(jax.tree.leaves(old), jax.tree.leaves(new))
    ):
        raise ValueError(
            "with_goal_encoder: the encoder parameters do not match the policy's goal encoder "
            "(different model.width_mult / depth_mult / encoding_size?)"
        )
    return {**params, "goal_encoder": new}


def param_counts(params: dict) -> dict[str, int]:
    """Number of parameters per top-level module, plus ``total`` (works on shape-only trees)."""
    counts = {
        name: sum(int(np.prod(leaf.shape)) for leaf in jax.tree.leaves(sub))
        for name, sub in params.items()
    }
    counts["total"] = sum(counts.values())
    return counts


def shape_param_counts(cfg: ModelConfig) -> dict[str, int]:
    """Parameter counts of ``cfg``'s policy computed shape-only (jax.eval_shape), with the trunks
    and projections of both encoders broken out (``obs_encoder.trunk`` ...)."""
    shapes = jax.eval_shape(lambda k: init_policy(k, cfg), jax.random.key(0))
    counts = param_counts(shapes)
    for enc in ("obs_encoder", "goal_encoder"):
        for part, sub in param_counts(shapes[enc]).items():
            if part != "total":
                counts[f"{enc}.{part}"] = sub
    return counts
