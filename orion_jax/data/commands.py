"""``orion data ...`` subcommands (thin: the logic lives in ``orion_jax.data.stats``)."""

from __future__ import annotations

from typing import Any


def register(subparsers: Any) -> None:
    """Add ``orion data stats``."""
    from orion_jax.config import add_config_arguments

    data = subparsers.add_parser("data", help="training-sample sources")
    sub = data.add_subparsers(dest="data_command", required=True)
    stats = sub.add_parser("stats", help="sample counts, class and angle histograms")
    stats.add_argument("datasets", nargs="+", help="dataset folders (NoMaD/GNM layout)")
    stats.add_argument("--num-bins", type=int, default=None, help="K ordinal bins")
    stats.add_argument("--bin-scheme", choices=("equal", "kmeans"), default=None)
    stats.add_argument("--split", choices=("train", "test", "all"), default="train")
    stats.add_argument(
        "--stage",
        type=int,
        choices=(1, 2),
        default=None,
        help="count the pairs of stage 1 (ORION goal rule) or stage 2 (NoMaD rule; default: "
        "data.goal_rule, whose default is nomad)",
    )
    stats.add_argument("--skip-bad", action="store_true", help="skip (and list) bad trajectories")
    stats.add_argument(
        "--decode-check",
        action="store_true",
        help="decode every image while indexing (finds JPEGs that only fail to decode)",
    )
    stats.add_argument("--out", default="", help="write the histograms to this PNG")
    add_config_arguments(stats)
    stats.set_defaults(func=_stats)


def _stats(args: Any) -> int:
    from orion_jax.config import config_from_args, override
    from orion_jax.data.stats import dataset_stats, format_stats, plot_stats

    changes: dict[str, Any] = {"data.paths": tuple(args.datasets)}
    if args.num_bins is not None:
        changes["objective.num_bins"] = args.num_bins
    if args.bin_scheme is not None:
        changes["objective.bin_scheme"] = args.bin_scheme
    if args.skip_bad:
        changes["data.skip_bad"] = True
    if args.decode_check:
        changes["data.decode_check"] = True
    if args.stage is not None:
        changes["data.goal_rule"] = "orion" if args.stage == 1 else "nomad"
    cfg = override(config_from_args(args), changes)
    stats = dataset_stats(cfg, args.split)
    print(format_stats(stats))
    if args.out:
        print(f"wrote {plot_stats(stats, args.out)}")
    return 0
