"""CE-only pretraining baseline (paper Sec. 4.5, "Geometry vs. Direction Labels").

A linear head over the encoder feature trained with cross-entropy. The classes
are all K + 1 control classes: the out-of-view class is included, so CE sees
exactly the labels ORION and NC-ETF see.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from orion_jax.objectives.classes import ObjectiveError
from orion_jax.objectives.stats import _check_batch


def init_ce_head(key, dim: int, num_classes: int) -> dict:
    """Linear head {"kernel": [D, C], "bias": [C]} with LeCun-normal weights and zero bias."""
    if dim < 1 or num_classes < 2:
        raise ObjectiveError(
            f"init_ce_head: need dim >= 1 and num_classes >= 2, got {dim}, {num_classes}"
        )
    kernel = jax.random.normal(key, (dim, num_classes), jnp.float32) / jnp.sqrt(float(dim))
    return {"kernel": kernel, "bias": jnp.zeros((num_classes,), jnp.float32)}


def ce_loss(head_params: dict, features, labels, mask=None) -> dict:
    """Mean cross-entropy of the linear head on features [B, D] -> {"total", "ce", "accuracy"}."""
    features = jnp.asarray(features, jnp.float32)
    kernel = head_params["kernel"]
    num_classes = kernel.shape[1]
    _check_batch(features, labels, mask, num_classes, kernel.shape[0], "ce_loss")
    logits = features @ kernel + head_params["bias"]
    log_probs = jax.nn.log_softmax(logits, axis=-1)
    safe_labels = jnp.clip(labels, 0, num_classes - 1)  # masked rows may hold padding
    nll = -jnp.take_along_axis(log_probs, safe_labels[:, None], axis=-1)[:, 0]
    hit = (jnp.argmax(logits, axis=-1) == labels).astype(jnp.float32)
    w = jnp.ones_like(nll) if mask is None else jnp.asarray(mask, jnp.float32)
    denom = jnp.maximum(jnp.sum(w), 1.0)
    ce = jnp.sum(w * nll) / denom
    return {"total": ce, "ce": ce, "accuracy": jnp.sum(w * hit) / denom}
