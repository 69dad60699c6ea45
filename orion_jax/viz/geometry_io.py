"""The representation analysis on checkpoints (``orion geometry``, the main job's last step).

Loads the encoders of stage-1 or stage-2 checkpoints, checks that they read one set of probe
batches alike, runs :func:`orion_jax.viz.geometry.geometry_report` on each with its own model
config, and writes the reports as ``geometry.md`` / ``geometry.json``, three figures and the
fitted linear probes (``linear_probes.npz``, which ``orion evaluate --linear-probe`` reads).
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from orion_jax.atomic import save_figure, write_text
from orion_jax.config import RunConfig
from orion_jax.evaluate.probes import PROBE_FILE, save_linear_probes
from orion_jax.viz.geometry import (
    PROBE_KEYS,
    REPORT_KEYS,
    SEPARATION_KEYS,
    GeometryError,
    geometry_report,
    ordinal_class_names,
    plot_confusion,
    plot_cosine_comparison,
    plot_projections,
    report_table,
)

# the config fields that say what a probe batch is to an encoder: its images, its context
# frames, and what its class labels mean; encoders compared on one set of batches share them
BATCH_FIELDS = (
    ("arena", "image_size"),
    ("model", "image_size"),
    ("model", "context_size"),
    ("objective", "num_bins"),
    ("objective", "fov_deg"),
    ("objective", "bin_scheme"),
    ("objective", "class_scheme"),
)


class Encoder(NamedTuple):
    """A checkpoint's encoder as the geometry functions read it."""

    name: str  # the checkpoint's method
    params: dict
    cfg: RunConfig  # its training config (model, bins)
    stage: int
    weights: str  # "params" (stage 1, what stage 2 starts from) | "ema_params" (stage 2)
    edges: np.ndarray | None = None  # class edges [K+1] its labels were cut at (meta), if saved
    variant: str = ""  # a sweep checkpoint's variant name (meta), else ""


def load_encoder(path: str | os.PathLike) -> Encoder:
    """A stage-1 or stage-2 checkpoint's encoder; GeometryError for any other file.

    Stage 1 gives its params (what ``train.init_encoder`` hands stage 2); stage 2 its EMA
    params when saved (the weights evaluation drives), else its params.
    """
    from orion_jax.config import from_dict
    from orion_jax.train.checkpoint import load_checkpoint
    from orion_jax.train.sources import locate_data_paths

    ckpt = load_checkpoint(path)
    from orion_jax.train.methods import checkpoint_stage

    stage = checkpoint_stage(ckpt.meta)
    if stage not in (1, 2):
        raise GeometryError(f"{path}: not a training checkpoint (meta stage = {stage!r})")
    weights = "ema_params" if stage == 2 and "ema_params" in ckpt.state else "params"
    if weights not in ckpt.state:
        raise GeometryError(f"{path}: a stage-{stage} checkpoint without {weights}")
    name = ckpt.meta.get("method", str(path))
    edges = ckpt.meta.get("class_edges")
    edges = None if edges is None else np.asarray(edges, np.float64)
    variant = str(ckpt.meta.get("variant", ""))
    # relative data paths found from any directory (where the run read them, if still there)
    cfg = locate_data_paths(from_dict(ckpt.config), ckpt.meta.get("data_dir"))
    return Encoder(name, ckpt.state[weights], cfg, stage, weights, edges, variant)


def load_stage1_encoder(path: str | os.PathLike) -> tuple[str, dict, RunConfig]:
    """(method name, params, run config) of a stage-1 checkpoint; GeometryError otherwise."""
    enc = load_encoder(path)
    if enc.stage != 1:
        raise GeometryError(f"{path}: not a stage-1 checkpoint (meta stage = {enc.stage!r})")
    return enc.name, enc.params, enc.cfg


def encoder_names(encoders: list[Encoder], paths: list[str]) -> list[str]:
    """One distinct name per encoder: its method; where methods repeat, with the sweep
    variant added (sweep checkpoints), then the run folder, then the file name (two
    checkpoints of one run), then a count (one file twice)."""
    names = [e.name for e in encoders]
    tells = (
        lambda e, p: e.variant,
        lambda e, p: Path(p).parent.name,
        lambda e, p: Path(p).stem,
    )
    for tell in tells:
        names = [
            f"{n} ({tell(e, p)})" if names.count(n) > 1 and tell(e, p) else n
            for n, e, p in zip(names, encoders, paths)
        ]
    seen: dict[str, int] = {}
    out = []
    for n in names:
        seen[n] = seen.get(n, 0) + 1
        out.append(n if seen[n] == 1 else f"{n} #{seen[n]}")
    return out


def check_batch_fields(encoders: list[Encoder], paths: list[str]) -> None:
    """GeometryError naming the field and both files where two encoders read batches apart."""
    first = encoders[0].cfg
    for enc, path in zip(encoders[1:], paths[1:]):
        for group, field in BATCH_FIELDS:
            a, b = getattr(getattr(first, group), field), getattr(getattr(enc.cfg, group), field)
            if a != b:
                raise GeometryError(
                    f"{path}: {group}.{field} = {b!r}, but {paths[0]} has {a!r}; encoders "
                    "compared on one set of batches must agree on it"
                )


def load_encoders(paths: list[str]) -> list[Encoder]:
    """:func:`load_encoder` of each path, checked to read one set of batches
    (:func:`check_batch_fields`)."""
    if not paths:
        raise GeometryError("no checkpoints given")
    encoders = [load_encoder(p) for p in paths]
    check_batch_fields(encoders, paths)
    return encoders


def analyse_encoders(
    encoders: list[Encoder],
    paths: list[str],
    source: Any,
    steps: range,
    names: list[str] | None = None,
    probe_l2: float = 0.0,
    min_class_samples: int = 1,
) -> dict[str, dict]:
    """:func:`geometry_report` of each encoder (from :func:`load_encoders`) on the same batches
    of ``source``, each with its own model config, the linear probe's ridge term
    ``probe_l2`` and the NC diagnostics' ``min_class_samples``; every report also holds
    ``checkpoint``,
    ``stage``, ``weights`` and ``params_digest`` (of the weights read, which name its linear
    probe for ``orion evaluate --linear-probe``). Keyed by ``names`` (default
    :func:`encoder_names`)."""
    from orion_jax.evaluate.probes import params_digest

    names = names or encoder_names(encoders, paths)
    if len(set(names)) != len(encoders):
        raise GeometryError(f"one distinct name per encoder needed, got {names}")
    reports = {}
    for name, enc, path in zip(names, encoders, paths):
        rep = geometry_report(enc.params, enc.cfg, source, steps, probe_l2, min_class_samples)
        reports[name] = rep | {
            "checkpoint": str(path),
            "stage": enc.stage,
            "weights": enc.weights,
            "params_digest": params_digest(enc.params),
        }
    return reports


def _plain(x: Any) -> Any:
    """JSON-ready: numbers and arrays as (nested) lists, NaN and inf as None."""
    if not isinstance(x, np.ndarray | np.generic | float | int):
        return x
    arr = np.asarray(x)
    if arr.dtype.kind == "f":
        arr = arr.astype(np.float64)
    return _finite_or_none(arr.tolist())


def _finite_or_none(v: Any) -> Any:
    if isinstance(v, list):
        return [_finite_or_none(u) for u in v]
    return None if isinstance(v, float) and not math.isfinite(v) else v


def write_geometry(
    reports: dict[str, dict],
    out_dir: str | os.PathLike,
    num_bins: int,
    probe_data: str | None = None,
    class_scheme: str = "ordinal",
) -> dict:
    """The reports as ``geometry.md`` / ``geometry.json`` and the three figures
    (``cosine_matrices.png``, ``projections.png``, ``linear_probe.png``) and the fitted
    probes (``linear_probes.npz``, :func:`probe_entries`) in ``out_dir``;
    returns {what: path}. ``class_scheme`` names the classes (REPO's orthants c0, c1, ...).
    ``probe_data`` says in words which data the batches came from
    (``train.sources.describe_source``)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    first = next(iter(reports.values()))
    names = ordinal_class_names(len(first["counts"]), num_bins, class_scheme)
    keys = REPORT_KEYS + PROBE_KEYS + SEPARATION_KEYS
    lines = [report_table(reports, keys), "", "KDE modes on the normalised ordinal axis:"]
    for name, rep in reports.items():
        modes = ", ".join(
            f"{names[k]} {m:+.2f}" if np.isfinite(m) else f"{names[k]} -"
            for k, m in enumerate(rep["modes"])
        )
        lines.append(f"- {name} (stage {rep['stage']}, {rep['weights']}): {modes}")
    counts = np.asarray(first["counts"]).astype(int).tolist()
    lines.append(f"\nclass counts ({', '.join(names)}): {counts}")
    if probe_data:
        lines.append(f"probe batches: {probe_data}")
    lines.append(f"linear probe and ordinal axis: {first['probe_split']}")
    if first.get("probe_l2"):
        lines.append(f"linear probe ridge term (l2): {first['probe_l2']:g}")
    least = int(first.get("min_class_samples", 1))
    left_out = [names[c] for c in first.get("left_out", [])]
    sides = {  # each side of the axis cross-fit leaves out its own small classes
        side: [names[c] for c in classes]
        for side, classes in first.get("axis_left_out", {}).items()
    }
    if least > 1:  # the NC diagnostics' classes: which were left out
        lines.append(
            f"NC diagnostics of classes of >= {least} samples; left out: "
            + (", ".join(left_out) or "none")
            + "".join(
                f"; on the axis, of the {side} side: {', '.join(gone) or 'none'}"
                for side, gone in sides.items()
                if gone != left_out
            )
        )
    if "scored_counts" in first:  # the axis measures and modes are of these samples
        scored = np.asarray(first["scored_counts"]).astype(int).tolist()
        lines.append(f"scored side's class counts: {scored}")  # in the order of the line above
    for name, rep in reports.items():
        if rep.get("axis_note"):
            lines.append(f"{name}: no axis measures ({rep['axis_note']})")
    paths = {"table": out / "geometry.md", "json": out / "geometry.json"}
    kept = ("checkpoint", "stage", "weights", "modes", "cosines", "probe_confusion", "axis_note")
    from orion_jax.versions import package_versions

    doc = {
        "probe_data": probe_data,
        "versions": package_versions(),
        "class_names": names,
        "class_counts": counts,
        "probe_split": first["probe_split"],
        "probe_l2": first.get("probe_l2", 0.0),
        "min_class_samples": least,
        "left_out": left_out,
        "axis_left_out": sides,
        "scored_counts": np.asarray(first.get("scored_counts", [])).astype(int).tolist(),
        "encoders": {
            name: {k: _plain(rep[k]) for k in keys + kept} for name, rep in reports.items()
        },
    }
    fig = plot_cosine_comparison({n: r["cosines"] for n, r in reports.items()}, names)
    paths["cosines"] = out / "cosine_matrices.png"
    save_figure(fig, paths["cosines"], dpi=120)
    plt.close(fig)
    fig, axes = plt.subplots(1, len(reports), figsize=(5.5 * len(reports), 3.4), squeeze=False)
    for ax, (name, rep) in zip(axes[0], reports.items()):
        try:
            if rep.get("axis_note"):  # REPO's orthants, or a side without two ordinal classes
                raise GeometryError(rep["axis_note"])
            plot_projections(rep["features"], rep["labels"], rep["axis"], num_bins, ax=ax)
        except GeometryError as err:  # a collapsed encoder has no density to draw
            ax.text(0.5, 0.5, str(err), ha="center", transform=ax.transAxes, wrap=True)
        ax.set_title(name)
    fig.tight_layout()
    paths["projections"] = out / "projections.png"
    save_figure(fig, paths["projections"], dpi=120)
    plt.close(fig)
    fig, axes = plt.subplots(1, len(reports), figsize=(4.4 * len(reports), 4.0), squeeze=False)
    for ax, (name, rep) in zip(axes[0], reports.items()):
        title = f"{name}: accuracy {rep['probe_accuracy']:.2f}"
        plot_confusion(rep["probe_confusion"], names, ax=ax, title=title)
    fig.tight_layout()
    paths["probe"] = out / "linear_probe.png"
    save_figure(fig, paths["probe"], dpi=120)
    plt.close(fig)
    if probes := probe_entries(reports):
        paths["probes"] = save_linear_probes(out / PROBE_FILE, probes)
    # the table and the JSON last: a run killed while drawing leaves the earlier run's
    # geometry.json, not a new one beside the earlier run's figures
    write_text(paths["table"], "\n".join(lines) + "\n")
    write_text(paths["json"], json.dumps(doc, indent=2, allow_nan=False) + "\n")
    return paths


def probe_entries(reports: dict[str, dict]) -> list[dict]:
    """Each report's fitted linear probe as a ``linear_probes.npz`` entry, named by the digest
    of the weights it read (reports without one, from :func:`geometry.geometry_report`
    called directly, are left out)."""
    entries = []
    for name, rep in reports.items():
        if "params_digest" not in rep:
            continue
        entries.append(
            {
                "digest": rep["params_digest"],
                "name": name,
                "checkpoint": rep.get("checkpoint", ""),
                "weights": rep.get("weights", ""),
                "fit": rep.get("probe_split", ""),
                "l2": float(rep.get("probe_l2", 0.0)),
                "accuracy": float(rep["probe_accuracy"]),
                "kernel": rep["probe_weights"]["kernel"],
                "bias": rep["probe_weights"]["bias"],
            }
        )
    return entries
