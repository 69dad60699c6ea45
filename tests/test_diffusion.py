"""DDPM schedule / step / sampler and the action representation against float64 numpy."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from orion_jax.diffusion import (
    ActionStats,
    action_stats_from_config,
    add_noise,
    ddpm_posterior,
    ddpm_step,
    deltas_to_waypoints,
    diffusion_loss_terms,
    make_schedule,
    normalize_actions,
    normalize_deltas,
    sample,
    scale_waypoints,
    to_local_frame,
    unnormalize_actions,
    unnormalize_deltas,
    unscale_waypoints,
    waypoints_to_deltas,
)
from orion_jax.diffusion_config import DiffusionConfig
from orion_jax.optim import adamw_init, adamw_update, lr_at

# REFERENCE sec. 10: the betas the public PyTorch NoMaD uses for T = 10.
REFERENCE_BETAS = [
    0.027907, 0.075494, 0.124396, 0.17719, 0.237282,
    0.309883, 0.404003, 0.536998, 0.743829, 0.999,
]  # fmt: skip


def _np_schedule(steps):
    """squaredcos_cap_v2 in float64 (REFERENCE sec. 3)."""
    abar = [math.cos((s / steps + 0.008) / 1.008 * math.pi / 2) ** 2 for s in range(steps + 1)]
    betas = np.array([min(1 - abar[i + 1] / abar[i], 0.999) for i in range(steps)])
    return betas, np.cumprod(1 - betas)


def _np_step(abar, eps, t, x):
    """Reverse-step mean and std in float64, written straight from REFERENCE sec. 3."""
    a_t = abar[t]
    a_prev = abar[t - 1] if t > 0 else 1.0
    alpha = a_t / a_prev
    beta = 1 - alpha
    x0 = np.clip((x - np.sqrt(1 - a_t) * eps) / np.sqrt(a_t), -1, 1)
    mean = np.sqrt(a_prev) * beta / (1 - a_t) * x0 + np.sqrt(alpha) * (1 - a_prev) / (1 - a_t) * x
    var = max((1 - a_prev) / (1 - a_t) * beta, 1e-20)
    return mean, (np.sqrt(var) if t > 0 else 0.0)


def test_schedule_matches_float64_and_reference_betas():
    sched = make_schedule(10)
    betas, abar = _np_schedule(10)
    np.testing.assert_allclose(np.asarray(sched.betas), betas, atol=1e-6)
    np.testing.assert_allclose(np.asarray(sched.alphas), 1 - betas, atol=1e-6)
    np.testing.assert_allclose(np.asarray(sched.alphas_cumprod), abar, atol=1e-6)
    np.testing.assert_allclose(np.asarray(sched.betas), REFERENCE_BETAS, atol=1e-6)
    assert sched.betas.dtype == jnp.float32 and sched.num_steps == 10
    with pytest.raises(ValueError, match="num_train_steps"):
        make_schedule(0)


def test_add_noise_matches_float64():
    sched = make_schedule(10)
    _, abar = _np_schedule(10)
    rng = np.random.default_rng(0)
    x0 = rng.uniform(-1, 1, (4, 8, 2)).astype(np.float32)
    eps = rng.normal(size=(4, 8, 2)).astype(np.float32)
    t = np.array([0, 3, 7, 9])
    got = add_noise(sched, jnp.asarray(x0), jnp.asarray(eps), jnp.asarray(t))
    want = np.sqrt(abar[t])[:, None, None] * x0 + np.sqrt(1 - abar[t])[:, None, None] * eps
    np.testing.assert_allclose(np.asarray(got), want, atol=1e-6)


def test_ddpm_step_matches_float64_for_every_t():
    sched = make_schedule(10)
    _, abar = _np_schedule(10)
    rng = np.random.default_rng(1)
    x = rng.normal(size=(3, 8, 2)).astype(np.float32)
    eps = rng.normal(size=(3, 8, 2)).astype(np.float32)
    step = jax.jit(lambda t, k: ddpm_step(sched, jnp.asarray(eps), t, jnp.asarray(x), k))
    posterior = jax.jit(lambda t: ddpm_posterior(sched, jnp.asarray(eps), t, jnp.asarray(x)))
    for t in range(10):
        mean, std = posterior(jnp.int32(t))  # t traced
        want_mean, want_std = _np_step(abar, eps.astype(np.float64), t, x.astype(np.float64))
        np.testing.assert_allclose(np.asarray(mean), want_mean, atol=1e-6, err_msg=f"t={t}")
        np.testing.assert_allclose(np.asarray(std), want_std, atol=1e-6, err_msg=f"t={t}")
        key = jax.random.key(t)
        z = np.asarray(jax.random.normal(key, x.shape))  # the documented noise draw
        got = np.asarray(step(jnp.int32(t), key))  # t traced
        np.testing.assert_allclose(got, want_mean + want_std * z, atol=1e-5, err_msg=f"t={t}")
    # per-sample t: each sample follows its own step
    ts = np.array([0, 4, 9])
    mean, std = posterior(jnp.asarray(ts, jnp.int32))
    for i, t in enumerate(ts):
        want_mean, want_std = _np_step(abar, eps[i].astype(np.float64), t, x[i].astype(np.float64))
        np.testing.assert_allclose(np.asarray(mean[i]), want_mean, atol=1e-6)
        np.testing.assert_allclose(np.asarray(std[i]), want_std, atol=1e-6)


def _oracle(sched, target):
    """A denoiser that predicts exactly the noise taking ``target`` [N, H, A] to x."""

    def fn(x, t, cond):
        abar = sched.alphas_cumprod[t][:, None, None]
        return (x - jnp.sqrt(abar) * target(cond)) / jnp.sqrt(1 - abar)

    return fn


def test_sampler_shapes_determinism_and_conditioning():
    sched = make_schedule(10)
    targets = jnp.stack([jnp.full((8, 2), v) for v in (-0.5, 0.1, 0.7)])  # cond [B=3, 8, 2]
    run = jax.jit(lambda c, k: sample(_oracle(sched, lambda cc: cc), sched, c, k))
    a = run(targets, jax.random.key(0))
    assert a.shape == (3, 8, 8, 2)
    # an exact x0 predictor lands every sample of observation b on its own target
    np.testing.assert_allclose(
        np.asarray(a), np.broadcast_to(np.asarray(targets)[:, None], a.shape), atol=1e-5
    )

    noisy = jax.jit(lambda c, k: sample(lambda x, t, cc: 0.3 * x, sched, c, k))
    b1, b2 = noisy(targets, jax.random.key(1)), noisy(targets, jax.random.key(1))
    b3 = noisy(targets, jax.random.key(2))
    np.testing.assert_array_equal(np.asarray(b1), np.asarray(b2))
    assert np.abs(np.asarray(b1) - np.asarray(b3)).max() > 1e-2
    assert np.abs(np.asarray(b1[:, 0]) - np.asarray(b1[:, 1])).max() > 1e-2  # samples differ

    # unrolling the loop (wholly, or 3 steps per iteration with a remainder) keeps the samples
    for unroll in (10, 3):
        fn = jax.jit(lambda c, k, u=unroll: sample(lambda x, t, cc: 0.3 * x, sched, c, k, unroll=u))
        np.testing.assert_allclose(np.asarray(fn(targets, jax.random.key(1))), b1, atol=1e-6)
    with pytest.raises(ValueError, match="sampler_unroll"):
        sample(lambda x, t, cc: x, sched, targets, jax.random.key(0), unroll=0)


def test_loss_mask_divides_by_valid_count():
    sched = make_schedule(10)
    x0 = jax.random.uniform(jax.random.key(3), (3, 8, 2), minval=-1, maxval=1)
    offset = jnp.array([0.5, 3.0, 1.0])
    # oracle noise + a per-sample offset c -> that sample's squared error is exactly c^2
    oracle = _oracle(sched, lambda _: x0)

    def fn(x, t, cond):
        return oracle(x, t, cond) + cond[:, None, None]

    loss = jax.jit(lambda m: diffusion_loss_terms(fn, sched, x0, offset, jax.random.key(4), m))
    assert float(loss(jnp.array([1.0, 0.0, 1.0]))) == pytest.approx((0.25 + 1.0) / 2, rel=1e-4)
    assert float(loss(None)) == pytest.approx((0.25 + 9.0 + 1.0) / 3, rel=1e-4)
    assert float(loss(jnp.zeros(3))) == 0.0


def test_action_normalisation_hand_example_and_round_trip():
    stats = ActionStats.default()
    wp = jnp.array([[1.0, 0.0], [2.0, 1.0], [2.5, 3.0]])
    np.testing.assert_allclose(np.asarray(waypoints_to_deltas(wp)), [[1, 0], [1, 1], [0.5, 2]])
    # x: 2 (d + 2.5) / 7.5 - 1,  y: 2 (d + 4) / 8 - 1 = d / 4
    want = [[-1 / 15, 0.0], [-1 / 15, 0.25], [-0.2, 0.5]]
    np.testing.assert_allclose(np.asarray(normalize_actions(wp, stats)), want, atol=1e-6)
    np.testing.assert_allclose(np.asarray(normalize_deltas(jnp.array([-2.5, 4.0]), stats)), [-1, 1])
    rng = np.random.default_rng(5)
    wps = jnp.asarray(rng.normal(size=(4, 6, 8, 2)), jnp.float32)
    back = unnormalize_actions(normalize_actions(wps, stats), stats)
    np.testing.assert_allclose(np.asarray(back), np.asarray(wps), atol=1e-5)
    d = jnp.asarray(rng.normal(size=(5, 2)), jnp.float32)
    np.testing.assert_allclose(
        np.asarray(unnormalize_deltas(normalize_deltas(d, stats), stats)), d, atol=1e-6
    )
    np.testing.assert_allclose(
        np.asarray(deltas_to_waypoints(waypoints_to_deltas(wps))), wps, atol=1e-5
    )
    cfg_stats = action_stats_from_config(DiffusionConfig())
    np.testing.assert_array_equal(cfg_stats.min, stats.min)
    with pytest.raises(ValueError, match="action_max"):
        action_stats_from_config(DiffusionConfig(action_min=(0.0, 0.0), action_max=(1.0, 0.0)))


def test_local_frame_and_scaling_hand_example():
    # robot at (1, 2) facing +y: the point one metre ahead is (1, 0), the one to its left (0, 1)
    world = jnp.array([[1.0, 3.0], [0.0, 2.0], [3.0, 2.0]])
    local = to_local_frame(world, jnp.array([1.0, 2.0]), jnp.pi / 2)
    np.testing.assert_allclose(np.asarray(local), [[1, 0], [0, 1], [0, -2]], atol=1e-6)
    # batched robots
    origins = jnp.array([[0.0, 0.0], [1.0, 2.0]])
    both = to_local_frame(jnp.stack([world, world]), origins, jnp.array([0.0, jnp.pi / 2]))
    np.testing.assert_allclose(np.asarray(both[0]), np.asarray(world), atol=1e-6)
    np.testing.assert_allclose(np.asarray(both[1]), np.asarray(local), atol=1e-6)
    scaled = scale_waypoints(local, metric_waypoint_spacing=0.25, waypoint_spacing=2)
    np.testing.assert_allclose(np.asarray(scaled), [[2, 0], [0, 2], [0, -4]], atol=1e-6)
    np.testing.assert_allclose(np.asarray(unscale_waypoints(scaled, 0.25, 2)), local, atol=1e-6)


# --- a tiny denoiser learns a two-mode trajectory distribution --------------------------------

_H = 8
_STATS = ActionStats(np.array([0.0, -1.0], np.float32), np.array([2.0, 1.0], np.float32))
_STEPS_I = np.arange(1, _H + 1, dtype=np.float32)


def _two_mode_batch(key, n):
    """Trajectories x = i, y = +-0.05 c i^2 (c ~ 1 +- 10%): curving left or right, normalised."""
    k_side, k_curv = jax.random.split(key)
    side = jnp.where(jax.random.bernoulli(k_side, 0.5, (n,)), 1.0, -1.0)
    curv = 0.05 * (1.0 + 0.1 * jax.random.normal(k_curv, (n,)))
    i = jnp.asarray(_STEPS_I)
    wp = jnp.stack([jnp.broadcast_to(i, (n, _H)), (side * curv)[:, None] * i**2], axis=-1)
    return normalize_actions(wp, _STATS)


def _mlp_init(key, widths=(2 * _H + 16, 256, 256, 256, 2 * _H)):
    layers = []
    for fan_in, fan_out in zip(widths[:-1], widths[1:]):
        key, k = jax.random.split(key)
        layers.append(
            (jax.random.normal(k, (fan_in, fan_out)) / np.sqrt(fan_in), jnp.zeros(fan_out))
        )
    return layers


def _mlp(layers, x, t, cond):
    freqs = jnp.exp(jnp.linspace(0.0, np.log(100.0), 8)) / 10.0
    angles = t[:, None].astype(jnp.float32) * freqs
    h = jnp.concatenate([x.reshape(x.shape[0], -1), jnp.sin(angles), jnp.cos(angles)], axis=-1)
    for w, b in layers[:-1]:
        h = jax.nn.silu(h @ w + b)
    w, b = layers[-1]
    return (h @ w + b).reshape(x.shape)


def test_tiny_denoiser_learns_two_modes():
    sched = make_schedule(10)
    num_steps = 600

    def train_step(carry, key):
        params, opt = carry
        k_data, k_loss = jax.random.split(key)
        x0 = _two_mode_batch(k_data, 256)

        def loss_fn(p):
            return diffusion_loss_terms(lambda x, t, c: _mlp(p, x, t, c), sched, x0, None, k_loss)

        loss, grads = jax.value_and_grad(loss_fn)(params)
        lr = lr_at(opt.step, base_lr=3e-3, warmup_steps=50, total_steps=num_steps)
        params, opt = adamw_update(grads, opt, params, lr=lr, weight_decay=0.0)
        return (params, opt), loss

    @jax.jit
    def train(key):
        params = _mlp_init(key)
        keys = jax.random.split(jax.random.fold_in(key, 1), num_steps)
        (params, _), losses = jax.lax.scan(train_step, (params, adamw_init(params)), keys)
        return params, losses

    params, losses = train(jax.random.key(0))
    assert float(losses[-50:].mean()) < 0.5 * float(losses[:10].mean())

    draw = jax.jit(
        lambda p, k: sample(
            lambda x, t, c: _mlp(p, x, t, c), sched, jnp.zeros((1, 1)), k, num_samples=256
        )
    )
    wp = np.asarray(unnormalize_actions(draw(params, jax.random.key(7))[0], _STATS))
    rms = {
        side: np.sqrt(
            ((wp - np.stack([_STEPS_I, side * 0.05 * _STEPS_I**2], -1)) ** 2).sum(-1).mean(-1)
        )
        for side in (1.0, -1.0)
    }
    near_left, near_right = rms[1.0] < 1.0, rms[-1.0] < 1.0  # the two modes are 3.3 apart (RMS)
    assert near_left.mean() >= 0.2 and near_right.mean() >= 0.2, (
        near_left.mean(),
        near_right.mean(),
    )
    between = ~(near_left | near_right)
    assert between.mean() < 0.1, between.mean()
