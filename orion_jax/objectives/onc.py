"""ORION's ordinal neural-collapse objective (paper Eqs. 1-5, supplement "Stable Statistics").

Dual track: running statistics give stable, detached reference quantities;
the current batch's features carry the gradient.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from orion_jax.choices import check_choice
from orion_jax.objectives.classes import ObjectiveError
from orion_jax.objectives.config import ORD_CENTRES
from orion_jax.objectives.etf import cdnv
from orion_jax.objectives.stats import (
    ClassStats,
    class_variances,
    class_weights,
    global_mean,
    update_class_stats,
)

_sg = jax.lax.stop_gradient


def ordinal_targets(num_bins: int):
    """Eq. 2's equally spaced targets t_k = k - (K - 1) / 2 -> [K] float32."""
    return jnp.arange(num_bins, dtype=jnp.float32) - 0.5 * (num_bins - 1)


def _normalize(v):
    """v / ||v|| and ||v|| (the direction is 0 where the norm is 0)."""
    norm = jnp.sqrt(jnp.sum(v * v))
    return v / jnp.where(norm > 0, norm, 1.0), norm


def update_ordinal_axis(stats: ClassStats, prev_axis, num_bins: int, axis_ema=0.95):
    """Eq. 2 with EMA: w = normalize(beta w_prev + (1 - beta) w_raw) from running means -> [D].

    w_raw = M~^T t / ||M~^T t|| over the K ordinal classes' running centred means
    (OOV excluded, unseen classes are zero rows). With no previous axis (all zero)
    w = w_raw; if M~^T t = 0 the previous axis is kept. Detached.
    """
    seen = (stats.count[:num_bins] > 0).astype(jnp.float32)
    centred = (stats.mean[:num_bins] - global_mean(stats)) * seen[:, None]
    w_raw, raw_norm = _normalize(centred.T @ ordinal_targets(num_bins))
    prev_axis = _sg(prev_axis)
    blended, blend_norm = _normalize(axis_ema * prev_axis + (1.0 - axis_ema) * w_raw)
    has_prev = jnp.sum(prev_axis * prev_axis) > 0
    w = jnp.where(has_prev & (blend_norm > 0), blended, jnp.where(has_prev, prev_axis, w_raw))
    return _sg(jnp.where(raw_norm > 0, w, prev_axis))


def track_class_stats(
    stats: ClassStats, features, labels, *, num_bins: int, axis_ema=0.95, mask=None
) -> ClassStats:
    """Merge a batch [B, D] into the running statistics and move the EMA axis (Eq. 2). Detached.

    The bookkeeping of ``orion_loss`` steps 1 and 5, for every method: NC-ETF, CE and stage-2
    runs call it as a statistic only (nothing in their loss reads it), so the logged ordinal
    ``violations`` are measured on the same kind of axis whatever the method.
    """
    new_stats = update_class_stats(stats, features, labels, mask)
    num_bins = min(num_bins, new_stats.count.shape[0])  # REPO: 8 classes, the order is moot
    axis = update_ordinal_axis(new_stats, stats.axis, num_bins, axis_ema)
    return new_stats._replace(axis=axis)


def orion_loss(
    features,
    labels,
    stats: ClassStats,
    weights,
    *,
    num_bins: int,
    axis_ema=0.95,
    mask=None,
    ord_centre: str = "global",
):
    """ORION loss (Eq. 5) of features [B, D], labels [B] in [0, K] -> (terms, new_stats).

    terms: {"total", "cdnv", "ord", "orth"} scalars; weights [3] = (lambda_cdnv,
    lambda_ord, lambda_orth), a traced array so the loss vmaps over ablation variants.

    Dual-track design (supplement, "Stable Statistics Estimation"):
      1. new_stats = exact Chan merge of the batch into ``stats`` (detached).
      2. Reference constants (stop_gradient) from new_stats: running class means mu_k,
         the count-weighted global mean mu_bar over all C = K + 1 classes (OOV included),
         and the axis w.
      3. Shaped quantities from the batch (differentiable): centred class means
         m~_k = mean_{y_i = k} h_i - mu_bar for classes present in the batch, and
         sigma_k^2 = mean_{y_i = k} ||h_i - mu_k||^2 (summed over dimensions,
         population divisor, centred on the running mean). Classes absent from the
         batch use their detached running values (sum(M2_k) / n_k).
      4. CDNV (Eq. 1) over all pairs of classes seen so far (OOV included).
      5. Axis (Eq. 2) from the running centred means of the K ordinal classes, smoothed
         by EMA (beta = axis_ema), stored in new_stats.axis; see ``update_ordinal_axis``.
      6. L_ord (Eq. 3) = mean_k (m~_k^T w - t_k)^2 over ordinal classes seen so far (an
         ordinal class never seen has no mean and is left out; once every class has been
         seen this is the mean over all K). ``ord_centre`` = "global" centres m~_k on
         mu_bar as above (the paper's one definition of the centred means); "ordinal"
         centres them on the unweighted mean of the seen ordinal classes' running means,
         like the targets (sum_k t_k = 0; while some class is unseen, that mean sits at the
         seen targets' mean along w). Under "global" sum_c n_c p_c = 0 over all
         classes, so when the OOV class is small, unequal class counts leave L_ord a floor
         (p_k = t_k for every k needs sum_k n_k t_k = -n_OOV p_OOV).
      7. L_orth (Eq. 4) = mean over non-OOV, unmasked samples of ||(I - w w^T)(h_n - mu_{y_n})||^2,
         0 when there are none.
      8. total = weights @ [cdnv, ord, orth].
    """
    features = jnp.asarray(features, jnp.float32)
    check_choice("objective.ord_centre", ord_centre, ORD_CENTRES, ObjectiveError)
    num_classes = num_bins + 1
    if stats.count.shape != (num_classes,):
        raise ObjectiveError(
            f"orion_loss: stats hold {stats.count.shape[0]} classes but num_bins={num_bins} "
            f"needs {num_classes} (K ordinal + OOV)"
        )
    weights = jnp.asarray(weights, jnp.float32)
    if weights.shape != (3,):
        raise ObjectiveError(f"orion_loss: weights must be [3], got {weights.shape}")
    new_stats = track_class_stats(
        stats, features, labels, num_bins=num_bins, axis_ema=axis_ema, mask=mask
    )
    axis = new_stats.axis

    onehot = class_weights(labels, num_classes, mask)
    centred, variances, resid = _batch_geometry(features, labels, onehot, new_stats)
    l_cdnv = cdnv(centred, variances, new_stats.count > 0)
    seen = new_stats.count[:num_bins] > 0
    ordinal = centred[:num_bins]
    if ord_centre == "ordinal":
        # re-centre: + mu_bar - (mean of the seen ordinal means), then place that mean at the
        # seen targets' mean along the axis (0 once every class has been seen)
        seen_t = _seen_mean(ordinal_targets(num_bins)[:, None], seen)[0]
        centre = _seen_mean(new_stats.mean[:num_bins], seen) - seen_t * axis
        ordinal = ordinal + _sg(global_mean(new_stats) - centre)[None, :]
    l_ord = _ordinal_projection_loss(ordinal, axis, seen)
    ordinal_sample = jnp.sum(onehot[:, :num_bins], axis=1)  # 0 for OOV and masked samples
    l_orth = orth_compactness(resid, axis, ordinal_sample)

    terms = {"cdnv": l_cdnv, "ord": l_ord, "orth": l_orth}
    terms["total"] = weights @ jnp.stack([l_cdnv, l_ord, l_orth])
    return terms, new_stats


def _batch_geometry(features, labels, onehot, new_stats: ClassStats):
    """Step 3 of ``orion_loss``: centred class means [C, D], variances [C], residuals [B, D]."""
    run_means = _sg(new_stats.mean)
    mu_bar = _sg(global_mean(new_stats))
    n_b = jnp.sum(onehot, axis=0)
    in_batch = n_b > 0
    batch_means = (onehot.T @ features) / jnp.maximum(n_b, 1.0)[:, None]
    centred = jnp.where(in_batch[:, None], batch_means - mu_bar, run_means - mu_bar)
    safe_labels = jnp.clip(labels, 0, run_means.shape[0] - 1)  # masked rows may hold padding
    resid = features - run_means[safe_labels]  # h_n - mu_{y_n}, running mean detached
    batch_var = (onehot.T @ jnp.sum(resid * resid, axis=-1)) / jnp.maximum(n_b, 1.0)
    variances = jnp.where(in_batch, batch_var, _sg(class_variances(new_stats)))
    return centred, variances, resid


def _seen_mean(means, seen):
    """Unweighted mean of the seen rows of means [K, D] -> [D] (0 if none)."""
    weight = seen.astype(jnp.float32)
    return (weight @ means) / jnp.maximum(jnp.sum(weight), 1.0)


def _ordinal_projection_loss(centred, axis, seen):
    """Eq. 3 over the seen ordinal classes: centred [K, D], axis [D], seen [K] -> scalar."""
    t = ordinal_targets(centred.shape[0])
    weight = seen.astype(jnp.float32)
    return jnp.sum(weight * (centred @ axis - t) ** 2) / jnp.maximum(jnp.sum(weight), 1.0)


def orth_compactness(resid, axis, weight):
    """Eq. 4: weighted mean of ||(I - w w^T) r_n||^2 for residuals [B, D], axis [D], weight [B]."""
    off_axis = resid - (resid @ axis)[:, None] * axis[None, :]
    sq = jnp.sum(off_axis * off_axis, axis=-1)
    return jnp.sum(weight * sq) / jnp.maximum(jnp.sum(weight), 1.0)
