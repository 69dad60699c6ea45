"""CE-only pretraining baseline (paper Sec. 4.5, "Geometry vs. Direction Labels").

A linear head over the encoder feature trained with cross-entropy over the same
K directional bins ORION orders. Out-of-view samples (class K) have no direction
to classify: they are masked out of the loss, so the head has K outputs. Under
the REPO class scheme every one of the 8 orthants is a class of the head.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from orion_jax.objectives.classes import ObjectiveError, num_classes
from orion_jax.objectives.config import ObjectiveConfig
from orion_jax.objectives.stats import _check_batch


def ce_num_classes(cfg: ObjectiveConfig) -> int:
    """Outputs of the CE head: the K direction bins (OOV is masked, not a class) or 8 (REPO)."""
    if cfg.class_scheme == "ordinal":
        return cfg.num_bins
    return num_classes(cfg)


def init_ce_head(key, dim: int, num_classes: int) -> dict:
    """Linear head {"kernel": [D, C], "bias": [C]} with LeCun-normal weights and zero bias."""
    if dim < 1 or num_classes < 2:
        raise ObjectiveError(
            f"init_ce_head: need dim >= 1 and num_classes >= 2, got {dim}, {num_classes}"
        )
    kernel = jax.random.normal(key, (dim, num_classes), jnp.float32) / jnp.sqrt(float(dim))
    return {"kernel": kernel, "bias": jnp.zeros((num_classes,), jnp.float32)}


def ce_loss(head_params: dict, features, labels, mask=None) -> dict:
    """Mean cross-entropy of a C-output head on features [B, D] -> {"total", "ce", "accuracy"}.

    labels [B] in [0, C]: label C (the out-of-view class K of a K-output head) is masked
    out like a row with mask False; both means run over the remaining samples (0 if none).
    """
    features = jnp.asarray(features, jnp.float32)
    kernel = head_params["kernel"]
    num_classes = kernel.shape[1]
    _check_batch(features, labels, mask, num_classes + 1, kernel.shape[0], "ce_loss")
    logits = features @ kernel + head_params["bias"]
    log_probs = jax.nn.log_softmax(logits, axis=-1)
    safe_labels = jnp.clip(labels, 0, num_classes - 1)  # OOV and masked rows carry no weight
    nll = -jnp.take_along_axis(log_probs, safe_labels[:, None], axis=-1)[:, 0]
    hit = (jnp.argmax(logits, axis=-1) == labels).astype(jnp.float32)
    # OOV (C) carries no weight; so would a -1 under jit, where labels go unchecked
    w = ((labels >= 0) & (labels < num_classes)).astype(jnp.float32)
    if mask is not None:
        w = w * jnp.asarray(mask, jnp.float32)
    denom = jnp.maximum(jnp.sum(w), 1.0)
    ce = jnp.sum(w * nll) / denom
    return {"total": ce, "ce": ce, "accuracy": jnp.sum(w * hit) / denom}
