"""Pose tracks: expert episodes kept as poses without images (``.npz``), written and read
whole, and checked when read (:func:`tracks_problem`). :mod:`orion_jax.arena.collect`
records them; training renders them on device.
"""

from __future__ import annotations

import warnings
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from orion_jax.atomic import write_npz

# What collect_episodes records for one config changes with the simulator, not only with the
# config: track files carry the version (absent before 2), and the training sources' track
# cache has it in its file names, so tracks of an older simulator are collected again.
# 2: the MJX timestep fills the decision period (arena physics_step); before, a 4 Hz
# decision simulated 0.24 s.
COLLECTION_VERSION = 2


@dataclass(frozen=True)
class Tracks:
    """Expert episodes as poses: poses [N, T, 3] (valid up to lengths [N]) and their maps."""

    poses: np.ndarray
    lengths: np.ndarray
    map_ids: np.ndarray  # [N] index into map_names
    collisions: np.ndarray  # [N]
    map_names: tuple[str, ...]
    map_seeds: tuple[int, ...]  # texture seed of each map's model
    decision_hz: float
    collection_version: int = COLLECTION_VERSION  # the simulator that recorded them

    @property
    def metric_waypoint_spacing(self) -> float:
        """Mean distance (m) between consecutive recorded poses."""
        steps = [
            np.linalg.norm(np.diff(p[:n, :2], axis=0), axis=1)
            for p, n in zip(self.poses, self.lengths)
        ]
        steps = np.concatenate([s for s in steps if len(s)]) if steps else np.zeros(1)
        return float(steps.mean()) if steps.size else 0.0


def save_tracks(path: str | Path, tracks: Tracks) -> Path:
    """Write pose tracks as ``.npz`` (atomically: an interrupted write leaves no file)."""
    arrays = dict(
        poses=tracks.poses,
        lengths=tracks.lengths,
        map_ids=tracks.map_ids,
        collisions=tracks.collisions,
        map_names=np.array(tracks.map_names),
        map_seeds=np.array(tracks.map_seeds),
        decision_hz=np.asarray(tracks.decision_hz),
        collection_version=np.asarray(tracks.collection_version),
    )
    return write_npz(path, arrays)


# the arrays save_tracks writes (collection_version aside, which older files lack)
_TRACK_ARRAYS = (
    "poses",
    "lengths",
    "map_ids",
    "collisions",
    "map_names",
    "map_seeds",
    "decision_hz",
)


def tracks_problem(tracks: Tracks) -> str | None:
    """What makes ``tracks`` unusable, in words (None when nothing): shapes that disagree,
    lengths past the recorded frames, map ids past the map list, a rate that is not a
    positive number, or a pose that is not finite (its track and frame named)."""
    poses = np.asarray(tracks.poses)
    if poses.ndim != 3 or poses.shape[2] != 3:
        return f"poses are {poses.shape}, not [tracks, frames, 3] (x, y, yaw)"
    n, t = poses.shape[:2]
    lengths, ids = np.asarray(tracks.lengths), np.asarray(tracks.map_ids)
    for name, arr in (("lengths", lengths), ("map_ids", ids), ("collisions", tracks.collisions)):
        if np.shape(arr) != (n,):
            return f"{name} is {np.shape(arr)}, not one value per track ({n},)"
    if not np.issubdtype(lengths.dtype, np.integer) or not np.issubdtype(ids.dtype, np.integer):
        return f"lengths ({lengths.dtype}) and map_ids ({ids.dtype}) must be integers"
    if bad := np.flatnonzero((lengths < 1) | (lengths > t)).tolist():
        return f"track {bad[0]} has length {int(lengths[bad[0]])}, outside 1..{t} recorded frames"
    if len(tracks.map_seeds) != len(tracks.map_names):
        return f"{len(tracks.map_seeds)} map_seeds for {len(tracks.map_names)} map_names"
    if bad := np.flatnonzero((ids < 0) | (ids >= len(tracks.map_names))).tolist():
        return f"track {bad[0]} names map {int(ids[bad[0]])} of {len(tracks.map_names)} map_names"
    if not (np.isfinite(tracks.decision_hz) and tracks.decision_hz > 0):
        return f"decision_hz is {tracks.decision_hz}, not a positive number"
    bad_pose = ~np.isfinite(poses).all(axis=2) & (np.arange(t) < lengths[:, None])
    if bad_pose.any():
        track, frame = (int(i) for i in np.argwhere(bad_pose)[0])
        return f"track {track} frame {frame} has a pose that is not finite: {poses[track, frame]}"
    return None


def load_tracks(path: str | Path) -> Tracks:
    """Read pose tracks written by :func:`save_tracks`; ValueError naming a corrupt file, and
    a warning naming a file recorded by an older simulator (:data:`COLLECTION_VERSION`)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"pose tracks {path} do not exist")
    try:
        with np.load(path, allow_pickle=False) as z:
            missing = set(_TRACK_ARRAYS) - set(z.files)
            if missing:
                tracks = None
            else:
                tracks = Tracks(
                    z["poses"],
                    z["lengths"],
                    z["map_ids"],
                    z["collisions"],
                    tuple(str(s) for s in z["map_names"]),
                    tuple(int(s) for s in z["map_seeds"]),
                    float(z["decision_hz"]),
                    int(z["collection_version"]) if "collection_version" in z.files else 1,
                )
    except (OSError, EOFError, KeyError, zipfile.BadZipFile) as err:
        raise ValueError(f"pose tracks {path} are truncated or corrupt: {err}") from err
    except (TypeError, ValueError) as err:  # an array of the wrong kind (text poses, say)
        raise ValueError(f"pose tracks {path}: an array of the wrong kind: {err}") from err
    if tracks is None:
        what = "not a pose-track file" if "poses" in missing else "pose tracks"
        raise ValueError(f"{path}: {what} (missing {sorted(missing)})")
    if problem := tracks_problem(tracks):
        raise ValueError(f"pose tracks {path}: {problem}")
    if tracks.collection_version < COLLECTION_VERSION:
        warnings.warn(
            f"pose tracks {path} were recorded by an older simulator (collection version "
            f"{tracks.collection_version} < {COLLECTION_VERSION}: a 4 Hz decision simulated "
            "0.24 s, not 0.25 s); collect them again (orion collect) for tracks that match "
            "what evaluation simulates",
            stacklevel=2,
        )
    return tracks
