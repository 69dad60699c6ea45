"""A dataset folder's metadata file: ``dataset.json`` (or ``dataset.yaml`` / ``.yml``) with
``metric_waypoint_spacing`` (metres between frames) and optionally ``decision_hz`` (frames
per second, which `orion collect` writes)."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

from orion_jax.data.errors import DatasetError


def dataset_metadata(folder: Path) -> tuple[Path, dict] | None:
    """A dataset's metadata file (dataset.json, else dataset.yaml / .yml) and its mapping;
    None when it has none. A file that does not parse to a mapping is a DatasetError."""
    for name in ("dataset.json", "dataset.yaml", "dataset.yml"):
        meta = folder / name
        if not meta.is_file():
            continue
        text = meta.read_text()
        if name.endswith("json"):
            try:
                data = json.loads(text)
            except ValueError as err:  # json.JSONDecodeError
                raise DatasetError(f"{meta}: does not parse as JSON: {err}") from err
        else:
            try:
                import yaml  # only a YAML metadata file needs PyYAML (not a dependency)
            except ImportError as err:
                raise DatasetError(
                    f"{meta}: reading YAML needs PyYAML (pip install pyyaml), or write the "
                    "same fields to dataset.json"
                ) from err
            try:
                data = yaml.safe_load(text)
            except yaml.YAMLError as err:
                raise DatasetError(f"{meta}: does not parse as YAML: {err}") from err
        if data is None:
            data = {}
        if not isinstance(data, dict):
            raise DatasetError(f"{meta}: holds {type(data).__name__}, not a mapping of fields")
        return meta, data
    return None


def dataset_spacing(folder: Path, cfg: Any, i: int) -> float:
    """metric_waypoint_spacing of dataset ``i``: the config's value, else the metadata file."""
    if cfg.metric_spacing:
        if len(cfg.metric_spacing) != len(cfg.paths):
            raise DatasetError(
                f"data.metric_spacing has {len(cfg.metric_spacing)} values for "
                f"{len(cfg.paths)} dataset paths"
            )
        value = cfg.metric_spacing[i]
        if not _positive_number(value):
            raise DatasetError(
                f"data.metric_spacing[{i}] (for {folder}) must be a positive number of metres, "
                f"not {value!r}"
            )
        return float(value)
    found = dataset_metadata(folder)
    if found is not None:
        meta, data = found
        value = data.get("metric_waypoint_spacing")
        if not _positive_number(value):
            raise DatasetError(
                f"{meta}: metric_waypoint_spacing must be a positive number, not {value!r}"
            )
        return float(value)
    raise DatasetError(
        f"{folder}: no dataset.json with metric_waypoint_spacing (or set data.metric_spacing)"
    )


def dataset_rate(folder: Path) -> float | None:
    """Frames per second the dataset was recorded at (its metadata's ``decision_hz``, which
    `orion collect` writes); None when the metadata does not say."""
    found = dataset_metadata(folder)
    if found is None or "decision_hz" not in found[1]:
        return None
    meta, data = found
    value = data["decision_hz"]
    if not _positive_number(value):
        raise DatasetError(f"{meta}: decision_hz must be a positive number, not {value!r}")
    return float(value)


def _positive_number(value: Any) -> bool:
    """A finite number above 0 (YAML's ``true`` is a bool, not a spacing of 1)."""
    return (
        isinstance(value, int | float)
        and not isinstance(value, bool)
        and math.isfinite(value)
        and value > 0
    )
