"""Sample counts and class / angle histograms of datasets on disk (``orion data stats``)."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import numpy as np

from orion_jax.atomic import save_figure
from orion_jax.data import samplers
from orion_jax.data.gnm import SampleIndex, build_index, goal_pairs


@dataclasses.dataclass(frozen=True)
class DataStats:
    """Counts over every (sample, goal offset) pair the goal rule can draw from one split."""

    datasets: tuple[str, ...]
    trajectories: np.ndarray  # [D] per dataset
    samples: np.ndarray  # [D] (trajectory, t) samples per dataset
    pairs: int  # (sample, goal offset) pairs
    class_counts: np.ndarray  # [C] real goals only (negatives are counted in `negatives`)
    angle_counts: np.ndarray  # [A] real goals only
    angle_edges_deg: np.ndarray  # [A+1]
    edges_deg: np.ndarray  # [K+1] class edges
    skipped: tuple[tuple[str, str], ...]
    goal_rule: str = "nomad"  # which pairs were counted (data.goal_rule)
    # NoMaD's offset-0 pairs (a goal of another trajectory): no direction, so not in
    # class_counts (training keeps them out of the NC statistics too)
    negatives: int = 0


def index_stats(index: SampleIndex, cfg: Any, angle_bins: int = 36) -> DataStats:
    """Statistics of an index for a RunConfig (its data and objective fields)."""
    from orion_jax.objectives import num_classes

    edges = samplers.index_edges(index, cfg.data, cfg.objective)
    rows, offsets = goal_pairs(index)
    cls = samplers.pair_classes(index, rows, offsets, cfg.data, cfg.objective, edges)
    negative = offsets == 0  # only the NoMaD rule draws offset 0
    angles = np.rad2deg(samplers.pair_angles(index, cfg.data.waypoint_spacing))
    angle_edges = np.linspace(-180.0, 180.0, angle_bins + 1)
    n_data = len(cfg.data.paths)
    traj_ds = index.traj_dataset
    return DataStats(
        datasets=tuple(str(p) for p in cfg.data.paths),
        trajectories=np.bincount(traj_ds, minlength=n_data),
        samples=np.bincount(traj_ds[index.rows[:, 0]], minlength=n_data),
        pairs=int(rows.size),
        class_counts=np.bincount(cls[~negative], minlength=num_classes(cfg.objective)),
        angle_counts=np.histogram(angles, angle_edges)[0],
        angle_edges_deg=angle_edges,
        edges_deg=np.rad2deg(edges),
        skipped=index.skipped,
        goal_rule=cfg.data.goal_rule,
        negatives=int(negative.sum()),
    )


def dataset_stats(cfg: Any, split: str = "train") -> DataStats:
    """Statistics of ``split`` of the datasets in ``cfg.data.paths``."""
    return index_stats(build_index(cfg.data, split, verbose=False), cfg)  # skips: in the report


_RULES = {
    "nomad": "stage 2's pairs, offset 0 = a negative from another trajectory",
    "orion": "stage 1's pairs, goals min_goal_dist..max_goal_dist ahead",
}


def format_stats(stats: DataStats) -> str:
    """A plain-text report: per-dataset counts, the class histogram and the angle histogram."""
    lines = ["dataset  trajectories  samples"]
    for name, nt, ns in zip(stats.datasets, stats.trajectories, stats.samples):
        lines.append(f"{name}  {nt}  {ns}")
    rule = _RULES.get(stats.goal_rule, stats.goal_rule)
    lines.append(f"goal pairs: {stats.pairs} (goal rule {stats.goal_rule}: {rule})")
    if stats.negatives:
        lines.append(
            f"negatives: {stats.negatives} (goals of other trajectories: no direction class, "
            "left out of the class counts below)"
        )
    lines.append("class edges (deg): " + " ".join(f"{e:.1f}" for e in stats.edges_deg))
    total = max(int(stats.class_counts.sum()), 1)
    for c, n in enumerate(stats.class_counts):
        lines.append(f"class {c}: {n} ({100.0 * n / total:.1f}%)")
    lines.append("angle histogram (deg):")
    e = stats.angle_edges_deg
    for lo, hi, n in zip(e[:-1], e[1:], stats.angle_counts):
        if n:
            lines.append(f"  [{lo:6.1f}, {hi:6.1f}): {n}")
    if stats.skipped:  # what data.skip_bad left out, so a saved report says so too
        n = len(stats.skipped)
        lines.append(f"skipped (data.skip_bad): {n} trajector{'y' if n == 1 else 'ies'}")
        lines.extend(f"  {folder}: {why}" for folder, why in stats.skipped)
    return "\n".join(lines)


def plot_stats(stats: DataStats, path: str | Path) -> Path:
    """Write the class and angle histograms side by side as a PNG (matplotlib, Agg)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax_c, ax_a) = plt.subplots(1, 2, figsize=(10, 3.5))
    ax_c.bar(np.arange(len(stats.class_counts)), stats.class_counts, color="tab:blue")
    title = f"classes ({stats.negatives} negatives not shown)" if stats.negatives else "classes"
    ax_c.set(xlabel="class (0 = far right, K = out of view)", ylabel="pairs", title=title)
    e = stats.angle_edges_deg
    ax_a.bar(e[:-1], stats.angle_counts, width=np.diff(e), align="edge", color="tab:orange")
    for edge in stats.edges_deg:
        ax_a.axvline(edge, color="k", lw=0.8, ls="--")
    ax_a.set(xlabel="goal-relative angle (deg, + = left)", ylabel="pairs", title="angles")
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    save_figure(fig, path, dpi=100)
    plt.close(fig)
    return path
