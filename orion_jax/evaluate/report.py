"""Table 1 style reports: per-route method rows, bootstrap CIs, spread over seeds.

A result tree is plain JSON::

    {"routes": {route: {method: {metric: {"mean", "ci": [lo, hi], "n",
                                          "seed_means", "seed_std"}}}},
     "environments": {route: "Indoor" | "Outdoor"},
     "meta": {...}}

(``results.json`` adds ``"versions"``: the installed packages, ``orion_jax.versions``.)

The environment of a route (Table 1's first column) is its map theme's (indoor office /
lab corridors or outdoor streets), given by the runner; a result tree without it falls
back to the built-in route names' ``indoor-`` / ``outdoor-`` prefix.

SR and progress are shown in percent, collisions as mean contact events per
episode and heading jerk in degrees, as in the paper's Table 1. Every cell is
the mean over episodes of a per-episode value (for heading jerk: the mean of
per-episode medians), so one bootstrap over episodes serves all four columns.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from orion_jax.atomic import write_text
from orion_jax.evaluate.metrics import EXTRA_METRICS, METRICS, jerk_metric

# Column heads and the factor that turns the per-episode value into the shown unit.
_COLUMNS = {
    "success": ("SR (%) ↑", 100.0),
    "progress": ("Prog. (%) ↑", 100.0),
    "collisions": ("Collision ↓", 1.0),
    "heading_jerk": ("H-Jerk (med., deg) ↓", 1.0),
    "aim_jerk": ("H-Jerk (med., deg) ↓", 1.0),
}
# the footnote naming whose heading the H-Jerk column measured (evaluate.jerk_heading)
_JERK_NOTES = {
    "heading_jerk": "the robot's heading after each decision",
    "aim_jerk": "the heading each decision steered at (yaw + followed waypoint's bearing)",
}


def bootstrap_ci(
    values: np.ndarray, seed: int = 0, num_resamples: int = 1000, level: float = 0.95
) -> tuple[float, float]:
    """Percentile bootstrap CI of the mean of ``values`` [N] (resampling episodes, seeded)."""
    x = np.asarray(values, np.float64).ravel()
    if x.size == 0:
        raise ValueError("bootstrap_ci: no values")
    if not 0.0 < level < 1.0:
        raise ValueError(f"bootstrap_ci: level must lie in (0, 1), got {level}")
    rng = np.random.default_rng(seed)
    picks = rng.integers(0, x.size, size=(num_resamples, x.size))
    means = x[picks].mean(axis=1)
    tail = 100.0 * (1.0 - level) / 2.0
    lo, hi = np.percentile(means, [tail, 100.0 - tail])
    return float(lo), float(hi)


def summarize(
    per_seed: list[dict[str, np.ndarray]], seed: int = 0, num_resamples: int = 1000
) -> dict[str, dict[str, Any]]:
    """Mean, bootstrap 95% CI over all episodes, and spread over training seeds, per metric.

    ``per_seed`` holds one ``{metric: [E] per-episode values}`` dict per
    training seed (checkpoint); one entry means a single seed (std 0). The
    :data:`~orion_jax.evaluate.metrics.EXTRA_METRICS` are summarised when every seed has them.
    """
    if not per_seed:
        raise ValueError("summarize: no results")
    out = {}
    extra = [m for m in EXTRA_METRICS if all(m in run for run in per_seed)]
    for name in METRICS + tuple(extra):
        pooled = np.concatenate([np.asarray(run[name], np.float64) for run in per_seed])
        seed_means = [float(np.mean(run[name])) for run in per_seed]
        out[name] = {
            "mean": float(pooled.mean()),
            "ci": list(bootstrap_ci(pooled, seed, num_resamples)),
            "n": int(pooled.size),
            "seed_means": seed_means,
            "seed_std": float(np.std(seed_means, ddof=1)) if len(seed_means) > 1 else 0.0,
        }
    return out


ENVIRONMENTS = ("Indoor", "Outdoor")


def route_environment(route: str, environments: dict[str, str] | None = None) -> str:
    """Table 1's environment of ``route``: from ``environments``, else from a built-in name's
    prefix (``indoor-basic`` -> "Indoor"); "" when neither says."""
    if environments and route in environments:
        return environments[route]
    prefix = route.split("-", 1)[0].capitalize()
    return prefix if prefix in ENVIRONMENTS else ""


def build_results(
    table: dict[str, dict[str, list[dict[str, np.ndarray]]]],
    meta: dict[str, Any] | None = None,
    seed: int = 0,
    num_resamples: int = 1000,
    environments: dict[str, str] | None = None,
) -> dict[str, Any]:
    """``{route: {method: [per-seed metric dicts]}}`` -> the JSON result tree.

    ``environments`` (optional) names each route's environment, "Indoor" or "Outdoor";
    routes it leaves out are named by :func:`route_environment`.
    """
    routes = {
        route: {method: summarize(runs, seed, num_resamples) for method, runs in methods.items()}
        for route, methods in table.items()
    }
    envs = {route: route_environment(route, environments) for route in table}
    bad = {r: e for r, e in envs.items() if e and e not in ENVIRONMENTS}
    if bad:
        raise ValueError(f"environments must be one of {ENVIRONMENTS}, got {bad}")
    return {"routes": routes, "environments": envs, "meta": dict(meta or {})}


def _cell(stats: dict[str, Any], scale: float) -> str:
    lo, hi = (scale * v for v in stats["ci"])
    text = f"{scale * stats['mean']:.2f} [{lo:.2f}, {hi:.2f}]"
    if len(stats["seed_means"]) > 1:
        text += f" ± {scale * stats['seed_std']:.2f}"
    return text


def to_markdown(results: dict[str, Any]) -> str:
    """Table 1 layout: Environment | Route | Method rows, one block of method rows per route
    (the environment named where it changes); cells 'mean [95% CI] (± seed std)'. The H-Jerk
    column is ``meta["jerk_heading"]``'s (:func:`metrics.jerk_metric`; "robot" if absent)."""
    jerk = jerk_metric(results.get("meta", {}).get("jerk_heading", "robot"))
    columns = [jerk if m == "heading_jerk" else m for m in METRICS]
    heads = [_COLUMNS[m][0] for m in columns]
    lines = [
        "| Environment | Route | Method | " + " | ".join(heads) + " |",
        "|" + "---|" * (3 + len(heads)),
    ]
    shown_env = None
    for route, methods in results["routes"].items():
        env = route_environment(route, results.get("environments"))
        for i, (method, stats) in enumerate(methods.items()):
            if jerk not in stats:
                raise ValueError(
                    f"results of {method!r} on {route!r} have no {jerk} (from before it was "
                    "scored): show them with evaluate.jerk_heading=robot"
                )
            cells = [_cell(stats[m], _COLUMNS[m][1]) for m in columns]
            shown_route = route if i == 0 else ""
            first = i == 0 and env != shown_env
            shown_env = env
            lead = f"| {env if first else ''} | {shown_route} | {method} | "
            lines.append(lead + " | ".join(cells) + " |")
    n = {s["success"]["n"] for ms in results["routes"].values() for s in ms.values()}
    lines.append("")
    lines.append(
        f"Episodes per cell: {', '.join(str(v) for v in sorted(n))}. Brackets: bootstrap 95% CI "
        "over episodes; ± : standard deviation of the per-seed means (when several seeds). "
        f"H-Jerk: {_JERK_NOTES[jerk]}."
    )
    return "\n".join(lines) + "\n"


def set_aside_report(out_dir: str | Path) -> list[Path]:
    """Rename an earlier run's ``results.json`` / ``table.md`` in ``out_dir`` to
    ``results.previous.json`` / ``table.previous.md`` (replacing older ones there) before a
    new run starts, so that a run killed part-way leaves no table that looks like its own;
    returns the new names of those it moved."""
    moved = []
    for name in ("results.json", "table.md"):
        path = Path(out_dir) / name
        if path.is_file():
            aside = path.with_name(f"{path.stem}.previous{path.suffix}")
            path.replace(aside)
            moved.append(aside)
    return moved


def write_report(results: dict[str, Any], out_dir: str | Path) -> tuple[Path, Path]:
    """Write ``results.json`` and ``table.md`` into ``out_dir``; returns both paths."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    json_path, md_path = out / "results.json", out / "table.md"
    from orion_jax.versions import package_versions

    # results.json last: a run killed between the two leaves no results.json (an earlier
    # run's was set aside as it started, set_aside_report)
    write_text(md_path, to_markdown(results))
    write_text(json_path, json.dumps(results | {"versions": package_versions()}, indent=2))
    return json_path, md_path
