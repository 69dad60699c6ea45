"""The jaxpr FLOP counter (experiments/flop_count.py) against hand-worked counts."""

import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "experiments"))

import flop_count  # noqa: E402


def _conv(x, w, groups=1, stride=1):
    return jax.lax.conv_general_dilated(
        x, w, (stride, stride), "SAME", dimension_numbers=("NHWC", "HWIO", "NHWC"),
        feature_group_count=groups,
    )  # fmt: skip


def test_dense_and_conv_forward_counts():
    x = jnp.ones((2, 8, 8, 4))
    w = jnp.ones((3, 3, 4, 6))  # 4 -> 6 channels, 3x3, stride 2: out 2x4x4x6
    m = jnp.ones((6, 5))
    count = flop_count.matrix_flops(lambda a: _conv(a, w, stride=2) @ m, x)
    conv = 2 * (2 * 4 * 4 * 6) * 9 * 4
    dot = 2 * (2 * 4 * 4 * 5) * 6
    assert count.by_primitive == {"conv_general_dilated": conv, "dot_general": dot}
    assert count.total == conv + dot


def test_depthwise_counts_one_input_feature_per_output():
    x = jnp.ones((1, 6, 6, 8))
    w = jnp.ones((3, 3, 1, 8))
    count = flop_count.matrix_flops(lambda a: _conv(a, w, groups=8), x)
    assert count.total == 2 * (6 * 6 * 8) * 9


def test_gradient_of_a_conv_counts_input_and_filter_gradients():
    """Backward of a conv = one conv for the input gradient and one for the filter gradient,
    each with the forward's multiply-adds (also for a depthwise conv, whose filter gradient
    XLA writes with batch groups)."""
    x = jnp.ones((2, 6, 6, 8))
    for w, groups in ((jnp.ones((3, 3, 8, 4)), 1), (jnp.ones((3, 3, 1, 8)), 8)):
        forward = flop_count.matrix_flops(lambda a, k, g=groups: _conv(a, k, g), x, w).total
        both = flop_count.matrix_flops(
            jax.grad(lambda a, k, g=groups: jnp.sum(_conv(a, k, g)), argnums=(0, 1)), x, w
        )
        assert both.total == 3 * forward


def test_gradient_of_a_strided_conv_leaves_out_the_inserted_zeros():
    """The input gradient of a stride-2 convolution is a convolution over the cotangent with
    zeros between its elements (lhs_dilation 2): with a 2x2 kernel each input element meets
    one real tap, so it has the forward's multiply-adds, not 4x them."""
    x = jnp.ones((2, 8, 8, 3))
    w = jnp.ones((2, 2, 3, 5))

    def conv(a, k):
        return jax.lax.conv_general_dilated(
            a, k, (2, 2), "VALID", dimension_numbers=("NHWC", "HWIO", "NHWC")
        )

    forward = flop_count.matrix_flops(conv, x, w).total
    assert forward == 2 * (2 * 4 * 4 * 5) * 4 * 3
    both = flop_count.matrix_flops(jax.grad(lambda a, k: jnp.sum(conv(a, k)), (0, 1)), x, w)
    assert both.total == 3 * forward


def test_scan_multiplies_by_length_and_cond_takes_the_costlier_branch():
    m = jnp.ones((4, 4))

    def body(c, _):
        return c @ m, None

    scanned = flop_count.matrix_flops(lambda c: jax.lax.scan(body, c, None, length=7)[0], m)
    assert scanned.total == 7 * 2 * 4 * 4 * 4

    def branchy(p, c):
        return jax.lax.cond(p, lambda v: v @ m @ m, lambda v: v @ m, c)

    counted = flop_count.matrix_flops(branchy, True, m)
    assert counted.total == 2 * (2 * 4 * 4 * 4)


def test_while_loop_is_counted_once_and_named():
    m = jnp.ones((4, 4))
    count = flop_count.matrix_flops(
        lambda c: jax.lax.while_loop(lambda s: s[0] < 3, lambda s: (s[0] + 1, s[1] @ m), (0, c)),
        m,
    )
    assert count.total == 2 * 4 * 4 * 4
    assert len(count.unbounded) == 1


@pytest.mark.parametrize("remat", [False, True])
def test_counts_through_jit_and_remat_from_shapes_only(remat):
    m = jax.ShapeDtypeStruct((16, 8), jnp.bfloat16)

    def f(a):
        g = jax.checkpoint(lambda v: v @ v.T) if remat else (lambda v: v @ v.T)
        return jax.jit(g)(a)

    assert flop_count.matrix_flops(f, m).total == 2 * 16 * 16 * 8
