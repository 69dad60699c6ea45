"""Neural-collapse metrics and the NC-ETF baseline loss (Qi et al.; REFERENCE.md sec. 5).

All three metrics take a ``present`` mask over classes so that batches missing
some classes stay well defined: only present classes and their pairs count.
"""

from __future__ import annotations

import jax.numpy as jnp

from orion_jax.objectives.classes import ObjectiveError
from orion_jax.objectives.stats import _check_batch, class_weights

_SQRT_EPS = 1e-12  # keeps square roots differentiable at exact collapse
_CDNV_EPS = 1e-8  # keeps the CDNV ratio finite when two class means coincide


def _pair_mask(present):
    """present [C] bool -> [C, C] float, 1 for pairs i < j of present classes."""
    p = jnp.asarray(present, jnp.float32)
    upper = jnp.triu(jnp.ones((p.shape[0], p.shape[0]), jnp.float32), k=1)
    return upper * p[:, None] * p[None, :]


def _masked_std(values, weights):
    """Standard deviation with Bessel's correction (torch.std's default) over weighted entries."""
    n = jnp.sum(weights)
    mean = jnp.sum(values * weights) / jnp.maximum(n, 1.0)
    var = jnp.sum(weights * (values - mean) ** 2) / jnp.maximum(n - 1.0, 1.0)
    return jnp.sqrt(var + _SQRT_EPS), mean


def _safe_norm(x, axis=-1):
    return jnp.sqrt(jnp.sum(x * x, axis=axis) + _SQRT_EPS)


def cdnv(means, variances, present, global_mean=None, eps: float = _CDNV_EPS):
    """Eq. 1: mean over pairs i<j of present classes of (s_i + s_j) / (2 ||mu_i - mu_j||^2 + eps).

    means [C, D], variances [C] (summed over dimensions), present [C] bool. The
    ratio is shift invariant, so ``global_mean`` (centring) does not change it and
    is accepted only so callers can pass centred or raw means alike. No pair -> 0.
    """
    means = jnp.asarray(means)
    if global_mean is not None:
        means = means - global_mean
    pairs = _pair_mask(present)
    diff = means[:, None, :] - means[None, :, :]
    dist2 = jnp.sum(diff * diff, axis=-1)
    ratio = (variances[:, None] + variances[None, :]) / (2.0 * dist2 + eps)
    ratio = jnp.where(pairs > 0, ratio, 0.0)
    return jnp.sum(ratio) / jnp.maximum(jnp.sum(pairs), 1.0)


def std_norm(centred_means, present):
    """STD Norm: std_k ||mu~_k|| / mean_k ||mu~_k|| over present classes (centred_means [C, D])."""
    norms = _safe_norm(centred_means)
    std, mean = _masked_std(norms, jnp.asarray(present, jnp.float32))
    return std / (mean + _SQRT_EPS)


def std_angle(centred_means, present):
    """STD Angle: std of the cosines of pairs i<j of present centred class means (raw)."""
    unit = centred_means / _safe_norm(centred_means)[:, None]
    cosines = unit @ unit.T
    std, _ = _masked_std(cosines, _pair_mask(present))
    return std


def nc_etf_loss(features, labels, weights, *, num_classes: int, mask=None):
    """NC-ETF pretraining loss from batch statistics -> {"total", "cdnv", "std_norm", "std_angle"}.

    features [B, D], labels [B] in [0, num_classes), weights [3] = (cdnv, std_norm,
    std_angle) (reference 0.1, 10, 10). mu_G is the batch mean, class means are
    centred by it, sigma_k^2 = sum_i ||h_i - mean_k||^2 / (n_k - 1) as in the
    reference code (a class with one sample gets divisor 1, i.e. variance 0).
    Only classes present in the batch count.
    """
    features = jnp.asarray(features, jnp.float32)
    _check_batch(features, labels, mask, num_classes, features.shape[-1], "nc_etf_loss")
    weights = jnp.asarray(weights, jnp.float32)
    if weights.shape != (3,):
        raise ObjectiveError(f"nc_etf_loss: weights must be [3], got {weights.shape}")
    onehot = class_weights(labels, num_classes, mask)
    n = jnp.sum(onehot, axis=0)
    present = n > 0
    sample_w = jnp.sum(onehot, axis=1)
    mu_g = (sample_w @ features) / jnp.maximum(jnp.sum(sample_w), 1.0)
    means = (onehot.T @ features) / jnp.maximum(n, 1.0)[:, None]
    dev = features[:, None, :] - means[None, :, :]
    ss = jnp.einsum("bc,bcd->c", onehot, dev * dev)
    variances = ss / jnp.maximum(n - 1.0, 1.0)
    centred = means - mu_g
    terms = {
        "cdnv": cdnv(centred, variances, present),
        "std_norm": std_norm(centred, present),
        "std_angle": std_angle(centred, present),
    }
    terms["total"] = weights @ jnp.stack([terms["cdnv"], terms["std_norm"], terms["std_angle"]])
    return terms
