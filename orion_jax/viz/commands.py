"""``orion geometry``: the representation analysis of trained encoders (paper Fig. 5 and the
supplement's cosine matrices and linear probe), on checkpoints of either stage."""

from __future__ import annotations

import argparse
from pathlib import Path

from orion_jax.train.probe import FIRST_PROBE_STEP
from orion_jax.viz.linear_probe import check_ridge


def register(sub) -> None:
    """Add ``orion geometry`` to the ``orion`` parser."""
    p = sub.add_parser(
        "geometry",
        help="class-mean cosines, ordinal-axis projections and a linear probe of encoders",
    )
    p.add_argument("checkpoints", nargs="+", help="stage-1 or stage-2 checkpoint .npz files")
    p.add_argument(
        "--data",
        default=None,
        help="pose tracks (.npz) or GNM dataset folder(s), comma-separated (default: the first "
        "checkpoint's data config; for the arena's default data, expert tracks on held-out "
        "procedural maps with --split test, on the training maps with --split train)",
    )
    p.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="FIELD=VALUE",
        help="override a field of the probe batches' config (data.* or train.batch_size; "
        "repeatable), e.g. --set data.source=disk for GNM folders",
    )
    p.add_argument(
        "--split",
        choices=("train", "test"),
        default=None,
        help="probe the held-out data (test: GNM folders' test split, or for the default arena "
        "data expert tracks on held-out procedural maps) or the training data (default: test, "
        "as the paper's Fig. 5). A tracks file has no split: by default it is probed whole, "
        "and an explicit --split test is refused; pass held-out tracks with --data",
    )
    p.add_argument("--probe-steps", type=int, default=8, help="batches probed (default 8)")
    p.add_argument(
        "--first-step",
        type=int,
        default=FIRST_PROBE_STEP,
        help=f"source step of the first probe batch (default {FIRST_PROBE_STEP:,})",
    )
    p.add_argument(
        "--probe-l2",
        type=float,
        default=0.0,
        help="ridge term l2/2 * ||W||^2 of the linear probe, on standardised features "
        "(default 0: none)",
    )
    p.add_argument(
        "--min-class-samples",
        type=int,
        default=1,
        help="leave classes of fewer probe samples out of the NC diagnostics (one sample has "
        "no spread); the linear probe uses every sample (default 1: none left out)",
    )
    p.add_argument("--out", default="runs/geometry", help="output folder")
    p.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    from orion_jax.config import override, parse_overrides
    from orion_jax.train.probe import check_min_class_samples
    from orion_jax.train.sources import held_out_split, make_source, stage_config
    from orion_jax.viz import geometry_io

    if args.probe_steps < 1:
        raise ValueError(f"--probe-steps must be >= 1, got {args.probe_steps}")
    check_ridge(args.probe_l2, "--probe-l2")  # before the encoders load
    check_min_class_samples(args.min_class_samples, "--min-class-samples")
    paths = list(args.checkpoints)
    encoders = geometry_io.load_encoders(paths)
    changes = parse_overrides(args.overrides)
    if wrong := [k for k in changes if not k.startswith("data.") and k != "train.batch_size"]:
        raise ValueError(
            f"--set {', '.join(wrong)}: only the probe batches' data.* fields and "
            "train.batch_size can be set (the encoders keep their checkpoints' configs)"
        )
    if args.data:
        if "data.paths" in changes:
            raise ValueError("give --data or --set data.paths, not both")
        changes["data.paths"] = args.data
    # the probes draw uniform batches (the held-out data's own class mix) unless --set
    # data.balanced says otherwise, whatever the first checkpoint trained on
    cfg = override(encoders[0].cfg, {"data.balanced": False, **changes})
    if "data.paths" not in changes and (
        gone := [d for d in cfg.data.paths if not Path(d).exists()]
    ):
        raise FileNotFoundError(
            f"{paths[0]}: its config's data.paths ({', '.join(map(str, gone))}) are not found "
            "(a relative one is looked for where its run read it, when the checkpoint records "
            "that, then here; the probe data defaults to the checkpoint's training data); "
            "pass the data with --data"
        )
    split = args.split or held_out_split(cfg)
    # the batches of stage 1 (goals 3-20 frames ahead, where every direction bin occurs),
    # labelled with the first checkpoint's class edges when it saved them (k-means bins are
    # fitted to its training data, not to the probed data)
    try:
        source = make_source(stage_config(cfg, 1), split, encoders[0].edges)
    except ValueError as err:
        if "class edges" not in str(err):
            raise
        raise ValueError(f"{paths[0]}: its saved class_edges do not fit: {err}") from None
    probe_data = probe_description(cfg, split, data_given="data.paths" in changes)
    steps = range(args.first_step, args.first_step + args.probe_steps)
    reports = geometry_io.analyse_encoders(
        encoders,
        paths,
        source,
        steps,
        probe_l2=args.probe_l2,
        min_class_samples=args.min_class_samples,
    )
    objective = cfg.objective
    written = geometry_io.write_geometry(
        reports, args.out, objective.num_bins, probe_data, objective.class_scheme
    )
    print(written["table"].read_text(), end="")
    print(f"tables and figures in {written['table'].parent}")
    return 0


def probe_description(cfg, split: str, data_given: bool) -> str:
    """In words, the data ``orion geometry`` probes (written into its reports): the source's
    description, and, for a tracks file that came from the checkpoint's own config rather
    than ``--data``, that these are the tracks it was trained on."""
    from orion_jax.train.sources import describe_source, reads_tracks_file

    said = describe_source(cfg, split)
    if reads_tracks_file(cfg) and not data_given:
        said += ": the first checkpoint's training tracks (pass held-out ones with --data)"
    return said
