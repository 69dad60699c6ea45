"""Finished routes of an evaluation, kept so an interrupted ``orion evaluate`` resumes.

After each route, :func:`runner.evaluate` writes ``OUT/routes/<route tag>.json``: every
method's per-seed, per-episode metric arrays and a fingerprint of all that decided them
(:func:`route_fingerprints`, the package's own source files included). With ``resume`` a
route whose file holds the same fingerprint is read instead of run; any other route runs
(and its file is rewritten).
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any

import jax
import numpy as np

from orion_jax.atomic import write_text
from orion_jax.config import to_dict
from orion_jax.evaluate.probes import params_digest

# protocol fields that do not change a route's per-episode metrics: how the work is
# scheduled, and the table's resampling and H-Jerk column (done again from the kept metrics,
# which hold both jerks)
_NOT_PER_EPISODE = ("compile_workers", "bootstrap_resamples", "jerk_heading")


def route_file(out_dir: str | Path, tag: str) -> Path:
    """Where a finished route's metrics are kept."""
    return Path(out_dir) / "routes" / f"{tag}.json"


def _stats(stats: Any) -> Any:
    if stats is None:
        return None
    return {k: np.asarray(v).tolist() for k, v in stats._asdict().items()}


def map_file_hash(name: str) -> str:
    """sha1 of a map file's bytes; "" for a built-in route name."""
    path = Path(name)
    return hashlib.sha1(path.read_bytes()).hexdigest() if path.is_file() else ""


def _per_episode_config(cfg: Any) -> dict[str, Any]:
    """``cfg`` as a dict without the :data:`_NOT_PER_EPISODE` evaluate fields (a baseline's
    config is the protocol's, so they are left out of the methods' configs too)."""
    tree = to_dict(cfg)
    for key in _NOT_PER_EPISODE:
        tree["evaluate"].pop(key, None)
    return tree


def route_fingerprints(
    routes: list[str], methods: list, run_cfg: Any, nav: Any, shared: bool
) -> dict[str, str]:
    """Per route, a hash of everything that decides its metrics: the route, its index, the
    route list and whether the routes share one program (shared routes are padded to the
    largest, so then every map file's bytes count, else the route's own), the protocol
    config, the navigator settings, the backend, package versions (not the commit) and the
    package's own source files (:func:`versions.source_digest`: after a code change every route runs
    again), and per method its label, kind, config, waypoint spacing, action stats and a
    hash of its params."""
    from orion_jax.versions import package_versions, source_digest

    protocol = _per_episode_config(run_cfg)
    files = {n: map_file_hash(n) for n in routes}
    common = {
        "routes": list(routes),
        "shared": shared,
        "protocol": protocol,
        "nav": nav._asdict(),
        "backend": jax.default_backend(),
        # the commit left out: the source digest covers the code, so a commit of docs or
        # tests alone keeps the routes
        "versions": {k: v for k, v in package_versions().items() if k != "commit"},
        "source": source_digest(),
        "methods": [
            {
                "label": m.label,
                "kind": m.kind,
                "config": _per_episode_config(m.run_cfg),
                "spacing": float(m.spacing),
                "action_stats": _stats(m.action_stats),
                "params": [params_digest(p) for p in (m.params or [])],
            }
            for m in methods
        ],
    }
    out = {}
    for index, name in enumerate(routes):
        maps = files if shared else {name: files[name]}
        doc = {**common, "route": name, "index": index, "map_files": maps}
        text = json.dumps(doc, sort_keys=True, default=str)
        out[name] = hashlib.sha1(text.encode()).hexdigest()
    return out


def _array(v: Any) -> dict[str, Any]:
    arr = np.asarray(v)
    return {"dtype": str(arr.dtype), "values": arr.tolist()}


def save_route(
    path: Path, fingerprint: str, environment: str, table: dict[str, list[dict[str, Any]]]
) -> Path:
    """Write one finished route: ``table`` is {label: [per-seed {metric: array [E]}]} (each
    array with its dtype, so a resumed table is the one computed, to the last bit)."""
    metrics = {
        label: [{k: _array(v) for k, v in seed.items()} for seed in seeds]
        for label, seeds in table.items()
    }
    doc = {"fingerprint": fingerprint, "environment": environment, "metrics": metrics}
    return write_text(path, json.dumps(doc))


def load_route(path: Path, fingerprint: str) -> tuple[str, dict[str, list[dict]]] | None:
    """(environment, table) of a finished route, or None when there is no file or it holds
    another fingerprint (other settings: the route runs again). A file that does not parse
    raises ValueError naming it (rather than being run over unnoticed)."""
    if not path.exists():
        return None
    try:
        doc = json.loads(path.read_text())
        if not isinstance(doc, dict):
            raise TypeError(f"a {type(doc).__name__}, not an object")
        if doc.get("fingerprint") != fingerprint:
            return None
        table = {
            label: [
                {k: np.asarray(e["values"], dtype=e["dtype"]) for k, e in seed.items()}
                for seed in seeds
            ]
            for label, seeds in doc["metrics"].items()
        }
        return str(doc["environment"]), table
    except (ValueError, KeyError, TypeError) as err:
        raise ValueError(
            f"{path}: a finished route's results do not parse ({err}); delete it to run the "
            "route again"
        ) from err
