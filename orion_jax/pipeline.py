"""The main job, ``orion demo``: the whole pipeline at a size that finishes on a CPU.

expert tracks on procedural training maps -> stage 1 ORION pretraining of the
goal encoder -> stage 2 NoMaD training from that encoder -> closed-loop
evaluation on an unseen built-in route, next to the expert and random bounds ->
the representation geometry of both checkpoints on held-out maps (``orion geometry``).
"""

from __future__ import annotations

import json
import sys
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import jax

from orion_jax.atomic import write_text
from orion_jax.config import RunConfig, add_config_arguments, config_from_args, override


def _stage(
    cfg: RunConfig, stage: int, method: str, out: Path, steps: int | None, **extra: Any
) -> RunConfig:
    """The stage's config; ``steps`` None keeps the preset's length (epochs when it has them)."""
    from orion_jax.train.sources import stage_config

    changes = {"train.method": method, "train.out_dir": str(out)}
    if steps is not None:
        changes.update({"train.steps": steps, "train.epochs": 0})
    changes.update(extra)
    return stage_config(override(cfg, changes), stage)


def run_pipeline(
    cfg: RunConfig,
    out_dir: str | Path = "runs/demo",
    *,
    stage1_steps: int | None = None,
    stage2_steps: int | None = None,
    routes: tuple[str, ...] = ("indoor-basic",),
    progress: bool = True,
    resume: bool = False,
    stage1_balanced: bool = True,
    log=print,
) -> dict[str, Any]:
    """Run tracks -> stage 1 -> stage 2 -> evaluation; returns a summary dict (also saved).

    ``resume`` continues an interrupted run in ``out_dir``: each stage goes on from its last
    checkpoint (refused where the settings differ from the ones it trained with), a finished
    stage is not trained again, and finished routes of the evaluation are read back
    (``runner.evaluate(resume=True)``); tracks come from ``out_dir/cache`` either way.

    ``progress``: the training bars, and a line per evaluated route and method, on stderr.

    ``stage1_balanced``: stage 1 trains on class-balanced batches (``data.balanced``). The
    expert mostly drives straight, so uniform batches hold few samples of the side classes
    (in the demo's probe batches 7-11% near left or right, under 1% far); the probes and
    stage 2 draw uniform ones either way."""
    from orion_jax.arena.registry import get_map
    from orion_jax.evaluate import report, runner
    from orion_jax.evaluate.methods import baseline_method, load_methods
    from orion_jax.train.loop import train
    from orion_jax.train.methods import check_run_length, get_method
    from orion_jax.train.probe import FIRST_PROBE_STEP, nc_probe
    from orion_jax.train.sources import (
        ArenaSource,
        check_arena_frame_size,
        default_tracks,
        describe_source,
        held_out_tracks,
    )
    from orion_jax.train.state import init_state
    from orion_jax.versions import package_versions
    from orion_jax.viz import geometry_io

    for name, steps in (("stage1_steps", stage1_steps), ("stage2_steps", stage2_steps)):
        if steps is not None and steps < 1:
            raise ValueError(f"{name} must be >= 1 (or None for the config's), got {steps}")
    if stage1_steps is None or stage2_steps is None:  # the config's length is used
        check_run_length(cfg)
    for route in routes:  # parsed now, not after twenty minutes of training
        get_map(route)
    runner.check_protocol(cfg.evaluate)
    check_arena_frame_size(cfg)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    tracks = default_tracks(cfg, cache_dir=out / "cache")
    log(
        f"[1/5] expert tracks: {len(tracks.lengths)} episodes on {len(tracks.map_names)} "
        f"procedural maps, {int(tracks.lengths.sum())} frames, {int(tracks.collisions.sum())} "
        f"collisions ({time.perf_counter() - t0:.0f} s)"
    )
    by_epochs = cfg.train.epochs > 0
    steps1 = stage1_steps or (None if by_epochs else cfg.train.steps)
    cfg1 = _stage(cfg, 1, "orion", out / "stage1-orion", steps1)
    source1 = ArenaSource(cfg1, tracks)  # uniform batches: what the probes measure
    train1, train_source1 = cfg1, source1
    if stage1_balanced:
        train1 = override(cfg1, {"data.balanced": True})
        train_source1 = ArenaSource(train1, tracks, source1.edges)
    probe_steps = range(FIRST_PROBE_STEP, FIRST_PROBE_STEP + 4)  # batches no training step draws
    # the axis of one side of probe_split's cut (by map, here), its violations and variances
    # of the other
    before = nc_probe(
        init_state(cfg1, get_method("orion"), jax.random.PRNGKey(0)).params,
        cfg1,
        source1,
        probe_steps,
        cross_fit=True,
    )
    r1 = train(train1, train_source1, progress=progress, resume=resume)
    after = nc_probe(r1.state.params, cfg1, source1, probe_steps, cross_fit=True)
    first = _first_row(r1.run_dir)
    log(
        f"[2/5] stage 1 ORION, {int(r1.state.step)} steps{' (class-balanced)' * stage1_balanced}: "
        f"loss {first['loss/total']:.3f} -> "
        f"{r1.last_metrics['loss/total']:.3f}; on fresh statistics: ordinal violations "
        f"{before['violations']:.0f} -> {after['violations']:.0f}, orthogonal variance "
        f"{before['orth_var']:.3g} -> {after['orth_var']:.3g} ({time.perf_counter() - t0:.0f} s)"
        + "".join(f"; {r['axis_note']}" for r in (before, after) if r["axis_note"])
    )
    # stage 2 (both encoders, transformer, U-Net) costs ~4x a stage-1 step on a CPU
    steps2 = stage2_steps or (None if by_epochs else max(1, cfg.train.steps // 2))
    cfg2 = _stage(
        cfg,
        2,
        "nomad",
        out / "stage2-orion-nomad",
        steps2,
        **{"train.init_encoder": str(r1.checkpoint)},
    )
    r2 = train(cfg2, ArenaSource(cfg2, tracks), progress=progress, resume=resume)
    first2 = _first_row(r2.run_dir)
    log(
        f"[3/5] stage 2 NoMaD from the ORION encoder: loss {first2['loss/total']:.4f} -> "
        f"{r2.last_metrics['loss/total']:.4f} ({time.perf_counter() - t0:.0f} s)"
    )
    ecfg = replace(cfg2, evaluate=replace(cfg2.evaluate, routes=tuple(routes)))
    methods = load_methods([str(r2.checkpoint)], "orion+nomad")
    methods += [baseline_method(kind, ecfg) for kind in ("expert", "random")]
    # with progress, a line per route and method on stderr (beside the bars), as `orion
    # evaluate` prints them
    told = (lambda line: print(f"  {line}", file=sys.stderr, flush=True)) if progress else None
    results = runner.evaluate(methods, list(routes), ecfg, out / "eval", resume=resume, log=told)
    log(
        f"[4/5] closed-loop evaluation, {ecfg.evaluate.episodes} episodes per route "
        f"({time.perf_counter() - t0:.0f} s):\n{report.to_markdown(results)}"
    )
    # both encoders on stage-1 batches of held-out maps, labelled with the training tracks'
    # class edges (as the paper's Fig. 5 uses the test split): the NC diagnostics, the
    # ordinal-axis modes and Far-Near separations and the linear probe, as `orion geometry`
    # gives them (named as in the evaluation table: the stage-2 policy is NoMaD from the
    # ORION encoder)
    held_out = ArenaSource(cfg1, held_out_tracks(cfg, cache_dir=out / "cache"), source1.edges)
    ckpts = [str(r1.checkpoint), str(r2.checkpoint)]
    encoders = geometry_io.load_encoders(ckpts)
    names = ["orion", "orion+nomad"]
    reports = geometry_io.analyse_encoders(encoders, ckpts, held_out, probe_steps, names)
    written = geometry_io.write_geometry(
        reports, out / "geometry", cfg1.objective.num_bins, describe_source(cfg1, "test")
    )
    log(
        f"[5/5] representation geometry of both checkpoints ({time.perf_counter() - t0:.0f} s):"
        f"\n{written['table'].read_text().rstrip()}"
    )
    summary = {
        "stage1_checkpoint": str(r1.checkpoint),
        "stage2_checkpoint": str(r2.checkpoint),
        "stage1_final": r1.last_metrics,
        "stage1_batches": "class-balanced" if stage1_balanced else "uniform",
        "stage1_probe": {k: before[k] for k in ("violations", "orth_var")}
        | {f"after_{k}": after[k] for k in ("violations", "orth_var")}
        | {"split": after["probe_split"]},
        "stage2_final": r2.last_metrics,
        "evaluation": results,
        "geometry": str(written["json"]),
        "wall_s": time.perf_counter() - t0,
        "versions": package_versions(),
    }
    write_text(out / "summary.json", json.dumps(summary, indent=2, default=float))
    return summary


def _first_row(run_dir: Path) -> dict[str, Any]:
    with (Path(run_dir) / "metrics.jsonl").open() as f:
        return json.loads(f.readline())


def register(sub) -> None:
    """``orion demo``: the README's main job."""
    p = sub.add_parser("demo", help="the whole pipeline at tiny size (CPU minutes)")
    add_config_arguments(p, default_preset="demo")
    p.add_argument("--out", default="runs/demo")
    p.add_argument("--stage1-steps", type=int, default=None)
    p.add_argument("--stage2-steps", type=int, default=None)
    p.add_argument("--routes", default="indoor-basic")
    p.add_argument(
        "--resume",
        action="store_true",
        help="continue an interrupted demo in --out (finished stages are not trained again)",
    )
    p.add_argument(
        "--uniform-stage1",
        action="store_true",
        help="train stage 1 on uniform batches (default: class-balanced, data.balanced)",
    )
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=_run)


def _run(args) -> int:
    run_pipeline(
        config_from_args(args),
        args.out,
        stage1_steps=args.stage1_steps,
        stage2_steps=args.stage2_steps,
        routes=tuple(r for r in args.routes.split(",") if r),
        progress=not args.no_progress,
        resume=args.resume,
        stage1_balanced=not args.uniform_stage1,
    )
    return 0
