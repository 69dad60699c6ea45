"""Batch sources for the trainer: ``source.batch(step) -> Batch``, deterministic in (seed, step).

Being a function of the step (not an iterator) is what makes ``--resume`` exact:
the resumed run draws the very batches the interrupted one would have.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import replace
from pathlib import Path

import jax
import numpy as np

from orion_jax import objectives
from orion_jax.arrays import pytree_digest
from orion_jax.config import RunConfig
from orion_jax.diffusion import ActionStats
from orion_jax.train.methods import check_run_length

DEFAULT_TRAIN_MAPS = 4
DEFAULT_EPISODES = 4
# held-out procedural maps start at this seed, far above the training maps (seeds 0..3 by
# default; `orion collect --seed S --maps N` collects S..S+N-1, from S = 0 unless told)
HELD_OUT_FIRST_MAP = 10_000
SPLITS = ("train", "test")


def stage_config(cfg: RunConfig, stage: int) -> RunConfig:
    """Stage 1 draws goals by the ORION rule (3-20 ahead), stage 2 by the NoMaD rule."""
    rule = "orion" if stage == 1 else "nomad"
    return replace(cfg, data=replace(cfg.data, goal_rule=rule))


def samples_per_epoch(source) -> int:
    """Training samples in one pass over a source's data (``source.samples_per_epoch``)."""
    n = getattr(source, "samples_per_epoch", None)
    if n is None:
        raise ValueError(
            f"{type(source).__name__} has no samples_per_epoch: give train.steps instead of "
            "train.epochs / optim.warmup_epochs"
        )
    return int(n)


def resolve_epochs(cfg: RunConfig, source) -> RunConfig:
    """The config with epoch-based lengths turned into steps of this source's data.

    ``train.epochs`` > 0 sets ``train.steps`` and ``optim.warmup_epochs`` > 0 sets
    ``optim.warmup_steps`` (one epoch = samples_per_epoch // batch_size steps, at least 1); the
    epoch fields stay, so resolving again gives the same steps. Without them, ``cfg`` as is.
    A run of no length (``train.steps`` 0 and no epochs) is a ValueError naming both.
    """
    t, o = cfg.train, cfg.optim
    for name, value in (("train.epochs", t.epochs), ("optim.warmup_epochs", o.warmup_epochs)):
        if value < 0:
            raise ValueError(f"config field {name!r} must be >= 0, got {value}")
    check_run_length(cfg)
    if t.epochs <= 0 and o.warmup_epochs <= 0:
        return cfg
    per_epoch = max(1, samples_per_epoch(source) // t.batch_size)
    if t.epochs > 0:
        t = replace(t, steps=max(1, round(t.epochs * per_epoch)))
    if o.warmup_epochs > 0:
        o = replace(o, warmup_steps=round(o.warmup_epochs * per_epoch))
    return replace(cfg, train=t, optim=o)


def _action_stats(cfg: RunConfig) -> ActionStats:
    d = cfg.diffusion
    return ActionStats(np.asarray(d.action_min, np.float32), np.asarray(d.action_max, np.float32))


def _given_edges(edges, cfg: RunConfig) -> np.ndarray:
    """Class edges handed to a source, checked against the config's bin count."""
    edges = np.asarray(edges, np.float64)
    if edges.shape != (cfg.objective.num_bins + 1,):
        raise ValueError(
            f"class edges of shape {edges.shape} for objective.num_bins = "
            f"{cfg.objective.num_bins} (want {cfg.objective.num_bins + 1} edges)"
        )
    return edges


class ArenaSource:
    """Batches rendered on device from expert pose tracks (``data.arena_source``).

    The class edges are the config's (k-means ones fitted to these tracks) unless ``edges``
    [K+1] (radians) are given, e.g. a training run's, to label held-out tracks alike."""

    def __init__(self, cfg: RunConfig, tracks, edges=None):
        from orion_jax.arena import ArenaEnv
        from orion_jax.arena.camera import stack_scenes
        from orion_jax.data.arena_source import make_tracks

        self.cfg = cfg
        # arena_batch is jitted with its config static: keep only the stages it reads, so runs
        # that differ in training settings share one compiled batch function.
        self._batch_cfg = RunConfig(
            objective=cfg.objective, diffusion=cfg.diffusion, arena=cfg.arena, data=cfg.data
        )
        envs = [
            ArenaEnv.from_name(name, cfg.arena, seed)
            for name, seed in zip(tracks.map_names, tracks.map_seeds)
        ]
        self.scenes = stack_scenes([e.scene for e in envs])
        self.tracks = make_tracks(
            tracks.poses, tracks.lengths, tracks.map_ids, cfg.data, tracks.metric_waypoint_spacing
        )
        if edges is None:
            edges = objectives.class_edges(cfg.objective, _track_angles(self.tracks, cfg))
        self.edges = _given_edges(edges, cfg)
        self.pools = None  # data.balanced: every (anchor, goal) pair grouped by class
        if cfg.data.balanced:
            from orion_jax.data.arena_source import class_pools

            self.pools = class_pools(self.tracks, self.edges, cfg.data, cfg.objective)
        self.key = jax.random.PRNGKey(cfg.data.seed)
        self.action_stats = _action_stats(cfg)
        self.metric_waypoint_spacing = tracks.metric_waypoint_spacing
        self.data_hz = float(tracks.decision_hz)  # frames per second of the demonstrations
        # what the batches are drawn from (run_state.source_meta): re-collected tracks in
        # the same file are other data
        # (dtypes fixed: tracks just collected and the same read back from a file are equal)
        maps = [f"{name}:{seed}" for name, seed in zip(tracks.map_names, tracks.map_seeds)]
        self.data_digest = pytree_digest(
            {
                "poses": np.asarray(tracks.poses, np.float32),
                "lengths": np.asarray(tracks.lengths, np.int64),
                "map_ids": np.asarray(tracks.map_ids, np.int64),
                "maps": np.asarray(maps),
            }
        )
        # one epoch = every (track, frame) anchor once, as the disk source counts its samples
        self.samples_per_epoch = int(self.tracks.rows.shape[0])

    def batch(self, step: int):
        """The batch of training step ``step``."""
        from orion_jax.data.arena_source import arena_batch

        key = jax.random.fold_in(self.key, step)
        return arena_batch(
            key,
            self.tracks,
            self.scenes,
            self.edges,
            self._batch_cfg,
            self.cfg.train.batch_size,
            self.pools,
        )


def _track_angles(tracks, cfg: RunConfig):
    """Goal-relative angles of a large plan (only needed for k-means bin edges)."""
    if cfg.objective.bin_scheme != "kmeans":
        return None
    from orion_jax.data.arena_source import draw_plan, plan_labels

    plan = draw_plan(jax.random.PRNGKey(cfg.data.seed + 1), tracks, 4096, cfg.data)
    edges = objectives.equal_angle_edges(cfg.objective.num_bins, cfg.objective.fov_deg)
    lab = plan_labels(tracks, plan, edges, cfg.data, cfg.objective, cfg.diffusion)
    return np.asarray(lab["angle"])


class DiskBatchSource:
    """Batches decoded from GNM-layout folders on background threads (``data.loader``).

    ``split`` = "train" (what training reads) or "test" (the held-out trajectories). The class
    edges are ``edges`` [K+1] when given (a training run's), else the config's, k-means ones
    fitted on the train split (so k-means bins mean the same on both splits)."""

    def __init__(self, cfg: RunConfig, split: str = "train", edges=None):
        from orion_jax.data import disk_source
        from orion_jax.data.metadata import dataset_rate, dataset_spacing

        if split not in SPLITS:
            raise ValueError(f"DiskBatchSource: split must be 'train' or 'test', not {split!r}")
        self.cfg = cfg
        self.split = split
        if edges is not None:
            edges = _given_edges(edges, cfg)
        elif split != "train" and cfg.objective.bin_scheme != "equal":  # fitted on train
            edges = disk_source(cfg, "train").edges
        self.inner = disk_source(cfg, split, edges)
        self.edges = self.inner.edges
        self.action_stats = _action_stats(cfg)
        # Metres per waypoint unit at deployment: the first dataset's (the robot's own data
        # comes first in a mixture), written into checkpoints for the evaluator.
        self.metric_waypoint_spacing = dataset_spacing(Path(cfg.data.paths[0]), cfg.data, 0)
        self.data_hz = dataset_rate(Path(cfg.data.paths[0]))  # None: the metadata says not
        self.samples_per_epoch = self.inner.index.num_samples
        if self.samples_per_epoch < cfg.train.batch_size:  # else the first batch would fail
            from orion_jax.data.errors import DatasetError

            raise DatasetError(
                f"the {split} split of {', '.join(map(str, cfg.data.paths))} gives "
                f"{self.samples_per_epoch} samples, fewer than one batch (train.batch_size = "
                f"{cfg.train.batch_size}): give more trajectories or a smaller batch"
            )
        index = self.inner.index  # its trajectories' poses and lengths (not where they lie)
        self.data_digest = pytree_digest(
            {
                "poses": np.asarray(index.poses, np.float64),
                "traj_len": np.asarray(index.traj_len, np.int64),
                "traj_dataset": np.asarray(index.traj_dataset, np.int64),
                "scale": np.asarray(index.scale, np.float64),
            }
        )
        # the frames' names and byte sizes: a resume over changed frames (re-rendered, or a
        # corrupt one repaired) is said, not refused (run_state.frames_changed)
        self.frames_digest = pytree_digest({"frames": np.asarray(index.traj_frames)})
        self._iter, self._next_step = None, None

    def batch(self, step: int):
        """The batch of training step ``step`` (restarts the loader when steps jump)."""
        from orion_jax.data import iterate_batches

        if self._iter is None or step != self._next_step:
            self.close()  # the old loader's threads stop with it, not when it is collected
            self._iter = iterate_batches(
                self.inner, self.cfg.train.batch_size, start_step=step, drop_last=True
            )
        try:
            batch = next(self._iter)
        except BaseException:  # a decode error ends the loader: the next call starts anew
            self._iter = None
            raise
        self._next_step = step + 1
        return batch

    def close(self) -> None:
        """Stop the loader's threads and drop its prefetched batches (a later ``batch``
        starts it again); for notebooks and scripts that keep the source around."""
        if self._iter is not None:
            self._iter.close()
        self._iter = None


def default_tracks(
    cfg: RunConfig,
    cache_dir: str | Path = "runs/cache",
    maps: int = DEFAULT_TRAIN_MAPS,
    episodes: int = DEFAULT_EPISODES,
    first_map: int = 0,
):
    """Expert tracks on the procedural maps ``first_map .. first_map + maps - 1`` (the
    training maps by default), collected once and cached."""
    from orion_jax.arena import collect_episodes, load_tracks, save_tracks
    from orion_jax.arena.tracks import COLLECTION_VERSION

    spec = {
        "maps": maps,
        "episodes": episodes,
        "arena": repr(cfg.arena),
        "seed": cfg.data.seed,
        "collection": COLLECTION_VERSION,
    }
    if first_map:  # the training maps' cache files keep their names
        spec["first_map"] = first_map
    tag = hashlib.sha1(json.dumps(spec, sort_keys=True).encode()).hexdigest()[:10]
    path = Path(cache_dir) / f"tracks-{tag}.npz"
    if path.exists():
        return load_tracks(path)
    from orion_jax.arena import padded_envs, perturbed_params

    # padded to one box count: every map's episodes run in one compiled program
    seeds = range(first_map, first_map + maps)
    envs = padded_envs([f"procedural-{i}" for i in seeds], cfg.arena, seeds)

    tracks = collect_episodes(
        envs, episodes, jax.random.PRNGKey(cfg.data.seed), expert_params=perturbed_params()
    )
    path.parent.mkdir(parents=True, exist_ok=True)
    save_tracks(path, tracks)
    return tracks


def held_out_tracks(
    cfg: RunConfig,
    cache_dir: str | Path = "runs/cache",
    maps: int = DEFAULT_TRAIN_MAPS,
    episodes: int = DEFAULT_EPISODES,
):
    """Expert tracks on ``maps`` procedural maps from seed ``HELD_OUT_FIRST_MAP`` on, scenes
    the default training data does not hold (the test split of the arena's default data)."""
    return default_tracks(cfg, cache_dir, maps, episodes, first_map=HELD_OUT_FIRST_MAP)


def check_arena_frame_size(cfg: RunConfig) -> None:
    """ValueError unless ``data.image_size`` is ``arena.image_size``: the arena renders the
    training frames of arena data (checked up front, before tracks are collected)."""
    if cfg.arena.image_size != cfg.data.image_size:
        raise ValueError(
            f"arena.image_size {cfg.arena.image_size} != data.image_size "
            f"{cfg.data.image_size}: the arena renders the training frames, so set both"
        )


def make_source(
    cfg: RunConfig, split: str = "train", edges=None, cache_dir: str | Path = "runs/cache"
):
    """The configured source: ``data.source`` = "arena" (tracks .npz or default) or "disk".

    ``split`` = "train" (what training reads) or "test": the GNM folders' test trajectories,
    or, for the arena's default data, expert tracks on held-out procedural maps
    (:func:`held_out_tracks`). A tracks file has no split: "test" is then an error. Either
    split is labelled with ``edges`` [K+1] when given (a checkpoint's ``class_edges``); else
    the test split gets the train split's class edges. ``cache_dir`` holds the arena's
    default tracks.
    """
    if split not in SPLITS:
        raise ValueError(f"split must be one of {SPLITS}, not {split!r}")
    if cfg.data.source == "disk":
        if not cfg.data.paths:
            raise ValueError("data.source is 'disk' but data.paths names no dataset folder")
        return DiskBatchSource(cfg, split, edges)
    if cfg.data.source != "arena":
        raise ValueError(f"data.source must be 'arena' or 'disk', not {cfg.data.source!r}")
    check_arena_frame_size(cfg)  # before any tracks are collected
    from orion_jax.arena import load_tracks

    if cfg.data.paths:
        if len(cfg.data.paths) != 1 or not str(cfg.data.paths[0]).endswith(".npz"):
            folders = any(Path(p).is_dir() for p in cfg.data.paths)
            raise ValueError(
                f"arena source wants one pose-track .npz in data.paths, got {cfg.data.paths}"
                + (" (GNM dataset folders: --set data.source=disk)" if folders else "")
            )
        if split != "train":
            raise ValueError(
                f"data.paths names the tracks file {cfg.data.paths[0]}, which has no {split} "
                "split: a tracks file is read whole (held-out tracks come from orion collect "
                f"--preset <the run's> --seed {HELD_OUT_FIRST_MAP} --tracks-only --out DIR; "
                "pass DIR/poses.npz without a split)"
            )
        return ArenaSource(cfg, load_tracks(cfg.data.paths[0]), edges)
    if split == "train":
        return ArenaSource(cfg, default_tracks(cfg, cache_dir), edges)
    if edges is None and cfg.objective.bin_scheme != "equal":  # fitted on the training maps
        edges = ArenaSource(cfg, default_tracks(cfg, cache_dir)).edges
    return ArenaSource(cfg, held_out_tracks(cfg, cache_dir), edges)


def locate_data_paths(cfg: RunConfig, data_dir: str | None) -> RunConfig:
    """A checkpoint's config with its relative data paths (data.paths, data.split_file)
    found again: each one that exists under ``data_dir`` (the working directory its run read
    them from, ``meta["data_dir"]``) becomes that absolute path, so a checkpoint finds its
    data from any directory; the others stay as given (read against this working
    directory, e.g. after the project folder moved)."""
    if not data_dir:
        return cfg

    def found(path: str) -> str:
        there = Path(data_dir) / path
        return str(there) if path and not Path(path).is_absolute() and there.exists() else path

    data = replace(
        cfg.data,
        paths=tuple(found(str(p)) for p in cfg.data.paths),
        split_file=found(cfg.data.split_file),
    )
    return replace(cfg, data=data)


def reads_tracks_file(cfg: RunConfig) -> bool:
    """Whether the config's data is a pose-tracks file (arena source with data.paths), which
    has no split and is read whole."""
    return cfg.data.source == "arena" and bool(cfg.data.paths)


def held_out_split(cfg: RunConfig) -> str:
    """The split that holds data no training run read: "test", or "train" for a tracks file,
    which has no split and is read whole (``orion geometry``'s and the notebook's default)."""
    return "train" if reads_tracks_file(cfg) else "test"


def describe_source(cfg: RunConfig, split: str = "train") -> str:
    """In words, which data ``make_source(cfg, split)`` reads (for reports)."""
    paths = ", ".join(str(p) for p in cfg.data.paths)
    if cfg.data.source == "disk":
        return f"GNM folders {paths}, {split} split"
    if cfg.data.paths:
        return f"pose tracks {paths} (the whole file)"
    if split == "train":
        return f"expert tracks on the procedural training maps 0-{DEFAULT_TRAIN_MAPS - 1}"
    last = HELD_OUT_FIRST_MAP + DEFAULT_TRAIN_MAPS - 1
    return f"expert tracks on the held-out procedural maps {HELD_OUT_FIRST_MAP}-{last}"
