"""GroupNorm (+ swish) with a hand-written backward pass that keeps only its input.

JAX differentiates Flax's ``nn.GroupNorm`` followed by swish by keeping what its forward
computed for the backward pass: at the paper size in bfloat16, for every normalised tensor
x, the float32 ``x - mean`` and ``x**2`` (group-shaped) and the bf16 output and swish
intermediates, about 16 bytes per element next to x's 2 (``jax.ad_checkpoint.
print_saved_residuals`` of the observation encoder: 29 MB per 96x96 image, 10 MB of it
float32). ``group_norm_act`` computes the same function with a ``jax.custom_vjp`` whose
residuals are x itself and the per-(sample, group) mean and reciprocal standard deviation:
the backward pass recomputes the normalised values from x on the fly, so the trunk writes,
and later reads back, one tensor per normalisation where it wrote several.

``model.trunk_norm`` picks it ("fused") or Flax's module followed by swish ("flax"); both
keep the same parameters (``scale``, ``bias`` under the module name ``norm``), so a
checkpoint loads under either. Statistics are float32 whatever the compute dtype, with the
same E[x^2] - E[x]^2 variance as Flax.
"""

from __future__ import annotations

import functools

import flax.linen as nn
import jax
import jax.numpy as jnp


def _grouped(x: jax.Array, groups: int) -> jax.Array:
    """[N, ..., C] -> float32 [N, S, G, C/G] (S = product of the middle axes)."""
    n, c = x.shape[0], x.shape[-1]
    return x.reshape(n, -1, groups, c // groups).astype(jnp.float32)


def _stats(xg: jax.Array, eps: float) -> tuple[jax.Array, jax.Array]:
    """Per (sample, group) mean and 1 / sqrt(var + eps), float32 [N, 1, G, 1]."""
    mean = jnp.mean(xg, axis=(1, 3), keepdims=True)
    var = jnp.maximum(jnp.mean(xg * xg, axis=(1, 3), keepdims=True) - mean * mean, 0.0)
    return mean, jax.lax.rsqrt(var + eps)


def _affine(xhat, scale, bias, groups):
    c = scale.shape[0]
    return xhat * scale.reshape(groups, c // groups) + bias.reshape(groups, c // groups)


@functools.partial(jax.custom_vjp, nondiff_argnums=(3, 4, 5))
def group_norm_act(
    x: jax.Array, scale: jax.Array, bias: jax.Array, groups: int, eps: float, act: bool
) -> jax.Array:
    """GroupNorm of x [N, ..., C] over (middle axes, C / groups channels), then swish if
    ``act``; scale, bias [C] (float32). Output in x's dtype."""
    return _forward(x, scale, bias, groups, eps, act)[0]


def _forward(x, scale, bias, groups, eps, act):
    xg = _grouped(x, groups)
    mean, rstd = _stats(xg, eps)
    y = _affine((xg - mean) * rstd, scale, bias, groups)
    if act:
        y = y * jax.nn.sigmoid(y)
    return y.reshape(x.shape).astype(x.dtype), (x, scale, bias, mean, rstd)


def _backward(groups, eps, act, res, g_out):
    x, scale, bias, mean, rstd = res
    xhat = (_grouped(x, groups) - mean) * rstd
    g = _grouped(g_out, groups)
    if act:  # d swish(y) / dy = s (1 + y (1 - s)), s = sigmoid(y)
        y = _affine(xhat, scale, bias, groups)
        s = jax.nn.sigmoid(y)
        g = g * (s * (1.0 + y * (1.0 - s)))
    c = scale.shape[0]
    g_scale = jnp.sum(g * xhat, axis=(0, 1)).reshape(c)
    g_bias = jnp.sum(g, axis=(0, 1)).reshape(c)
    g_xhat = g * scale.reshape(groups, c // groups)
    a = jnp.mean(g_xhat, axis=(1, 3), keepdims=True)
    b = jnp.mean(g_xhat * xhat, axis=(1, 3), keepdims=True)
    g_x = rstd * (g_xhat - a - xhat * b)
    return (
        g_x.reshape(x.shape).astype(x.dtype),
        g_scale.astype(scale.dtype),
        g_bias.astype(bias.dtype),
    )


group_norm_act.defvjp(_forward, _backward)


class GroupNormAct(nn.Module):
    """``nn.GroupNorm`` (same parameters) followed by swish when ``act``, as one function
    with the backward pass of ``group_norm_act``."""

    num_groups: int
    epsilon: float = 1e-5
    act: bool = True
    dtype: jnp.dtype = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        c = x.shape[-1]
        if c % self.num_groups:
            raise ValueError(f"GroupNorm groups {self.num_groups} do not divide {c} channels")
        scale = self.param("scale", nn.initializers.ones, (c,), jnp.float32)
        bias = self.param("bias", nn.initializers.zeros, (c,), jnp.float32)
        x = x.astype(self.dtype)
        return group_norm_act(x, scale, bias, self.num_groups, self.epsilon, self.act)
