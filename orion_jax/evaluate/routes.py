"""Routes bound to the arena for evaluation: env, pure env functions, topological map, expert.

:func:`setup_route` builds one route on its own; :func:`setup_routes` builds every route of
a call so that they share one program per method (``evaluate.share_routes``): the maps'
MJX models padded to one box count (``arena.padded_envs``, ``arena.shared_worlds``) and
the topological maps to one node count (``rollout.pad_route``).
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import jax.numpy as jnp

from orion_jax.evaluate import rollout


@dataclass(frozen=True)
class RouteSetup:
    """One route bound to the arena: env, pure env functions, route arrays, expert functions.

    ``run_cfg`` is the protocol config the route was built with: its arena (decision rate,
    speed limits) drives the env, so the controllers of every method deploy with it too.
    With routes shared (:func:`setup_routes`) also the program every route runs through:
    ``shared_fns`` (one env's functions, driven by ``world``) and ``padded_route``.
    """

    name: str
    env: Any
    fns: rollout.EnvFns
    route: rollout.Route
    expert: tuple[Any, Any]
    run_cfg: Any
    shared_fns: rollout.EnvFns | None = None
    world: Any = None
    padded_route: rollout.Route | None = None


def _env_params(ev: Any):
    from orion_jax.arena import EnvParams

    return EnvParams(
        start_pos_noise=jnp.float32(ev.start_pos_noise),
        start_yaw_noise=jnp.float32(ev.start_yaw_noise),
        render_strength=jnp.float32(ev.render_strength),
        distractor_shift=jnp.float32(ev.distractor_shift),
    )


def env_fns(env: Any, params: Any) -> rollout.EnvFns:
    """An env's reset / step / observe as the rollout's world-first pure functions."""
    return rollout.EnvFns(
        reset=lambda world, key: env.reset(key, params, world),
        step=lambda world, state, action: env.step(state, action, world),
        observe=lambda world, state: env.observe(state, world),
        pose=lambda s: s.pose,
        collisions=lambda s: s.collisions,
        step_control=lambda world, state, control: env.step_control(state, control, world),
        control_ticks=env.control_ticks,
    )


def setup_route(name: str, run_cfg: Any, env: Any = None, scene: Any = None) -> RouteSetup:
    """Arena env, topological map and expert of a built-in route name or a map file
    (``env``: the route's env when already built, e.g. padded by :func:`setup_routes`;
    ``scene``: the camera scene its map's images are rendered from, default the env's own)."""
    from orion_jax.arena import ArenaEnv, ExpertParams, build_topomap, expert_action, expert_init

    ev, acfg = run_cfg.evaluate, run_cfg.arena
    env = env if env is not None else ArenaEnv.from_name(name, acfg)
    fns = env_fns(env, _env_params(ev))
    topo = build_topomap(env, acfg, spacing_m=ev.node_spacing_m, scene=scene)
    route = rollout.Route(
        node_images=jnp.asarray(topo.images),
        node_poses=jnp.asarray(topo.poses),
        goal_pose=jnp.asarray(topo.goal_pose),
        goal_tolerance=jnp.float32(topo.goal_tolerance),
        node_spacing=jnp.float32(topo.spacing_m),
        expert_path=env.route.arrays(),
    )

    def expert_step(state, es, path):
        if path is None:
            raise ValueError(
                f"route {name!r}: the expert needs the route's expert_path (arena Route.arrays)"
            )
        return expert_action(path, state.pose, state.clearance, es, ExpertParams(), acfg)

    return RouteSetup(name, env, fns, route, (expert_init, expert_step), run_cfg)


def setup_routes(names: list[str], run_cfg: Any) -> list[RouteSetup]:
    """Every route set up to share one program per method (``evaluate.share_routes``).

    The envs are padded to one box count, the routes to one node count and the expert's
    paths to one waypoint count; each setup keeps its own functions and unpadded route too
    (the metrics, figures and recordings use those).
    """
    from orion_jax.arena import padded_envs, shared_worlds

    envs = padded_envs(list(names), run_cfg.arena)
    driver, worlds = shared_worlds(envs)
    shared_fns = env_fns(driver, _env_params(run_cfg.evaluate))
    setups = [
        setup_route(n, run_cfg, e, w.scene) for n, e, w in zip(names, envs, worlds, strict=True)
    ]
    nodes = max(s.route.node_poses.shape[0] for s in setups)
    points = max(len(e.route.waypoints) for e in envs)

    def padded(s: RouteSetup) -> rollout.Route:
        return rollout.pad_route(s.route, nodes)._replace(expert_path=s.env.route.arrays(points))

    return [
        replace(s, shared_fns=shared_fns, world=w, padded_route=padded(s))
        for s, w in zip(setups, worlds, strict=True)
    ]


def map_environment(setup: RouteSetup) -> str:
    """Table 1's environment of a route: "Indoor" or "Outdoor", as its map's theme is."""
    from orion_jax.arena.textures import THEMES

    return "Indoor" if THEMES[setup.env.map.theme].indoor else "Outdoor"


def route_tag(name: str) -> str:
    """A file-name-safe tag of a route: its name, or a map file's stem."""
    return Path(name).stem if Path(name).suffix else name
