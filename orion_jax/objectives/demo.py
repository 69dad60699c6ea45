"""A CPU-seconds demo: a tiny MLP shaped by ORION (or NC-ETF / CE) on synthetic ordinal data.

Inputs are noisy, linearly mixed views of a latent goal-relative angle plus
nuisance dimensions; labels are the angle's control class (OOV included). The
optimiser is a minimal Adam private to this demo (the project's own lives in
``orion_jax/optim.py``).
"""

from __future__ import annotations

import time

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from orion_jax.objectives.ce import ce_loss, init_ce_head
from orion_jax.objectives.classes import (
    ObjectiveError,
    angle_to_class,
    equal_angle_edges,
    wrap_angle,
)
from orion_jax.objectives.config import ObjectiveConfig
from orion_jax.objectives.diagnostics import nc_diagnostics
from orion_jax.objectives.etf import nc_etf_loss
from orion_jax.objectives.onc import orion_loss, update_ordinal_axis
from orion_jax.objectives.stats import init_class_stats, update_class_stats

DEMO_OBJECTIVES = ("orion", "nc_etf", "ce")
_INPUT_DIM = 8
_NUISANCE_DIM = 4


class _TinyEncoder(nn.Module):
    """Two dense layers: inputs [B, 8] -> features [B, dim]."""

    dim: int
    hidden: int = 64

    @nn.compact
    def __call__(self, x):
        return nn.Dense(self.dim)(nn.gelu(nn.Dense(self.hidden)(x)))


def synthetic_batch(key, mixing, edges, batch_size: int, noise: float = 0.05):
    """Angles (1/6 out of view) -> (inputs [B, 8], labels [B] int32) via a fixed mixing [8, 8]."""
    k_view, k_in, k_out, k_nuis, k_noise = jax.random.split(key, 5)
    lo, hi = edges[0], edges[-1]
    in_view = jax.random.uniform(k_in, (batch_size,), minval=lo, maxval=hi)
    behind = jax.random.uniform(k_out, (batch_size,), minval=hi, maxval=lo + 2.0 * jnp.pi)
    oov = jax.random.uniform(k_view, (batch_size,)) < 1.0 / 6.0
    alpha = jnp.where(oov, behind, in_view)
    latent = jnp.concatenate(
        [
            jnp.stack([jnp.cos(alpha), jnp.sin(alpha)], axis=-1),
            jax.random.normal(k_nuis, (batch_size, _NUISANCE_DIM)),
            jnp.zeros((batch_size, _INPUT_DIM - 2 - _NUISANCE_DIM)),
        ],
        axis=-1,
    )
    inputs = latent @ mixing + noise * jax.random.normal(k_noise, latent.shape)
    labels = angle_to_class(wrap_angle(alpha), edges)
    return inputs, labels


def _adam_init(params):
    zeros = jax.tree.map(jnp.zeros_like, params)
    return {"m": zeros, "v": zeros, "t": jnp.zeros((), jnp.int32)}


def _adam_step(params, grads, opt, lr, b1=0.9, b2=0.999, eps=1e-8):
    """One bias-corrected Adam step (Kingma & Ba) on a pytree."""
    t = opt["t"] + 1
    m = jax.tree.map(lambda m, g: b1 * m + (1 - b1) * g, opt["m"], grads)
    v = jax.tree.map(lambda v, g: b2 * v + (1 - b2) * g * g, opt["v"], grads)
    c1, c2 = 1 - b1**t, 1 - b2**t
    params = jax.tree.map(
        lambda p, m, v: p - lr * (m / c1) / (jnp.sqrt(v / c2) + eps), params, m, v
    )
    return params, {"m": m, "v": v, "t": t}


def _make_step(model, objective, num_bins, mixing, edges, batch_size, lr):
    """The jitted train step (params, opt, stats, key) -> (params, opt, stats, terms)."""
    num_classes = num_bins + 1
    cfg = ObjectiveConfig()  # the paper's / reference weights
    orion_w = jnp.array([cfg.lambda_cdnv, cfg.lambda_ord, cfg.lambda_orth], jnp.float32)
    etf_w = jnp.array([cfg.etf_cdnv, cfg.etf_std_norm, cfg.etf_std_angle], jnp.float32)

    def loss_fn(params, stats, inputs, labels):
        feats = model.apply(params["encoder"], inputs)
        if objective == "orion":
            return orion_loss(
                feats, labels, stats, orion_w, num_bins=num_bins, axis_ema=cfg.axis_ema
            )
        new_stats = update_class_stats(stats, feats, labels)
        if objective == "nc_etf":
            return nc_etf_loss(feats, labels, etf_w, num_classes=num_classes), new_stats
        return ce_loss(params["head"], feats, labels), new_stats

    @jax.jit
    def step(params, opt, stats, key):
        inputs, labels = synthetic_batch(key, mixing, edges, batch_size)
        grad_fn = jax.grad(lambda p: _total(loss_fn(p, stats, inputs, labels)), has_aux=True)
        grads, (terms, stats) = grad_fn(params)
        params, opt = _adam_step(params, grads, opt, lr)
        return params, opt, stats, terms

    return step


def _total(out):
    terms, stats = out
    return terms["total"], (terms, stats)


def _make_probe(model, num_bins, dim):
    """Fresh (non-EMA) statistics and diagnostics of the current encoder on a fixed batch."""

    @jax.jit
    def probe(params, inputs, labels):
        feats = model.apply(params["encoder"], inputs)
        stats = update_class_stats(init_class_stats(num_bins + 1, dim), feats, labels)
        stats = stats._replace(axis=update_ordinal_axis(stats, stats.axis, num_bins, 0.0))
        return nc_diagnostics(feats, labels, stats, num_bins, with_nc1=False)

    return probe


def run_objectives_demo(
    steps: int = 300,
    seed: int = 0,
    num_bins: int = 5,
    dim: int = 16,
    log_every: int = 25,
    objective: str = "orion",
    batch_size: int = 256,
    lr: float = 3e-3,
    verbose: bool = False,
) -> list[dict]:
    """Train the tiny encoder -> rows of loss terms and probe diagnostics every ``log_every``."""
    if objective not in DEMO_OBJECTIVES:
        raise ObjectiveError(f"objective={objective!r} is not one of {', '.join(DEMO_OBJECTIVES)}")
    if steps < 1 or log_every < 1:
        raise ObjectiveError(f"steps and log_every must be >= 1, got {steps}, {log_every}")
    if num_bins < 2:
        raise ObjectiveError(f"num_bins must be >= 2 (ordinal bins in order), got {num_bins}")
    key = jax.random.key(seed)
    k_mix, k_init, k_head, k_probe, key = jax.random.split(key, 5)
    mixing = jax.random.normal(k_mix, (_INPUT_DIM, _INPUT_DIM)) / np.sqrt(_INPUT_DIM)
    edges = jnp.asarray(equal_angle_edges(num_bins))
    model = _TinyEncoder(dim)
    params = jax.jit(
        lambda k1, k2: {
            "encoder": model.init(k1, jnp.zeros((1, _INPUT_DIM))),
            "head": init_ce_head(k2, dim, num_bins),  # CE: the K bins, OOV masked
        }
    )(k_init, k_head)
    opt = _adam_init(params)
    stats = init_class_stats(num_bins + 1, dim)
    step = _make_step(model, objective, num_bins, mixing, edges, batch_size, lr)
    probe = _make_probe(model, num_bins, dim)
    probe_inputs, probe_labels = synthetic_batch(k_probe, mixing, edges, 1024)
    rows, start = [], time.perf_counter()
    for i in range(1, steps + 1):
        key, k_batch = jax.random.split(key)
        params, opt, stats, terms = step(params, opt, stats, k_batch)
        if i == 1 or i % log_every == 0 or i == steps:
            diag = probe(params, probe_inputs, probe_labels)
            row = {"step": i, "total": float(terms["total"])}
            row.update({k: float(v) for k, v in terms.items() if k != "total"})
            row.update({k: float(diag[k]) for k in ("orth_var", "etf_cos_gap", "cdnv_running")})
            row["violations"] = int(diag["violations"])
            row["time_s"] = time.perf_counter() - start
            rows.append(row)
            if verbose:
                if len(rows) == 1:
                    print(format_row(row), flush=True)
                print(format_row(row, rows[0]), flush=True)
    return rows


def format_row(row: dict, header_from: dict | None = None) -> str:
    """One fixed-width table line of a demo row (or its header when ``header_from`` is None)."""
    keys = list((header_from or row).keys())
    if header_from is None:
        return " ".join(f"{k:>12}" for k in keys)
    cells = []
    for k in keys:
        v = row[k]
        cells.append(f"{v:>12d}" if isinstance(v, int) else f"{v:>12.4g}")
    return " ".join(cells)


def format_table(rows: list[dict]) -> str:
    """The demo rows as a fixed-width text table."""
    if not rows:
        return "(no rows)"
    return "\n".join([format_row(rows[0])] + [format_row(r, rows[0]) for r in rows])
