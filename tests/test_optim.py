"""AdamW, schedule, clipping and EMA against hand-worked and float64 numpy values."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from orion_jax.optim import (
    AdamWState,
    adamw_init,
    adamw_update,
    clip_by_global_norm,
    ema_decay,
    ema_update,
    global_norm,
    lr_at,
    make_optimizer,
)
from orion_jax.optim_config import OptimConfig


def _numpy_adamw(p, grads_seq, lrs, wd, b1=0.9, b2=0.999, eps=1e-8):
    """Textbook AdamW in float64: bias-corrected m_hat / v_hat, decay on the pre-step weights."""
    p = np.asarray(p, np.float64)
    m = np.zeros_like(p)
    v = np.zeros_like(p)
    for t, (g, lr) in enumerate(zip(grads_seq, lrs), start=1):
        g = np.asarray(g, np.float64)
        m = b1 * m + (1 - b1) * g
        v = b2 * v + (1 - b2) * g**2
        m_hat = m / (1 - b1**t)
        v_hat = v / (1 - b2**t)
        p = p - lr * (m_hat / (np.sqrt(v_hat) + eps) + wd * p)
    return p


def test_first_step_on_quadratic_matches_hand_value():
    # f(p) = 0.5 * sum(a p^2), g = a p. Step 1: m_hat = g, v_hat = g^2, so
    # p1 = p0 (1 - lr wd) - lr g / (|g| + eps)  with lr = 0.1, wd = 0.01, g = [2, -1, 2].
    p0 = jnp.array([1.0, -2.0, 0.5])
    a = jnp.array([2.0, 0.5, 4.0])
    g = a * p0
    p1, state = adamw_update(g, adamw_init(p0), p0, lr=0.1, weight_decay=0.01)
    np.testing.assert_allclose(np.asarray(p1), [0.899, -1.898, 0.3995], atol=1e-6)
    assert int(state.step) == 1
    np.testing.assert_allclose(np.asarray(state.mu), 0.1 * np.asarray(g), rtol=1e-6)
    np.testing.assert_allclose(np.asarray(state.nu), 0.001 * np.asarray(g) ** 2, rtol=1e-6)


def test_weight_decay_is_decoupled():
    p = {"w": jnp.array([2.0, -3.0]), "b": jnp.array(1.5)}
    zero = jax.tree_util.tree_map(jnp.zeros_like, p)
    new, _ = adamw_update(zero, adamw_init(p), p, lr=0.1, weight_decay=0.5)
    # zero gradient: the Adam term is 0 / (0 + eps) = 0, only p (1 - lr wd) = 0.95 p remains
    np.testing.assert_allclose(np.asarray(new["w"]), [1.9, -2.85], rtol=1e-6)
    np.testing.assert_allclose(float(new["b"]), 1.425, rtol=1e-6)


def test_several_steps_match_numpy_float64():
    rng = np.random.default_rng(0)
    a = rng.uniform(0.5, 3.0, size=5)
    p0 = np.asarray(rng.normal(size=5), np.float32)
    p = jnp.asarray(p0)
    state = adamw_init(p)
    lrs = [0.05, 0.03, 0.02, 0.02, 0.01, 0.005]
    grads_seq = []
    for lr in lrs:
        # gradient of a non-quadratic loss at the current weights; numpy replays the sequence
        g = a * np.asarray(p, np.float64) + 0.1 * np.sin(np.asarray(p, np.float64))
        grads_seq.append(g)
        p, state = adamw_update(jnp.asarray(g, jnp.float32), state, p, lr=lr, weight_decay=0.1)
    p_ref = _numpy_adamw(p0, grads_seq, lrs, 0.1)
    np.testing.assert_allclose(np.asarray(p), p_ref, rtol=1e-5, atol=1e-6)
    assert int(state.step) == len(lrs)


def test_bf16_grads_keep_float32_state():
    params = {"w": jnp.ones((3,), jnp.float32)}
    grads = {"w": jnp.full((3,), 0.5, jnp.bfloat16)}
    init_fn, update_fn = make_optimizer(OptimConfig(lr=1e-2, warmup_steps=0), total_steps=10)
    new, opt, info = update_fn(grads, init_fn(params), params)
    assert new["w"].dtype == jnp.float32
    assert opt.mu["w"].dtype == jnp.float32 and opt.nu["w"].dtype == jnp.float32
    assert set(info) == {"lr", "grad_norm"}


@pytest.mark.parametrize(
    ("step", "expected"),
    [(0, 0.0), (5, 5e-4), (10, 1e-3), (60, 5e-4), (110, 0.0), (500, 0.0)],
)
def test_cosine_schedule_values(step, expected):
    # warm-up 10 steps to 1e-3, cosine to 0 at 110: the middle (60) is half of base
    lr = lr_at(step, base_lr=1e-3, warmup_steps=10, total_steps=110)
    assert float(lr) == pytest.approx(expected, abs=1e-9)


def test_schedule_final_fraction_constant_and_traced():
    kw = {"warmup_steps": 10, "total_steps": 110, "final_lr_frac": 0.1}
    assert float(lr_at(60, base_lr=1e-3, **kw)) == pytest.approx(5.5e-4, rel=1e-6)
    assert float(lr_at(110, base_lr=1e-3, **kw)) == pytest.approx(1e-4, rel=1e-6)
    assert float(lr_at(300, base_lr=1e-3, **kw)) == pytest.approx(1e-4, rel=1e-6)
    const = lr_at(50, base_lr=1e-3, warmup_steps=10, total_steps=110, schedule="constant")
    assert float(const) == pytest.approx(1e-3, rel=1e-6)
    # traced step and traced base_lr under jit + vmap
    sched = jax.jit(
        jax.vmap(lambda s, b: lr_at(s, base_lr=b, warmup_steps=10, total_steps=110), (0, None))
    )
    np.testing.assert_allclose(np.asarray(sched(jnp.array([5, 60]), 2e-3)), [1e-3, 1e-3], rtol=1e-6)
    with pytest.raises(ValueError, match="optim.schedule"):
        lr_at(0, base_lr=1e-3, warmup_steps=0, total_steps=10, schedule="linear")


def test_clip_by_global_norm():
    grads = {"a": jnp.array([3.0, 4.0]), "b": jnp.zeros((2, 2))}
    assert float(global_norm(grads)) == pytest.approx(5.0)
    clipped, norm = clip_by_global_norm(grads, 1.0)
    assert float(norm) == pytest.approx(5.0)
    np.testing.assert_allclose(np.asarray(clipped["a"]), [0.6, 0.8], rtol=1e-6)
    kept, _ = clip_by_global_norm(grads, 10.0)
    np.testing.assert_array_equal(np.asarray(kept["a"]), [3.0, 4.0])
    zero, norm0 = clip_by_global_norm({"a": jnp.zeros(3)}, 1.0)
    assert float(norm0) == 0.0 and not np.any(np.isnan(np.asarray(zero["a"])))


def test_ema_decay_values():
    # 1 - (1 + step)^-0.75: 0 at step 0, 1 - 2^-0.75 at 1, 1 - 11^-0.75 at 10, capped at 1e6
    assert float(ema_decay(0)) == 0.0
    assert float(ema_decay(1)) == pytest.approx(0.40539644, abs=1e-6)
    assert float(ema_decay(10)) == pytest.approx(0.83443997, abs=1e-6)
    assert float(ema_decay(1_000_000)) == pytest.approx(0.9999, abs=1e-7)
    steps = (2, 100, 12345, 200_000)  # the formula, its cap reached at step ~2.15e5
    want = [min(1 - (1 + s) ** -0.75, 0.9999) for s in steps]
    np.testing.assert_allclose([float(ema_decay(s)) for s in steps], want, rtol=1e-6)
    ema = ema_update({"w": jnp.zeros(2)}, {"w": jnp.ones(2)}, 1)
    np.testing.assert_allclose(np.asarray(ema["w"]), [2**-0.75] * 2, rtol=1e-6)
    first = ema_update({"w": jnp.zeros(2)}, {"w": jnp.full(2, 3.0)}, 0)
    np.testing.assert_allclose(np.asarray(first["w"]), [3.0, 3.0])  # step 0 copies


def test_vmap_update_over_learning_rates():
    p = jnp.array([1.0, -1.0, 2.0])
    g = jnp.array([0.3, -0.2, 0.1])
    state = adamw_init(p)
    lrs = jnp.array([0.0, 0.01, 0.1])
    batched = jax.vmap(lambda lr: adamw_update(g, state, p, lr=lr, weight_decay=0.1)[0])(lrs)
    for i, lr in enumerate([0.0, 0.01, 0.1]):
        single, _ = adamw_update(g, state, p, lr=lr, weight_decay=0.1)
        np.testing.assert_allclose(np.asarray(batched[i]), np.asarray(single), rtol=1e-6)
    np.testing.assert_array_equal(np.asarray(batched[0]), np.asarray(p))

    init_fn, update_fn = make_optimizer(OptimConfig(lr=0.1, warmup_steps=0), total_steps=5)
    run = jax.jit(jax.vmap(lambda s: update_fn(g, init_fn(p), p, lr_scale=s)[2]["lr"]))
    np.testing.assert_allclose(np.asarray(run(jnp.array([1.0, 0.5]))), [0.1, 0.05], rtol=1e-6)


def test_make_optimizer_clips_then_schedules():
    cfg = OptimConfig(lr=0.1, weight_decay=0.0, warmup_steps=2, clip_norm=1.0)
    init_fn, update_fn = make_optimizer(cfg, total_steps=10)
    params = {"w": jnp.array([1.0, 1.0])}
    opt = init_fn(params)
    assert isinstance(opt, AdamWState)
    grads = {"w": jnp.array([30.0, 40.0])}
    p1, opt, info = update_fn(grads, opt, params)
    assert float(info["grad_norm"]) == pytest.approx(50.0)
    assert float(info["lr"]) == 0.0  # warm-up starts at 0
    np.testing.assert_array_equal(np.asarray(p1["w"]), [1.0, 1.0])
    p2, opt, info = update_fn(grads, opt, p1)
    assert float(info["lr"]) == pytest.approx(0.05)  # step 1 of a 2-step warm-up
    # clipped grads [0.6, 0.8] twice: m_hat = g, v_hat = g^2 -> each weight moves by lr
    np.testing.assert_allclose(np.asarray(p2["w"]), [0.95, 0.95], rtol=1e-6)
    # Adam's step is scale-free, so the clip shows in the moments: two clipped gradients give
    # mu = (1 - b1^2) g and nu = (1 - b2^2) g^2 with g = [0.6, 0.8], not [30, 40]
    g = np.array([0.6, 0.8])
    np.testing.assert_allclose(np.asarray(opt.mu["w"]), (1 - cfg.b1**2) * g, rtol=1e-5)
    np.testing.assert_allclose(np.asarray(opt.nu["w"]), (1 - cfg.b2**2) * g**2, rtol=1e-5)
    with pytest.raises(ValueError, match="optim.schedule"):
        make_optimizer(OptimConfig(schedule="step"), total_steps=10)
