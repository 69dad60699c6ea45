"""One config system: a run is a tree of frozen dataclasses, one per pipeline stage.

Presets are a base plus explicit differences, and every field is reachable by
its dotted name (``model.width_mult=0.25``), which is also how CLI flags and
sweep files name it. A resolved config is saved beside every run as JSON and
read back with :func:`from_dict`.
"""

from __future__ import annotations

import dataclasses
import json
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from orion_jax.arena.config import ArenaConfig
from orion_jax.choices import check_choice, range_problem
from orion_jax.data.config import DataConfig
from orion_jax.diffusion_config import DiffusionConfig
from orion_jax.evaluate.config import EvalConfig
from orion_jax.nn.config import ModelConfig
from orion_jax.objectives.config import ObjectiveConfig
from orion_jax.optim_config import OptimConfig
from orion_jax.train.config import TrainConfig


@dataclass(frozen=True)
class RunConfig:
    """Everything one run needs; each field is one stage's config."""

    objective: ObjectiveConfig = field(default_factory=ObjectiveConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    diffusion: DiffusionConfig = field(default_factory=DiffusionConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)
    arena: ArenaConfig = field(default_factory=ArenaConfig)
    data: DataConfig = field(default_factory=DataConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    evaluate: EvalConfig = field(default_factory=EvalConfig)


class ConfigError(ValueError):
    """A config field or value that does not exist or does not parse."""


_PRESET_DIFFS: dict[str, dict[str, Any]] = {
    # The paper's sizes and recipe (Sec. 4.1, NoMaD defaults); the dataclass defaults hold the
    # sizes. Both stages run 30 epochs of the training data; stage 1 at lr 1e-5 with cosine
    # decay only, stage 2 at lr 1e-4 with NoMaD's 4-epoch warm-up (REFERENCE sec. 2). No
    # gradient clipping: NoMaD's training configs have it off (clipping: False; the paper
    # gives no stage-1 clipping either); the other presets clip at 1 for their larger rates.
    "paper": {
        "train.epochs": 30.0,
        "optim.pretrain_lr": 1e-5,
        "optim.pretrain_warmup": False,
        "optim.warmup_epochs": 4.0,
        "optim.clip_norm": 0.0,
    },
    # Minutes on a laptop CPU: a narrow, shallow network at 32x32.
    "demo": {
        "model.image_size": 32,
        "model.width_mult": 0.25,
        "model.depth_mult": 0.34,
        "model.encoding_size": 64,
        "model.num_layers": 2,
        "model.num_heads": 2,
        "model.ff_dim": 128,
        "model.unet_down_dims": (32, 64, 128),
        "model.step_embed_dim": 64,
        "arena.image_size": 32,
        "data.image_size": 32,
        "train.batch_size": 64,
        "train.steps": 300,
        "train.log_every": 25,
        "train.ckpt_every": 100,
        "optim.lr": 1e-3,
        "optim.warmup_steps": 20,
        "evaluate.episodes": 8,
        "evaluate.time_limit_s": 60.0,
    },
    # Seconds on CI: the smallest shapes that still exercise every code path.
    "tiny": {
        "model.image_size": 16,
        "model.width_mult": 0.125,
        "model.depth_mult": 0.2,
        # B0's first two MBConv stages (stem, MBConv1 with its residual, a stride-2 MBConv6
        # with squeeze-excite, head): the tests' cost is compiling, about linear in blocks
        "model.trunk_stages": 2,
        "model.encoding_size": 32,
        "model.num_layers": 1,
        "model.num_heads": 2,
        "model.ff_dim": 64,
        # two U-Net levels (8 -> 4 -> 8), not NoMaD's three: the stage-2 step compiles in
        # 37 s instead of 42 s on the 2-core box (2026-12-17)
        "model.unet_down_dims": (16, 32),
        "model.step_embed_dim": 32,
        "arena.image_size": 16,
        "arena.texture_size": 16,
        "data.image_size": 16,
        "train.batch_size": 16,
        "train.steps": 20,
        "train.log_every": 5,
        "train.ckpt_every": 10,
        "optim.lr": 1e-3,
        "evaluate.episodes": 2,
        "evaluate.time_limit_s": 20.0,
    },
}

PRESETS = tuple(_PRESET_DIFFS)


def preset(name: str, overrides: dict[str, Any] | None = None) -> RunConfig:
    """The named preset (``tiny`` / ``demo`` / ``paper``) with dotted overrides applied."""
    if name not in _PRESET_DIFFS:
        raise ConfigError(f"unknown preset {name!r}; choose one of {', '.join(PRESETS)}")
    cfg = override(RunConfig(), _PRESET_DIFFS[name])
    return override(cfg, overrides or {})


# (length in steps, length in epochs): a run length given in steps replaces one in epochs
_LENGTHS = (("train.steps", "train.epochs"), ("optim.warmup_steps", "optim.warmup_epochs"))


def override(cfg: RunConfig, overrides: dict[str, Any]) -> RunConfig:
    """A copy of ``cfg`` with ``{"stage.field": value}`` replaced (values may be strings).

    A length set in steps (``train.steps``, ``optim.warmup_steps``) without its length in
    epochs turns off the one ``cfg`` had (``train.epochs``, ``optim.warmup_epochs``; the
    paper preset sets both), which would otherwise replace it when training starts. Both
    set here keep their meaning: epochs > 0 replace the steps (a resolved config holds both).
    """
    for dotted, value in overrides.items():
        cfg = _set(cfg, dotted.split("."), value, dotted)
    for steps, epochs in _LENGTHS:
        if steps in overrides and epochs not in overrides:
            cfg = _set(cfg, epochs.split("."), 0.0, epochs)
    return cfg


def parse_overrides(items: list[str] | tuple[str, ...]) -> dict[str, str]:
    """``["model.width_mult=0.5", ...]`` -> ``{"model.width_mult": "0.5", ...}``."""
    out = {}
    for item in items:
        if "=" not in item:
            raise ConfigError(f"override {item!r} is not of the form stage.field=value")
        key, value = item.split("=", 1)
        out[key.strip()] = value.strip()
    return out


def _set(node: Any, path: list[str], value: Any, dotted: str) -> Any:
    names = {f.name: f for f in dataclasses.fields(node)}
    if path[0] not in names:
        raise ConfigError(
            f"config has no field {dotted!r} ({path[0]!r} is not one of {', '.join(names)})"
        )
    f = names[path[0]]
    current = getattr(node, path[0])
    if len(path) > 1:
        if not dataclasses.is_dataclass(current):
            raise ConfigError(f"config field {dotted!r}: {path[0]!r} has no sub-fields")
        return dataclasses.replace(node, **{path[0]: _set(current, path[1:], value, dotted)})
    hint = typing.get_type_hints(type(node))[f.name]
    value = _coerce(value, hint, dotted)
    _check_choice(type(node), f.name, value, dotted)
    rule = getattr(type(node), "RANGES", {}).get(f.name)
    if (problem := range_problem(dotted, value, rule)) is not None:
        raise ConfigError(problem)
    return dataclasses.replace(node, **{path[0]: value})


def _check_choice(stage: type, name: str, value: Any, dotted: str) -> None:
    """Refuse a text field's value outside the ones its stage config lists (``CHOICES``),
    when the field is set rather than when a program first reads it (after minutes of data
    collection, say)."""
    if dotted == "train.method":  # the method registry (train.methods, a light module)
        from orion_jax.train.methods import METHODS

        choices: tuple[str, ...] = tuple(METHODS)
    else:
        choices = getattr(stage, "CHOICES", {}).get(name)
        if choices is None:
            return
    check_choice(dotted, value, choices, ConfigError)


def _coerce(value: Any, hint: Any, dotted: str) -> Any:
    """Turn a string or JSON value into the field's declared type."""
    origin = typing.get_origin(hint)
    try:
        if origin is tuple:
            args = typing.get_args(hint)
            if isinstance(value, str):
                value = [v for v in value.replace("(", "").replace(")", "").split(",") if v.strip()]
            inner = args[0]
            return tuple(_coerce(v, inner, dotted) for v in value)
        if origin in (typing.Union, types.UnionType):
            return value
        if hint is bool:
            if isinstance(value, str):
                low = value.lower()
                if low not in ("1", "0", "true", "false", "yes", "no"):
                    raise ValueError(value)
                return low in ("1", "true", "yes")
            return bool(value)
        if hint is int:
            if isinstance(value, float) and not value.is_integer():
                raise ValueError(value)
            return int(value)
        if hint is float:
            return float(value)
        if hint is str:
            return str(value)
    except (TypeError, ValueError) as err:
        raise ConfigError(f"config field {dotted!r}: cannot read {value!r} as {hint}") from err
    return value


def to_dict(cfg: RunConfig) -> dict[str, Any]:
    """Plain nested dict (JSON-safe) of a config."""
    return json.loads(json.dumps(dataclasses.asdict(cfg)))


def from_dict(data: dict[str, Any]) -> RunConfig:
    """Inverse of :func:`to_dict`; unknown fields raise :class:`ConfigError`."""
    flat = {}
    for stage, fields in data.items():
        if not isinstance(fields, dict):
            raise ConfigError(f"config stage {stage!r} is not a mapping")
        for name, value in fields.items():
            flat[f"{stage}.{name}"] = value
    return override(RunConfig(), flat)


# Config fields that say where a run wrote its files and how it was computed, not what it
# trained: the same maths (to float reassociation) whichever values they take. A resumed run
# may change them; seeds of one evaluated method may differ in them (evaluate/seeds.py).
NOT_TRAINED_ON = frozenset(
    {
        "train.out_dir",
        "train.log_every",
        "train.ckpt_every",
        "train.sweep_mode",
        "train.curves",
        "data.num_threads",
        "data.prefetch",
        "data.cache_dir",
        "diffusion.sampler_unroll",
        "model.depthwise_grad",
        "model.remat",
    }
)


def flatten(cfg: RunConfig | dict[str, Any]) -> dict[str, Any]:
    """``{"stage.field": value}`` for every field of a config or of its :func:`to_dict` form
    (e.g. a checkpoint's stored config; for logs, sweep tables and config comparisons)."""
    tree = cfg if isinstance(cfg, dict) else to_dict(cfg)
    return {
        f"{stage}.{name}": value for stage, fields in tree.items() for name, value in fields.items()
    }


def files_named(value: Any, where: str | Path | None = None) -> Any:
    """A path field's value (one path or a list of them) as the absolute files it names,
    relative ones read against ``where`` (default: the working directory); "" stays ""."""
    if isinstance(value, (list, tuple)):
        return [files_named(p, where) for p in value]
    return str((Path(where or ".") / value).resolve()) if value else value


def add_config_arguments(parser: Any, default_preset: str = "demo") -> None:
    """Give an argparse parser ``--preset`` and repeatable ``--set stage.field=value``."""
    parser.add_argument("--preset", default=default_preset, choices=PRESETS, help="base config")
    parser.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="STAGE.FIELD=VALUE",
        help="override one config field (repeatable), e.g. --set model.width_mult=0.5",
    )


def config_from_args(args: Any) -> RunConfig:
    """The RunConfig named by ``--preset`` and ``--set`` on an argparse namespace."""
    return preset(args.preset, parse_overrides(args.overrides))
