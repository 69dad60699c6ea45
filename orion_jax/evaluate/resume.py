"""Finished routes of an evaluation, kept so an interrupted ``orion evaluate`` resumes.

After each route, :func:`runner.evaluate` writes ``OUT/routes/<route tag>.json``: every
method's per-seed, per-episode metric arrays and a fingerprint of all that decided them
(the route, its index and the route list, the map file's bytes, the protocol config, the
navigator settings, each method's label, kind, config, waypoint spacing, action stats and a
hash of its params). With ``resume`` a route whose file holds the same fingerprint is read
instead of run; any other route runs (and its file is rewritten).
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

# protocol fields that do not change a route's metrics (how the work is scheduled); the
# route list stays in: shared routes are padded to the largest of them
_SCHEDULING = ("compile_workers",)


def route_file(out_dir: str | Path, tag: str) -> Path:
    """Where a finished route's metrics are kept."""
    return Path(out_dir) / "routes" / f"{tag}.json"


def _params_hash(params: Any) -> str:
    h = hashlib.sha1()
    for path, leaf in jax.tree_util.tree_flatten_with_path(params)[0]:
        arr = np.ascontiguousarray(np.asarray(leaf))
        h.update(f"{jax.tree_util.keystr(path)}:{arr.dtype}:{arr.shape}".encode())
        h.update(arr.tobytes())
    return h.hexdigest()


def _stats(stats: Any) -> Any:
    if stats is None:
        return None
    return {k: np.asarray(v).tolist() for k, v in stats._asdict().items()}


def route_fingerprint(index: int, name: str, methods: list, run_cfg: Any, nav: Any) -> str:
    """A hash of everything that decides a route's metrics (see the module docstring)."""
    protocol = to_dict(run_cfg)
    for key in _SCHEDULING:
        protocol["evaluate"].pop(key, None)
    map_file = Path(name)
    doc = {
        "route": name,
        "index": index,
        "map_file": hashlib.sha1(map_file.read_bytes()).hexdigest() if map_file.is_file() else "",
        "protocol": protocol,
        "nav": nav._asdict(),
        "methods": [
            {
                "label": m.label,
                "kind": m.kind,
                "config": to_dict(m.run_cfg),
                "spacing": float(m.spacing),
                "action_stats": _stats(m.action_stats),
                "params": [_params_hash(p) for p in (m.params or [])],
            }
            for m in methods
        ],
    }
    text = json.dumps(doc, sort_keys=True, default=str)
    return hashlib.sha1(text.encode()).hexdigest()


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
