"""Representation geometry of trained encoders (paper Sec. 4.5 Fig. 5, supplement "Additional
Analysis"), after stage 1 or after stage 2.

Cosine matrices of centred class means, class distributions on the supervised
ordinal axis (Fig. 5's normalised KDE, h = 0.15, with each class's mode and the Far-Near
mode separations) and a linear probe of the control class. The probe is analysis only: it
never feeds back into training. matplotlib is imported inside the plotting functions (Agg
backend). :mod:`orion_jax.viz.geometry_io` runs it on checkpoints (``orion geometry``).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from orion_jax.config import RunConfig
from orion_jax.train.probe import (
    AXIS_KEYS,  # noqa: F401  (what geometry_report measures on the axis; users read it here)
    check_min_class_samples,
    features_probe,
    nc_probe,
    on_fitted_axis,
    probe_features,
    probe_split,
    scored_side,
)
from orion_jax.viz.linear_probe import GeometryError, linear_probe

KDE_BANDWIDTH = 0.15  # Fig. 5 caption, in units of the normalised projection
REPORT_KEYS = ("violations", "cdnv_running", "feature_norm", "orth_var", "along_var", "etf_cos_gap")
# Fig. 5's summary: KDE-mode distance between the far and the near bin of each side
SEPARATION_KEYS = ("far_near_right", "far_near_left")
# the linear probe's accuracy on the scored side, and what always answering the fit side's
# most common class (the lowest id of a tie) scores there (the probes' mix is skewed to S)
PROBE_KEYS = ("probe_accuracy", "probe_majority")
# a class's KDE mode needs this many probe samples (fewer: NaN, shown "-"): a mode of one or
# two samples is where those samples happen to lie, not a class's position
MIN_MODE_SAMPLES = 5
_PAPER_NAMES_K5 = ("FR", "NR", "S", "NL", "FL")  # class 0 = far right ... class 4 = far left


def ordinal_class_names(
    num_classes: int, num_bins: int | None = None, class_scheme: str = "ordinal"
) -> list[str]:
    """Names of classes 0..C-1: K ordinal bins from far right to far left, then OOV.

    K = 5 uses the paper's FR, NR, S, NL, FL; other K count away from the centre (R2, R1,
    S, L1, L2); REPO's orthant classes (``class_scheme="repo"``, whose 8 classes would pass
    for K = 7 bins and OOV), or a class count other than K + 1, get c0, c1, ...
    """
    k = num_classes - 1 if num_bins is None else num_bins
    if class_scheme != "ordinal" or num_classes != k + 1:
        return [f"c{i}" for i in range(num_classes)]
    if k == 5:
        ordinal = list(_PAPER_NAMES_K5)
    else:
        half = (k - 1) / 2
        ordinal = []
        for i in range(k):
            dist = abs(i - half)
            side = "R" if i < half else "L"
            ordinal.append("S" if dist == 0 else f"{side}{int(np.ceil(dist))}")
    return ordinal + ["OOV"]


def paper_order(num_classes: int, num_bins: int | None = None) -> list[int]:
    """Class indices in the paper's display order: far left ... far right, then OOV."""
    k = num_classes - 1 if num_bins is None else num_bins
    if num_classes != k + 1:
        return list(range(num_classes))
    return list(range(k - 1, -1, -1)) + [k]


def _axes(ax, figsize=(4.5, 4.0)):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if ax is None:
        _, ax = plt.subplots(figsize=figsize)
    return ax


def plot_cosine_matrix(cosines, class_names=None, ax=None, *, order="paper", title=None):
    """Heatmap of class-mean cosines [C, C] with annotated values -> matplotlib Axes.

    ``order="paper"`` shows far left ... far right, OOV (as the paper's figure); ``None``
    keeps class-index order; a list of indices picks any order. NaN entries (classes absent
    from the probe batches, see :func:`present_cosines`) are drawn grey with a dash.
    """
    cos, names = _ordered(cosines, class_names, order, "plot_cosine_matrix")
    c = cos.shape[0]
    ax = _axes(ax)
    import matplotlib

    cmap = matplotlib.colormaps["RdBu_r"].with_extremes(bad="0.85")
    im = ax.imshow(np.ma.masked_invalid(cos), vmin=-1.0, vmax=1.0, cmap=cmap)
    ax.set_xticks(range(c), names)
    ax.set_yticks(range(c), names)
    for i in range(c):
        for j in range(c):
            colour = "white" if abs(cos[i, j]) > 0.6 else "black"
            text = "-" if np.isnan(cos[i, j]) else f"{cos[i, j]:.2f}"
            ax.text(j, i, text, ha="center", va="center", fontsize=7, color=colour)
    ax.figure.colorbar(im, ax=ax, fraction=0.046, pad=0.04)
    if title:
        ax.set_title(title)
    return ax


def present_cosines(cosines, counts) -> np.ndarray:
    """Cosines [C, C] with the rows and columns of unseen classes (counts [C] == 0) set NaN.

    An unseen class keeps a zero running mean, so its centred mean is just -mu_bar and its
    cosines are artefacts, not geometry.
    """
    cos = np.array(cosines, np.float64)
    absent = np.asarray(counts) <= 0
    cos[absent, :] = np.nan
    cos[:, absent] = np.nan
    return cos


def sample_projections(features, axis, reference=None) -> np.ndarray:
    """Per-sample projections features [N, D] @ axis [D], normalised to zero mean and unit
    variance over the rows ``reference`` [N] bool marks (all when None; the callers pass the
    ordinal samples, ``labels < K``: the out-of-view class is not on the axis, so its
    projections would move the scale of the ones that are)."""
    z = np.asarray(features, np.float64) @ np.asarray(axis, np.float64)
    ref = z if reference is None else z[np.asarray(reference, bool)]
    std = ref.std() if ref.size else np.nan
    if not np.isfinite(std) or std <= 0:
        raise GeometryError("sample_projections: all projections are equal (zero variance)")
    return (z - ref.mean()) / std


def gaussian_kde(values, grid, bandwidth: float = KDE_BANDWIDTH) -> np.ndarray:
    """Gaussian kernel density of samples values [N] evaluated on grid [G] -> [G]."""
    v = np.asarray(values, np.float64).reshape(-1)
    if v.size == 0:
        raise GeometryError("gaussian_kde: no samples")
    if bandwidth <= 0:
        raise GeometryError(f"gaussian_kde: bandwidth must be > 0, got {bandwidth}")
    u = (np.asarray(grid, np.float64)[:, None] - v[None, :]) / bandwidth
    return np.exp(-0.5 * u * u).sum(axis=1) / (v.size * bandwidth * np.sqrt(2.0 * np.pi))


def class_modes(
    z,
    labels,
    num_bins: int,
    bandwidth: float = KDE_BANDWIDTH,
    min_samples: int = MIN_MODE_SAMPLES,
) -> np.ndarray:
    """KDE mode of each ordinal class's normalised projections z [N] -> [K] (NaN for a class
    with fewer than ``min_samples`` samples)."""
    z, labels = np.asarray(z), np.asarray(labels)
    grid = np.linspace(z.min() - 3 * bandwidth, z.max() + 3 * bandwidth, 801)
    modes = np.full(num_bins, np.nan)
    for k in range(num_bins):
        if np.sum(labels == k) >= max(1, min_samples):
            modes[k] = grid[np.argmax(gaussian_kde(z[labels == k], grid, bandwidth))]
    return modes


def far_near_separation(modes) -> tuple[float, float]:
    """(right, left) separation of the KDE modes of the far and the near bin of each side, in
    normalised units, signed so that the ordered case is positive: m1 - m0 and m(K-1) -
    m(K-2) for class 0 = far right ... K-1 = far left (the paper: 0.37-0.53 for ORION against
    < 0.06 for NoMaD at K = 5); negative when far and near are in the wrong order. NaN where
    a mode is NaN, and for K < 4, which has no near bin apart from straight ahead."""
    m = np.asarray(modes, np.float64)
    if m.shape[0] < 4:
        return float("nan"), float("nan")
    return float(m[1] - m[0]), float(m[-1] - m[-2])


def plot_projections(
    features, labels, axis, num_bins: int, ax=None, *, bandwidth=KDE_BANDWIDTH, method="kde"
):
    """Per-class distributions of normalised ordinal-axis projections (Fig. 5) -> Axes.

    features [N, D], labels [N], axis [D]; only the K ordinal classes are drawn (OOV is
    not on the axis). ``method="hist"`` draws density histograms instead of KDE curves.
    """
    feats, labels = np.asarray(features), np.asarray(labels)
    if feats.ndim != 2 or labels.shape != (feats.shape[0],):
        raise GeometryError(
            f"plot_projections: features {feats.shape} and labels {labels.shape} do not match"
        )
    if method not in ("kde", "hist"):
        raise GeometryError(f"plot_projections: method must be 'kde' or 'hist', not {method!r}")
    z = sample_projections(feats, axis, labels < num_bins)
    names = ordinal_class_names(num_bins + 1)
    ax = _axes(ax, figsize=(5.5, 3.2))
    # The view spans the central 99% of samples: one far outlier would squash every curve.
    lo, hi = np.quantile(z, [0.005, 0.995])
    grid = np.linspace(lo - 3 * bandwidth, hi + 3 * bandwidth, 400)
    colours = _ordinal_colours(num_bins)
    for k in paper_order(num_bins + 1)[:-1]:
        zk = z[labels == k]
        if zk.size == 0:
            continue
        if method == "kde":
            ax.plot(grid, gaussian_kde(zk, grid, bandwidth), color=colours[k], label=names[k])
        else:
            ax.hist(zk, bins=30, density=True, histtype="step", color=colours[k], label=names[k])
    ax.set_xlabel("projection on the ordinal axis (normalised)")
    ax.set_ylabel("density")
    ax.legend(fontsize=7, ncol=num_bins)
    return ax


def _ordinal_colours(num_bins: int):
    import matplotlib

    cmap = matplotlib.colormaps["coolwarm"]
    return [cmap(k / max(num_bins - 1, 1)) for k in range(num_bins)]


def _ordered(matrix, class_names, order, where):
    """A square matrix and its class names rearranged into ``order`` (see plot_cosine_matrix)."""
    m = np.asarray(matrix, np.float64)
    if m.ndim != 2 or m.shape[0] != m.shape[1]:
        raise GeometryError(f"{where}: matrix must be [C, C], got {m.shape}")
    c = m.shape[0]
    names = list(class_names) if class_names is not None else ordinal_class_names(c)
    if len(names) != c:
        raise GeometryError(f"{where}: {len(names)} class names for {c} classes")
    idx = paper_order(c) if order == "paper" else list(range(c)) if order is None else list(order)
    return m[np.ix_(idx, idx)], [names[i] for i in idx]


def plot_confusion(confusion, class_names=None, ax=None, *, order="paper", title=None):
    """Row-normalised confusion matrix [C, C] (rows true, columns predicted) -> Axes.

    Cells show counts, colours the fraction of the true class; ``order`` as in
    :func:`plot_cosine_matrix`.
    """
    conf, names = _ordered(confusion, class_names, order, "plot_confusion")
    c = conf.shape[0]
    rates = conf / np.maximum(conf.sum(axis=1, keepdims=True), 1.0)
    ax = _axes(ax)
    ax.imshow(rates, vmin=0.0, vmax=1.0, cmap="Blues")
    ax.set_xticks(range(c), names)
    ax.set_yticks(range(c), names)
    ax.set_xlabel("predicted")
    ax.set_ylabel("true")
    for i in range(c):
        for j in range(c):
            colour = "white" if rates[i, j] > 0.6 else "black"
            ax.text(j, i, f"{int(conf[i, j])}", ha="center", va="center", fontsize=7, color=colour)
    if title:
        ax.set_title(title)
    return ax


def geometry_report(
    params,
    cfg: RunConfig,
    source: Any,
    steps: range,
    probe_l2: float = 0.0,
    min_class_samples: int = 1,
) -> dict[str, Any]:
    """``nc_probe`` of params on ``source.batch(s)`` for s in steps, plus a linear probe
    (ridge term ``probe_l2``, :func:`linear_probe`'s ``l2``; ``probe_l2`` in the report).
    ``min_class_samples``: the NC diagnostics leave out classes of fewer samples
    (``train.probe.features_probe``; ``left_out`` lists those of all samples, and the axis
    measures leave out those of each side); the linear probe and the modes use every sample.

    The linear probe and the ordinal axis are fit on one side of the samples and measured
    on the other (:func:`probe_split`: by map or dataset folder where the batches hold two
    or more, else by trajectory where they hold two or more, else by batch halves; one
    batch of one trajectory: both on the same samples, as :func:`nc_probe` cross-fits);
    ``probe_split`` says which. The :data:`AXIS_KEYS`, the KDE modes and the Far-Near
    separations are of the scored side on the fit side's axis; the other diagnostics of all
    samples. The cosines of classes absent from the batches are NaN. ``modes`` [K]: each
    ordinal class's KDE mode on the normalised axis (NaN below :data:`MIN_MODE_SAMPLES`
    samples of the scored side). The axis measures and modes are NaN, ``axis_note`` saying
    why, for ``objective.class_scheme="repo"`` (orthant classes are not ordered bins), when
    either side holds fewer than two ordinal classes, or when the fitted axis is zero.
    ``scored_counts`` [C]: the scored side's class counts. Also the scored side's features
    [N, D] and labels [N] with the axis [D], for :func:`plot_projections`.
    """
    steps = list(steps)
    if not steps:
        raise GeometryError("geometry_report: steps is empty")
    least = check_min_class_samples(min_class_samples)
    feats, labels, groups, trajs = probe_features(params, cfg, source, steps, with_groups=True)
    report = features_probe(feats, labels, cfg, min_class_samples=least)
    k, c = cfg.objective.num_bins, report["counts"].shape[0]
    fit, split = probe_split(groups, len(steps), trajs)
    scored = scored_side(fit)
    test = None if fit.all() else (feats[scored], labels[scored])
    weights, acc, conf = linear_probe(feats[fit], labels[fit], c, test=test, l2=probe_l2)
    common = int(np.bincount(labels[fit], minlength=c).argmax())
    majority = float(np.mean(labels[scored] == common))
    # the axis of the fit side, measured on the scored side (one batch of one trajectory:
    # fitted and measured on the same samples)
    report |= on_fitted_axis(feats, labels, cfg, fit, least)
    axis, note = report["axis"], report["axis_note"]
    feats, labels = feats[scored], labels[scored]
    modes = np.full(k, np.nan)
    if not note:
        try:
            modes = class_modes(sample_projections(feats, axis, labels < k), labels, k)
        except GeometryError:  # every projection equal (a collapsed encoder): no density
            pass
    right, left = far_near_separation(modes)
    return report | {
        "modes": modes,
        "far_near_right": right,
        "far_near_left": left,
        "cosines": present_cosines(report["cosines"], report["counts"]),
        "probe_accuracy": acc,
        "probe_majority": majority,
        "probe_confusion": conf,
        "probe_split": split,
        "probe_l2": float(probe_l2),
        "min_class_samples": least,
        "scored_counts": np.bincount(labels, minlength=c),
        "probe_weights": weights,
        "features": feats,
        "labels": labels,
    }


def plot_cosine_comparison(cosines: dict[str, Any], class_names=None):
    """Cosine matrices {name: [C, C]} side by side -> matplotlib Figure."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if not cosines:
        raise GeometryError("plot_cosine_comparison: no encoders given")
    fig, axes = plt.subplots(1, len(cosines), figsize=(4.6 * len(cosines), 4.0), squeeze=False)
    for ax, (name, cos) in zip(axes[0], cosines.items()):
        plot_cosine_matrix(cos, class_names, ax=ax, title=name)
    fig.tight_layout()
    return fig


def compare_encoders(encoders: dict[str, Any], cfg: RunConfig, source: Any, steps: range):
    """Cosine matrices of several encoders {name: params} on the same batches -> Figure."""
    cos = {}
    for name, params in encoders.items():
        rep = nc_probe(params, cfg, source, steps)
        cos[name] = present_cosines(rep["cosines"], rep["counts"])
    return plot_cosine_comparison(cos)


def report_table(reports: dict[str, dict], keys=REPORT_KEYS + PROBE_KEYS) -> str:
    """A markdown table of scalar diagnostics, one row per encoder."""
    lines = ["| encoder | " + " | ".join(keys) + " |", "|---" * (len(keys) + 1) + "|"]
    for name, rep in reports.items():
        cells = [_cell(rep[k]) for k in keys]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _cell(value: Any) -> str:
    """A table cell: floats to 4 significant digits, NaN (not measured) as "-"."""
    if isinstance(value, float):
        return "-" if np.isnan(value) else f"{value:.4g}"
    return str(value)
