"""Datasets on disk in the NoMaD/GNM layout: validation, train/test split and the sample index.

Layout of one dataset folder::

    DATASET/
      dataset.json          {"metric_waypoint_spacing": 0.25}  (or dataset.yaml; or set
                            DataConfig.metric_spacing, one value per path, which wins)
      TRAJ_A/0.jpg 1.jpg ... traj_data.pkl   {"position": [T, 2], "yaw": [T]}
      TRAJ_B/...

Every non-hidden subfolder is a trajectory. The split is either ``DataConfig.split_file`` (a
text file naming the TRAIN trajectories, one per line, as ``TRAJ`` or ``DATASET/TRAJ``; all
others are test) or a seeded ratio (``split_ratio`` of each dataset's trajectories, ranked by a
hash of ``split_seed`` and the name: :mod:`orion_jax.data.splits`). The sample index
(trajectory, time, largest goal offset) is cached under a key that hashes every parameter it
depends on and every file's name, size and mtime.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import re
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from orion_jax.atomic import write_bytes, write_npz
from orion_jax.choices import check_choice
from orion_jax.data.config import GOAL_RULES
from orion_jax.data.errors import DatasetError
from orion_jax.data.frames import check_images_decode, check_jpeg, read_poses
from orion_jax.data.metadata import dataset_metadata, dataset_rate, dataset_spacing  # noqa: F401
from orion_jax.data.splits import select_split

# 2: trajectory folders are stored resolved (1 kept them as given, relative to the working
# directory the index was built from, while the key is of the resolved dataset paths);
# 3: traj_frames (each trajectory's frame names and sizes, for the training data's digest);
# 4: a yaw not [T] / [T, 1] refused, padding after a JPEG's end marker up to 4 KiB accepted
# (an index cached under 3 may hold what these checks now decide otherwise)
INDEX_VERSION = 4
_JPG = re.compile(r"^(0|[1-9]\d*)\.jpg$")  # 0.jpg, 1.jpg, ...: NoMaD's names, unpadded
_PADDED = re.compile(r"^0\d+\.jpg$")


@dataclass(frozen=True)
class SampleIndex:
    """Trajectories of one split and the samples they give (numpy; see module docstring).

    traj_dirs [n] str, traj_dataset [n] int, traj_start [n] / traj_len [n] into ``poses``
    [sum T, 3] (x, y, yaw, float64), scale [n] metric spacing x waypoint spacing,
    rows [S, 3] (trajectory, t, largest goal offset in steps), min_offset the smallest offset;
    traj_frames [n] str, a sha1 of each trajectory's frames' names and byte sizes (a frame
    written again to another size changes it; where the folder lies, its files' times and
    a rewrite to the same size do not).
    """

    traj_dirs: np.ndarray
    traj_dataset: np.ndarray
    traj_start: np.ndarray
    traj_len: np.ndarray
    poses: np.ndarray
    scale: np.ndarray
    rows: np.ndarray
    min_offset: int
    traj_frames: np.ndarray
    skipped: tuple[tuple[str, str], ...] = ()

    @property
    def num_samples(self) -> int:
        """Number of (trajectory, t) samples."""
        return int(self.rows.shape[0])


def _scan(cfg: Any) -> list[tuple[int, str, Path, list]]:
    """(dataset id, 'DATASET/TRAJ', folder, [(file, size, mtime_ns)]) for every trajectory."""
    if not cfg.paths:
        raise DatasetError("no dataset paths given (data.paths)")
    found = []
    given: dict[Path, Path] = {}  # resolved folder -> the path given for it
    for i, root in enumerate(cfg.paths):
        root = Path(root)
        if root.is_file():
            hint = " (pose tracks? they are arena data: data.source=arena)" * (
                root.suffix == ".npz"
            )
            raise DatasetError(f"dataset folder {root} is a file, not a folder{hint}")
        if not root.is_dir():
            raise FileNotFoundError(f"dataset folder {root} does not exist")
        real = root.resolve()
        if real in given:
            twice = str(given[real]) == str(root)
            raise DatasetError(
                f"data.paths: {root} is listed twice"
                if twice
                else f"data.paths: {given[real]} and {root} are one folder ({real})"
            )
        given[real] = root
        subs = sorted(p for p in root.iterdir() if p.is_dir() and not p.name.startswith("."))
        if not subs:
            hint = " (pose tracks? give its poses.npz, data.source=arena)" * (
                (root / "poses.npz").is_file()
            )
            raise DatasetError(f"dataset folder {root} holds no trajectory folders{hint}")
        for sub in subs:
            files = sorted(
                (e.name, e.stat().st_size, e.stat().st_mtime_ns)
                for e in os.scandir(sub)
                if e.is_file()
            )
            # named by the resolved folder: "." or ".." or a link names the dataset as its
            # folder's own name does (split files and the ratio split's order use the name)
            found.append((i, f"{real.name}/{sub.name}", sub, files))
    # a split file names trajectories DATASET/TRAJ: two of one name would be one to it
    seen: dict[str, Path] = {}
    for _, name, sub, _ in found:
        if name in seen:
            raise DatasetError(
                f"data.paths: {seen[name]} and {sub} are both trajectory {name!r} (named by "
                "their dataset folder and their own folder): rename one dataset folder"
            )
        seen[name] = sub
    return found


def index_key(cfg: Any, split: str, trajs: list, spacings: list[float]) -> str:
    """Hash of every input of the sample index: parameters, split and each file's stat."""
    fields = (
        "context_size len_traj_pred waypoint_spacing goal_rule min_goal_dist max_goal_dist "
        "split_ratio split_seed split_file skip_bad decode_check"
    ).split()
    params = {f: getattr(cfg, f) for f in fields}
    if cfg.split_file:
        st = Path(cfg.split_file).stat()
        params["split_file_stat"] = (st.st_size, st.st_mtime_ns)
    params.update(version=INDEX_VERSION, split=split, spacings=spacings)
    params["paths"] = [str(Path(p).resolve()) for p in cfg.paths]
    h = hashlib.sha256(json.dumps(params, sort_keys=True).encode())
    for ds, name, _, files in trajs:
        h.update(json.dumps([ds, name, files]).encode())
    return h.hexdigest()[:24]


def load_trajectory(folder: Path, files: list, cfg: Any) -> np.ndarray:
    """Validate one trajectory folder (poses, images, length) and return its poses [T, 3]."""
    poses = read_poses(folder)
    frames = sorted(int(m.group(1)) for m in (_JPG.match(f[0]) for f in files) if m)
    missing = sorted(set(range(len(poses))) - set(frames))
    padded = sorted(f[0] for f in files if _PADDED.match(f[0]))
    # zero-padded names standing in for missing frames (a stray one beside them is left)
    if padded and int(padded[0][:-4]) in missing:
        raise DatasetError(
            f"{folder / padded[0]}: frames are named 0.jpg, 1.jpg, ... (the frame index, no "
            f"leading zeros), as traj_data.pkl's rows are numbered; rename the "
            f"{len(padded)} zero-padded ones"
        )
    if missing:  # name the file first: a deleted image is the usual cause of a count mismatch
        more = f" (and {len(missing) - 1} more)" if len(missing) > 1 else ""
        raise DatasetError(
            f"{folder / f'{missing[0]}.jpg'}: missing image{more}; traj_data.pkl has "
            f"{len(poses)} positions"
        )
    if len(frames) != len(poses):
        raise DatasetError(
            f"{folder}: {len(frames)} images but traj_data.pkl has {len(poses)} positions"
        )
    need = (cfg.context_size + cfg.len_traj_pred) * cfg.waypoint_spacing + 1
    if len(poses) < need:
        raise DatasetError(
            f"{folder}: {len(poses)} frames, shorter than context + prediction ({need} frames)"
        )
    for t in range(len(poses)):
        check_jpeg(folder / f"{t}.jpg")
    if cfg.decode_check:
        record = decoded_record(folder, files, cfg)
        if not record.exists():
            check_images_decode(folder, len(poses), cfg.num_threads)
            write_bytes(record, b"")
    return poses


def decoded_record(folder: Path, files: list, cfg: Any) -> Path:
    """The marker that every image of ``folder`` decoded, as its files are now: named by a
    hash of the folder's absolute path and its (file, size, mtime_ns) list, in
    ``cache_dir(cfg)/decoded``. ``data.decode_check`` decodes a trajectory only while no
    marker of it exists, so the indices of other splits and goal rules (stage 1, stage 2,
    the test split) do not decode it again; a file edited, added or removed is decoded
    anew."""
    text = json.dumps([str(Path(folder).resolve()), [list(f) for f in files]])
    return cache_dir(cfg) / "decoded" / hashlib.sha256(text.encode()).hexdigest()[:32]


def sample_rows(num_frames: int, cfg: Any) -> np.ndarray:
    """(t, largest goal offset) [S, 2] of one trajectory: context before, N waypoints after."""
    ws = cfg.waypoint_spacing
    t = np.arange(cfg.context_size * ws, num_frames - cfg.len_traj_pred * ws)
    max_off = np.minimum(cfg.max_goal_dist, (num_frames - 1 - t) // ws)
    keep = max_off >= goal_min_offset(cfg)
    return np.stack([t[keep], max_off[keep]], axis=1)


def goal_min_offset(cfg: Any) -> int:
    """Smallest goal offset: 0 (a negative) under the NoMaD rule, min_goal_dist under ORION's.

    DatasetError naming the field when the rule could draw no real goal: max_goal_dist < 1,
    or under ORION's rule a min_goal_dist outside 1..max_goal_dist (offset 0 is a negative).
    """
    check_choice("data.goal_rule", cfg.goal_rule, GOAL_RULES, DatasetError)
    if cfg.max_goal_dist < 1:
        raise DatasetError(f"data.max_goal_dist must be >= 1, got {cfg.max_goal_dist}")
    if cfg.goal_rule == "orion" and not 1 <= cfg.min_goal_dist <= cfg.max_goal_dist:
        raise DatasetError(
            f"data.min_goal_dist must be in 1..data.max_goal_dist ({cfg.max_goal_dist}) under "
            f"the orion goal rule, got {cfg.min_goal_dist}"
        )
    return 0 if cfg.goal_rule == "nomad" else cfg.min_goal_dist


def cache_dir(cfg: Any) -> Path:
    """Where sample indices are cached: data.cache_dir, $ORION_CACHE or ~/.cache/orion_jax."""
    if cfg.cache_dir:
        return Path(cfg.cache_dir)
    return Path(os.environ.get("ORION_CACHE", Path.home() / ".cache" / "orion_jax")) / "index"


def build_index(cfg: Any, split: str = "train", verbose: bool = True) -> SampleIndex:
    """The sample index of ``split`` over ``cfg.paths`` (a DataConfig), from cache when valid.

    Bad trajectories raise (naming the file) unless ``cfg.skip_bad``; then they are left out,
    printed and listed in ``index.skipped``.
    """
    trajs = _scan(cfg)
    spacings = [dataset_spacing(Path(p), cfg, i) for i, p in enumerate(cfg.paths)]
    chosen = select_split(trajs, cfg, split)
    if not chosen:
        how = (
            f"data.split_file {cfg.split_file} leaves no trajectory for it"
            if cfg.split_file
            else f"data.split_ratio = {cfg.split_ratio} of {len(trajs)} trajectories leaves "
            f"none for it; set data.split_ratio or data.split_file"
        )
        raise DatasetError(f"split {split!r} of {', '.join(map(str, cfg.paths))} is empty: {how}")
    path = cache_dir(cfg) / f"{index_key(cfg, split, chosen, spacings)}.npz"
    index = _load_cached(path) if path.is_file() else None
    if index is None:
        index = _build(chosen, spacings, cfg, split)
        _save_cached(path, index)
    if index.skipped and verbose:
        print(f"skipped {len(index.skipped)} bad trajectories:")
        for folder, reason in index.skipped:
            print(f"  {folder}: {reason}")
    return index


def _build(chosen: list, spacings: list[float], cfg: Any, split: str) -> SampleIndex:
    dirs, ds_ids, lens, poses, rows, frames, skipped = [], [], [], [], [], [], []
    for ds, _, folder, files in chosen:
        try:
            p = load_trajectory(folder, files, cfg)
        except (DatasetError, FileNotFoundError) as err:
            if not cfg.skip_bad:
                raise
            skipped.append((str(folder.resolve()), str(err)))
            continue
        r = sample_rows(len(p), cfg)
        rows.append(np.concatenate([np.full((len(r), 1), len(dirs)), r], axis=1))
        # resolved: the cache key is of the resolved dataset paths, so one cached index serves
        # every working directory the dataset is named from
        dirs.append(str(folder.resolve()))
        ds_ids.append(ds)
        lens.append(len(p))
        poses.append(p)
        frames.append(frames_digest(files))
    if not dirs:
        raise DatasetError(f"split {split!r} has no usable trajectory ({len(skipped)} skipped)")
    if not any(len(r) for r in rows):
        raise DatasetError(
            f"split {split!r} of {', '.join(map(str, cfg.paths))} gives no sample: its "
            f"{len(dirs)} trajectories (at most {max(lens)} frames) are too short for a goal "
            f"at least {goal_min_offset(cfg)} waypoints ahead (data.goal_rule = "
            f"{cfg.goal_rule!r}, data.min_goal_dist = {cfg.min_goal_dist}) past a context of "
            f"{cfg.context_size} frames, every {cfg.waypoint_spacing} frames"
        )
    lens = np.asarray(lens, np.int64)
    return SampleIndex(
        traj_dirs=np.asarray(dirs),
        traj_dataset=np.asarray(ds_ids, np.int32),
        traj_start=np.concatenate([[0], np.cumsum(lens)[:-1]]).astype(np.int64),
        traj_len=lens,
        poses=np.concatenate(poses),
        scale=np.asarray([spacings[d] * cfg.waypoint_spacing for d in ds_ids], np.float64),
        rows=np.concatenate(rows).astype(np.int64),
        min_offset=goal_min_offset(cfg),
        traj_frames=np.asarray(frames),
        skipped=tuple(skipped),
    )


def frames_digest(files: list) -> str:
    """sha1 of a trajectory's frames (``_scan``'s (name, size, mtime) of its files): their
    names and byte sizes in frame order, not their times (a copy keeps the digest)."""
    sized = sorted((int(m.group(1)), size) for name, size, _ in files if (m := _JPG.match(name)))
    return hashlib.sha1(json.dumps(sized).encode()).hexdigest()


def _save_cached(path: Path, index: SampleIndex) -> None:
    arrays = {f.name: getattr(index, f.name) for f in dataclasses.fields(index)}
    arrays["min_offset"] = np.asarray(index.min_offset)
    arrays["skipped"] = np.asarray([json.dumps(s) for s in index.skipped], dtype=str)
    write_npz(path, arrays)  # atomic: a crash never leaves half an index under the key


def _load_cached(path: Path) -> SampleIndex | None:
    """The cached index at ``path``, or None (said, naming the file) when it does not read
    back as one: the index is derived from the dataset, so it is built again in its place."""
    try:
        with np.load(path) as z:
            data = {k: z[k] for k in z.files}
        data["min_offset"] = int(data["min_offset"])
        data["skipped"] = tuple(tuple(json.loads(s)) for s in data["skipped"].tolist())
        return SampleIndex(**data)
    except (OSError, ValueError, KeyError, TypeError, EOFError, zipfile.BadZipFile) as err:
        print(f"{path}: the cached sample index does not read ({err!r}); building it again")
        return None


def goal_pairs(index: SampleIndex) -> tuple[np.ndarray, np.ndarray]:
    """Every (row, offset) pair the goal rule can draw: row ids [P] and offsets [P]."""
    return row_offset_pairs(index.rows[:, 2], index.min_offset)


def row_offset_pairs(max_offsets: np.ndarray, min_offset: int) -> tuple[np.ndarray, np.ndarray]:
    """(row ids [P], offsets [P]) of every offset min_offset..max_offsets[r] of every row r,
    in row order (the pairs of sample rows whose largest goal offsets are ``max_offsets``)."""
    counts = np.asarray(max_offsets) - min_offset + 1
    row_ids = np.repeat(np.arange(counts.size), counts)
    first = np.cumsum(counts) - counts
    offsets = np.arange(row_ids.size) - np.repeat(first, counts) + min_offset
    return row_ids, offsets


def pose_at(index: SampleIndex, traj: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Poses [..., 3] of trajectory ``traj`` at frame ``t`` (broadcasting)."""
    return index.poses[index.traj_start[traj] + t]
