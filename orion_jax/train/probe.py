"""Geometry of a trained encoder on fresh statistics (for tests, notebooks and sweep tables).

Training logs report diagnostics on the *running* statistics, which by design
(Welford over the whole run) still remember the features of early, untrained
steps. A probe re-measures the encoder as it is now: class statistics built
from scratch over a few batches, the supervised axis (Eq. 2) taken without
EMA, then the NC diagnostics, the class projections and the cosine matrix.
"""

from __future__ import annotations

import functools
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from orion_jax import objectives
from orion_jax.config import RunConfig
from orion_jax.train.state import program_config
from orion_jax.train.steps import nc_site_features

# the source step of the first probe batch: far past any training run's steps, so the batch
# indices are unseen (the data is the same: pass held-out tracks for held-out frames)
FIRST_PROBE_STEP = 1_000_000
# what is measured on the ordinal axis: of other samples than the axis is fitted on (fitted
# and measured on the same samples, noise alone would put the classes in order: each class
# mean leans towards its own target on an axis it helped to fit)
AXIS_KEYS = ("violations", "along_var", "orth_var", "projections")


def probe_features(
    params, cfg: RunConfig, source: Any, steps: range, with_groups: bool = False
) -> tuple[np.ndarray, ...]:
    """Deterministic (no dropout) NC-site features [N, D] and labels [N] over source batches;
    ``with_groups`` adds each sample's ``dataset_id`` [N] (its map or dataset folder) and
    ``traj_id`` [N] (its trajectory)."""
    fn = _features_program(program_config(cfg))
    feats, labels, groups, trajs = [], [], [], []
    for step in steps:
        batch = source.batch(step)
        feats.append(np.asarray(fn(params, batch)))
        labels.append(np.asarray(batch.label))
        groups.append(np.asarray(batch.dataset_id))
        trajs.append(np.asarray(batch.traj_id))
    out = (np.concatenate(feats), np.concatenate(labels))
    return (*out, np.concatenate(groups), np.concatenate(trajs)) if with_groups else out


@functools.lru_cache(maxsize=16)
def _features_program(cfg: RunConfig):
    return jax.jit(lambda p, b: nc_site_features(p, cfg, b, None)[0])


def nc_probe(
    params, cfg: RunConfig, source: Any, steps: range, cross_fit: bool = False
) -> dict[str, Any]:
    """Diagnostics of ``params`` on fresh statistics over ``source.batch(s)`` for s in steps.

    ``cross_fit``: the :data:`AXIS_KEYS` of the later half of the batches on the axis the
    first half gives (:func:`on_fitted_axis`: NaN, ``axis_note`` saying why, where they
    measure nothing), the rest of all; it needs two batches or more."""
    steps = list(steps)
    if cross_fit and len(steps) < 2:
        raise ValueError(f"nc_probe: cross_fit needs two probe batches or more, got {len(steps)}")
    feats, labels = probe_features(params, cfg, source, steps)
    report = features_probe(feats, labels, cfg)
    if cross_fit:
        fit = np.arange(len(labels)) < len(labels) * (len(steps) // 2) // len(steps)
        report |= on_fitted_axis(feats, labels, cfg, fit)
    return report


def on_fitted_axis(feats: np.ndarray, labels: np.ndarray, cfg: RunConfig, fit) -> dict:
    """The :data:`AXIS_KEYS` of the samples not in ``fit`` [N] bool on the ordinal axis the
    ``fit`` samples give, that ``axis`` [D] and ``axis_note`` (:func:`axis_problem`; when
    it is not "", the AXIS_KEYS are NaN)."""
    fit = np.asarray(fit, bool)
    axis = fitted_axis(feats[fit], labels[fit], cfg)
    on_axis = features_probe(feats[~fit], labels[~fit], cfg, axis)
    note = axis_problem(cfg, labels[fit], labels[~fit], axis)
    measured = without_axis(on_axis) if note else on_axis
    return {key: measured[key] for key in AXIS_KEYS} | {"axis": axis, "axis_note": note}


def axis_problem(cfg: RunConfig, fit_labels, scored_labels, axis) -> str:
    """Why the ordinal axis measures nothing ("" when it does): REPO's orthant classes are
    not ordered bins; a side with fewer than two ordinal classes has no order to fit (S
    alone gives a zero axis, which would read as every pair out of order) or to measure
    (one class is never out of order, which would read as perfect); a zero fitted axis."""
    k = cfg.objective.num_bins
    if cfg.objective.class_scheme != "ordinal":
        return f"{cfg.objective.class_scheme} classes are not ordered bins: no ordinal axis"
    for side, labels in (("fit", fit_labels), ("scored", scored_labels)):
        labels = np.asarray(labels)
        if np.unique(labels[labels < k]).size < 2:
            return f"the {side} side holds fewer than two ordinal classes: no order to measure"
    if not np.any(np.asarray(axis)):
        return "the fit side's class means give a zero ordinal axis"
    return ""


def without_axis(report: dict) -> dict:
    """``report`` with its :data:`AXIS_KEYS` NaN (scalars as floats, arrays of their shape)."""
    return report | {
        key: np.full(np.shape(report[key]), np.nan) if np.ndim(report[key]) else float("nan")
        for key in AXIS_KEYS
    }


def features_probe(
    feats: np.ndarray, labels: np.ndarray, cfg: RunConfig, axis: Any = None
) -> dict[str, Any]:
    """:func:`nc_probe` of NC-site features [N, D] and labels [N] already computed.

    ``axis`` [D] (optional): the ordinal axis to measure on, one fitted on other samples
    (``viz.geometry.geometry_report`` does so); by default the axis these samples give, on
    which their own class means project in order more often than chance would put them."""
    k = cfg.objective.num_bins
    given = None if axis is None else jnp.asarray(axis, jnp.float32)
    diag, projections, cosines, counts, axis = _geometry(
        jnp.asarray(feats), jnp.asarray(labels), objectives.num_classes(cfg.objective), k, given
    )
    out = {name: float(v) for name, v in diag.items()}
    out["axis"] = np.asarray(axis)
    out["projections"] = np.asarray(projections)
    out["cosines"] = np.asarray(cosines)
    out["counts"] = np.asarray(counts)
    return out


def fitted_axis(feats: np.ndarray, labels: np.ndarray, cfg: RunConfig) -> np.ndarray:
    """The ordinal axis (Eq. 2, no EMA) [D] that features [N, D] with labels [N] give; zero
    when their ordinal classes' centred means have no component along the targets (e.g.
    only the straight-ahead class, whose target is 0)."""
    nc = objectives.num_classes(cfg.objective)
    return np.asarray(_axis(jnp.asarray(feats), jnp.asarray(labels), nc, cfg.objective.num_bins))


@functools.partial(jax.jit, static_argnums=(2, 3))
def _axis(feats: jax.Array, labels: jax.Array, num_classes: int, k: int) -> jax.Array:
    stats = objectives.init_class_stats(num_classes, feats.shape[1])
    stats = objectives.update_class_stats(stats, feats, labels)
    return objectives.update_ordinal_axis(stats, jnp.zeros_like(stats.axis), k, axis_ema=0.0)


@functools.partial(jax.jit, static_argnums=(2, 3))
def _geometry(feats: jax.Array, labels: jax.Array, num_classes: int, k: int, given_axis=None):
    """(diagnostics, class projections, mean cosines, counts, ordinal axis) of fresh
    statistics, on ``given_axis`` [D] when given, else on the axis (Eq. 2) they give."""
    stats = objectives.init_class_stats(num_classes, feats.shape[1])
    stats = objectives.update_class_stats(stats, feats, labels)
    if given_axis is None:
        axis = objectives.update_ordinal_axis(stats, jnp.zeros_like(stats.axis), k, axis_ema=0.0)
    else:
        axis = given_axis
    stats = stats._replace(axis=axis)
    # nc1's pseudo-inverse dominates the compile: left out where the axis is given (the
    # caller reads the axis measures of these samples, geometry_report's AXIS_KEYS)
    diag = objectives.nc_diagnostics(feats, labels, stats, k, with_nc1=given_axis is None)
    projections = objectives.class_projections(stats.mean[:k], objectives.global_mean(stats), axis)
    # about the class means' own centre, as nc_diagnostics' etf_cos_gap (an ETF reads as one)
    cosines = objectives.class_mean_cosines(stats.mean, objectives.class_means_centre(stats))
    return diag, projections, cosines, stats.count, axis
