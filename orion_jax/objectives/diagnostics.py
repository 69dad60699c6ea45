"""Geometry diagnostics for training logs and analysis (ordinal order, ETF angles, NC1).

Everything is jit-friendly: counts come back as int32 arrays, never Python ints.
"""

from __future__ import annotations

import jax.numpy as jnp

from orion_jax.objectives.etf import _pair_mask, cdnv, std_angle, std_norm
from orion_jax.objectives.stats import (
    ClassStats,
    class_means_centre,
    class_variances,
    class_weights,
    global_mean,
)


def class_projections(means, global_mean, axis):
    """Centred class means on the ordinal axis: means [C, D], global_mean [D], axis [D] -> [C]."""
    return (means - global_mean) @ axis


def ordinal_violations(projections, present=None):
    """Consecutive classes out of order in projections [K]: pairs (k, k+1) with p_{k+1} <= p_k
    -> int32 count.

    With ``present`` [K] bool the absent classes are skipped: each present class is compared
    with the nearest present class before it (with NR absent, FR and S are a pair).
    """
    if present is None:
        return jnp.sum(projections[1:] <= projections[:-1]).astype(jnp.int32)
    count, last, have = jnp.int32(0), projections[0], jnp.bool_(False)
    for k in range(projections.shape[0]):  # K is small and static
        here = present[k]
        count = count + (here & have & (projections[k] <= last)).astype(jnp.int32)
        last = jnp.where(here, projections[k], last)
        have = have | here
    return count


def class_mean_cosines(means, global_mean):
    """Cosines between centred class means: means [C, D], global_mean [D] -> [C, C]."""
    centred = means - global_mean
    norms = jnp.sqrt(jnp.sum(centred * centred, axis=-1))
    unit = centred / jnp.where(norms > 0, norms, 1.0)[:, None]
    return unit @ unit.T


def within_class_variance_split(features, labels, means, axis, mask=None):
    """Mean squared residual h - mu_y along and across the axis -> (along, across) scalars."""
    resid = features - means[labels]
    along = resid @ axis
    across = jnp.sum(resid * resid, axis=-1) - along * along
    w = jnp.ones_like(along) if mask is None else jnp.asarray(mask, jnp.float32)
    denom = jnp.maximum(jnp.sum(w), 1.0)
    return jnp.sum(w * along * along) / denom, jnp.sum(w * jnp.maximum(across, 0.0)) / denom


def feature_norm(features, mask=None):
    """Mean L2 norm of features [B, D] (over unmasked rows) -> scalar."""
    norms = jnp.sqrt(jnp.sum(features * features, axis=-1))
    w = jnp.ones_like(norms) if mask is None else jnp.asarray(mask, jnp.float32)
    return jnp.sum(w * norms) / jnp.maximum(jnp.sum(w), 1.0)


def nc1_trace_ratio(features, labels, num_classes: int, mask=None):
    """NC1 = Tr(Sigma_W Sigma_B^+) / C over the classes present in the batch -> scalar.

    Sigma_W: mean outer product of h - mu_y over samples; Sigma_B: mean outer product
    of the centred class means over present classes (Papyan et al.).
    """
    onehot = class_weights(labels, num_classes, mask)
    n = jnp.sum(onehot, axis=0)
    present = (n > 0).astype(jnp.float32)
    sample_w = jnp.sum(onehot, axis=1)
    total = jnp.maximum(jnp.sum(sample_w), 1.0)
    means = (onehot.T @ features) / jnp.maximum(n, 1.0)[:, None]
    mu_g = (sample_w @ features) / total
    resid = (features - means[labels]) * sample_w[:, None]
    sigma_w = resid.T @ resid / total
    centred = (means - mu_g) * present[:, None]
    num_present = jnp.maximum(jnp.sum(present), 1.0)
    sigma_b = centred.T @ centred / num_present
    return jnp.trace(sigma_w @ jnp.linalg.pinv(sigma_b, hermitian=True)) / num_present


def nc_diagnostics(
    features, labels, stats: ClassStats, num_bins: int, mask=None, with_nc1: bool = True
) -> dict:
    """Scalars for training logs from a batch [B, D] and the (updated) running statistics.

    The class count C comes from ``stats``; the first ``num_bins`` are the ordinal ones.
    violations: ordinal order errors of the running centred means on stats.axis
    (int32, seen classes only); cdnv / std_norm / std_angle / etf_cos_gap from the
    running means of the seen classes (OOV included; etf_cos_gap = mean |cos - (-1 / (C' - 1))|
    over pairs of the C' seen classes; std_* and the cosines centred on the unweighted mean
    of the seen class means, :func:`class_means_centre`, so an exact ETF reads as one
    whatever the class counts); along_var / orth_var / feature_norm / nc1 from the batch.
    ``with_nc1=False`` leaves out nc1, whose pseudo-inverse dominates the compile time.
    """
    num_classes = stats.count.shape[0]  # K + 1, or 8 for REPO (then the order is moot)
    num_bins = min(num_bins, num_classes)
    seen = stats.count > 0
    mu_bar = global_mean(stats)
    proj = class_projections(stats.mean[:num_bins], mu_bar, stats.axis)
    centre = class_means_centre(stats)
    centred = stats.mean - centre
    pairs = _pair_mask(seen)
    cosines = class_mean_cosines(stats.mean, centre)
    # a simplex ETF of the C' classes seen so far has pairwise cosines -1 / (C' - 1): the
    # target of the classes present, not of all C (classes a probe's batches lack, say)
    etf_target = -1.0 / jnp.maximum(jnp.sum(seen) - 1.0, 1.0)
    gap = jnp.sum(pairs * jnp.abs(cosines - etf_target)) / jnp.maximum(jnp.sum(pairs), 1.0)
    ordinal = class_weights(labels, num_classes, mask)[:, :num_bins].sum(axis=1)
    along, across = within_class_variance_split(features, labels, stats.mean, stats.axis, ordinal)
    out = {
        "violations": ordinal_violations(proj, seen[:num_bins]),
        "cdnv_running": cdnv(stats.mean, class_variances(stats), seen),
        "std_norm": std_norm(centred, seen),
        "std_angle": std_angle(centred, seen),
        "etf_cos_gap": gap,
        "along_var": along,
        "orth_var": across,
        "feature_norm": feature_norm(features, mask),
    }
    if with_nc1:
        out["nc1"] = nc1_trace_ratio(features, labels, num_classes, mask)
    return out
