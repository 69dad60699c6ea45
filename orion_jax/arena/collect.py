"""Expert demonstrations: vmapped episodes over maps, kept as pose tracks or written as GNM data.

The NoMaD / GNM layout written by :func:`write_gnm_dataset`::

    OUT/dataset.json                       metric_waypoint_spacing, decision_hz, maps, seeds
    OUT/<map>_<episode>/0.jpg, 1.jpg, ...  one frame per decision
    OUT/<map>_<episode>/traj_data.pkl      {"position": [T, 2] float, "yaw": [T] float}

Pose tracks (:func:`save_tracks`, ``.npz``) hold the same episodes without
images, for rendering on device during training.
"""

from __future__ import annotations

import json
import math
import pickle
import zipfile
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from orion_jax.arena.env import ArenaEnv, EnvParams
from orion_jax.arena.expert import ExpertParams, expert_action, expert_init
from orion_jax.atomic import write_npz

DONE_RADIUS = 0.5  # m: an episode ends once the expert is this close to the goal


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
    """Decisions that comfortably cover the route at the expert's speed."""
    return int(math.ceil(1.5 * env.route.length / speed * env.cfg.decision_hz)) + 40


def expert_episode(
    env: ArenaEnv, key: jnp.ndarray, env_params: EnvParams, expert_params: ExpertParams, steps: int
):
    """One expert episode. -> (poses [steps, 3] before each decision, length, collisions)"""
    waypoints = jnp.asarray(env.route.waypoints)
    clearance = jnp.asarray(env.route.clearance)
    k_env, k_exp = jax.random.split(key)
    state = env.reset(k_env, env_params)

    def _decision(carry, _):
        state, es = carry
        action, es = expert_action(
            waypoints,
            clearance,
            state.pose,
            state.clearance,
            es,
            expert_params,
            env.cfg,
            env.route.spacing,
        )
        return (env.step(state, action), es), state.pose

    (state, _), poses = jax.lax.scan(_decision, (state, expert_init(k_exp)), None, length=steps)
    done = jnp.linalg.norm(poses[:, :2] - env.goal, axis=1) < DONE_RADIUS
    length = jnp.where(done.any(), jnp.argmax(done) + 1, steps)
    return poses, length, state.collisions


def collect_episodes(
    envs: Sequence[ArenaEnv],
    episodes: int,
    key: jnp.ndarray,
    env_params: EnvParams | None = None,
    expert_params: ExpertParams | None = None,
    steps: int | None = None,
) -> Tracks:
    """``episodes`` vmapped expert episodes on every env (one compiled program per map)."""
    env_params = env_params or EnvParams()
    expert_params = expert_params or ExpertParams()
    steps = steps or max(episode_steps(e) for e in envs)
    poses, lengths, ids, hits = [], [], [], []
    for i, env in enumerate(envs):
        keys = jax.random.split(jax.random.fold_in(key, i), episodes)
        run = jax.jit(
            jax.vmap(lambda k, e=env: expert_episode(e, k, env_params, expert_params, steps))
        )
        p, n, c = jax.device_get(run(keys))
        poses.append(p)
        lengths.append(n)
        hits.append(c)
        ids.append(np.full(episodes, i, np.int32))
    return Tracks(
        poses=np.concatenate(poses).astype(np.float32),
        lengths=np.concatenate(lengths).astype(np.int32),
        map_ids=np.concatenate(ids),
        collisions=np.concatenate(hits).astype(np.int32),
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
    )
    return write_npz(path, arrays)


def load_tracks(path: str | Path) -> Tracks:
    """Read pose tracks written by :func:`save_tracks`; ValueError naming a corrupt file."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"pose tracks {path} do not exist")
    try:
        with np.load(path, allow_pickle=False) as z:
            missing = {"poses", "lengths", "map_ids", "map_names"} - set(z.files)
            if missing:
                raise ValueError(f"{path}: not a pose-track file (missing {sorted(missing)})")
            return Tracks(
                z["poses"],
                z["lengths"],
                z["map_ids"],
                z["collisions"],
                tuple(str(s) for s in z["map_names"]),
                tuple(int(s) for s in z["map_seeds"]),
                float(z["decision_hz"]),
            )
    except (OSError, EOFError, KeyError, zipfile.BadZipFile) as err:
        raise ValueError(f"pose tracks {path} are truncated or corrupt: {err}") from err


def write_gnm_dataset(
    out: str | Path,
    tracks: Tracks,
    envs: Sequence[ArenaEnv],
    render_strength: float = 0.0,
    seed: int = 0,
) -> Path:
    """Render every track's frames and write the NoMaD/GNM layout under ``out``."""
    import cv2

    from orion_jax.arena import camera

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    names = []
    for i, env in enumerate(envs):
        render = jax.jit(
            jax.vmap(lambda p, rp, e=env: camera.render(e.scene, p, rp, e.cfg), in_axes=(0, None))
        )
        for j in np.flatnonzero(tracks.map_ids == i):
            n = int(tracks.lengths[j])
            params = camera.random_render_params(
                jax.random.key(seed * 100003 + int(j)), render_strength
            )
            frames = np.asarray(render(jnp.asarray(tracks.poses[j, :n]), params))
            folder = out / f"{env.map.name}_{int(j):04d}"
            folder.mkdir(exist_ok=True)
            for t, frame in enumerate(frames):
                cv2.imwrite(str(folder / f"{t}.jpg"), cv2.cvtColor(frame, cv2.COLOR_RGB2BGR))
            with open(folder / "traj_data.pkl", "wb") as f:
                pickle.dump(
                    {
                        "position": tracks.poses[j, :n, :2].astype(np.float64),
                        "yaw": tracks.poses[j, :n, 2].astype(np.float64),
                    },
                    f,
                )
            names.append(folder.name)
    meta = {
        "metric_waypoint_spacing": tracks.metric_waypoint_spacing,
        "decision_hz": tracks.decision_hz,
        "maps": list(tracks.map_names),
        "map_seeds": list(tracks.map_seeds),
        "trajectories": names,
    }
    (out / "dataset.json").write_text(json.dumps(meta, indent=2))
    return out
