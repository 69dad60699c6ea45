"""Depthwise 2-D convolution ("SAME" padding) with a choice of filter-gradient lowering.

The forward pass is one ``lax.conv_general_dilated`` with ``feature_group_count = C``. JAX
differentiates its filter as a ``batch_group_count = C`` convolution, which XLA's CPU and
CUDA back ends run as a dense convolution: C times the FLOPs of the forward pass (XLA's
cost analysis of EfficientNet-B0's encoder gradient at 96x96 counts 3.85 GFLOP per image
against 0.15 forward; jax-ml/jax#13800 reports the same on CUDA). ``filter_grad`` picks how
the filter gradient is computed instead:

- ``"xla"``: JAX's own rule (the dense batch-grouped convolution);
- ``"taps"``: one multiply-and-sum over batch and space per kernel tap, on the padded
  input shifted by that tap (forward FLOPs, k*k reads of the activations);
- ``"grouped"``: the same sum as one feature-grouped convolution with batch and channel
  swapped: the padded input as one image of C*B channels in C groups, the output gradient
  as its C filters of size Ho x Wo, dilated by the stride.

The input gradient is JAX's own in every case (the transpose of the forward pass). The
forward pass itself is picked by ``forward``:

- ``"conv"``: one ``lax.conv_general_dilated`` with ``feature_group_count = C`` (cuDNN's
  depthwise kernels on the GPU);
- ``"taps"``: the sum over the k*k taps of the padded input, shifted by the tap and strided,
  times that tap's per-channel weight, accumulated in float32: only elementwise work and
  slices, which XLA fuses into one loop over the output (its transpose, the input
  gradient, likewise into pads and adds).

All modes agree to float rounding (``tests/test_nn.py``); which is fastest is measured per
device by ``experiments/bench_policy.py --parts depthwise``.
"""

from __future__ import annotations

import functools

import flax.linen as nn
import jax
import jax.numpy as jnp
from jax import lax

from orion_jax.choices import check_choice
from orion_jax.nn.config import DEPTHWISE_FORWARDS as FORWARDS
from orion_jax.nn.config import DEPTHWISE_GRADS as FILTER_GRADS

_DIMS = ("NHWC", "HWIO", "NHWC")


def same_pads(size: int, kernel: int, stride: int) -> tuple[int, int]:
    """(low, high) padding of one spatial axis under "SAME": output ceil(size / stride)."""
    out = -(-size // stride)
    total = max((out - 1) * stride + kernel - size, 0)
    return total // 2, total - total // 2


def _padded(x: jax.Array, kernel: int, stride: int) -> jax.Array:
    (t, b), (lft, r) = (same_pads(x.shape[a], kernel, stride) for a in (1, 2))
    return jnp.pad(x, ((0, 0), (t, b), (lft, r), (0, 0)))


def _tap(xp: jax.Array, i: int, j: int, ho: int, wo: int, stride: int) -> jax.Array:
    """The padded input under kernel tap (i, j): [B, Ho, Wo, C], strided like the output."""
    b, _, _, c = xp.shape
    end = (b, i + (ho - 1) * stride + 1, j + (wo - 1) * stride + 1, c)
    return lax.slice(xp, (0, i, j, 0), end, (1, stride, stride, 1))


def _forward(x: jax.Array, w: jax.Array, stride: int, forward: str = "conv") -> jax.Array:
    if forward == "taps":
        k = w.shape[0]
        xp = _padded(x, k, stride)
        ho, wo = -(-x.shape[1] // stride), -(-x.shape[2] // stride)
        w32 = w.astype(jnp.float32)
        out = sum(
            _tap(xp, i, j, ho, wo, stride).astype(jnp.float32) * w32[i, j, 0]
            for i in range(k)
            for j in range(k)
        )
        return out.astype(x.dtype)
    pads = [same_pads(x.shape[a], w.shape[a - 1], stride) for a in (1, 2)]
    return lax.conv_general_dilated(
        x, w, (stride, stride), pads, dimension_numbers=_DIMS, feature_group_count=x.shape[-1]
    )


def _filter_grad_taps(x: jax.Array, g: jax.Array, kernel: int, stride: int) -> jax.Array:
    """dW [k, k, 1, C] as k*k sums over (batch, rows, cols) of shifted input x gradient."""
    xp = _padded(x, kernel, stride)
    _, ho, wo, c = g.shape
    g32 = g.astype(jnp.float32)
    taps = []
    for i in range(kernel):
        for j in range(kernel):
            patch = _tap(xp, i, j, ho, wo, stride)
            taps.append(jnp.sum(patch.astype(jnp.float32) * g32, axis=(0, 1, 2)))
    return jnp.stack(taps).reshape(kernel, kernel, 1, c)


def _filter_grad_grouped(x: jax.Array, g: jax.Array, kernel: int, stride: int) -> jax.Array:
    """dW [k, k, 1, C] as one feature-grouped convolution (batch and channels swapped)."""
    xp = _padded(x, kernel, stride)
    b, hp, wp, c = xp.shape
    # one image whose channel index is c * B + b: group c holds channel c of every sample
    lhs = jnp.transpose(xp, (1, 2, 3, 0)).reshape(1, hp, wp, c * b)
    rhs = jnp.transpose(g, (1, 2, 0, 3))  # [Ho, Wo, B (in per group), C (out)]
    out = lax.conv_general_dilated(
        lhs,
        rhs,
        (1, 1),
        "VALID",
        rhs_dilation=(stride, stride),
        dimension_numbers=_DIMS,
        feature_group_count=c,
        preferred_element_type=jnp.float32,
    )
    return out.reshape(kernel, kernel, 1, c)


@functools.partial(jax.custom_vjp, nondiff_argnums=(2, 3, 4))
def depthwise_conv(
    x: jax.Array, w: jax.Array, stride: int, filter_grad: str, forward: str = "conv"
) -> jax.Array:
    """x [B, H, W, C], w [k, k, 1, C] -> [B, ceil(H/s), ceil(W/s), C] ("SAME", stride s)."""
    return _forward(x, w, stride, forward)


def _fwd(x, w, stride, filter_grad, forward):
    return _forward(x, w, stride, forward), (x, w)


def _bwd(stride, filter_grad, forward, res, g):
    x, w = res
    _, input_vjp = jax.vjp(lambda x_: _forward(x_, w, stride, forward), x)
    (gx,) = input_vjp(g)
    if filter_grad == "xla":  # JAX's rule for the grouped convolution
        _, filter_vjp = jax.vjp(lambda w_: _forward(x, w_, stride), w)
        (gw,) = filter_vjp(g)
    elif filter_grad == "taps":
        gw = _filter_grad_taps(x, g, w.shape[0], stride)
    else:
        gw = _filter_grad_grouped(x, g, w.shape[0], stride)
    return gx, gw.astype(w.dtype)


depthwise_conv.defvjp(_fwd, _bwd)


class DepthwiseConv(nn.Module):
    """Bias-free depthwise conv; its parameter ``kernel`` [k, k, 1, C] is ``nn.Conv``'s."""

    kernel: int
    stride: int = 1
    filter_grad: str = "taps"
    dtype: jnp.dtype = jnp.float32
    forward: str = "conv"

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        check_choice("model.depthwise_grad", self.filter_grad, FILTER_GRADS)
        check_choice("model.depthwise_forward", self.forward, FORWARDS)
        c = x.shape[-1]
        w = self.param(
            "kernel", nn.initializers.lecun_normal(), (self.kernel, self.kernel, 1, c), jnp.float32
        )
        return depthwise_conv(
            x.astype(self.dtype), w.astype(self.dtype), self.stride, self.filter_grad, self.forward
        )
