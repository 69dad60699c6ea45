"""Atomic, pickle-free checkpoints of training-state pytrees.

One checkpoint is one ``.npz`` file: every pytree leaf stored under its key-path name
(``params/decoder/Dense_0/kernel``) plus a ``__header__`` member holding UTF-8 JSON with the
format version, the run config, the action stats, free-form meta and, per leaf, its key path,
dtype, shape and kind. Leaves numpy cannot store natively are kept as raw bits: bfloat16 (and
other ml_dtypes) as same-width unsigned integers, typed PRNG keys as their ``key_data`` with
the key implementation recorded. Files are written to a temporary name in the same folder,
fsynced and renamed over the target, so a crash mid-save never leaves a partial checkpoint.
"""

from __future__ import annotations

import dataclasses
import json
import os
import re
import zipfile
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from orion_jax.atomic import write_npz
from orion_jax.diffusion import ActionStats

FORMAT_VERSION = 1
_HEADER = "__header__"
# at least 8 digits: checkpoint_path pads to 8, and a step past 99,999,999 takes more
_CKPT_RE = re.compile(r"^ckpt_(\d{8,})\.npz$")
# the temp files a checkpoint (atomic.write_npz) or one of a run folder's own small files
# (config.json, a trimmed metrics.jsonl, curves.png, a sweep variant's result.json) is
# written to before it takes its name
_TEMP_RE = re.compile(
    r"^\.(ckpt_\d{8,}\.npz|config\.json|metrics\.jsonl|curves\.png|result\.json)"
    r"\.[A-Za-z0-9_]+\.tmp$"
)
# dtypes np.save writes without pickling; anything else is stored as raw bits.
_NATIVE_KINDS = "biuf"


class CheckpointError(ValueError):
    """A checkpoint file that is corrupt, truncated, or does not match what the caller expects."""


class Checkpoint(NamedTuple):
    """What :func:`load_checkpoint` returns."""

    state: Any
    config: dict
    action_stats: ActionStats | None
    meta: dict


def checkpoint_path(run_dir: str | os.PathLike, step: int) -> Path:
    """``run_dir/ckpt_XXXXXXXX.npz`` for a step, at least 8 digits (the name
    :func:`latest_checkpoint` looks for)."""
    return Path(run_dir) / f"ckpt_{int(step):08d}.npz"


def _entry(k: Any) -> list:
    """One key-path entry as JSON: ["dict", key] / ["seq", index] / ["attr", name]."""
    if isinstance(k, jax.tree_util.DictKey):
        return ["dict", str(k.key)]
    if isinstance(k, jax.tree_util.SequenceKey):
        return ["seq", int(k.idx)]
    if isinstance(k, jax.tree_util.GetAttrKey):
        return ["attr", k.name]
    if isinstance(k, jax.tree_util.FlattenedIndexKey):
        return ["seq", int(k.key)]
    raise CheckpointError(f"checkpoint: unsupported pytree key {k!r}")


def _leaf_name(path: list) -> str:
    return "/".join(str(v) for _, v in path) or "_root"


def _encode_leaf(leaf: Any) -> tuple[np.ndarray, dict]:
    """A leaf -> (array numpy can store, header record without the path)."""
    if isinstance(leaf, jax.Array) and jnp.issubdtype(leaf.dtype, jax.dtypes.prng_key):
        data = np.asarray(jax.random.key_data(leaf))
        rec = {"kind": "key", "impl": str(jax.random.key_impl(leaf))}
        return data, rec | {"dtype": str(data.dtype), "shape": list(leaf.shape)}
    arr = np.asarray(leaf)
    rec = {"kind": "scalar" if isinstance(leaf, int | float | bool) else "array"}
    rec |= {"dtype": str(arr.dtype), "shape": list(arr.shape)}
    if arr.dtype.kind not in _NATIVE_KINDS or arr.dtype.name not in np.sctypeDict:
        rec["kind"] = "bits"
        arr = arr.view(np.dtype(f"u{arr.dtype.itemsize}"))
    return arr, rec


def _decode_leaf(arr: np.ndarray, rec: dict) -> Any:
    if rec["kind"] == "key":
        return jax.random.wrap_key_data(jnp.asarray(arr), impl=rec["impl"])
    if rec["kind"] == "bits":
        return arr.view(jnp.dtype(rec["dtype"]))
    if rec["kind"] == "scalar":
        return arr.item()
    return arr


def _json_safe(obj: Any, what: str) -> Any:
    if obj is None:
        return None
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        obj = dataclasses.asdict(obj)
    try:
        return json.loads(json.dumps(obj))
    except TypeError as err:
        raise CheckpointError(f"checkpoint {what} is not JSON-serialisable: {err}") from err


def save_checkpoint(
    path: str | os.PathLike,
    state: dict,
    *,
    config: Any,
    action_stats: ActionStats | None = None,
    meta: dict | None = None,
) -> Path:
    """Atomically write ``state`` (dict of pytrees: params, ema_params, opt_state, class_stats,
    step, key)."""
    path = Path(path)
    flat, treedef = jax.tree_util.tree_flatten_with_path(state)
    arrays, records = {}, []
    for keypath, leaf in flat:
        entries = [_entry(k) for k in keypath]
        name = _leaf_name(entries)
        if name in arrays or name == _HEADER:
            raise CheckpointError(f"checkpoint {path}: two leaves share the name {name!r}")
        arrays[name], rec = _encode_leaf(leaf)
        records.append({"path": entries, "name": name} | rec)
    stats = None
    if action_stats is not None:
        stats = {
            "min": np.asarray(action_stats.min).tolist(),
            "max": np.asarray(action_stats.max).tolist(),
        }
    header = {
        "format_version": FORMAT_VERSION,
        "config": _json_safe(config, "config") or {},
        "action_stats": stats,
        "meta": _json_safe(meta, "meta") or {},
        "treedef": str(treedef),  # for humans; loading rebuilds from the per-leaf paths
        "leaves": records,
    }
    arrays[_HEADER] = np.frombuffer(json.dumps(header).encode(), dtype=np.uint8)
    write_npz(path, arrays)
    return path


def _read(path: Path) -> tuple[dict, dict[str, np.ndarray]]:
    """Header and every stored array of a checkpoint file, or CheckpointError naming it."""
    header = read_header(path)
    version = header.get("format_version")
    if version != FORMAT_VERSION:
        raise CheckpointError(
            f"checkpoint {path}: format version {version}, expected {FORMAT_VERSION}"
        )
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {name: z[name] for name in z.files if name != _HEADER}
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as err:
        raise CheckpointError(f"checkpoint {path} is truncated or corrupt: {err}") from err
    missing = [r["name"] for r in header["leaves"] if r["name"] not in arrays]
    if missing:
        raise CheckpointError(f"checkpoint {path} is missing leaf {missing[0]!r}")
    return header, arrays


def read_header(path: str | os.PathLike) -> dict:
    """A checkpoint's header alone (config, meta, leaf records), no array read: what a resume
    compares before it restores anything. CheckpointError naming a file that is not one."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint {path} does not exist")
    with open(path, "rb") as f:
        start = f.read(4)
    if not start.startswith(b"PK"):  # numpy would read it as a pickle and advise allow_pickle
        raise CheckpointError(
            f"checkpoint {path} is not an .npz archive (it starts {start!r}): not a checkpoint, "
            "or one overwritten"
        )
    try:
        with np.load(path, allow_pickle=False) as z:
            header = json.loads(z[_HEADER].tobytes().decode())
    except KeyError as err:
        raise CheckpointError(
            f"checkpoint {path} has no {_HEADER} (not an orion-jax checkpoint)"
        ) from err
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as err:
        raise CheckpointError(f"checkpoint {path} is truncated or corrupt: {err}") from err
    header.setdefault("config", {})
    header.setdefault("meta", {})
    return header


def _nested(records: list[dict], leaves: list[Any]) -> Any:
    """Rebuild nested dicts (lists for sequence entries) from key paths."""
    root: dict = {}
    for rec, leaf in zip(records, leaves):
        node = root
        entries = rec["path"] or [["dict", "_root"]]
        for _, key in entries[:-1]:
            node = node.setdefault(key, {})
        node[entries[-1][1]] = leaf

    def _fix(node: Any) -> Any:
        if not isinstance(node, dict):
            return node
        fixed = {k: _fix(v) for k, v in node.items()}
        if (
            fixed
            and all(isinstance(k, int) for k in fixed)
            and sorted(fixed) == list(range(len(fixed)))
        ):
            return [fixed[i] for i in range(len(fixed))]
        return fixed

    return _fix(root)


def _restore(path: Path, header: dict, arrays: dict, template: Any) -> Any:
    """Decoded leaves put into ``template``'s structure; CheckpointError at the first mismatch."""
    by_name = {r["name"]: r for r in header["leaves"]}
    flat, treedef = jax.tree_util.tree_flatten_with_path(template)
    wanted = [(_leaf_name([_entry(k) for k in keypath]), t_leaf) for keypath, t_leaf in flat]
    wanted_names = {name for name, _ in wanted}
    extra = [r["name"] for r in header["leaves"] if r["name"] not in wanted_names]
    missing = [name for name, _ in wanted if name not in by_name]
    if missing:
        unused = f" (its leaves the template lacks: {', '.join(extra[:3])})" if extra else ""
        raise CheckpointError(
            f"checkpoint {path} has no leaf {missing[0]!r} that the template expects{unused}"
        )
    if extra:
        raise CheckpointError(f"checkpoint {path} has leaf {extra[0]!r} that the template lacks")
    leaves = []
    for name, t_leaf in wanted:
        rec = by_name[name]
        leaf = _decode_leaf(arrays[name], rec)
        _check_leaf(path, name, leaf, t_leaf)
        if isinstance(t_leaf, jax.Array | jax.ShapeDtypeStruct) and rec["kind"] != "key":
            leaf = jnp.asarray(leaf)
        leaves.append(leaf)
    return jax.tree_util.tree_unflatten(treedef, leaves)


def _check_leaf(path: Path, name: str, leaf: Any, t_leaf: Any) -> None:
    got_shape, want_shape = _shape_of(leaf), _shape_of(t_leaf)
    if got_shape != want_shape:
        raise CheckpointError(
            f"checkpoint {path}: leaf {name!r} has shape {got_shape}, the template expects "
            f"{want_shape} (a checkpoint of another config?)"
        )
    got, want = _dtype_of(leaf), _dtype_of(t_leaf)
    if got != want:
        raise CheckpointError(
            f"checkpoint {path}: leaf {name!r} has dtype {got}, the template expects {want}"
        )


def _shape_of(x: Any) -> tuple:
    return tuple(x.shape) if hasattr(x, "shape") else tuple(np.shape(x))


def _dtype_of(x: Any) -> str:
    if isinstance(x, bool | int | float):
        return type(x).__name__
    dtype = x.dtype
    if jnp.issubdtype(dtype, jax.dtypes.prng_key):
        return "key"
    return str(dtype)


def _check_config(path: Path, stored: dict, expected: Any) -> None:
    """Every field present in ``expected`` must equal the stored one (dotted name on mismatch)."""

    def walk(want: Any, have: Any, prefix: str) -> None:
        if isinstance(want, dict):
            for k, v in want.items():
                dotted = f"{prefix}.{k}" if prefix else str(k)
                if not isinstance(have, dict) or k not in have:
                    raise CheckpointError(f"checkpoint {path}: config has no field {dotted!r}")
                walk(v, have[k], dotted)
        elif want != have:
            raise CheckpointError(
                f"checkpoint {path}: config {prefix} = {have!r}, expected {want!r}"
            )

    walk(_json_safe(expected, "expected_config"), stored, "")


def load_checkpoint(
    path: str | os.PathLike, *, template: Any = None, expected_config: Any = None
) -> Checkpoint:
    """Read a checkpoint; into ``template``'s exact structure if given, else as nested dicts.

    ``expected_config`` (a dict or dataclass) is compared field by field with the stored config;
    only the fields it names are checked.
    """
    path = Path(path)
    header, arrays = _read(path)
    if expected_config is not None:
        _check_config(path, header["config"], expected_config)
    if template is not None:
        state = _restore(path, header, arrays, template)
    else:
        records = header["leaves"]
        state = _nested(records, [_decode_leaf(arrays[r["name"]], r) for r in records])
    stats = header.get("action_stats")
    if stats is not None:
        stats = ActionStats(
            np.asarray(stats["min"], np.float32), np.asarray(stats["max"], np.float32)
        )
    return Checkpoint(state, header["config"], stats, header["meta"])


def _list_checkpoints(run_dir: str | os.PathLike) -> list[tuple[int, Path]]:
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        return []
    found = [(int(m.group(1)), p) for p in run_dir.iterdir() if (m := _CKPT_RE.match(p.name))]
    return sorted(found)


def is_checkpoint_name(name: str) -> bool:
    """Whether ``name`` is a run's checkpoint file name (``ckpt_XXXXXXXX.npz``)."""
    return _CKPT_RE.match(name) is not None


def latest_checkpoint(run_dir: str | os.PathLike) -> Path | None:
    """The ``ckpt_XXXXXXXX.npz`` with the highest step in ``run_dir``; None if there is none yet."""
    found = _list_checkpoints(run_dir)
    return found[-1][1] if found else None


def clear_checkpoints(run_dir: str | os.PathLike, keep: Path | str | None = None) -> list[Path]:
    """Delete every ``ckpt_XXXXXXXX.npz`` of ``run_dir`` but ``keep``; returns the deleted paths.
    A sweep variant calls it after writing its one final checkpoint (``keep``): an earlier
    sweep's checkpoints of other steps would outrank it as the folder's latest. (A single
    run started afresh moves an earlier run's checkpoints aside instead, train.loop.)"""
    spare = Path(keep).resolve() if keep else None
    doomed = [p for _, p in _list_checkpoints(run_dir) if p.resolve() != spare]
    for p in doomed:
        p.unlink()
    return doomed


def remove_stale_temps(run_dir: str | os.PathLike) -> list[Path]:
    """Delete the temp files a killed process was writing in ``run_dir``: checkpoints'
    (``.ckpt_XXXXXXXX.npz.*.tmp``, each up to a whole checkpoint: left alone, a run
    preempted again and again would fill the disk) and those of the folder's own small files
    (``.config.json.*.tmp``, ``.metrics.jsonl.*.tmp``, ``.curves.png.*.tmp``,
    ``.result.json.*.tmp``); returns the deleted paths. Call it only as the folder's one
    writer, before writing there."""
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        return []
    stale = [p for p in run_dir.iterdir() if _TEMP_RE.match(p.name) and p.is_file()]
    for p in stale:
        p.unlink()
    return stale


def prune_checkpoints(run_dir: str | os.PathLike, keep: int = 3) -> list[Path]:
    """Delete all but the ``keep`` newest checkpoints of ``run_dir``; returns the deleted paths."""
    if keep < 1:
        raise ValueError(f"prune_checkpoints: keep must be >= 1, got {keep}")
    found = _list_checkpoints(run_dir)
    doomed = [p for _, p in found[:-keep]]
    for p in doomed:
        p.unlink()
    return doomed
