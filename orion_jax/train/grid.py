"""Sweep files: a grid of variants over a preset, grouped by the shapes they share.

A sweep file (TOML) names a preset, base overrides and a grid::

    preset = "tiny"
    out_dir = "runs/loss-ablation"
    [set]
    "train.steps" = 200
    [grid]
    method = ["orion", "cdnv", "cdnv+ord", "ord+orth", "cdnv+orth"]
    seed = [0, 1]
    # optional: lr_scale = [1.0, 0.3], lambdas = [[1, 1, 1], [1, 0, 1]] (method = ["orion"]
    # or nc-joint only: the ablations fix their own weights),
    # and any dotted config field, e.g. "objective.num_bins" = [3, 5, 7]

The variant axis carries what is traced (seed, loss weights, learning-rate
scale, and methods of one family); every other difference (K, NC site, a
method family) starts another group (:func:`group_variants`). An optional
``[stage2]`` table follows every stage-1 variant with a stage-2 run from its
encoder (:func:`stage2_variants`). :mod:`orion_jax.train.sweep` trains them; a variant
already trained under its folder is found by :func:`variant_checkpoint` and reused once
:func:`finished` has checked its settings.
"""

from __future__ import annotations

import itertools
import json
import tomllib
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from orion_jax.config import RunConfig, override, preset, to_dict
from orion_jax.train import checkpoint as ckpt
from orion_jax.train.checkpoint import CheckpointError
from orion_jax.train.methods import configure_for_method, get_method
from orion_jax.train.run_state import resume_mismatch
from orion_jax.train.sources import stage_config
from orion_jax.train.state import Hyper, hyper_for

_TRACED = ("seed", "lambdas", "lr_scale", "method")


@dataclass(frozen=True)
class Variant:
    """One cell of the grid."""

    name: str
    cfg: RunConfig
    hyper: Hyper
    group: str
    cell: str = ""  # the grid cell without its seed: the row label in evaluation tables
    # a [stage2] variant: the stage-1 variant whose final checkpoint is its encoder
    encoder_from: str = ""


def load_sweep(
    path: str | Path,
    data: str | None = None,
    preset_name: str | None = None,
    overrides: dict[str, Any] | None = None,
    stage2_overrides: dict[str, Any] | None = None,
) -> tuple[dict[str, Any], list[Variant]]:
    """Parse a sweep file into its header and the list of variants (clear errors on bad keys).

    ``data`` (``orion sweep --data``) replaces the file's ``data.paths``. The command line's
    ``preset_name`` (``--preset``) replaces the file's ``preset``, ``overrides`` (``--set``)
    go over its ``[set]`` and ``stage2_overrides`` (``--stage2-set``) over its ``[stage2]
    set``, key by key (e.g. ``--preset paper --set train.epochs=30`` over a ``[set]`` of
    ``train.steps``: both lengths given, the epochs win). The returned ``spec`` is the
    merged one."""
    path = Path(path)
    if path.is_dir():
        raise ValueError(f"sweep file {path} is a folder: give the .toml file")
    try:
        spec = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as err:
        raise ValueError(f"{path}: not valid TOML: {err}") from err
    unknown = set(spec) - {"preset", "out_dir", "set", "grid", "name", "stage2"}
    if unknown:
        raise ValueError(f"{path}: unknown top-level keys {sorted(unknown)}")
    if preset_name:
        spec["preset"] = preset_name
    if overrides:
        spec["set"] = {**spec.get("set", {}), **overrides}
    if stage2_overrides:
        if "stage2" not in spec:
            raise ValueError(f"{path}: --stage2-set given, but the sweep has no [stage2] table")
        if isinstance(spec["stage2"], dict) and isinstance(spec["stage2"].get("set", {}), dict):
            table = spec["stage2"]
            spec["stage2"] = {**table, "set": {**table.get("set", {}), **stage2_overrides}}
    base = preset(spec.get("preset", "tiny"), spec.get("set", {}))
    grid = spec.get("grid", {})
    if not grid:
        raise ValueError(f"{path}: the [grid] table is empty")
    variants = with_data(expand_grid(base, grid), data)
    if "stage2" in spec:  # checked now, not after stage 1 has trained
        if (got := _stage2_shape_problem(spec["stage2"])) is not None:
            raise ValueError(f"{path}: [stage2] takes `method` and a `set` table, got {got}")
        for v in variants:
            try:
                stage2_config(spec["stage2"], v)
            except ValueError as err:
                raise ValueError(f"{path}: [stage2] of {v.name}: {err}") from None
    return spec, variants


def with_data(variants: list[Variant], data: str | None) -> list[Variant]:
    """The variants with ``data`` (``orion sweep --data``) as their ``data.paths``, over
    whatever the sweep file set (the command line wins)."""
    if not data:
        return variants
    out = []
    for v in variants:
        cfg = override(v.cfg, {"data.paths": data})
        out.append(replace(v, cfg=cfg, group=_group_key(cfg)))
    return out


def expand_grid(base: RunConfig, grid: dict[str, list[Any]]) -> list[Variant]:
    """The cartesian product of ``grid`` over ``base``, each variant with its group key."""
    keys = list(grid)
    for k, values in grid.items():
        if not isinstance(values, list) or not values:
            raise ValueError(f"sweep grid entry {k!r} must be a non-empty list")
    out = []
    for combo in itertools.product(*(grid[k] for k in keys)):
        choice = dict(zip(keys, combo))
        dotted = {k: v for k, v in choice.items() if k not in _TRACED}
        cfg = override(base, dotted)
        method = get_method(choice.get("method", cfg.train.method))
        cfg = override(
            cfg, {"train.method": method.name, "train.seed": choice.get("seed", cfg.train.seed)}
        )
        # the goal rule of the method's stage: each variant's config.json and checkpoint say
        # what it trained on
        cfg = stage_config(configure_for_method(cfg), method.stage)
        extra = {}
        if "lambdas" in choice:
            if not (method.name == "orion" or method.family == "nc-joint"):
                own = (
                    "fixes its own weights ("
                    + ", ".join(f"{w:g}" for w in method.onc_weights)
                    + "), so its variant would train another loss under its name"
                    if method.family == "onc"
                    else "trains no ORION terms"
                )
                raise ValueError(
                    f"sweep grid: lambdas weigh the ORION terms of orion and nc-joint; method "
                    f"{method.name!r} {own}: drop lambdas or use method=orion"
                )
            weights = choice["lambdas"]
            if not isinstance(weights, list) or len(weights) != 3:
                raise ValueError(
                    f"sweep grid: each lambdas entry is 3 weights (CDNV, ordinal, orthogonal), "
                    f"got {weights!r}"
                )
            extra["onc_weights"] = tuple(float(x) for x in weights)
        if "lr_scale" in choice:
            extra["lr_scale"] = float(choice["lr_scale"])
        hyper = hyper_for(cfg, method, **extra)
        name = "_".join(f"{_short(k)}={_fmt(v)}" for k, v in choice.items())
        cell = "_".join(f"{_short(k)}={_fmt(v)}" for k, v in choice.items() if k != "seed")
        out.append(Variant(name, cfg, hyper, _group_key(cfg), cell or method.name))
    return out


def _group_key(cfg: RunConfig) -> str:
    """The config with its traced parts (seed, method within a family, encoder path) blanked:
    variants with equal keys share shapes and so one compiled program."""
    method = get_method(cfg.train.method)
    static = replace(cfg, train=replace(cfg.train, seed=0, method=method.family, init_encoder=""))
    return json.dumps(to_dict(static), sort_keys=True)


def _short(key: str) -> str:
    return key.rsplit(".", 1)[-1]


def _fmt(v: Any) -> str:
    return "-".join(_fmt(x) for x in v) if isinstance(v, list | tuple) else str(v)


def group_variants(variants: list[Variant]) -> list[list[Variant]]:
    """Variants that can share one compiled program, in first-seen order."""
    groups: dict[str, list[Variant]] = {}
    for v in variants:
        groups.setdefault(v.group, []).append(v)
    return list(groups.values())


def _stage2_shape_problem(table: Any) -> str | None:
    """What is wrong with the shape of a ``[stage2]`` table, in words (None if nothing)."""
    if not isinstance(table, dict):
        return repr(table)
    if not isinstance(table.get("set", {}), dict):
        return f"set = {table['set']!r}"
    if set(table) - {"method", "set"}:
        return str(sorted(table))
    return None


def _stage2_method(stage2: dict[str, Any]):
    method = get_method(stage2.get("method", "nomad"))
    if method.stage != 2:
        raise ValueError(f"[stage2] method {method.name!r} is not a stage-2 method")
    return method


def stage2_config(stage2: dict[str, Any], variant: Variant) -> RunConfig:
    """The config of ``variant``'s stage-2 run (``[stage2]``'s method and ``set`` over the
    stage-1 variant's config), without its encoder: :func:`load_sweep` builds these before
    any training, so a bad ``[stage2]`` table stops the sweep before stage 1 runs.

    Class-balanced batches are stage 1's alone (NC-ETF's, as ``orion demo`` balances its
    stage 1): stage 2 trains on uniform ones unless ``[stage2] set`` asks for them."""
    method = _stage2_method(stage2)
    base = replace(variant.cfg, data=replace(variant.cfg.data, balanced=False))
    cfg = override(base, {**stage2.get("set", {}), "train.method": method.name})
    return stage_config(configure_for_method(cfg), method.stage)


def stage2_variants(stage2: dict[str, Any], stage1: list[Variant], out: Path) -> list[Variant]:
    """One stage-2 variant per stage-1 variant, starting from its final checkpoint.

    ``[stage2]`` in the sweep file: ``method`` (default "nomad") and a ``set`` table of
    overrides (e.g. ``"train.steps"``, ``"optim.lr"``); the seed stays the variant's.
    """
    method = _stage2_method(stage2)
    out_vars = []
    for v in stage1:
        # the stage-1 run's final checkpoint as its result names it (its length may have
        # come from train.epochs, resolved only once its data was known)
        enc = variant_checkpoint(out, v.name)
        cfg = override(stage2_config(stage2, v), {"train.init_encoder": str(enc)})
        hyper = hyper_for(cfg, method)
        name, cell = f"{v.name}/stage2-{method.name}", f"{method.name} ({v.cell})"
        out_vars.append(Variant(name, cfg, hyper, _group_key(cfg), cell, encoder_from=v.name))
    return out_vars


def variant_checkpoint(out: Path, name: str) -> Path:
    """The final checkpoint of the finished variant ``name`` (named in its ``result.json``,
    found in its own folder, so a sweep moved or read from another directory still finds
    it). CheckpointError naming ``result.json`` when it does not parse or names none."""
    result = Path(out) / name / "result.json"
    try:
        stored = json.loads(result.read_text())["checkpoint"]
    except (ValueError, KeyError, TypeError) as err:
        raise CheckpointError(
            f"{result} does not parse as a finished variant's result ({err!r}); delete "
            f"{result.parent} to train the variant again"
        ) from None
    return result.parent / Path(stored).name


def finished(variant: Variant, out: Path, data_digest: Any = None) -> bool:
    """Whether ``variant`` has finished under ``out`` (its ``result.json`` exists), checked
    against the settings it trained with (its final checkpoint's config and loss weights):
    a finished variant whose sweep file, ``--set`` or ``--data`` changed since is refused,
    naming the fields, rather than reused under settings it did not train with.
    ``data_digest``: a callable giving the data's digest (``run_state.source_meta``), called
    only for a finished variant: data collected again into the same files is refused too."""
    result = out / variant.name / "result.json"
    if not result.exists():
        return False
    path = variant_checkpoint(out, variant.name)
    header = ckpt.read_header(path)
    keys = ("hyper", "data_dir", "data_digest")
    meta = {k: header["meta"][k] for k in keys if k in header["meta"]}
    # a length in epochs became steps of the data it trained on, whose fields are compared;
    # a [stage2] variant's encoder is its stage-1 variant's checkpoint, found in that
    # variant's folder under this sweep (which passed this check itself), wherever the folder
    # now lies (an encoder the sweep file or --set names is compared as any file)
    ignore = tuple(
        steps
        for steps, epochs, value in (
            ("train.steps", "train.epochs", variant.cfg.train.epochs),
            ("optim.warmup_steps", "optim.warmup_epochs", variant.cfg.optim.warmup_epochs),
        )
        if value > 0
    ) + (("train.init_encoder",) if variant.encoder_from else ())
    args = (header["config"], meta, variant.cfg, variant.hyper, ignore)
    changed = resume_mismatch(*args)
    if not changed and data_digest is not None and "data_digest" in meta:
        changed = resume_mismatch(*args, data_digest())  # its data read only when needed
    if changed:
        raise CheckpointError(
            f"sweep variant {variant.name!r} finished in {result.parent} under other settings "
            f"than asked now: {'; '.join(changed)}. Give the sweep another --out (or out_dir), "
            f"or delete {result.parent} to train it again"
        )
    return True
