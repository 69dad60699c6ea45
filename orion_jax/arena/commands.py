"""``orion arena show|list`` and ``orion collect``: thin wrappers over the arena library."""

from __future__ import annotations

import argparse

from orion_jax.config import add_config_arguments, config_from_args


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the arena subcommands."""
    arena = subparsers.add_parser("arena", help="inspect arena maps")
    sub = arena.add_subparsers(dest="arena_command", required=True)
    lst = sub.add_parser("list", help="list the built-in maps")
    lst.set_defaults(func=_list)
    show = sub.add_parser("show", help="top-down PNG, first-person strip, optional rerun file")
    show.add_argument("map", help="built-in map name, procedural-<seed>, or a map file")
    show.add_argument("--out", default="arena_show")
    show.add_argument("--spacing", type=float, default=None, help="subgoal spacing (m)")
    show.add_argument("--frames", type=int, default=8)
    show.add_argument("--no-render", action="store_true", help="top-down view only")
    show.add_argument("--rerun", action="store_true", help="also write <map>.rrd")
    add_config_arguments(show, default_preset="paper")
    show.set_defaults(func=_show)

    collect = subparsers.add_parser("collect", help="expert demonstrations on procedural maps")
    collect.add_argument("--maps", type=int, default=4, help="number of procedural maps")
    collect.add_argument("--episodes", type=int, default=8, help="episodes per map")
    collect.add_argument("--out", required=True)
    collect.add_argument("--seed", type=int, default=0, help="first map seed and episode key")
    collect.add_argument("--steps", type=int, default=None, help="decisions per episode")
    collect.add_argument("--tracks-only", action="store_true", help="write poses.npz, no images")
    collect.add_argument("--clean", action="store_true", help="no expert perturbations")
    collect.add_argument("--render-strength", type=float, default=0.5)
    collect.add_argument(
        "--resume",
        action="store_true",
        help="keep the trajectories an interrupted export of these settings finished",
    )
    add_config_arguments(collect, default_preset="paper")
    collect.set_defaults(func=_collect)


def _list(args) -> int:
    from orion_jax.arena.registry import MAPS

    for name, make in MAPS.items():
        gmap = make()
        print(
            f"{name:28s} {gmap.shape[0]}x{gmap.shape[1]} cells of {gmap.cell_size:g} m, "
            f"theme {gmap.theme}, tolerance {gmap.goal_tolerance:g} m"
        )
    return 0


def _show(args) -> int:
    from orion_jax.arena.env import ArenaEnv
    from orion_jax.arena.show import show_map

    cfg = config_from_args(args).arena
    env = ArenaEnv.from_name(args.map, cfg)
    for path in show_map(env, args.out, args.spacing, args.frames, not args.no_render, args.rerun):
        print(path)
    print(f"route {env.route.length:.1f} m, {len(env.boxes)} boxes, {env.mj_model.ngeom} geoms")
    return 0


def _collect(args) -> int:
    import time
    from pathlib import Path

    import jax
    import numpy as np

    from orion_jax.arena.collect import (
        DONE_RADIUS,
        check_export_folder,
        collect_episodes,
        export_folders,
        track_map_ids,
        write_gnm_dataset,
    )
    from orion_jax.arena.env import EnvParams
    from orion_jax.arena.expert import ExpertParams, perturbed_params
    from orion_jax.arena.tracks import save_tracks
    from orion_jax.arena.worlds import padded_envs

    if args.maps < 1 or args.episodes < 1:
        raise ValueError(f"--maps and --episodes must be >= 1 (got {args.maps}, {args.episodes})")
    cfg = config_from_args(args).arena
    seeds = [args.seed + i for i in range(args.maps)]
    # padded to one box count: one compiled program for every map's episodes (the padding
    # boxes are invisible, so the camera renders what the unpadded maps show)
    envs = padded_envs([f"procedural-{s}" for s in seeds], cfg, seeds)
    out = Path(args.out)
    if not args.tracks_only:  # refused before the episodes are collected, not after
        map_ids = track_map_ids(args.maps, args.episodes)
        check_export_folder(out, export_folders([e.map.name for e in envs], map_ids))
    start = time.perf_counter()
    tracks = collect_episodes(
        envs,
        args.episodes,
        jax.random.key(args.seed),
        env_params=EnvParams(start_pos_noise=0.2, start_yaw_noise=0.3),
        expert_params=ExpertParams() if args.clean else perturbed_params(),
        steps=args.steps,
    )
    elapsed = time.perf_counter() - start
    save_tracks(out / "poses.npz", tracks)
    if not args.tracks_only:
        write_gnm_dataset(out, tracks, envs, args.render_strength, args.seed, args.resume)
    # reached: the last recorded pose within DONE_RADIUS of its map's goal (an episode that
    # gets there at its last decision has length == steps, so the length alone cannot tell)
    last = tracks.poses[np.arange(len(tracks.lengths)), tracks.lengths - 1, :2]
    goals = np.asarray([envs[i].goal for i in tracks.map_ids], np.float32)
    reached = float(np.mean(np.linalg.norm(last - goals, axis=1) < DONE_RADIUS))
    print(
        f"{len(tracks.lengths)} episodes on {args.maps} maps in {elapsed:.1f} s; "
        f"reached goal {reached:.0%}, collisions {int(tracks.collisions.sum())}, "
        f"metric_waypoint_spacing {tracks.metric_waypoint_spacing:.3f} m -> {out}"
    )
    return 0
