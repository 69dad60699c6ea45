"""Maps that share one compiled program: envs padded to one box count, and their worlds.

Everything that differs between maps of equal shapes is an :class:`orion_jax.arena.env.World`
pytree; :func:`shared_worlds` checks that two maps' MJX models differ only in array values
and naming / drawing fields, and returns one driver env plus each map's world.
"""

from __future__ import annotations

import copy
import dataclasses
from collections.abc import Sequence
from typing import Any

import jax
import numpy as np

from orion_jax.arena.config import ArenaConfig
from orion_jax.arena.env import ArenaEnv, World, _camera
from orion_jax.arena.mjcf import map_boxes

# Fields of the MJX model that only name, draw or describe things: maps that share a
# program may differ in these (the first map's are used), never in anything else.
_VISUAL_FIELDS = ("name", "tex_", "mat_", "ntex", "nmat", "signature", "stat", "geom_rbound_hfield")


def padded_envs(
    names: list[str], cfg: ArenaConfig | None = None, seed: int | Sequence[int] = 0
) -> list:
    """Envs of map names / files, padded to one box count (a single map is not padded).

    ``seed`` is every map's texture seed, or one seed per map."""
    from orion_jax.arena.registry import get_map

    maps = [get_map(n) for n in names]
    seeds = [seed] * len(maps) if isinstance(seed, int) else [int(s) for s in seed]
    if len(seeds) != len(maps):
        raise ValueError(f"padded_envs: {len(seeds)} seeds for {len(maps)} maps")
    if len(maps) < 2:
        return [ArenaEnv(m, cfg, s) for m, s in zip(maps, seeds, strict=True)]
    slots = max(sum(len(b) for b in map_boxes(m, s)) for m, s in zip(maps, seeds, strict=True))
    return [ArenaEnv(m, cfg, s, box_slots=slots) for m, s in zip(maps, seeds, strict=True)]


def _static_fields(obj: Any, prefix: str = "") -> dict[str, Any]:
    """The non-array fields of an MJX model (recursing into its option / impl parts)."""
    out = {}
    for f in dataclasses.fields(obj):
        v = getattr(obj, f.name)
        if dataclasses.is_dataclass(v):
            out.update(_static_fields(v, f"{prefix}{f.name}."))
        elif not isinstance(v, jax.Array):
            out[prefix + f.name] = v
    return out


def _visual(name: str) -> bool:
    """Whether a dotted field name is one of the naming / drawing fields."""
    return any(part.startswith(_VISUAL_FIELDS) for part in name.split("."))


def shared_worlds(envs: list[ArenaEnv]) -> tuple[ArenaEnv, list[World]]:
    """One env whose functions drive every env's world, and those worlds (equal shapes).

    The envs must come from :func:`padded_envs` (one box count) with one arena config. Their
    MJX models may differ only in array values and in naming / drawing fields; a model
    that differs in anything physics reads statically (geom types, contact flags, bodies,
    joints, solver options) is an error naming the map and the field.
    """
    if not envs:
        raise ValueError("shared_worlds needs at least one env")
    base = envs[0]
    for env in envs[1:]:
        if env.cfg != base.cfg:
            raise ValueError(f"map {env.map.source}: another arena config than {base.map.source}")
        if env.mj_model.ngeom != base.mj_model.ngeom:
            raise ValueError(
                f"map {env.map.source} has {env.mj_model.ngeom} geoms, {base.map.source} "
                f"{base.mj_model.ngeom}: build the envs with padded_envs (one box count)"
            )
        ours, theirs = _static_fields(base.model), _static_fields(env.model)
        for name, value in ours.items():
            if _visual(name):
                continue
            other = theirs.get(name)
            same = type(value) is type(other) and (
                np.array_equal(np.asarray(value), np.asarray(other))
                if isinstance(value, np.ndarray)
                else value == other
            )
            if not same:
                raise ValueError(
                    f"map {env.map.source}: its MJX model differs from {base.map.source}'s in "
                    f"the static field {name!r}, so the two cannot share one program"
                )
    shapes = [[np.shape(x) for x in e._leaves] for e in envs]
    shared = tuple(i for i in base._shared if all(s[i] == shapes[0][i] for s in shapes))
    for i in set(base._shared) - set(shared):
        path = jax.tree_util.keystr(jax.tree_util.tree_flatten_with_path(base.model)[0][i][0])
        if not _visual(path.strip(".")):
            raise ValueError(f"the maps' MJX models differ in the shape of {path}")
    slots = max(e.obstacle_geoms.size for e in envs)
    camera = _camera()
    scenes = [None] * len(envs)
    if camera is not None:
        stacked = camera.stack_scenes([e.scene for e in envs])
        scenes = [jax.tree.map(lambda x, i=i: x[i], stacked) for i in range(len(envs))]
    worlds = [e._make_world(shared, slots, sc) for e, sc in zip(envs, scenes, strict=True)]
    driver = copy.copy(base)
    driver._shared, driver._world = shared, worlds[0]
    return driver, worlds
