"""Training-curve PNG from a run's JSONL metric log (matplotlib, headless)."""

from __future__ import annotations

import json
import math
from pathlib import Path

from orion_jax.atomic import save_figure

# after the loss terms, the panels in this order (the NC diagnostics first: the ordinal
# violations are stage 1's target and the joint-training figure's curve), then the rest by name
FIRST_PANELS = ("violations", "cdnv_running", "feature_norm", "lr", "grad_norm", "samples_per_s")


def _panel_order(key: str) -> tuple:
    if key.startswith("loss/"):
        return (0, 0, key)
    if key in FIRST_PANELS:
        return (1, FIRST_PANELS.index(key), key)
    return (2, 0, key)


def plot_metrics(jsonl: str | Path, out_png: str | Path, max_panels: int = 12) -> Path:
    """One panel per logged loss / diagnostic over steps (:data:`FIRST_PANELS` order after
    the loss terms, at most ``max_panels``); returns the PNG path."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = [json.loads(ln) for ln in Path(jsonl).read_text().splitlines() if ln.strip()]
    keys = [k for k in rows[0] if k != "step" and isinstance(rows[0][k], int | float)]
    keys = sorted(keys, key=_panel_order)[:max_panels]
    cols = min(3, len(keys)) or 1
    nrows = math.ceil(len(keys) / cols) or 1
    fig, axes = plt.subplots(nrows, cols, figsize=(4 * cols, 2.8 * nrows), squeeze=False)
    steps = [r["step"] for r in rows]
    for ax, key in zip(axes.flat, keys):
        vals = [r.get(key, math.nan) for r in rows]
        ax.plot(steps, vals)
        positive = all(v > 0 for v in vals if v == v)
        if key.startswith("loss/") and positive and max(vals) / max(min(vals), 1e-12) > 50:
            ax.set_yscale("log")
        ax.set_title(key, fontsize=9)
        ax.set_xlabel("step", fontsize=8)
    for ax in list(axes.flat)[len(keys) :]:
        ax.axis("off")
    fig.tight_layout()
    save_figure(fig, out_png, dpi=90)
    plt.close(fig)
    return Path(out_png)
