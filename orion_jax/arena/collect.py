"""Expert demonstrations: vmapped episodes over maps, kept as pose tracks or written as GNM data.

The NoMaD / GNM layout written by :func:`write_gnm_dataset`::

    OUT/dataset.json                       metric_waypoint_spacing, decision_hz, maps, seeds
    OUT/<map>_<episode>/0.jpg, 1.jpg, ...  one frame per decision
    OUT/<map>_<episode>/traj_data.pkl      {"position": [T, 2] float, "yaw": [T] float}

Pose tracks (:class:`orion_jax.arena.tracks.Tracks`, written by ``save_tracks``) hold the
same episodes without images, for rendering on device during training.
"""

from __future__ import annotations

import dataclasses
import json
import math
import pickle
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from orion_jax.arena.env import ArenaEnv, EnvParams, World
from orion_jax.arena.expert import ExpertParams, RoutePath, expert_action, expert_init
from orion_jax.arena.tracks import Tracks
from orion_jax.atomic import write_bytes, write_text
from orion_jax.jpeg import jpeg_problem

DONE_RADIUS = 0.5  # m: an episode ends once the expert is this close to the goal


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
    same = resume and _read_marker(marker) == settings
    if resume and not same:
        print(f"{out}: no export of these settings to resume; rendering every trajectory")
    # No metadata of an earlier export describes this one while it is written (the loader
    # refuses a folder without dataset.json, which is written last), even under the same
    # settings: other tracks may be going into the same folders.
    (out / "dataset.json").unlink(missing_ok=True)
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
                jpg = folder / f"{t}.jpg"
                if not cv2.imwrite(str(jpg), cv2.cvtColor(frame, cv2.COLOR_RGB2BGR)):
                    raise OSError(f"{jpg}: opencv could not write the frame")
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
    # every frame whole (a power loss may keep the poses file and lose a frame's tail)
    return not any(jpeg_problem(folder / f"{t}.jpg") for t in range(len(poses["yaw"])))


def _read_marker(marker: Path) -> Any:
    """An earlier export's settings (``render.json``), or None when there are none that
    parse (said, naming the file: the export is then rendered again)."""
    if not marker.exists():
        return None
    try:
        return json.loads(marker.read_text())
    except (OSError, ValueError) as err:
        print(f"{marker}: does not parse ({err}); not resuming the export it marked")
        return None
