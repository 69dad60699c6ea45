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


def check_min_class_samples(value: Any, name: str = "min_class_samples") -> int:
    """``value`` as an int >= 1, else ValueError naming ``name`` and the value."""
    if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < 1:
        raise ValueError(f"{name} must be a whole number >= 1, got {value!r}")
    return int(value)


def small_classes(labels: np.ndarray, num_classes: int, min_samples: int) -> np.ndarray:
    """The classes [sorted ints] that ``labels`` [N] holds at least once but fewer than
    ``min_samples`` times: left out of the NC diagnostics (one sample has no spread, which
    makes its class look collapsed and lowers the CDNV of its pairs)."""
    labels = np.asarray(labels)
    if labels.size and (labels.min() < 0 or labels.max() >= num_classes):
        raise ValueError(
            f"probe labels must lie in [0, {num_classes}), got {labels.min()}..{labels.max()}"
        )
    counts = np.bincount(labels, minlength=num_classes)
    return np.flatnonzero((counts > 0) & (counts < min_samples))


def _kept_samples(labels: np.ndarray, num_classes: int, min_samples: int):
    """(mask [N] of the samples whose class holds >= ``min_samples`` of them, the classes
    left out: :func:`small_classes`)."""
    left_out = small_classes(labels, num_classes, min_samples)
    return ~np.isin(labels, left_out), left_out


def _without_small_classes(feats, labels, num_classes: int, min_samples: int):
    """(features, labels) of the samples whose class holds >= ``min_samples`` of them, and
    the classes left out (:func:`small_classes`)."""
    labels = np.asarray(labels)
    keep, left_out = _kept_samples(labels, num_classes, min_samples)
    return np.asarray(feats)[keep], labels[keep], left_out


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
    params,
    cfg: RunConfig,
    source: Any,
    steps: range,
    cross_fit: bool = False,
    min_class_samples: int = 1,
) -> dict[str, Any]:
    """Diagnostics of ``params`` on fresh statistics over ``source.batch(s)`` for s in steps.

    ``cross_fit``: the :data:`AXIS_KEYS` of one side of the samples on the axis the other
    side gives (:func:`probe_split`: by map, else by trajectory, else by batch halves, as
    ``orion geometry`` splits them; :func:`on_fitted_axis`: NaN, ``axis_note`` saying why,
    where they measure nothing), with ``probe_split`` saying which; the rest of all. One
    batch is cut by map or trajectory when it holds two or more, else fit and scored on
    itself (``probe_split`` says so). ``min_class_samples``: see :func:`features_probe`
    (on each side, for the cross-fit)."""
    steps = list(steps)
    if not steps:
        raise ValueError("nc_probe: no probe batches (steps is empty)")
    least = check_min_class_samples(min_class_samples)
    if not cross_fit:
        feats, labels = probe_features(params, cfg, source, steps)
        return features_probe(feats, labels, cfg, min_class_samples=least)
    feats, labels, groups, trajs = probe_features(params, cfg, source, steps, with_groups=True)
    fit, split = probe_split(groups, len(steps), trajs)
    report = features_probe(feats, labels, cfg, min_class_samples=least)
    fitted = on_fitted_axis(feats, labels, cfg, fit, least)
    return report | fitted | {"probe_split": split}


def on_fitted_axis(
    feats: np.ndarray, labels: np.ndarray, cfg: RunConfig, fit, min_class_samples: int = 1
) -> dict:
    """The :data:`AXIS_KEYS` of the samples not in ``fit`` [N] bool on the ordinal axis the
    ``fit`` samples give (``fit`` all True, :func:`probe_split`'s one batch of one
    trajectory: of the same samples), that ``axis`` [D] and ``axis_note``
    (:func:`axis_problem`; when it is not "", the AXIS_KEYS are NaN). Each side leaves out
    its classes of fewer than ``min_class_samples`` samples (:func:`small_classes`), listed
    in ``axis_left_out`` {"fit": [...], "scored": [...]}."""
    fit = np.asarray(fit, bool)
    scored = scored_side(fit)
    nc = objectives.num_classes(cfg.objective)
    least = check_min_class_samples(min_class_samples)
    fit_feats, fit_labels, fit_out = _without_small_classes(feats[fit], labels[fit], nc, least)
    axis = fitted_axis(fit_feats, fit_labels, cfg)
    scored_labels = np.asarray(labels)[scored]
    scored_kept, scored_out = _kept_samples(scored_labels, nc, least)
    kept_labels = scored_labels[scored_kept]
    note = axis_problem(cfg, fit_labels, kept_labels, axis)
    if note and kept_labels.size == 0:  # nothing left to measure: NaN, of a report's shapes
        on_axis = features_probe(feats[scored], labels[scored], cfg, axis)
    else:
        on_axis = features_probe(feats[scored], labels[scored], cfg, axis, least)
    measured = without_axis(on_axis) if note else on_axis
    return {key: measured[key] for key in AXIS_KEYS} | {
        "axis": axis,
        "axis_note": note,
        "axis_left_out": {"fit": fit_out.tolist(), "scored": scored_out.tolist()},
    }


def scored_side(fit: np.ndarray) -> np.ndarray:
    """The samples a probe fit on ``fit`` [N] bool is scored on: the others, or, when
    ``fit`` holds every sample (:func:`probe_split`'s one batch of one trajectory), the same."""
    return fit if fit.all() else ~fit


def probe_split(
    groups: np.ndarray, num_batches: int, trajectories: np.ndarray
) -> tuple[np.ndarray, str]:
    """Which probe samples a probe is fit on (mask [N]) and, in words, how it is scored:
    the linear probe of ``orion geometry`` and the ordinal axis of it and of
    :func:`nc_probe` (``cross_fit``). Samples of two or more maps or dataset folders
    (``groups`` [N], the batches' ``dataset_id``): fit on the first of them by id, scored
    on the rest, so no frame is in both. One map or folder whose samples come from two or
    more trajectories (``trajectories`` [N], the batches' ``traj_id``): the same cut by
    trajectory, so no observation frame is in both (an arena map's tracks follow one route,
    so their views are alike; a negative's goal may come from the other side). Samples of
    one trajectory: the first half of the batches, then the rest, which draw from the same
    frames; one batch of it: fit and scored on the same samples.

    The cut by id is where the fit side's share of the samples comes closest to half (maps
    and trajectories hold unequal numbers of frames), each side keeping at least one id; of
    two cuts equally close, the one with the smaller fit side."""
    groups, trajectories = np.asarray(groups), np.asarray(trajectories)
    if trajectories.shape != groups.shape or groups.ndim != 1:
        raise ValueError(
            f"probe_split: trajectories {trajectories.shape} and groups {groups.shape} are "
            "not one id per sample"
        )
    if cut := _cut_by_id(groups):
        fit, ids, k = cut
        return fit, (
            f"fit on dataset_id {', '.join(map(str, ids[:k]))} "
            f"({int(fit.sum())} samples), scored on {', '.join(map(str, ids[k:]))} "
            f"({int((~fit).sum())} samples)"
        )
    if cut := _cut_by_id(trajectories):
        fit, ids, k = cut
        return fit, (
            f"fit on {k} of the {ids.size} trajectories drawn, by traj_id "
            f"({int(fit.sum())} samples), scored on the other {ids.size - k} "
            f"({int((~fit).sum())} samples; one map or folder: its other trajectories)"
        )
    n = groups.shape[0]
    n_fit = n * (num_batches // 2) // max(num_batches, 1)
    if n_fit == 0 or n_fit == n:
        return np.ones(n, bool), (
            f"fit and scored on the same {n} samples (one batch of one trajectory)"
        )
    fit = np.arange(n) < n_fit
    return fit, (
        f"fit on the first {num_batches // 2} of {num_batches} batches ({n_fit} samples), "
        f"scored on the rest ({n - n_fit}; one trajectory: both draw from its frames)"
    )


def _cut_by_id(values: np.ndarray) -> tuple[np.ndarray, np.ndarray, int] | None:
    """(the mask of the samples whose id is among ``ids[:k]``, ``ids`` the sorted distinct
    ``values``, k) for the k that brings their share nearest half; None under two ids."""
    ids, sizes = np.unique(values, return_counts=True)
    if ids.size < 2:
        return None
    before = np.cumsum(sizes)[:-1]  # samples of ids[:k + 1], k = 0 .. len(ids) - 2
    k = int(np.argmin(np.abs(before - values.shape[0] / 2))) + 1
    return np.isin(values, ids[:k]), ids, k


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
    feats: np.ndarray,
    labels: np.ndarray,
    cfg: RunConfig,
    axis: Any = None,
    min_class_samples: int = 1,
) -> dict[str, Any]:
    """:func:`nc_probe` of NC-site features [N, D] and labels [N] already computed.

    ``axis`` [D] (optional): the ordinal axis to measure on, one fitted on other samples
    (``viz.geometry.geometry_report`` does so); by default the axis these samples give, on
    which their own class means project in order more often than chance would put them.

    ``min_class_samples``: a class with fewer samples than this (but one or more) is left
    out of every diagnostic, as if the batches lacked its samples; its cosines and its
    projection are NaN, ``counts`` [C] still counts its samples and ``left_out`` lists such
    classes (default 1: none is left out)."""
    k, nc = cfg.objective.num_bins, objectives.num_classes(cfg.objective)
    least = check_min_class_samples(min_class_samples)
    feats, kept, left_out = _without_small_classes(feats, labels, nc, least)
    counts = np.bincount(np.asarray(labels), minlength=nc)  # of every sample, left out too
    if kept.size == 0:
        raise ValueError(
            f"every class of the {int(counts.sum())} probe samples has fewer than "
            f"min_class_samples={least} (class counts {counts.tolist()}): nothing to measure"
        )
    given = None if axis is None else jnp.asarray(axis, jnp.float32)
    diag, projections, cosines, axis = _geometry(
        jnp.asarray(feats), jnp.asarray(kept), nc, k, given
    )
    out = {name: float(v) for name, v in diag.items()}
    out["axis"] = np.asarray(axis)
    projections = np.array(projections)
    projections[left_out[left_out < k]] = np.nan
    out["projections"] = projections
    cosines = np.array(cosines)
    cosines[left_out, :] = cosines[:, left_out] = np.nan
    out["cosines"] = cosines
    out["counts"] = counts.astype(np.float32)
    out["left_out"] = left_out
    out["min_class_samples"] = least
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
    """(diagnostics, class projections, mean cosines, ordinal axis) of fresh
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
    return diag, projections, cosines, axis
