"""Expert demonstrations: vmapped episodes over maps, kept as pose tracks or written as GNM data.

The NoMaD / GNM layout written by :func:`write_gnm_dataset`::

    OUT/dataset.json                       metric_waypoint_spacing, decision_hz, maps, seeds
    OUT/<map>_<episode>/0.jpg, 1.jpg, ...  one frame per decision
    OUT/<map>_<episode>/traj_data.pkl      {"position": [T, 2] float, "yaw": [T] float}

Pose tracks (:func:`save_tracks`, ``.npz``) hold the same episodes without
images, for rendering on device during training.
"""

from __future__ import annotations

import dataclasses
import json
import math
import pickle
import warnings
import zipfile
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from orion_jax.arena.env import ArenaEnv, EnvParams, World
from orion_jax.arena.expert import ExpertParams, RoutePath, expert_action, expert_init
from orion_jax.atomic import write_bytes, write_npz, write_text

DONE_RADIUS = 0.5  # m: an episode ends once the expert is this close to the goal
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


def episode_steps(env: ArenaEnv, speed: float = 0.8) -> int:
    """Decisions that comfortably cover the route at the expert's speed (m/s; the arena's
    max_speed caps it)."""
    if not speed > 0:
        raise ValueError(f"the expert's speed must be > 0 m/s, got {speed}")
    speed = min(speed, env.cfg.max_speed)
    return int(math.ceil(1.5 * env.route.length / speed * env.cfg.decision_hz)) + 40


def expert_episode(
    env: ArenaEnv,
    key: jnp.ndarray,
    env_params: EnvParams,
    expert_params: ExpertParams,
    steps: int,
    world: World | None = None,
    path: RoutePath | None = None,
):
    """One expert episode. -> (poses [steps, 3] before each decision, length, collisions)

    ``world`` and ``path`` (``Route.arrays``, padded) drive another map of one shared
    program (``shared_worlds``); default ``env``'s own."""
    path = env.route.arrays() if path is None else path
    goal = env.goal if world is None else world.goal
    k_env, k_exp = jax.random.split(key)
    state = env.reset(k_env, env_params, world)

    def _decision(carry, _):
        state, es = carry
        action, es = expert_action(path, state.pose, state.clearance, es, expert_params, env.cfg)
        return (env.step(state, action, world), es), state.pose

    (state, _), poses = jax.lax.scan(_decision, (state, expert_init(k_exp)), None, length=steps)
    done = jnp.linalg.norm(poses[:, :2] - goal, axis=1) < DONE_RADIUS
    length = jnp.where(done.any(), jnp.argmax(done) + 1, steps)
    return poses, length, state.collisions


def track_map_ids(num_maps: int, episodes: int) -> np.ndarray:
    """Map id [num_maps * episodes] int32 of each track :func:`collect_episodes` returns:
    every episode of map 0, then of map 1, ..."""
    return np.repeat(np.arange(num_maps, dtype=np.int32), episodes)


def _one_program(envs: Sequence[ArenaEnv]) -> bool:
    """Whether ``envs`` were padded to one box count (``padded_envs``) and so share a program."""
    return len(envs) > 1 and all(e.box_slots > 0 and e.box_slots == envs[0].box_slots for e in envs)


def collect_episodes(
    envs: Sequence[ArenaEnv],
    episodes: int,
    key: jnp.ndarray,
    env_params: EnvParams | None = None,
    expert_params: ExpertParams | None = None,
    steps: int | None = None,
) -> Tracks:
    """``episodes`` vmapped expert episodes on every env.

    Envs from ``padded_envs`` (one box count) run in one compiled program, vmapped over
    their worlds and padded route paths; others (unpadded) compile one program per map.
    Either way map ``i``'s episodes draw their keys from ``fold_in(key, i)``, and the
    randomisation and expert settings are traced arguments, so collections that differ
    only in them (``orion collect`` and the training tracks) share a compiled program."""
    # float32 arrays, not Python floats: the same program whichever way they were given
    env_params = jax.tree.map(jnp.float32, env_params or EnvParams())
    expert_params = jax.tree.map(jnp.float32, expert_params or ExpertParams())
    steps = steps or max(episode_steps(e, float(expert_params.speed)) for e in envs)
    if not jnp.issubdtype(key.dtype, jax.dtypes.prng_key):  # a raw PRNGKey: the same bits
        key = jax.random.wrap_key_data(key)
    keys = [jax.random.split(jax.random.fold_in(key, i), episodes) for i in range(len(envs))]
    if _one_program(envs):
        from orion_jax.arena.worlds import shared_worlds

        driver, worlds = shared_worlds(list(envs))
        size = max(len(e.route.waypoints) for e in envs)
        paths = [e.route.arrays(size) for e in envs]
        stack = lambda trees: jax.tree.map(lambda *x: jnp.stack(x), *trees)  # noqa: E731

        def one(world, path, k, ep, xp):
            return expert_episode(driver, k, ep, xp, steps, world, path)

        run = jax.jit(
            jax.vmap(jax.vmap(one, in_axes=(None, None, 0, None, None)), (0, 0, 0, None, None))
        )
        out = run(stack(worlds), stack(paths), jnp.stack(keys), env_params, expert_params)
        poses, lengths, hits = (
            np.asarray(x).reshape((-1,) + x.shape[2:]) for x in jax.device_get(out)
        )
    else:
        parts = []
        for env, k in zip(envs, keys, strict=True):
            run = jax.jit(
                jax.vmap(
                    lambda k, ep, xp, e=env: expert_episode(e, k, ep, xp, steps), (0, None, None)
                )
            )
            parts.append(jax.device_get(run(k, env_params, expert_params)))
        poses, lengths, hits = (np.concatenate(x) for x in zip(*parts, strict=True))
    return Tracks(
        poses=np.asarray(poses, np.float32),
        lengths=np.asarray(lengths, np.int32),
        map_ids=track_map_ids(len(envs), episodes),
        collisions=np.asarray(hits, np.int32),
        map_names=tuple(e.map.name for e in envs),
        map_seeds=tuple(e.seed for e in envs),
        decision_hz=float(envs[0].cfg.decision_hz),
    )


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


def write_gnm_dataset(
    out: str | Path,
    tracks: Tracks,
    envs: Sequence[ArenaEnv],
    render_strength: float = 0.0,
    seed: int = 0,
    resume: bool = False,
) -> Path:
    """Render every track's frames and write the NoMaD/GNM layout under ``out``.

    Each trajectory's ``traj_data.pkl`` is written last, whole: a folder with one is
    finished. ``resume`` keeps the finished folders of an interrupted export of the same
    settings (``render.json``: render strength, seed, camera config, maps) whose poses are
    these tracks', and renders the rest; under other settings every folder is rendered
    again. Under other settings every folder's poses file goes before the new settings are
    written, and a folder rendered again loses its frames first, so a kill part way leaves
    folders unfinished, never old frames under a finished mark.

    ValueError, before anything is written, when ``out`` holds folders this export does not
    write (an earlier export of more maps or episodes): the loader reads every folder as a
    trajectory, so they would join the training data.
    """
    import cv2

    from orion_jax.arena import camera

    out = Path(out)
    planned = export_folders([env.map.name for env in envs], tracks.map_ids)
    check_export_folder(out, planned)
    out.mkdir(parents=True, exist_ok=True)
    settings = {
        "render_strength": float(render_strength),
        "seed": int(seed),
        "arena": dataclasses.asdict(envs[0].cfg),
        "maps": [env.map.name for env in envs],
        "map_seeds": [int(env.seed) for env in envs],
    }
    settings = json.loads(json.dumps(settings))  # as read back (tuples become lists)
    marker = out / "render.json"
    same = resume and marker.exists() and json.loads(marker.read_text()) == settings
    if resume and not same:
        print(f"{out}: no export of these settings to resume; rendering every trajectory")
    if not same:  # no folder stays finished under the new settings' mark
        for name in planned:
            (out / name / "traj_data.pkl").unlink(missing_ok=True)
    write_text(marker, json.dumps(settings, indent=2))
    kept, folders = 0, iter(planned)  # the loop below visits the tracks in planned's order
    # one render program for every map: their scenes padded to one shape
    scenes = camera.stack_scenes([env.scene for env in envs])
    for i, env in enumerate(envs):
        scene = jax.tree.map(lambda x, i=i: x[i], scenes)
        for j in np.flatnonzero(tracks.map_ids == i):
            n = int(tracks.lengths[j])
            folder = out / next(folders)
            poses = {
                "position": tracks.poses[j, :n, :2].astype(np.float64),
                "yaw": tracks.poses[j, :n, 2].astype(np.float64),
            }
            if same and _finished(folder, poses):
                kept += 1
                continue
            params = camera.random_render_params(
                jax.random.key(seed * 100003 + int(j)), render_strength
            )
            folder.mkdir(exist_ok=True)
            _clear(folder)
            frames = camera.render_poses(scene, tracks.poses[j, :n], params, env.cfg)
            for t, frame in enumerate(frames):
                cv2.imwrite(str(folder / f"{t}.jpg"), cv2.cvtColor(frame, cv2.COLOR_RGB2BGR))
            # written last and whole: a trajectory cut short by a kill has no poses file,
            # which the loader reports (data/gnm.py), rather than a partial one
            write_bytes(folder / "traj_data.pkl", pickle.dumps(poses))
    meta = {
        "metric_waypoint_spacing": tracks.metric_waypoint_spacing,
        "decision_hz": tracks.decision_hz,
        "maps": list(tracks.map_names),
        "map_seeds": list(tracks.map_seeds),
        "trajectories": planned,
    }
    write_text(out / "dataset.json", json.dumps(meta, indent=2))
    if resume:
        print(f"{out}: kept {kept} finished trajectories, rendered {len(planned) - kept}")
    return out


def export_folders(map_names: Sequence[str], map_ids: np.ndarray) -> list[str]:
    """The trajectory folder names :func:`write_gnm_dataset` writes, in its order: track ``j``
    on map ``map_ids[j]`` goes to ``<map name>_<j:04d>``."""
    map_ids = np.asarray(map_ids)
    return [
        f"{name}_{int(j):04d}"
        for i, name in enumerate(map_names)
        for j in np.flatnonzero(map_ids == i)
    ]


def check_export_folder(out: str | Path, folders: Sequence[str]) -> None:
    """ValueError naming the folders in ``out`` that an export of ``folders`` would not write
    (the loader reads every folder as a trajectory, so they would join the data); called by
    :func:`write_gnm_dataset`, and by ``orion collect`` before it collects."""
    out = Path(out)
    if not out.is_dir():
        return
    wanted = set(folders)
    stale = sorted(
        p.name
        for p in out.iterdir()
        if p.is_dir() and not p.name.startswith(".") and p.name not in wanted
    )
    if stale:
        more = f" and {len(stale) - 5} more" if len(stale) > 5 else ""
        raise ValueError(
            f"{out} holds folders this export does not write ({', '.join(stale[:5])}{more}); "
            "the loader would read them as trajectories: remove them or export to another folder"
        )


def _clear(folder: Path) -> None:
    """Remove an earlier export's poses file (first: the folder is then unfinished) and frames
    from ``folder``, so a shorter track or other settings leave none of the old ones."""
    (folder / "traj_data.pkl").unlink(missing_ok=True)
    for frame in folder.glob("*.jpg"):
        if frame.stem.isdigit():
            frame.unlink()


def _finished(folder: Path, poses: dict[str, np.ndarray]) -> bool:
    """Whether an earlier export finished ``folder`` with these poses: its poses file (written
    after every frame) holds them and every frame is there."""
    try:
        with open(folder / "traj_data.pkl", "rb") as f:
            have = pickle.load(f)
    except (OSError, EOFError, ValueError, pickle.UnpicklingError):
        return False
    if not isinstance(have, dict):
        return False
    if not all(np.array_equal(np.asarray(have.get(k)), v) for k, v in poses.items()):
        return False
    return all((folder / f"{t}.jpg").is_file() for t in range(len(poses["yaw"])))
