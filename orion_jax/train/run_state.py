"""What a training run's checkpoints hold and how a run starts from one: the checkpointed
form of the state, the meta facts of its data and traced hyperparameters, the resume check
(what may and may not change), and loading a stage-1 encoder into a stage-2 state."""

from __future__ import annotations

import os
import shutil
from pathlib import Path
from typing import Any

import jax
import numpy as np

from orion_jax.config import NOT_TRAINED_ON, RunConfig, files_named, flatten
from orion_jax.train import checkpoint as ckpt
from orion_jax.train.methods import checkpoint_stage
from orion_jax.train.state import Hyper, TrainState


def source_meta(source: Any) -> dict:
    """Facts about the training data the evaluator needs, for a checkpoint's meta.

    ``metric_waypoint_spacing``: metres per decoded waypoint unit of the training data (the
    evaluator's default scale for the policy's waypoints). ``data_hz``: the frame rate of
    the (first) training dataset, when known: the policy's context frames are that far
    apart, so the evaluator warns when its decision rate differs. ``class_edges``: the direction-bin
    edges [K+1] (radians) the labels were cut at (k-means ones are fitted to the training
    data), so held-out data can be labelled as the run's was (``orion geometry``).
    ``data_dir``: the working directory the run's relative data paths were read against
    (``sources.locate_data_paths`` finds them from elsewhere). ``data_digest``: a sha1 of
    the trajectories the batches are drawn from (the tracks' poses, lengths and maps; a
    dataset's trajectory poses, lengths and scales; not its images), so a resume or a
    finished sweep variant finds trajectories re-collected under the same path
    (:func:`resume_mismatch`). ``frames_digest`` (disk datasets): a sha1 of the frames'
    names and byte sizes, compared on resume by :func:`frames_changed`.
    """
    meta = {"data_dir": str(Path.cwd())}
    for key in ("data_digest", "frames_digest"):
        digest = getattr(source, key, None)
        if digest is not None:
            meta[key] = str(digest)
    spacing = getattr(source, "metric_waypoint_spacing", None)
    if spacing is not None:
        meta["metric_waypoint_spacing"] = float(spacing)
    rate = getattr(source, "data_hz", None)
    if rate is not None:
        meta["data_hz"] = float(rate)
    edges = getattr(source, "edges", None)
    if edges is not None:
        meta["class_edges"] = [float(e) for e in np.asarray(edges)]
    return meta


# config fields a resumed run may change: where it writes and how it computes, not what it
# trains (the evaluate section is read by `orion evaluate` only)
RESUME_FREE = NOT_TRAINED_ON


# config fields that name files: a resume compares the files they name, not the strings
_FILE_FIELDS = ("data.paths", "data.split_file", "train.init_encoder")


def resume_mismatch(
    stored: dict,
    meta: dict,
    cfg: RunConfig,
    hyper: Hyper,
    ignore: tuple[str, ...] = (),
    data_digest: str | None = None,
) -> list[str]:
    """What differs between a checkpoint's run (its stored config and meta) and the run asked
    to resume it, as "field: was A, now B" lines; empty when the resume continues that run.

    Every trained-on field counts (``RESUME_FREE`` and the evaluate section do not); fields
    an older checkpoint lacks are not compared. Relative paths (data, the stage-1 encoder)
    are compared as the files they name: against the checkpoint's ``data_dir`` and this
    working directory, so resuming from another directory with the same relative paths is
    caught. ``ignore`` names further fields left out. ``data_digest`` (the source's, see
    :func:`source_meta`) is compared with the checkpoint's where both have one: the same
    files holding other data (tracks collected again into the same path) count as a change.
    """
    was = {k: v for k, v in flatten(stored).items() if not k.startswith("evaluate.")}
    now = flatten(cfg)
    here = str(Path.cwd())
    then_dir = meta.get("data_dir") or here  # older checkpoints: read where we are now
    changed = []
    for key in sorted(set(was) & set(now)):
        if key in RESUME_FREE or key in ignore:
            continue
        a, b = was[key], now[key]
        if key in _FILE_FIELDS:
            a, b = files_named(a, then_dir), files_named(b, here)
        if a != b:
            changed.append(f"{key}: was {a!r}, now {b!r}")
    if "hyper" in meta:  # a sweep variant's traced loss weights and lr scale
        given = hyper_meta(hyper)
        for key in sorted(set(meta["hyper"]) & set(given)):
            a, b = np.asarray(meta["hyper"][key]), np.asarray(given[key])
            if a.shape != b.shape or not np.array_equal(a, b):
                changed.append(f"hyper {key}: was {meta['hyper'][key]}, now {given[key]}")
    then = meta.get("data_digest")
    # other files named, or another split of them: that line says why the data differ
    named = any(line.startswith(("data.paths:", "data.split_file:")) for line in changed)
    if then is not None and data_digest is not None and then != data_digest and not named:
        where = (
            "data.paths names files that now hold other data"
            if cfg.data.paths
            else "the tracks given (with no data.paths: the default arena tracks, collected "
            "into the tracks cache) are other tracks"
        )
        changed.append(
            f"the training data: {where} (digest was {then[:12]}, now {data_digest[:12]})"
        )
    return changed


def frames_changed(checkpoint: Path, source: Any, reused: bool = False) -> str | None:
    """The line a resume from ``checkpoint`` prints when the frames of ``source``'s dataset
    differ from the ones its meta recorded (``frames_digest``: names and byte sizes), else
    None. Said, not refused: a frame repaired after it stopped a run, or frames rendered
    again, are what the user chose to train on; the trajectories themselves are checked by
    :func:`resume_mismatch`. ``reused``: ``checkpoint`` is a finished sweep variant's, kept
    as it is rather than resumed."""
    now = getattr(source, "frames_digest", None)
    then = ckpt.read_header(checkpoint)["meta"].get("frames_digest") if now else None
    if then is None or now is None or then == now:
        return None
    return (
        f"note: the frames of data.paths differ from the ones {checkpoint} trained on "
        f"(their names or byte sizes: rendered again, or a frame repaired; digest was "
        f"{then[:12]}, now {now[:12]}); "
        + (
            f"its finished result is kept (delete {checkpoint.parent} to train it on these)"
            if reused
            else "resuming on the frames there now"
        )
    )


def hyper_meta(hyper: Hyper) -> dict[str, Any]:
    """A run's traced hyperparameters as JSON for its checkpoints' meta (a sweep variant's
    loss weights and learning-rate scale live here, not in its config), its schedule's
    length left out (the config has it)."""
    kept = {k: v for k, v in hyper._asdict().items() if k not in ("total_steps", "warmup_steps")}
    return {k: np.asarray(local_copy(v), np.float64).round(8).tolist() for k, v in kept.items()}


def state_to_tree(state: TrainState) -> dict[str, Any]:
    """The checkpointed form of a TrainState."""
    return dict(state._asdict())


def tree_to_state(tree: dict[str, Any]) -> TrainState:
    """Inverse of :func:`state_to_tree`."""
    return TrainState(**tree)


def check_stage1_header(path: str | os.PathLike, header: dict[str, Any]) -> None:
    """CheckpointError naming a stage-2 checkpoint given as a stage-1 encoder (its header,
    ``checkpoint.read_header``): it holds every module, so loading it would warm-start the
    whole policy under the name of a stage-1 encoder."""
    if checkpoint_stage(header["meta"]) == 2:
        raise ckpt.CheckpointError(
            f"{path} is a stage-2 checkpoint (method {header['meta'].get('method', '?')!r}); "
            "train.init_encoder takes a stage-1 encoder (orion pretrain's)"
        )


# where a fresh start moves an earlier run it finds in its folder (train.loop)
EARLIER_RUN = "earlier-run"
# where set_aside_earlier_run gathers the files before they replace earlier-run/
PENDING_EARLIER_RUN = f".{EARLIER_RUN}.pending"


def set_aside_earlier_run(run_dir: Path) -> tuple[Path | None, bool]:
    """A fresh start in a folder holding an earlier run's checkpoints moves them, with that
    run's metrics.jsonl, config.json and curves.png, into ``run_dir/earlier-run/`` (replacing
    one left there) before it writes anything. Returns (that folder, True); (the folder,
    False) when there were no checkpoints but an earlier fresh start, killed before its
    first checkpoint, left one; (None, False) when there is neither. The caller deletes the
    folder once this run has a checkpoint of its own.

    Left in place, a kill before this run's first checkpoint would have --resume continue
    the earlier run with this run's rows as its history, and their higher steps would
    outrank this run's own; moved, a mistaken fresh start keeps them until this run has a
    checkpoint (moved back, the earlier run resumes).

    The files go into a pending folder first, the log and config before the checkpoints,
    which then replaces ``earlier-run/``: a start killed part way is finished by the next
    one (checkpoints left in the folder, or a pending folder, say where it stopped)."""
    if not run_dir.is_dir():
        return None, False
    aside, pending = run_dir / EARLIER_RUN, run_dir / PENDING_EARLIER_RUN
    found = sorted(p for p in run_dir.iterdir() if ckpt.is_checkpoint_name(p.name))
    if not found and not pending.is_dir():
        return (aside if aside.is_dir() else None), False
    pending.mkdir(exist_ok=True)
    if found:
        for name in ("metrics.jsonl", "config.json", "curves.png"):
            if (run_dir / name).exists():
                os.replace(run_dir / name, pending / name)
        for p in found:
            os.replace(p, pending / p.name)
    shutil.rmtree(aside, ignore_errors=True)
    os.replace(pending, aside)
    return aside, True


def check_encoder_outside(encoder: str | os.PathLike, run_dir: str | os.PathLike) -> None:
    """CheckpointError when the stage-1 encoder is one of ``run_dir``'s own checkpoints, or
    of the earlier run a fresh start set aside there (``run_dir/earlier-run/``): the stage-2
    run would outrank, overwrite, prune or delete it, and a resume would find it first."""
    path, run = Path(encoder).resolve(), Path(run_dir).resolve()
    if path.parent in (run, run / EARLIER_RUN) and ckpt.is_checkpoint_name(path.name):
        raise ckpt.CheckpointError(
            f"the stage-1 encoder {encoder} is a checkpoint of this run's folder {run_dir}"
            + (" (an earlier run set aside there)" if path.parent != run else "")
            + ": train stage 2 into another --out"
        )


def load_encoder_into(state: TrainState, path: str | os.PathLike) -> TrainState:
    """Replace the policy modules a stage-1 checkpoint trained (goal encoder, ...) in ``state``.

    A stage-2 checkpoint is refused, naming its method: it holds every module, so loading it
    would warm-start the whole policy under the name of a stage-1 encoder.
    """
    check_stage1_header(path, ckpt.read_header(path))
    loaded = ckpt.load_checkpoint(path)
    src = loaded.state["params"]
    missing = [k for k in src if k not in state.params and k != "ce_head"]
    if missing:
        raise ckpt.CheckpointError(f"{path}: modules {missing} are not part of this policy")

    def merge(params):
        out = dict(params)
        for name, sub in src.items():
            if name == "ce_head":
                continue
            template = params[name]
            if jax.tree.structure(template) != jax.tree.structure(sub) or any(
                np.shape(a) != np.shape(b)
                for a, b in zip(jax.tree.leaves(template), jax.tree.leaves(sub))
            ):
                raise ckpt.CheckpointError(
                    f"{path}: module {name!r} has other shapes than this model config"
                )
            out[name] = jax.tree.map(
                lambda t, s: np.asarray(s, dtype=np.asarray(t).dtype), template, sub
            )
        return out

    state = state._replace(params=merge(state.params), ema_params=merge(state.ema_params))
    # The encoder's class statistics travel with it (the evaluator's class probe reads them);
    # stage 2 goes on merging its batches into them from there (nc-joint as its loss's
    # statistics, the other methods as statistics only, for the diagnostics).
    stats = loaded.state.get("class_stats")
    if stats is not None and np.shape(stats["mean"]) == np.shape(state.class_stats.mean):
        state = state._replace(
            class_stats=type(state.class_stats)(
                **{k: np.asarray(stats[k], np.float32) for k in state.class_stats._fields}
            )
        )
    return state


def local_copy(x: Any) -> Any:
    """A replicated array spanning several hosts as this host's copy (checkpoints are host
    arrays); anything else as is."""
    if isinstance(x, jax.Array) and not x.is_fully_addressable:
        return np.asarray(x.addressable_data(0))
    return x
