"""``orion model ...`` subcommands (thin: the counting lives in ``orion_jax.policy``)."""

from __future__ import annotations

import argparse
import dataclasses

from orion_jax.config import add_config_arguments, config_from_args, preset

# Measured on the public PyTorch NoMaD (REFERENCE sec. 10).
_TORCH_REFERENCE = {
    "obs_encoder.trunk": 4_007_548,
    "goal_encoder.trunk": 4_008_412,
    "noise_pred": 3_849_538,
}
_ROW_ORDER = (
    "obs_encoder",
    "obs_encoder.trunk",
    "obs_encoder.project",
    "goal_encoder",
    "goal_encoder.trunk",
    "goal_encoder.project",
    "context",
    "dist_head",
    "noise_pred",
    "action_head",
    "nc_norm",
    "total",
)
# The torch model also registers unused parameters; the used count is the total less these.
_TORCH_TOTAL, _TORCH_CLASSIFIERS, _TORCH_TEMPLATE_LAYER = 19_049_675, 2_562_000, 789_760


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``orion model summary``."""
    model = subparsers.add_parser("model", help="inspect the policy networks")
    sub = model.add_subparsers(dest="model_command", required=True)
    summary = sub.add_parser("summary", help="per-module parameter counts (shape-only, no compute)")
    add_config_arguments(summary)
    summary.set_defaults(func=_summary)


def _summary(args: argparse.Namespace) -> int:
    from orion_jax.policy import shape_param_counts

    cfg = config_from_args(args).model
    full = dataclasses.replace(
        preset("paper").model, policy=cfg.policy, nc_layernorm=cfg.nc_layernorm
    )
    ours, paper = shape_param_counts(cfg), shape_param_counts(full)
    rows = [name for name in _ROW_ORDER if name in paper]
    head = f"{'module':<22}{args.preset + ' (as set)':>16}{'paper size':>14}{'torch NoMaD':>14}"
    print(
        f"policy={cfg.policy} image={cfg.image_size} width={cfg.width_mult} depth={cfg.depth_mult}"
        f" stages={cfg.trunk_stages}"
    )
    print(head)
    print("-" * len(head))
    for name in rows:
        ref = _TORCH_REFERENCE.get(name)
        ref_text = f"{ref:,}" if ref is not None else ""
        print(f"{name:<22}{ours.get(name, 0):>16,}{paper[name]:>14,}{ref_text:>14}")
    if cfg.policy != "nomad":
        return 0
    used = _TORCH_TOTAL - _TORCH_CLASSIFIERS - _TORCH_TEMPLATE_LAYER
    print(
        f"torch NoMaD holds {_TORCH_TOTAL:,} parameters: {_TORCH_CLASSIFIERS:,} in the two unused "
        f"classifier heads, {_TORCH_TEMPLATE_LAYER:,} in the unused template encoder layer, "
        f"{used:,} used"
    )
    return 0
