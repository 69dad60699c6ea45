"""``orion pretrain`` / ``orion train`` / ``orion sweep``: thin wrappers over the library."""

from __future__ import annotations

import argparse

from orion_jax.config import add_config_arguments, config_from_args, override
from orion_jax.train.methods import methods_for_stage


def _common(p: argparse.ArgumentParser, stage: int) -> None:
    add_config_arguments(p, default_preset="demo")
    p.add_argument("--method", choices=methods_for_stage(stage), default=None)
    p.add_argument("--out", default=None, help="run directory (default: train.out_dir)")
    p.add_argument("--resume", action="store_true", help="continue from the run's last checkpoint")
    p.add_argument("--steps", type=int, default=None, help="shorthand for --set train.steps=N")
    p.add_argument(
        "--data", default=None, help="pose tracks (.npz) or GNM dataset folder(s), comma-separated"
    )
    p.add_argument("--no-progress", action="store_true")


def register(sub) -> None:
    """Add the training subcommands to the ``orion`` parser."""
    p = sub.add_parser("pretrain", help="stage 1: train the goal encoder with an NC objective")
    _common(p, 1)
    p.set_defaults(func=_run_stage, stage=1)
    p = sub.add_parser("train", help="stage 2: train the full policy end to end")
    _common(p, 2)
    p.add_argument("--init-encoder", default=None, help="stage-1 checkpoint to start from")
    p.set_defaults(func=_run_stage, stage=2)
    p = sub.add_parser("sweep", help="train a grid of variants from a TOML sweep file")
    p.add_argument("file")
    p.add_argument("--out", default=None)
    p.add_argument("--data", default=None)
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=_run_sweep)


def _stage_overrides(args) -> dict:
    changes = {}
    if args.method:
        changes["train.method"] = args.method
    if args.steps is not None:
        changes["train.steps"] = args.steps
    if args.out:
        changes["train.out_dir"] = args.out
    if getattr(args, "init_encoder", None):
        changes["train.init_encoder"] = args.init_encoder
    if args.data:
        changes["data.paths"] = args.data
    return changes


def _run_stage(args) -> int:
    from orion_jax.train.loop import train
    from orion_jax.train.sources import make_source, stage_config

    cfg = stage_config(override(config_from_args(args), _stage_overrides(args)), args.stage)
    source = make_source(cfg)
    result = train(cfg, source, resume=args.resume, progress=not args.no_progress)
    row = result.last_metrics
    shown = {
        k: v
        for k, v in row.items()
        if k.startswith("loss/") or k in ("violations", "samples_per_s")
    }
    print(
        f"{cfg.train.method}: step {row.get('step')} "
        + " ".join(f"{k}={v:.4g}" for k, v in shown.items())
    )
    print(f"checkpoint: {result.checkpoint}")
    return 0


def _run_sweep(args) -> int:
    from orion_jax.train.sources import make_source, stage_config
    from orion_jax.train.sweep import run_sweep

    def source_for(cfg):
        if args.data:
            cfg = override(cfg, {"data.paths": args.data})
        from orion_jax.train.methods import get_method

        return make_source(stage_config(cfg, get_method(cfg.train.method).stage))

    rows = run_sweep(args.file, source_for, out_dir=args.out, progress=not args.no_progress)
    where = f"{rows[0]['sweep_dir']}/results.md" if rows else "nowhere (no variants)"
    print(f"{len(rows)} variants; results in {where}")
    return 0
