"""Running per-class feature statistics (supplement "Stable Statistics Estimation").

Each batch is merged into the running (count, mean, M2) with the exact parallel
form of Welford's update (Chan et al.; REFERENCE.md sec. 5), so the result does
not depend on how the samples were split into batches or in which order.

Precision: the statistics are float32 (the package does not turn on x64). Counts are exact up
to 2**24 (16.7M) samples per class. A batch moves a class mean by d n_b / n, which is lost to
rounding once it is under half a float32 step of the mean: with n_b = 43 (batch 256 over six
classes) at n = 1e7, a shift of a coordinate under about 1.4% of its value is dropped, so the
means of a run of tens of millions of samples per class stop following slow drift. The
paper's per-sample Welford (d / n_k per sample) reaches this limit n_b times sooner. The tiny
and demo presets see under 20,000 samples; the paper preset's 30 epochs of a large dataset can
reach it.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from orion_jax.objectives.classes import ObjectiveError


class ClassStats(NamedTuple):
    """Running statistics of C classes (OOV included) over D feature dimensions."""

    count: jax.Array  # [C] float32, samples seen per class
    mean: jax.Array  # [C, D] running class means
    m2: jax.Array  # [C, D] per-dimension sums of squared deviations from the class mean
    axis: jax.Array  # [D] EMA ordinal axis w (zero before any ordinal class was seen)


def init_class_stats(num_classes: int, dim: int) -> ClassStats:
    """All-zero statistics for ``num_classes`` classes of ``dim``-dimensional features."""
    if num_classes < 1 or dim < 1:
        raise ObjectiveError(
            f"init_class_stats: need num_classes, dim >= 1, got {num_classes}, {dim}"
        )
    return ClassStats(
        count=jnp.zeros((num_classes,), jnp.float32),
        mean=jnp.zeros((num_classes, dim), jnp.float32),
        m2=jnp.zeros((num_classes, dim), jnp.float32),
        axis=jnp.zeros((dim,), jnp.float32),
    )


def class_weights(labels, num_classes: int, mask=None):
    """labels [B] int, mask [B] | None -> one-hot weights [B, C] float32 (masked rows are zero)."""
    onehot = jax.nn.one_hot(labels, num_classes, dtype=jnp.float32)  # out-of-range -> zero row
    if mask is not None:
        onehot = onehot * jnp.asarray(mask, jnp.float32)[:, None]
    return onehot


def batch_moments(features, onehot):
    """features [B, D], one-hot [B, C] -> per-class (n [C], mean [C, D], M2 [C, D]) of the batch."""
    n = jnp.sum(onehot, axis=0)
    mean = (onehot.T @ features) / jnp.maximum(n, 1.0)[:, None]
    dev = features[:, None, :] - mean[None, :, :]  # [B, C, D]
    m2 = jnp.einsum("bc,bcd->cd", onehot, dev * dev)
    return n, mean, m2


def update_class_stats(stats: ClassStats, features, labels, mask=None) -> ClassStats:
    """Merge a batch (features [B, D], labels [B], mask [B] | None) into the running statistics.

    Chan's merge per class: d = mu_b - mu_a, n = n_a + n_b, mu = mu_a + d n_b / n,
    M2 = M2_a + M2_b + d^2 n_a n_b / n. Classes absent from the batch come out
    unchanged; nothing here carries a gradient. Labels outside [0, C) count as masked
    (checked and refused when the labels are concrete).
    """
    num_classes, dim = stats.mean.shape
    _check_batch(features, labels, mask, num_classes, dim, "update_class_stats")
    features = jax.lax.stop_gradient(jnp.asarray(features, jnp.float32))
    onehot = class_weights(labels, num_classes, mask)
    n_b, mean_b, m2_b = batch_moments(features, onehot)
    n_a = stats.count
    n = n_a + n_b
    safe_n = jnp.maximum(n, 1.0)[:, None]
    delta = mean_b - stats.mean
    mean = stats.mean + delta * (n_b[:, None] / safe_n)
    m2 = stats.m2 + m2_b + delta * delta * ((n_a * n_b)[:, None] / safe_n)
    new = ClassStats(count=n, mean=mean, m2=m2, axis=stats.axis)
    return jax.tree.map(jax.lax.stop_gradient, new)


def class_variances(stats: ClassStats):
    """Running within-class variance summed over dimensions [C]: sum_d M2 / n (0 if unseen)."""
    return jnp.sum(stats.m2, axis=-1) / jnp.maximum(stats.count, 1.0)


def global_mean(stats: ClassStats):
    """Count-weighted mean of all samples of all classes [D] (OOV included; 0 if none)."""
    total = jnp.sum(stats.count)
    return (stats.count @ stats.mean) / jnp.maximum(total, 1.0)


def class_means_centre(stats: ClassStats):
    """Unweighted mean of the seen classes' means [D] (0 if none): the centre a simplex ETF
    is defined about. It is the batch mean of class-balanced batches (Qi et al.'s setting);
    on the data's own class mix the count-weighted :func:`global_mean` leans towards the
    common classes, and an exact ETF of the class means would not read as one about it."""
    seen = (stats.count > 0).astype(stats.mean.dtype)
    return (seen @ stats.mean) / jnp.maximum(jnp.sum(seen), 1.0)


def _check_batch(features, labels, mask, num_classes, dim, where):
    """Refuse mismatched shapes always, and out-of-range labels when they are concrete."""
    if features.ndim != 2 or features.shape[1] != dim:
        raise ObjectiveError(f"{where}: features must be [B, {dim}], got {features.shape}")
    if labels.shape != features.shape[:1]:
        raise ObjectiveError(f"{where}: labels must be [{features.shape[0]}], got {labels.shape}")
    if mask is not None and jnp.shape(mask) != features.shape[:1]:
        raise ObjectiveError(f"{where}: mask must be [{features.shape[0]}], got {jnp.shape(mask)}")
    if not isinstance(labels, jax.core.Tracer) and not isinstance(mask, jax.core.Tracer):
        values = np.asarray(labels)
        if mask is not None:
            values = values[np.asarray(mask, bool)]  # masked rows may hold padding labels
        if values.size and (values.min() < 0 or values.max() >= num_classes):
            raise ObjectiveError(
                f"{where}: labels must lie in [0, {num_classes}), got range "
                f"[{values.min()}, {values.max()}]"
            )
