"""The Flax modules of orion_jax.nn: parameter counts, layout details and float64 references."""

import contextlib
import io
import re

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.special import erf

from orion_jax.nn import (
    ConditionalUnet1D,
    ContextTransformer,
    DistanceHead,
    EfficientNetTrunk,
    ModelConfig,
    block_specs,
    mish,
    norm_groups,
    normalize_images,
    round_filters,
    round_repeats,
    sinusoidal_positions,
    sinusoidal_step_embedding,
)
from orion_jax.nn.efficientnet import drop_connect
from orion_jax.nn.transformer import self_attention


def _count(tree) -> int:
    return sum(int(np.prod(leaf.shape)) for leaf in jax.tree.leaves(tree))


def _shape_init(module, *inputs) -> dict:
    """Parameter shapes of ``module`` without computing anything."""
    return jax.eval_shape(lambda k: module.init(k, *inputs), jax.random.key(0))["params"]


def _random_init(module, *inputs, seed=0) -> dict:
    """Variables filled from numpy (fan-in scaled kernels, small random biases and scales).

    Compiling Flax's own per-parameter random initialisers costs minutes on a loaded CPU.
    """
    rng = np.random.default_rng(seed)

    def fill(path, leaf):
        if path[-1].key == "kernel":
            fan_in = leaf.shape[0] if path[-2].key in ("query", "key", "value") else None
            fan_in = fan_in or int(np.prod(leaf.shape[:-1]))
            return jnp.asarray(rng.normal(size=leaf.shape) / np.sqrt(fan_in), jnp.float32)
        base = 1.0 if path[-1].key == "scale" else 0.0
        return jnp.asarray(base + 0.1 * rng.normal(size=leaf.shape), jnp.float32)

    return {"params": jax.tree_util.tree_map_with_path(fill, _shape_init(module, *inputs))}


def test_full_size_trunk_parameter_counts():
    """B0 trunk (stem + 16 MBConv + head conv/norm) as measured on the torch NoMaD (REF sec. 10)."""
    rgb = _count(_shape_init(EfficientNetTrunk(), jnp.zeros((1, 96, 96, 3))))
    stacked = _count(_shape_init(EfficientNetTrunk(), jnp.zeros((1, 96, 96, 6))))
    assert rgb == 4_007_548
    assert stacked - rgb == 864  # 3 more input channels x 32 filters x 3 x 3


def test_full_size_unet_transformer_and_distance_head_counts():
    """U-Net equals the torch NoMaD's measured 3,849,538 exactly; the others are hand-derived."""
    unet = ConditionalUnet1D()
    n_unet = _count(
        _shape_init(unet, jnp.zeros((1, 8, 2)), jnp.zeros((1,), jnp.int32), jnp.zeros((1, 256)))
    )
    assert n_unet == 3_849_538  # same number as REFERENCE sec. 10 (no deviation)
    d, ff = 256, 1024
    # Per layer: q, k, v, out projections with biases; two LayerNorms; the feed-forward pair.
    per_layer = 4 * (d * d + d) + 2 * 2 * d + (d * ff + ff) + (ff * d + d)
    ctx = _count(_shape_init(ContextTransformer(), jnp.zeros((1, 5, d)), jnp.ones((1, 5), bool)))
    assert ctx == 4 * per_layer == 3_159_040
    head = _count(_shape_init(DistanceHead(), jnp.zeros((1, d))))
    assert head == (256 * 64 + 64) + (64 * 16 + 16) + (16 + 1)


def test_width_and_depth_rounding_by_hand():
    assert round_filters(32, 1.0) == 32 and round_filters(1280, 1.0) == 1280
    assert round_filters(16, 0.125) == 8  # floor at one divisor
    assert round_filters(80, 0.125) == 16  # 10 rounds to 8, which is < 0.9 * 10, so + 8
    assert round_filters(1280, 0.125) == 160
    assert round_repeats(4, 0.2) == 1 and round_repeats(3, 1.0) == 3 and round_repeats(4, 0.34) == 2


def test_trunk_stages_keep_b0s_first_stages_and_name_bad_values():
    """``stages`` keeps B0's first stages: the same blocks, names and shapes as the full trunk
    up to there; the output side is then H / 2**(stem + stride-2 stages kept)."""
    full = block_specs(1.0, 1.0)
    assert len(full) == 16 and block_specs(1.0, 1.0, 7) == full
    assert block_specs(1.0, 1.0, 2) == full[:3]  # stage 1 (1 block) + stage 2 (2 blocks)
    assert block_specs(0.125, 0.2, 2) == [(8, 8, 3, 1, 1), (8, 8, 3, 2, 6)]
    x = jnp.zeros((1, 16, 16, 3))
    short = _shape_init(EfficientNetTrunk(width_mult=0.125, depth_mult=0.2, stages=2), x)
    whole = _shape_init(EfficientNetTrunk(width_mult=0.125, depth_mult=0.2), x)
    assert sorted(short) == ["block0", "block1", "head", "stem"]
    for name in ("stem", "block0", "block1"):
        assert jax.tree.map(jnp.shape, short[name]) == jax.tree.map(jnp.shape, whole[name])
    out = jax.eval_shape(
        lambda: EfficientNetTrunk(width_mult=0.125, depth_mult=0.2, stages=2).init_with_output(
            jax.random.key(0), x
        )[0]
    )
    assert out.shape == (1, 4, 4, 160)
    with pytest.raises(ValueError, match="stages must be 1..7, got 8"):
        block_specs(1.0, 1.0, 8)
    from orion_jax.policy import check_config

    with pytest.raises(ValueError, match=r"model.trunk_stages=0 \(choose 1..7\)"):
        check_config(ModelConfig(trunk_stages=0))


@pytest.mark.parametrize(
    ("channels", "groups"), [(32, 2), (144, 9), (1280, 80), (8, 1), (56, 2), (40, 2), (3, 1)]
)
def test_norm_groups_divide_channels(channels, groups):
    assert norm_groups(channels) == groups


@pytest.mark.parametrize("size", [16, 17, 40, 96])
def test_trunk_same_padding_output_size(size):
    """TF "SAME" padding: every stride-2 stage rounds up, so the output side is ceil(H / 32)."""
    trunk = EfficientNetTrunk(width_mult=0.125, depth_mult=0.2)
    x = jnp.zeros((2, size, size, 3))
    params = _shape_init(trunk, x)
    out = jax.eval_shape(lambda p: trunk.apply({"params": p}, x), params)
    assert out.shape == (2, -(-size // 32), -(-size // 32), 160)


def test_normalize_images_matches_float64():
    rng = np.random.default_rng(0)
    images = rng.integers(0, 256, size=(2, 4, 4, 6), dtype=np.uint8)
    mean = np.array([0.485, 0.456, 0.406] * 2)
    std = np.array([0.229, 0.224, 0.225] * 2)
    want = (images.astype(np.float64) / 255.0 - mean) / std
    np.testing.assert_allclose(np.asarray(normalize_images(jnp.asarray(images))), want, atol=1e-5)
    with pytest.raises(ValueError, match="multiple of 3"):
        normalize_images(jnp.zeros((1, 4, 4, 4), jnp.uint8))


def test_positional_and_step_embeddings_by_formula():
    length, dim = 5, 6
    pos = sinusoidal_positions(length, dim)
    for p in range(length):
        for i in range(dim // 2):
            angle = p / 10000.0 ** (2 * i / dim)
            assert pos[p, 2 * i] == pytest.approx(np.sin(angle), abs=1e-6)
            assert pos[p, 2 * i + 1] == pytest.approx(np.cos(angle), abs=1e-6)
    steps = np.array([0, 3, 9])
    emb = np.asarray(sinusoidal_step_embedding(jnp.asarray(steps), 8))
    freqs = 10000.0 ** (-np.arange(4) / 3.0)  # half = 4 frequencies spread over [1, 1e-4]
    want = np.concatenate([np.sin(steps[:, None] * freqs), np.cos(steps[:, None] * freqs)], -1)
    np.testing.assert_allclose(emb, want, atol=1e-5)
    x = np.linspace(-4, 4, 9)
    np.testing.assert_allclose(
        np.asarray(mish(jnp.asarray(x))), x * np.tanh(np.log1p(np.exp(x))), atol=1e-6
    )


def test_drop_connect_zeroes_whole_samples_and_rescales():
    x = jnp.ones((4000, 2, 2, 3))
    out = np.asarray(drop_connect(x, 0.25, jax.random.key(1)))
    per_sample = out.reshape(4000, -1)
    assert np.all(per_sample == per_sample[:, :1])  # one decision per sample
    assert set(np.unique(per_sample)) <= {0.0, np.float32(1 / 0.75)}
    assert np.mean(per_sample[:, 0] == 0.0) == pytest.approx(0.25, abs=0.03)


def test_trunk_stochastic_only_with_rng():
    x = jax.random.uniform(jax.random.key(0), (4, 8, 8, 3))
    trunk = EfficientNetTrunk(width_mult=0.125, depth_mult=0.2)  # block 4 is a dropped skip
    plain = EfficientNetTrunk(width_mult=0.125, depth_mult=0.2, drop_connect=0.0)
    params = _random_init(trunk, x)

    @jax.jit
    def run(params, x):
        train = [trunk.apply(params, x, False, rngs={"dropout": jax.random.key(k)}) for k in (2, 3)]
        plain_train = plain.apply(params, x, False, rngs={"dropout": jax.random.key(2)})
        return trunk.apply(params, x), train, plain_train

    eval_out, train, plain_train = run(params, x)
    assert not np.allclose(train[0], eval_out) and not np.allclose(train[0], train[1])
    # Drop-connect is the trunk's only stochastic layer: with rate 0 training equals evaluation.
    np.testing.assert_allclose(plain_train, eval_out, atol=1e-6)


# remat is a memory option of training alone: its equality (42 s cold on the 2-core box) is in
# the slow tier; the default one keeps the two options that change arithmetic
_SLOW = pytest.mark.slow


@pytest.mark.parametrize(
    "option", [pytest.param("remat", marks=_SLOW), "depthwise_forward", "trunk_norm"]
)
def test_trunk_options_keep_params_outputs_and_gradients(option):
    """model.remat recomputes each block in the backward pass, model.depthwise_forward="taps"
    runs the depthwise convolutions as sums over taps, model.trunk_norm="fused" differentiates
    GroupNorm + swish by hand: the same parameter tree, the same output and gradients
    (drop-connect on, the same dropout key). B0's first three stages: both block kinds, the
    residual, squeeze-excite, 3x3 and 5x5 depthwise filters at strides 1 and 2."""
    x = jax.random.uniform(jax.random.key(0), (2, 8, 8, 3))
    small = dict(width_mult=0.125, depth_mult=0.2, stages=3)
    plain = EfficientNetTrunk(**small)
    value = {"remat": True, "depthwise_forward": "taps", "trunk_norm": "fused"}[option]
    remat = EfficientNetTrunk(**small, **{option: value})
    params = _random_init(plain, x)
    shapes = jax.tree.map(jnp.shape, _shape_init(remat, x))
    assert shapes == jax.tree.map(jnp.shape, params["params"])

    def loss(module, p):
        out = module.apply(p, x, False, rngs={"dropout": jax.random.key(4)})
        return jnp.sum(out**2)

    got = jax.jit(jax.value_and_grad(lambda p: loss(remat, p)))(params)
    want = jax.jit(jax.value_and_grad(lambda p: loss(plain, p)))(params)
    # recomputed in other fusions, or summed in another order: equal to float32 rounding (a
    # wrong dropout mask in the recomputation, or a wrong tap, would differ at the size of
    # the activations); the tap sums' rounding passes through every GroupNorm after them
    for a, b in zip(jax.tree.leaves(got), jax.tree.leaves(want), strict=True):
        if option == "remat":
            np.testing.assert_allclose(a, b, rtol=1e-4, atol=2e-5)
        else:  # to 1e-4 of the leaf's own scale
            np.testing.assert_allclose(a, b, rtol=2e-3, atol=1e-4 * float(np.abs(b).max()))


@pytest.fixture(scope="module")
def context_module():
    mod = ContextTransformer(num_layers=2, num_heads=2, ff_dim=24, dropout=0.1)
    tokens = jax.random.normal(jax.random.key(0), (3, 5, 8))
    params = _random_init(mod, tokens, jnp.ones((3, 5), bool))
    return mod, params, tokens


_CONTEXT_EVAL = jax.jit(lambda m, p, t, v: m.apply(p, t, v), static_argnums=0)
_CONTEXT_TRAIN = jax.jit(
    lambda m, p, t, v, k: m.apply(p, t, v, False, rngs={"dropout": k}), static_argnums=0
)


def _run_context(mod, params, tokens, valid, key=None):
    """Jitted apply (one compile per input shape and mode, cached across the tests)."""
    if key is None:
        return _CONTEXT_EVAL(mod, params, tokens, valid)
    return _CONTEXT_TRAIN(mod, params, tokens, valid, key)


def test_goal_mask_hides_goal_and_equals_observation_only_mean(context_module):
    mod, params, tokens = context_module
    masked = jnp.array([[True] * 4 + [False]] * 3)
    other_goal = tokens.at[:, -1].set(100.0 * jax.random.normal(jax.random.key(5), (3, 8)))
    out_a = _run_context(mod, params, tokens, masked)
    out_b = _run_context(mod, params, other_goal, masked)
    np.testing.assert_allclose(out_a, out_b, atol=1e-6)  # no dependence on the goal feature
    obs_only = _run_context(mod, params, tokens[:, :4], jnp.ones((3, 4), bool))
    np.testing.assert_allclose(out_a, obs_only, atol=1e-5)
    unmasked = jnp.ones((3, 5), bool)
    assert not np.allclose(
        _run_context(mod, params, tokens, unmasked), _run_context(mod, params, other_goal, unmasked)
    )


def _layer_norm(x, p):
    mu = x.mean(-1, keepdims=True)
    var = ((x - mu) ** 2).mean(-1, keepdims=True)
    return (x - mu) / np.sqrt(var + 1e-5) * p["scale"] + p["bias"]


def _numpy_context(params, tokens, valid):
    """Float64 pre-LN encoder (torch TransformerEncoderLayer norm_first=True) + masked mean."""
    p64 = jax.tree.map(lambda a: np.asarray(a, np.float64), params["params"])
    x = np.asarray(tokens, np.float64) + sinusoidal_positions(*tokens.shape[1:])
    for name in sorted(p64):
        lp = p64[name]
        h = _layer_norm(x, lp["norm1"])
        q, k, v = (
            np.einsum("bld,dhk->blhk", h, lp["attn"][n]["kernel"]) + lp["attn"][n]["bias"]
            for n in ("query", "key", "value")
        )
        logits = np.einsum("bqhk,bshk->bhqs", q, k) / np.sqrt(q.shape[-1])
        logits = np.where(valid[:, None, None, :], logits, -np.inf)
        w = np.exp(logits - logits.max(-1, keepdims=True))
        w = w / w.sum(-1, keepdims=True)
        att = np.einsum("bhqs,bshk->bqhk", w, v)
        x = (
            x
            + np.einsum("bqhk,hkd->bqd", att, lp["attn"]["out"]["kernel"])
            + lp["attn"]["out"]["bias"]
        )
        h = _layer_norm(x, lp["norm2"]) @ lp["ff1"]["kernel"] + lp["ff1"]["bias"]
        h = 0.5 * h * (1 + erf(h / np.sqrt(2)))
        x = x + h @ lp["ff2"]["kernel"] + lp["ff2"]["bias"]
    wts = valid[..., None].astype(np.float64)
    return (x * wts).sum(1) / wts.sum(1)


def test_context_transformer_matches_float64_reference(context_module):
    mod, params, tokens = context_module
    valid = np.array([[True] * 5, [True] * 4 + [False], [True] * 5])
    out = _run_context(mod, params, tokens, jnp.asarray(valid))
    np.testing.assert_allclose(out, _numpy_context(params, tokens, valid), atol=2e-5)


def test_context_dropout_only_with_rng(context_module):
    mod, params, tokens = context_module
    valid = jnp.ones((3, 5), bool)
    base = _run_context(mod, params, tokens, valid)
    noisy = _run_context(mod, params, tokens, valid, jax.random.key(3))
    assert not np.allclose(base, noisy)


def test_attention_dropout_draws_per_sample_and_head():
    """The encoder layer's attention drops weights independently per sample (torch's
    attention dropout), not with Flax's default single mask broadcast over the batch."""
    attn = self_attention(num_heads=2, dim=8, dropout=0.5, dtype=jnp.float32)
    row = jax.random.normal(jax.random.key(0), (1, 5, 8))
    x = jnp.tile(row, (4, 1, 1))  # four identical samples
    params = attn.init(jax.random.key(1), x, x, deterministic=True)
    out = attn.apply(params, x, x, deterministic=False, rngs={"dropout": jax.random.key(2)})
    same = attn.apply(params, x, x, deterministic=True)
    np.testing.assert_allclose(same[1:], jnp.broadcast_to(same[0], same[1:].shape), atol=1e-6)
    assert not np.allclose(out[0], out[1]) and not np.allclose(out[1], out[2])


def test_distance_head_last_layer_is_float32_under_bf16():
    """Under bf16 compute the predicted distance is not rounded to bf16 (the navigator's
    argmin over nodes would tie): the last layer computes in float32."""
    z = jax.random.normal(jax.random.key(0), (64, 12)) * 4.0
    bf16 = DistanceHead(dtype=jnp.bfloat16)
    params = _random_init(bf16, z)
    out = jax.jit(bf16.apply)(params, z)
    assert out.dtype == jnp.float32
    rounded = out.astype(jnp.bfloat16).astype(jnp.float32)
    assert int(jnp.sum(rounded != out)) > 32  # most values carry more than bf16's 8 bits


def test_distance_head_matches_float64_mlp():
    head = DistanceHead()
    z = jax.random.normal(jax.random.key(0), (5, 12))
    params = _random_init(head, z)
    p = jax.tree.map(lambda a: np.asarray(a, np.float64), params["params"])
    h = np.maximum(np.asarray(z, np.float64) @ p["fc0"]["kernel"] + p["fc0"]["bias"], 0)
    h = np.maximum(h @ p["fc1"]["kernel"] + p["fc1"]["bias"], 0)
    want = (h @ p["out"]["kernel"] + p["out"]["bias"])[:, 0]
    np.testing.assert_allclose(jax.jit(head.apply)(params, z), want, atol=1e-5)


def test_unet_shapes_and_conditioning():
    unet = ConditionalUnet1D(down_dims=(8, 16, 12), groups=8, step_embed_dim=8)
    noisy = jax.random.normal(jax.random.key(0), (3, 8, 2))
    steps = jnp.array([0, 4, 9])
    cond = jax.random.normal(jax.random.key(1), (3, 6))
    params = _random_init(unet, noisy, steps, cond)
    apply = jax.jit(unet.apply)
    out = apply(params, noisy, steps, cond)
    assert out.shape == (3, 8, 2)
    assert not np.allclose(out, apply(params, noisy, steps + 1, cond))
    assert not np.allclose(out, apply(params, noisy, steps, cond + 1.0))
    # 12 channels cannot hold 8 groups: the norm falls back to 6 (a divisor) instead of failing.
    assert params["params"]["mid0"]["block1"]["GroupNorm_0"]["scale"].shape == (12,)


def _np_mish(x):
    return x * np.tanh(np.logaddexp(0.0, x))


def _np_conv1d(x, p, stride=1, pad=(0, 0), dilate=1):
    """[B, T, C] x kernel [K, C, O] (+ bias) in float64: zeros inserted between inputs
    (``dilate``, a transposed conv), padded, then correlated at ``stride``."""
    if dilate > 1:
        b, t, c = x.shape
        spread = np.zeros((b, (t - 1) * dilate + 1, c))
        spread[:, ::dilate] = x
        x = spread
    x = np.pad(x, ((0, 0), pad, (0, 0)))
    k = p["kernel"].shape[0]
    n = (x.shape[1] - k) // stride + 1
    out = sum(x[:, i : i + stride * (n - 1) + 1 : stride] @ p["kernel"][i] for i in range(k))
    return out + p["bias"]


def _np_group_norm(x, p, groups):
    b, t, c = x.shape
    g = x.reshape(b, t, groups, c // groups)
    mean = g.mean(axis=(1, 3), keepdims=True)
    var = g.var(axis=(1, 3), keepdims=True)
    return ((g - mean) / np.sqrt(var + 1e-5)).reshape(b, t, c) * p["scale"] + p["bias"]


def _np_conv_block(x, p, groups):
    h = _np_conv1d(x, p["Conv_0"], pad=(1, 1))
    return _np_mish(_np_group_norm(h, p["GroupNorm_0"], groups))


def _np_res_block(x, cond, p, groups):
    h = _np_conv_block(x, p["block1"], groups)
    h = h + (_np_mish(cond) @ p["film"]["kernel"] + p["film"]["bias"])[:, None, :]
    h = _np_conv_block(h, p["block2"], groups)
    return h + (_np_conv1d(x, p["residual"]) if "residual" in p else x)


def _np_unet(p, sample, steps, cond, dims, groups, embed):
    """diffusion_policy's ConditionalUnet1D (NoMaD's, bias-only FiLM) in float64 numpy."""
    half = embed // 2
    freq = np.exp(np.arange(half) * -(np.log(10000.0) / (half - 1)))
    ang = np.asarray(steps, np.float64)[:, None] * freq
    emb = np.concatenate([np.sin(ang), np.cos(ang)], axis=-1)
    emb = _np_mish(emb @ p["step_fc1"]["kernel"] + p["step_fc1"]["bias"])
    emb = emb @ p["step_fc2"]["kernel"] + p["step_fc2"]["bias"]
    c = np.concatenate([emb, cond], axis=-1)
    x, skips = sample, []
    for i in range(len(dims)):
        x = _np_res_block(x, c, p[f"down{i}_res1"], groups)
        x = _np_res_block(x, c, p[f"down{i}_res2"], groups)
        skips.append(x)
        if i < len(dims) - 1:
            x = _np_conv1d(x, p[f"down{i}_pool"], stride=2, pad=(1, 1))
    x = _np_res_block(_np_res_block(x, c, p["mid0"], groups), c, p["mid1"], groups)
    for j in range(len(dims) - 1):
        x = np.concatenate([x, skips.pop()], axis=-1)  # (x, skip), as torch.cat((x, h.pop()))
        x = _np_res_block(x, c, p[f"up{j}_res1"], groups)
        x = _np_res_block(x, c, p[f"up{j}_res2"], groups)
        x = _np_conv1d(x, p[f"up{j}_unpool"], pad=(2, 2), dilate=2)  # ConvTranspose1d(4, 2, 1)
    x = _np_conv_block(x, p["final_block"], groups)
    return _np_conv1d(x, p["final_conv"])


def test_unet_matches_float64_reference():
    """The whole noise predictor against a float64 numpy build of the same layout: FiLM after
    block1 (Mish on the condition first), residual 1x1 convs, stride-2 downsampling, skips
    concatenated after the running features, transposed-conv upsampling."""
    dims, groups, embed = (8, 16, 16), 4, 8
    unet = ConditionalUnet1D(down_dims=dims, groups=groups, step_embed_dim=embed)
    noisy = jax.random.normal(jax.random.key(0), (2, 8, 2))
    steps = jnp.array([0, 7])
    cond = jax.random.normal(jax.random.key(1), (2, 6))
    params = _random_init(unet, noisy, steps, cond, seed=3)
    p = jax.tree.map(lambda a: np.asarray(a, np.float64), params["params"])
    args = (np.asarray(noisy, np.float64), np.asarray(steps), np.asarray(cond, np.float64))
    want = _np_unet(p, *args, dims, groups, embed)
    got = jax.jit(unet.apply)(params, noisy, steps, cond)
    np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-4)


def _np_same_conv2d(x, kernel, stride, depthwise):
    """TF "SAME" conv in float64 (pad total max((ceil(H/s) - 1) s + k - H, 0), the smaller
    half before), bias-free; ``depthwise`` kernels are [k, k, 1, C]."""
    k, h = kernel.shape[0], x.shape[1]
    n = -(-h // stride)
    total = max((n - 1) * stride + k - h, 0)
    x = np.pad(
        x, ((0, 0), (total // 2, total - total // 2), (total // 2, total - total // 2), (0, 0))
    )
    out = 0.0
    for i in range(k):
        for j in range(k):
            patch = x[
                :, i : i + stride * (n - 1) + 1 : stride, j : j + stride * (n - 1) + 1 : stride
            ]
            out = out + (patch * kernel[i, j, 0] if depthwise else patch @ kernel[i, j])
    return out


def _np_gn2d(x, p, groups):
    b, h, w, c = x.shape
    g = x.reshape(b, h, w, groups, c // groups)
    mean, var = g.mean(axis=(1, 2, 4), keepdims=True), g.var(axis=(1, 2, 4), keepdims=True)
    return ((g - mean) / np.sqrt(var + 1e-5)).reshape(x.shape) * p["scale"] + p["bias"]


def _np_swish(x):
    return x / (1.0 + np.exp(-x))


def _np_mbconv(x, p, stride, skip):
    """EfficientNet's MBConv in float64: expand 1x1 -> depthwise -> squeeze-excite (its width
    from the block input) -> project 1x1 (no activation) -> + input; GroupNorm C // 16."""

    def conv_norm(h, q, stride=1, depthwise=False, act=True):
        h = _np_same_conv2d(h, q["conv"]["kernel"], stride, depthwise)
        h = _np_gn2d(h, q["norm"], max(1, h.shape[-1] // 16))
        return _np_swish(h) if act else h

    h = conv_norm(x, p["expand"]) if "expand" in p else x
    h = conv_norm(h, p["depthwise"], stride, depthwise=True)
    sq = h.mean(axis=(1, 2), keepdims=True)
    sq = _np_swish(sq @ p["se_reduce"]["kernel"][0, 0] + p["se_reduce"]["bias"])
    gate = 1.0 / (1.0 + np.exp(-(sq @ p["se_expand"]["kernel"][0, 0] + p["se_expand"]["bias"])))
    h = conv_norm(h * gate, p["project"], act=False)
    return h + x if skip else h


@pytest.mark.parametrize(
    "c_in,c_out,kernel,stride,expand", [(16, 16, 3, 1, 4), (16, 24, 5, 2, 6), (16, 16, 3, 1, 1)]
)
def test_mbconv_matches_float64_reference(c_in, c_out, kernel, stride, expand):
    """One MBConv block against float64 numpy (odd input size: the stride-2 "SAME" pad is
    uneven); with drop-connect on, each sample keeps its input and either drops the whole
    branch or keeps it scaled by 1 / (1 - rate)."""
    from orion_jax.nn.efficientnet import _MBConv

    block = _MBConv(c_in, c_out, kernel, stride, expand, drop_rate=0.5)
    x = jax.random.normal(jax.random.key(0), (6, 7, 7, c_in))
    params = _random_init(block, x, True, seed=1)
    p = jax.tree.map(lambda a: np.asarray(a, np.float64), params["params"])
    skip = stride == 1 and c_in == c_out
    want = _np_mbconv(np.asarray(x, np.float64), p, stride, skip)
    got = jax.jit(lambda v: block.apply(params, v, True))(x)
    np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-4)
    if not skip:
        return
    train = block.apply(params, x, False, rngs={"dropout": jax.random.key(3)})
    branch = np.asarray(got - x)
    kept = [np.allclose(train[i], x[i] + 2.0 * branch[i], atol=1e-4) for i in range(6)]
    dropped = [np.allclose(train[i], x[i], atol=1e-6) for i in range(6)]
    assert all(k != d for k, d in zip(kept, dropped, strict=True)) and any(kept) and any(dropped)


# the default tier keeps 3x3 stride 1 and 5x5 stride 2 (the trunk-option test above runs taps
# through all four kinds of B0 block); the other two pairs are in the slow tier
@pytest.mark.parametrize(
    "size,kernel,stride",
    [(9, 3, 1), (10, 5, 2), pytest.param(7, 3, 2, marks=_SLOW), pytest.param(6, 5, 1, marks=_SLOW)],
)
def test_depthwise_filter_gradients_agree(size, kernel, stride):
    """ "taps" and "grouped" filter gradients equal JAX's own rule; so do input gradients."""
    from orion_jax.nn import depthwise_conv

    kx, kw, kt = jax.random.split(jax.random.key(size * kernel + stride), 3)
    x = jax.random.normal(kx, (3, size, size, 5))
    w = jax.random.normal(kw, (kernel, kernel, 1, 5))
    target = jax.random.normal(kt, (3, -(-size // stride), -(-size // stride), 5))

    def grads(mode, forward="conv"):
        def loss(w, x):
            return jnp.sum((depthwise_conv(x, w, stride, mode, forward) - target) ** 2)

        return jax.jit(jax.grad(loss, (0, 1)))(w, x)

    ref_w, ref_x = grads("xla")
    # the forward pass is exactly "SAME" lax.conv_general_dilated
    ref_out = jax.lax.conv_general_dilated(
        x,
        w,
        (stride, stride),
        "SAME",
        dimension_numbers=("NHWC", "HWIO", "NHWC"),
        feature_group_count=5,
    )
    np.testing.assert_allclose(depthwise_conv(x, w, stride, "taps"), ref_out, atol=1e-5)
    # the forward pass as a sum over taps, and its transpose as the input gradient
    taps_out = depthwise_conv(x, w, stride, "taps", "taps")
    np.testing.assert_allclose(taps_out, ref_out, rtol=1e-5, atol=1e-4)
    for mode, forward in (("taps", "conv"), ("grouped", "conv"), ("taps", "taps")):
        gw, gx = grads(mode, forward)
        np.testing.assert_allclose(gw, ref_w, rtol=1e-4, atol=1e-3)
        np.testing.assert_allclose(gx, ref_x, rtol=1e-5, atol=1e-4)
    # in bfloat16 the taps accumulate in float32: as close to float32 as the conv's result
    xb, wb = x.astype(jnp.bfloat16), w.astype(jnp.bfloat16)
    exact = depthwise_conv(xb.astype(jnp.float32), wb.astype(jnp.float32), stride, "taps")
    taps_b = depthwise_conv(xb, wb, stride, "taps", "taps")
    assert taps_b.dtype == jnp.bfloat16
    err = float(jnp.max(jnp.abs(taps_b.astype(jnp.float32) - exact)))
    assert err <= 0.02 * float(jnp.max(jnp.abs(exact))), err


@pytest.mark.parametrize("act", [True, False])
def test_fused_group_norm_matches_flax_in_value_and_gradients(act):
    """group_norm_act against nn.GroupNorm (+ swish) with random scale and bias, float32:
    output and the gradients of x, scale and bias; in bf16, within bf16 rounding."""
    from orion_jax.nn import GroupNormAct

    x = 3.0 + 2.0 * jax.random.normal(jax.random.key(0), (3, 5, 4, 12))  # off-centre input
    ref = nn.GroupNorm(num_groups=3, epsilon=1e-5)
    params = ref.init(jax.random.key(1), x)
    params = jax.tree.map(lambda p: p + 0.5 * jax.random.normal(jax.random.key(2), p.shape), params)
    fused = GroupNormAct(num_groups=3, epsilon=1e-5, act=act)
    weight = jax.random.normal(jax.random.key(3), x.shape)

    def loss(apply, p, v):
        return jnp.sum(apply(p, v) * weight)

    def want_apply(p, v):
        y = ref.apply(p, v)
        return nn.swish(y) if act else y

    got = jax.value_and_grad(lambda p, v: loss(fused.apply, p, v), argnums=(0, 1))(params, x)
    want = jax.value_and_grad(lambda p, v: loss(want_apply, p, v), argnums=(0, 1))(params, x)
    for a, b in zip(jax.tree.leaves(got), jax.tree.leaves(want), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-5 * float(np.abs(b).max()))
    xb = x.astype(jnp.bfloat16)
    out_b = GroupNormAct(num_groups=3, act=act, dtype=jnp.bfloat16).apply(params, xb)
    assert out_b.dtype == jnp.bfloat16
    g_b = jax.grad(lambda v: jnp.sum(fused.apply(params, v).astype(jnp.float32) * weight))(xb)
    assert g_b.dtype == jnp.bfloat16
    for a, b in ((out_b, want_apply(params, x)), (g_b, want[1][1])):
        err = float(jnp.max(jnp.abs(a.astype(jnp.float32) - b)))
        assert err <= 0.02 * float(jnp.max(jnp.abs(b))), err
    with pytest.raises(ValueError, match="groups 5 do not divide 12"):
        GroupNormAct(num_groups=5).init(jax.random.key(0), x)


def test_fused_group_norm_keeps_only_its_input_for_the_backward_pass():
    """The point of trunk_norm="fused": the residuals JAX keeps between the passes are the
    input and per-group statistics, not float32 copies of the normalised tensor."""
    from jax.ad_checkpoint import print_saved_residuals

    from orion_jax.nn import GroupNormAct

    x = jax.random.normal(jax.random.key(0), (2, 8, 8, 32), jnp.bfloat16)
    fused = GroupNormAct(num_groups=2, dtype=jnp.bfloat16)
    params = fused.init(jax.random.key(1), x)
    sizes = {"bf16": 2, "f32": 4}

    def kept(apply):
        """Bytes of the residuals that are not the input itself (as JAX prints them)."""
        out = io.StringIO()
        with contextlib.redirect_stdout(out):
            print_saved_residuals(lambda v: jnp.sum(apply(params, v).astype(jnp.float32)), x)
        total = 0
        for line in out.getvalue().splitlines():
            match = re.match(r"\s*(\w+)\[([\d,]*)\]", line)
            if match and "argument" not in line:
                dims = [int(d) for d in match.group(2).split(",") if d]
                total += int(np.prod(dims)) * sizes.get(match.group(1), 4)
        return total

    def flax_apply(p, v):
        return nn.swish(nn.GroupNorm(num_groups=2, dtype=jnp.bfloat16).apply(p, v))

    assert kept(fused.apply) <= 1024  # statistics only (x is the argument itself)
    assert kept(flax_apply) >= 4 * x.size * 2  # several float32 tensors of x's size
