"""The policy function surface at the ``tiny`` preset: shapes, jit, modes, masking, bf16, helpers.

Every network call goes through jax.jit: op-by-op execution compiles each primitive on its own
and is far slower on CPU than one compiled program.
"""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from orion_jax import policy as P
from orion_jax.config import preset

B = 3


@pytest.fixture(scope="module")
def cfg():
    return preset("tiny").model


@pytest.fixture(scope="module")
def params(cfg):
    return P.init_policy(jax.random.key(0), cfg)


@pytest.fixture(scope="module")
def batch(cfg):
    keys = jax.random.split(jax.random.key(1), 4)
    s, t = cfg.image_size, cfg.context_size + 1
    return {
        "obs_ctx": jax.random.randint(keys[0], (B, t, s, s, 3), 0, 256).astype(jnp.uint8),
        "goal": jax.random.randint(keys[1], (B, s, s, 3), 0, 256).astype(jnp.uint8),
        "goal_mask": jnp.array([False, True, False]),
        "noisy": jax.random.normal(keys[2], (B, cfg.horizon, 2)),
        "timestep": jnp.array([0, 5, 9], jnp.int32),
    }


@pytest.fixture(scope="module")
def fns(cfg):
    """Each public function jitted on its own (cfg closed over, so static)."""
    return {
        "encode_obs": jax.jit(lambda p, x: P.encode_obs(p, cfg, x)),
        "encode_goal": jax.jit(lambda p, o, g: P.encode_goal(p, cfg, o, g)),
        "aggregate_context": jax.jit(lambda p, f, g, m: P.aggregate_context(p, cfg, f, g, m)),
        "predict_noise": jax.jit(lambda p, x, t, z: P.predict_noise(p, cfg, x, t, z)),
        "predict_distance": jax.jit(lambda p, z: P.predict_distance(p, cfg, z)),
        "nc_features": jax.jit(lambda p, g, z: P.nc_features(p, cfg, g, z)),
    }


@pytest.fixture(scope="module")
def outputs(cfg, params, batch, fns):
    obs_ctx = batch["obs_ctx"]
    t = cfg.context_size + 1
    flat = obs_ctx.reshape((B * t,) + obs_ctx.shape[2:])
    feats = fns["encode_obs"](params, flat).reshape(B, t, -1)
    goal_feat = fns["encode_goal"](params, obs_ctx[:, -1], batch["goal"])
    z = fns["aggregate_context"](params, feats, goal_feat, batch["goal_mask"])
    return {
        "feats": feats,
        "goal_feat": goal_feat,
        "z": z,
        "noise": fns["predict_noise"](params, batch["noisy"], batch["timestep"], z),
        "distance": fns["predict_distance"](params, z),
        "nc": fns["nc_features"](params, goal_feat, z),
    }


def test_parameter_tree_and_counts(cfg, params):
    assert set(params) == {"obs_encoder", "goal_encoder", "context", "dist_head", "noise_pred"}
    assert all(leaf.dtype == jnp.float32 for leaf in jax.tree.leaves(params))
    counts = P.param_counts(params)
    assert counts["total"] == sum(leaf.size for leaf in jax.tree.leaves(params))
    for module, subtree in params.items():  # each module counted over its own leaves
        assert counts[module] == sum(leaf.size for leaf in jax.tree.leaves(subtree)), module
    assert set(counts) == set(params) | {"total"}
    # The 6-channel stem is the only difference between the two encoders: 3 x 3 x 3 x 8 more.
    assert counts["goal_encoder"] - counts["obs_encoder"] == 3 * 3 * 3 * 8
    assert P.shape_param_counts(cfg)["total"] == counts["total"]


def test_init_is_lecun_scaled_and_seeded(params, cfg):
    kernel = params["context"]["layer0"]["ff1"]["kernel"]  # [32, 64]: fan-in 32
    assert float(jnp.std(kernel)) == pytest.approx(1 / np.sqrt(32), rel=0.1)
    assert float(jnp.max(jnp.abs(kernel))) <= 2 / np.sqrt(32) / 0.8796 + 1e-6
    assert np.all(np.asarray(params["context"]["layer0"]["norm1"]["scale"]) == 1.0)
    # Under jit (e.g. vmapped over seeds) the traced path gives the same numbers.
    traced = jax.jit(lambda k: P.init_policy(k, cfg)["dist_head"])(jax.random.key(0))
    for a, b in zip(jax.tree.leaves(traced), jax.tree.leaves(params["dist_head"])):
        np.testing.assert_array_equal(a, b)


def test_shapes_of_every_function(cfg, outputs):
    d = cfg.encoding_size
    assert outputs["feats"].shape == (B, cfg.context_size + 1, d)
    assert outputs["goal_feat"].shape == outputs["z"].shape == outputs["nc"].shape == (B, d)
    assert outputs["noise"].shape == (B, cfg.horizon, 2)
    assert outputs["distance"].shape == (B,)
    assert all(v.dtype == jnp.float32 for v in outputs.values())
    assert all(bool(jnp.all(jnp.isfinite(v))) for v in outputs.values())
    np.testing.assert_array_equal(outputs["nc"], outputs["goal_feat"])  # nc_site="goal_encoder"


def test_masked_goal_is_ignored(params, outputs, fns):
    """Goal masked (sample 1): z does not change when the goal feature does; the others do."""
    other = outputs["goal_feat"] + 3.0
    mask = jnp.array([False, True, False])
    z_other = fns["aggregate_context"](params, outputs["feats"], other, mask)
    np.testing.assert_allclose(z_other[1], outputs["z"][1], atol=1e-5)
    assert not np.allclose(z_other[0], outputs["z"][0])
    assert not np.allclose(z_other[2], outputs["z"][2])


def test_encode_context_composes_and_key_switches_training(cfg, params, batch, outputs):
    @jax.jit
    def both(params, key):
        args = (params, cfg, batch["obs_ctx"], batch["goal"], batch["goal_mask"])
        return P.encode_context(*args), P.encode_context(*args, key=key)

    (z, goal_feat), (z_train, _) = both(params, jax.random.key(7))
    np.testing.assert_allclose(z, outputs["z"], atol=1e-5)
    np.testing.assert_allclose(goal_feat, outputs["goal_feat"], atol=1e-5)
    assert not np.allclose(z_train, z, atol=1e-3)  # dropout / drop-connect on only with a key
    (z_again, _), (z_train_again, _) = both(params, jax.random.key(7))
    np.testing.assert_array_equal(z_again, z)
    np.testing.assert_array_equal(z_train_again, z_train)


def test_each_encoder_is_stochastic_only_with_a_key(cfg, params, batch, outputs):
    """The encoders' own dropout and drop-connect (not only the transformer's) switch on
    with a key: each encoder alone differs from its deterministic output, repeatably."""
    frames, goal = batch["obs_ctx"][:, -1], batch["goal"]

    @jax.jit
    def run(params, key):
        obs = P.encode_obs(params, cfg, frames, key=key)
        return obs, P.encode_goal(params, cfg, frames, goal, key=key)

    obs, goal_feat = run(params, jax.random.key(5))
    np.testing.assert_allclose(
        P.encode_obs(params, cfg, frames), outputs["feats"][:, -1], atol=1e-5
    )
    assert not np.allclose(obs, outputs["feats"][:, -1], atol=1e-4)
    assert not np.allclose(goal_feat, outputs["goal_feat"], atol=1e-4)
    again = run(params, jax.random.key(5))
    np.testing.assert_array_equal(again[0], obs)
    np.testing.assert_array_equal(again[1], goal_feat)


def test_bfloat16_compute_close_to_float32(cfg, params, batch, outputs):
    bf16 = dataclasses.replace(cfg, compute_dtype="bfloat16")

    @jax.jit
    def run(params, frames, z):
        feats = P.encode_obs(params, bf16, frames)
        noise = P.predict_noise(params, bf16, batch["noisy"], batch["timestep"], z)
        return feats, noise

    frames = batch["obs_ctx"][:, 0]
    feats, noise = run(params, frames, outputs["z"])
    assert feats.dtype == noise.dtype == jnp.float32
    for got, want in ((feats, outputs["feats"][:, 0]), (noise, outputs["noise"])):
        rel = float(jnp.linalg.norm(got - want) / jnp.linalg.norm(want))
        assert 0.0 < rel < 0.08  # bf16 rounding shows, but stays small


def test_vint_policy_with_context_site_layernorm(cfg, batch):
    vint = dataclasses.replace(cfg, policy="vint", nc_site="context", nc_layernorm=True)
    params = P.init_policy(jax.random.key(2), vint)
    assert "action_head" in params and "noise_pred" not in params and "nc_norm" in params
    z = jax.random.normal(jax.random.key(3), (B, vint.encoding_size)) * 5.0 + 2.0
    goal_feat = jnp.zeros_like(z)
    actions, nc = jax.jit(
        lambda p, z, g: (P.predict_actions(p, vint, z), P.nc_features(p, vint, g, z))
    )(params, z, goal_feat)
    assert actions.shape == (B, vint.horizon, 2)
    # nc_site="context" picks z; a fresh LayerNorm (scale 1, bias 0) standardises each row.
    zc = np.asarray(z, np.float64)
    want = (zc - zc.mean(-1, keepdims=True)) / np.sqrt(zc.var(-1, keepdims=True) + 1e-5)
    np.testing.assert_allclose(nc, want, atol=1e-4)
    with pytest.raises(ValueError, match="nomad"):
        P.predict_noise(params, vint, batch["noisy"], batch["timestep"], z)


def test_goal_encoder_swap(params, cfg):
    enc = jax.tree.map(lambda a: np.asarray(a) + 1.0, P.goal_encoder_params(params))
    swapped = P.with_goal_encoder(params, enc)
    assert swapped["goal_encoder"] is enc and swapped["obs_encoder"] is params["obs_encoder"]
    assert params["goal_encoder"] is not enc  # the input is not modified
    with pytest.raises(ValueError, match="goal encoder"):
        P.with_goal_encoder(params, params["obs_encoder"])  # 3-channel stem: wrong shapes


@pytest.mark.parametrize(
    ("field", "value"),
    [("policy", "gnm"), ("nc_site", "decoder"), ("compute_dtype", "float16"), ("horizon", 7)],
)
def test_bad_config_names_the_field(cfg, field, value):
    with pytest.raises(ValueError, match=f"model.{field}"):
        P.check_config(dataclasses.replace(cfg, **{field: value}))


def test_bad_images_raise(params, cfg):
    with pytest.raises(ValueError, match="uint8"):
        P.encode_obs(params, cfg, jnp.zeros((2, 16, 16, 3), jnp.float32))
    with pytest.raises(ValueError, match="context_size"):
        P.aggregate_context(params, cfg, jnp.zeros((2, 3, 32)), jnp.zeros((2, 32)), jnp.zeros(2))


def test_model_summary_command(capsys):
    from orion_jax.cli import main

    assert main(["model", "summary", "--preset", "tiny"]) == 0
    out = capsys.readouterr().out
    assert "4,007,548" in out and "3,849,538" in out and "15,697,915" in out
    # the tiny total, as test_parameter_tree_and_counts counts it
    tiny_total = P.shape_param_counts(preset("tiny").model)["total"]
    assert f"{tiny_total:,}" in out and "stages=2" in out
