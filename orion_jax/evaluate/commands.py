"""``orion evaluate``: the paper's closed-loop protocol on built-in routes or map files."""

from __future__ import annotations

import argparse
import sys

from orion_jax.config import add_config_arguments


def register(sub) -> None:
    """Add ``orion evaluate`` to the ``orion`` parser."""
    p = sub.add_parser("evaluate", help="closed-loop navigation evaluation (paper Table 1)")
    p.add_argument(
        "checkpoints",
        nargs="*",
        help="checkpoint .npz files (same label = seeds; evaluate.stack_methods=true stacks "
        "methods of one network into one program)",
    )
    add_config_arguments(p, default_preset="paper")
    p.add_argument("--routes", default=None, help="comma-separated route names or map files")
    p.add_argument("--episodes", type=int, default=None, help="episodes per route")
    p.add_argument(
        "--policy", default="", help="baselines to add as rows: expert, random (comma-separated)"
    )
    p.add_argument(
        "--label",
        action="append",
        default=None,
        help="table label: once for every checkpoint, or once per checkpoint in their order "
        "(checkpoints of one label are its seeds; default: the method in each checkpoint)",
    )
    p.add_argument("--out", default="runs/eval", help="output folder")
    p.add_argument("--trace", action="store_true", help="save per-episode traces (.npz)")
    p.add_argument(
        "--linear-probe",
        action="append",
        default=None,
        metavar="FILE",
        help="linear_probes.npz of orion geometry: the traces' and videos' probe_class comes "
        "from the linear probe fitted on each checkpoint (default: its nearest class mean)",
    )
    p.add_argument("--record", default="", help="episode ids to render as mp4 + rerun, e.g. 0,3")
    p.add_argument(
        "--resume",
        action="store_true",
        help="read the routes an interrupted run of these settings finished (--out/routes/) "
        "instead of running them again",
    )
    p.add_argument(
        "--no-progress",
        action="store_true",
        help="do not print a line to stderr as each method finishes a route",
    )
    p.set_defaults(func=_run)


def _protocol_config(args: argparse.Namespace):
    """The checkpoint's config (arena and model must match it) or the preset, plus --set."""
    from orion_jax.config import from_dict, override, parse_overrides, preset

    overrides = parse_overrides(args.overrides)
    if args.routes:
        overrides["evaluate.routes"] = args.routes
    if args.episodes is not None:
        overrides["evaluate.episodes"] = args.episodes
    if args.checkpoints:
        from orion_jax.train.checkpoint import load_checkpoint

        return override(from_dict(load_checkpoint(args.checkpoints[0]).config), overrides)
    return preset(args.preset, overrides)


def _run(args: argparse.Namespace) -> int:
    from orion_jax.evaluate import runner
    from orion_jax.evaluate.methods import baseline_method, load_methods, with_run_options

    cfg = _protocol_config(args)
    if args.label and not args.checkpoints:
        raise ValueError("--label names checkpoints' rows: give checkpoint files with it")
    if args.linear_probe and not args.checkpoints:
        raise ValueError("--linear-probe reads checkpoints' encoders: give checkpoint files")
    methods = (
        load_methods(args.checkpoints, args.label, args.linear_probe) if args.checkpoints else []
    )
    for m in methods:
        if m.run_cfg.arena.image_size != cfg.arena.image_size:
            raise ValueError(
                f"checkpoint of {m.label!r} was trained on {m.run_cfg.arena.image_size} px "
                f"images, the protocol renders {cfg.arena.image_size} px"
            )
    baselines = [b.strip() for b in args.policy.split(",") if b.strip()]
    for kind in baselines:
        if kind not in ("expert", "random"):
            raise ValueError(f"--policy {kind!r}: choose expert or random")
        methods.append(baseline_method(kind, cfg))
    if not methods:
        raise ValueError("orion evaluate: give checkpoint files and/or --policy expert,random")
    # the run options here, not only inside runner.evaluate, so --record reruns match
    methods = [with_run_options(m, cfg.evaluate) for m in methods]
    record = _record_ids(args.record, cfg.evaluate.episodes)
    hook = _media_hook(args.out, record, cfg, methods)
    log = None if args.no_progress else lambda line: print(line, file=sys.stderr, flush=True)
    results = runner.evaluate(
        methods, list(cfg.evaluate.routes), cfg, args.out, args.trace, hook, args.resume, log
    )
    from orion_jax.evaluate.report import to_markdown

    if again := results["meta"]["resumed_routes"]:
        print(f"read back from {args.out}/routes/ (finished earlier): {', '.join(again)}")

    print(to_markdown(results), end="")
    print(f"wrote {args.out}/results.json and {args.out}/table.md")
    return 0


def _record_ids(text: str, episodes: int) -> list[int]:
    """``--record`` as episode ids, checked before any route runs (a bad id, or rerun missing
    for the recordings, would otherwise stop the run after its first route's episodes)."""
    try:
        record = [int(i) for i in text.split(",") if i.strip()]
    except ValueError:
        raise ValueError(f"--record {text!r}: give episode ids, e.g. 0,3") from None
    if bad := [i for i in record if not 0 <= i < episodes]:
        raise ValueError(f"--record {bad}: episodes run from 0 to {episodes - 1}")
    if record:
        import importlib

        importlib.import_module("rerun")  # ModuleNotFoundError: the CLI names the package
    return record


def _media_hook(out: str, record: list[int], cfg, methods):
    """Per route: a Fig. 3 top-down PNG of episode 0 of every method, mp4 + rrd of chosen ones."""
    from pathlib import Path

    import numpy as np

    from orion_jax.evaluate import runner
    from orion_jax.evaluate.routes import route_tag
    from orion_jax.viz import figures

    camera = {"hfov_deg": cfg.arena.hfov_deg, "camera_height": cfg.arena.camera_height}
    reruns: dict = {}  # each method's rerun program, reused by every shared route

    def hook(setup, nav, keys, by_method):
        walls = figures.walls_from_boxes(np.asarray(setup.env.boxes))
        route = {
            "node_xy": np.asarray(setup.route.node_poses)[:, :2],
            "goal_xy": np.asarray(setup.route.goal_pose)[:2],
            "goal_tolerance": float(setup.route.goal_tolerance),
        }
        tag = route_tag(setup.name)
        paths = {
            label: np.asarray(tr[0].poses[0])[np.asarray(tr[0].active[0])][:, :2]
            for label, tr in by_method.items()
        }
        figures.route_comparison(
            Path(out) / f"topdown_{tag}.png",
            route["node_xy"],
            route["goal_xy"],
            route["goal_tolerance"],
            paths,
            walls,
            title=f"{tag}: episode 0",
        )
        if not record:
            return
        for method in methods:
            picked = keys[np.asarray(record)]
            trace = runner.rerun_episodes(method, setup, nav, picked, reruns)
            names = _class_names(method)
            for j, ep in enumerate(record):
                stem = Path(out) / "episodes" / f"{tag}__{method.label}__ep{ep:03d}"
                fps = cfg.arena.decision_hz
                figures.episode_video(f"{stem}.mp4", trace, j, route, camera, fps, walls, names)
                figures.episode_recording(f"{stem}.rrd", trace, j, route, camera, fps, walls)

    return hook


def _class_names(method) -> list[str] | None:
    """The names of the classes a method's probe labels (None: it has no probe)."""
    if not method.probe:
        return None
    from orion_jax.objectives import num_classes
    from orion_jax.viz.geometry import ordinal_class_names

    objective = method.run_cfg.objective
    return ordinal_class_names(num_classes(objective), objective.num_bins, objective.class_scheme)
