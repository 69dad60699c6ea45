"""``orion pretrain`` / ``orion train`` / ``orion sweep``: thin wrappers over the library."""

from __future__ import annotations

import argparse

from orion_jax.config import (
    ConfigError,
    add_config_arguments,
    config_from_args,
    override,
    parse_overrides,
)
from orion_jax.train.methods import check_method_config, get_method, methods_for_stage

# the method each command trains when neither --method nor --set train.method names one
DEFAULT_METHOD = {1: "orion", 2: "nomad"}


def _common(p: argparse.ArgumentParser, stage: int) -> None:
    add_config_arguments(p, default_preset="demo")
    p.add_argument(
        "--method",
        choices=methods_for_stage(stage),
        default=None,
        help=f"default: train.method when set, else {DEFAULT_METHOD[stage]}",
    )
    p.add_argument("--out", default=None, help="run directory (default: train.out_dir)")
    p.add_argument("--resume", action="store_true", help="continue from the run's last checkpoint")
    p.add_argument(
        "--steps",
        type=int,
        default=None,
        help="run length in steps (sets train.steps=N and train.epochs=0)",
    )
    p.add_argument("--epochs", type=float, default=None, help="shorthand for train.epochs=N")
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
    p.add_argument("--out", default=None, help="sweep folder (default: the file's out_dir)")
    p.add_argument("--data", default=None, help="replaces every variant's data.paths")
    p.add_argument("--preset", default=None, help="replaces the file's preset (e.g. paper)")
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="over the file's [set] (every variant), repeatable",
    )
    p.add_argument(
        "--stage2-set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="over the file's [stage2] set, repeatable",
    )
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=_run_sweep)


def stage_method(args) -> str:
    """The method a stage command trains: ``--method``, else ``--set train.method`` (which must
    belong to the command's stage), else the stage's default."""
    if args.method:
        return args.method
    name = parse_overrides(args.overrides).get("train.method")
    if name is None:
        return DEFAULT_METHOD[args.stage]
    method = get_method(name)
    if method.stage != args.stage:
        command = "pretrain" if args.stage == 1 else "train"
        other = "train" if args.stage == 1 else "pretrain"
        raise ConfigError(
            f"train.method={name!r} is a stage-{method.stage} method: `orion {command}` trains "
            f"{', '.join(methods_for_stage(args.stage))}; use `orion {other}`"
        )
    return name


def _stage_overrides(args) -> dict:
    changes = {"train.method": stage_method(args)}
    if args.steps is not None and args.epochs is not None:
        raise ConfigError("give --steps or --epochs, not both")
    if args.steps is not None:
        changes.update({"train.steps": args.steps, "train.epochs": 0})
    if args.epochs is not None:
        changes["train.epochs"] = args.epochs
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
    check_method_config(cfg)  # before any data is read or collected
    mesh, devices = _data_parallel()
    _check_init_encoder(cfg, args)
    source = make_source(cfg)
    if mesh is not None:
        from orion_jax.train.sharding import ShardedSource

        source = ShardedSource(source, mesh)
    _say(_plan_line(cfg, source, devices))
    result = train(cfg, source, resume=args.resume, progress=not args.no_progress, mesh=mesh)
    row = result.last_metrics
    shown = {
        k: v
        for k, v in row.items()
        if k.startswith("loss/") or k in ("violations", "lr", "samples_per_s")
    }
    _say(
        f"{cfg.train.method}: step {row.get('step')} "
        + " ".join(f"{k}={v:.4g}" for k, v in shown.items())
    )
    _say(f"checkpoint: {result.checkpoint}")
    return 0


def _check_init_encoder(cfg, args) -> None:
    """Read a stage-2 run's ``train.init_encoder`` header before any data is read or collected:
    a missing, truncated or foreign file, a stage-2 checkpoint, or one of the run folder's own
    checkpoints is named at once rather than after the tracks.
    One process only: with several, process 0 alone reads the encoder when training starts
    and its refusal stops every process (train.loop); an early exit of process 0 here would
    leave the others waiting for it. Not when a resume finds a checkpoint to continue from
    (the encoder is not read then)."""
    import jax

    from orion_jax.train.checkpoint import latest_checkpoint, read_header
    from orion_jax.train.run_state import check_encoder_outside, check_stage1_header

    if args.stage != 2 or not cfg.train.init_encoder or jax.process_count() > 1:
        return
    check_encoder_outside(cfg.train.init_encoder, cfg.train.out_dir)
    if args.resume and latest_checkpoint(cfg.train.out_dir) is not None:
        return
    check_stage1_header(cfg.train.init_encoder, read_header(cfg.train.init_encoder))


def _data_parallel():
    """Start ``jax.distributed`` when its variables are set; with more than one device, the
    data mesh the batch is split over (else None) and the device count."""
    import jax

    from orion_jax.train.sharding import data_mesh, maybe_initialize_distributed

    maybe_initialize_distributed()
    n = jax.device_count()
    return (data_mesh() if n > 1 else None), n


def _plan_line(cfg, source, devices: int) -> str:
    from orion_jax.train.sources import resolve_epochs
    from orion_jax.train.state import stage_lr, stage_warmup_steps

    run = resolve_epochs(cfg, source)
    method = get_method(run.train.method)
    epochs = f" ({run.train.epochs:g} epochs)" if run.train.epochs > 0 else ""
    where = f"data-parallel over {devices} devices" if devices > 1 else "1 device"
    return (
        f"{method.name} (stage {method.stage}): {run.train.steps} steps{epochs} at batch "
        f"{run.train.batch_size}, lr {stage_lr(run, method):g}, warm-up "
        f"{stage_warmup_steps(run, method)} steps, {where}"
    )


def _say(line: str) -> None:
    import jax

    if jax.process_index() == 0:
        print(line, flush=True)


def _run_sweep(args) -> int:
    import jax

    from orion_jax.train.sharding import data_mesh
    from orion_jax.train.sources import make_source
    from orion_jax.train.sweep import run_sweep

    # one host: a sweep's variants live in one process; its batches split over local devices
    n = jax.local_device_count()
    mesh = data_mesh(jax.local_devices()) if n > 1 else None
    if mesh is not None:
        print(f"sweep: data-parallel over {n} devices", flush=True)
    rows = run_sweep(
        args.file,
        make_source,
        out_dir=args.out,
        progress=not args.no_progress,
        mesh=mesh,
        data=args.data,
        preset_name=args.preset,
        overrides=parse_overrides(args.set),
        stage2_overrides=parse_overrides(args.stage2_set),
    )
    where = f"{rows[0]['sweep_dir']}/results.md" if rows else "nowhere (no variants)"
    print(f"{len(rows)} variants; results in {where}")
    return 0
