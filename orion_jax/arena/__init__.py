"""The MJX arena: maps, the Husky world, the environment API, the expert and demonstrations.

The JAX camera lives in :mod:`orion_jax.arena.camera` (imported on use, not here).
"""

import contextlib as _contextlib
import io as _io

# mujoco.mjx prints "Failed to import warp" on every import when the optional Warp backend
# is absent; this package uses only the JAX implementation, so keep that line off stdout.
with _contextlib.redirect_stdout(_io.StringIO()):
    import mujoco.mjx  # noqa: F401

from orion_jax.arena.collect import collect_episodes, expert_episode, write_gnm_dataset
from orion_jax.arena.env import ArenaEnv, EnvParams, EnvState, World
from orion_jax.arena.expert import (
    ExpertParams,
    ExpertState,
    Route,
    RoutePath,
    expert_action,
    expert_init,
    perturbed_params,
    plan_route,
)
from orion_jax.arena.maps import GridMap, MapError, load_map, parse_map
from orion_jax.arena.mjcf import build_model, map_to_mjcf
from orion_jax.arena.registry import MAPS, get_map, procedural_map
from orion_jax.arena.topomap import TopoMap, build_topomap
from orion_jax.arena.tracks import Tracks, load_tracks, save_tracks
from orion_jax.arena.worlds import padded_envs, shared_worlds

__all__ = [
    "MAPS",
    "ArenaEnv",
    "World",
    "padded_envs",
    "shared_worlds",
    "EnvParams",
    "EnvState",
    "ExpertParams",
    "ExpertState",
    "GridMap",
    "MapError",
    "Route",
    "RoutePath",
    "TopoMap",
    "Tracks",
    "build_model",
    "build_topomap",
    "collect_episodes",
    "expert_action",
    "expert_episode",
    "expert_init",
    "get_map",
    "load_map",
    "load_tracks",
    "map_to_mjcf",
    "parse_map",
    "perturbed_params",
    "plan_route",
    "procedural_map",
    "save_tracks",
    "write_gnm_dataset",
]
