"""Class probes the evaluator reads at every decision (the ``probe_class`` of traces, drawn on
the videos as the supplement's linear-probe figure draws its classes on the observation).

A probe is linear, ``{"kernel": [D, C], "bias": [C]}``, over the NC-site features of the
subgoal pair; its label is ``argmax(h @ kernel + bias)``. Two kinds:

- the nearest class mean of a checkpoint's own class statistics (the default; a nearest-mean
  rule is linear: ``argmin |h - mu_c|^2 = argmax h . mu_c - |mu_c|^2 / 2``), and
- a fitted linear probe (the supplement's "linear probing head", analysis only) from
  ``orion geometry``'s ``linear_probes.npz``, found by the digest of the parameters it was
  fitted on, which are the ones evaluation drives (EMA weights of a stage-2 checkpoint).
"""

from __future__ import annotations

import json
import zipfile
from pathlib import Path
from typing import Any

import numpy as np

from orion_jax.arrays import pytree_digest as params_digest  # the weights' sha1 names a probe
from orion_jax.atomic import write_npz

PROBE_FILE = "linear_probes.npz"
_HEADER = "header_json"
# the bias of a class the statistics never saw: never the argmax, and finite in float32
_ABSENT = -1e30


class ProbeError(ValueError):
    """A probe file that cannot be read, or no probe in it for a checkpoint."""


def nearest_mean_probe(means: np.ndarray, valid: np.ndarray) -> dict[str, np.ndarray]:
    """The nearest-class-mean rule over the classes ``valid`` [C] marks, means [C, D], as a
    linear probe (float32)."""
    valid = np.asarray(valid, bool)
    means = np.where(valid[:, None], np.asarray(means, np.float64), 0.0)  # unseen: no NaN either
    bias = np.where(valid, -0.5 * np.sum(means * means, axis=1), _ABSENT)
    return {"kernel": means.T.astype(np.float32), "bias": bias.astype(np.float32)}


def probe_label(feats: Any, probe: dict[str, Any]) -> Any:
    """The probe's class of NC-site features [..., D] (int32; jnp or np alike)."""
    import jax.numpy as jnp

    return jnp.argmax(feats @ probe["kernel"] + probe["bias"], axis=-1).astype(jnp.int32)


def save_linear_probes(path: str | Path, entries: list[dict[str, Any]]) -> Path:
    """Write fitted probes to ``path`` (atomically). Each entry: ``digest`` (of the params
    fitted on), ``kernel`` [D, C], ``bias`` [C], and whatever else names it (encoder name,
    checkpoint, weights, fit split, accuracy), kept in the header."""
    arrays, header = {}, []
    for i, entry in enumerate(entries):
        arrays[f"kernel_{i}"] = np.asarray(entry["kernel"], np.float32)
        arrays[f"bias_{i}"] = np.asarray(entry["bias"], np.float32)
        header.append({k: v for k, v in entry.items() if k not in ("kernel", "bias")})
    arrays[_HEADER] = np.frombuffer(json.dumps(header).encode(), np.uint8)
    return write_npz(path, arrays)


def load_linear_probes(path: str | Path) -> dict[str, dict[str, Any]]:
    """{params digest: entry with ``kernel`` and ``bias``} of a file :func:`save_linear_probes`
    wrote; ProbeError naming the file when it is missing, truncated or not such a file."""
    path = Path(path)
    if not path.is_file():
        raise ProbeError(f"linear probe file {path} does not exist (orion geometry writes it)")
    try:
        with np.load(path, allow_pickle=False) as z:
            header = json.loads(z[_HEADER].tobytes().decode())
            out = {}
            for i, entry in enumerate(header):
                out[entry["digest"]] = entry | {
                    "kernel": np.asarray(z[f"kernel_{i}"], np.float32),
                    "bias": np.asarray(z[f"bias_{i}"], np.float32),
                    "file": str(path),
                }
    except (OSError, ValueError, EOFError, KeyError, TypeError, zipfile.BadZipFile) as err:
        raise ProbeError(
            f"linear probe file {path} is truncated or not one orion geometry wrote: {err!r}"
        ) from None
    return out


def load_probe_files(paths: list[str | Path]) -> dict[str, dict[str, Any]]:
    """:func:`load_linear_probes` of several files, merged; ValueError naming both files when
    two hold other probes for the same weights (the same probe twice is fine)."""
    fitted: dict[str, dict[str, Any]] = {}
    for path in paths:
        for digest, entry in load_linear_probes(path).items():
            if digest in fitted and not all(
                np.array_equal(fitted[digest][k], entry[k]) for k in ("kernel", "bias")
            ):
                raise ValueError(
                    f"{fitted[digest]['file']} and {path} hold other linear probes for the same "
                    f"weights ({entry.get('checkpoint', '?')}): give one of them"
                )
            fitted[digest] = entry
    return fitted


def probe_for(
    probes: dict[str, dict[str, Any]], params: Any, checkpoint: str, dims: tuple[int, int]
) -> dict[str, Any]:
    """The fitted probe of the checkpoint whose evaluated ``params`` these are, checked to
    read ``dims`` = (feature dim D, class count C); ProbeError naming the checkpoint and the
    probe files when none was fitted on these params."""
    entry = probes.get(params_digest(params))
    if entry is None:
        files = sorted({e["file"] for e in probes.values()}) or ["(none)"]
        fitted = sorted(str(e.get("checkpoint", "?")) for e in probes.values())
        raise ProbeError(
            f"{checkpoint}: no linear probe in {', '.join(files)} was fitted on its weights "
            f"(fitted on: {', '.join(fitted) or 'nothing'}); run orion geometry on it first"
        )
    shape = tuple(entry["kernel"].shape)
    if shape != tuple(dims) or entry["bias"].shape != (dims[1],):
        raise ProbeError(
            f"{checkpoint}: its linear probe in {entry['file']} reads {shape} (features x "
            f"classes), the checkpoint's NC site gives {tuple(dims)}"
        )
    return {"kernel": entry["kernel"], "bias": entry["bias"]}
