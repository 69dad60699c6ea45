"""The config system: dotted overrides, their type coercion, the JSON round trip, and text fields
refused when set (not when a program first reads them)."""

import dataclasses
import math
import re

import pytest

from orion_jax.cli import main
from orion_jax.config import ConfigError, RunConfig, from_dict, preset, to_dict
from orion_jax.train.methods import METHODS


def _listed_fields(listing: str):
    """(dotted name, default, what is listed) of every field a stage config lists in its
    ``listing`` class attribute (``CHOICES`` or ``RANGES``)."""
    cfg = RunConfig()
    for stage in dataclasses.fields(cfg):
        node = getattr(cfg, stage.name)
        for name, listed in getattr(type(node), listing, {}).items():
            yield f"{stage.name}.{name}", getattr(node, name), listed


def test_every_listed_text_field_refuses_other_values_and_takes_its_own():
    fields = list(_listed_fields("CHOICES"))
    assert {"objective.ord_centre", "model.policy", "evaluate.jerk_heading", "data.source"} <= {
        f for f, _, _ in fields
    }
    for dotted, default, choices in fields:
        assert default in choices, dotted  # the defaults are among the listed values
        for value in choices:
            stage, name = dotted.split(".")
            assert getattr(getattr(preset("tiny", {dotted: value}), stage), name) == value
        with pytest.raises(ConfigError, match=rf"^{dotted} must be one of .*got 'typo'$"):
            preset("tiny", {dotted: "typo"})


def _outside(interval: str) -> list[float]:
    """Values just outside an interval's finite, closed or open ends."""
    from orion_jax.choices import _bounds

    low, high, low_closed, high_closed = _bounds(interval)
    out = []
    if math.isfinite(low):
        out.append(low - 1 if low_closed else low)
    if math.isfinite(high):
        out.append(high + 1 if high_closed else high)
    return out


def test_every_number_field_refuses_values_outside_its_interval():
    """Each stage config's RANGES: every preset's values lie inside, a value at an open end or
    past a closed one is refused naming the field, and so is NaN or inf in any number field
    (a NaN learning rate trained to a checkpoint of NaNs, a batch of 0 on nothing)."""
    fields = list(_listed_fields("RANGES"))
    named = {f for f, _, _ in fields}
    assert {"optim.lr", "train.batch_size", "evaluate.episodes", "arena.decision_hz"} <= named
    cfg = RunConfig()
    for stage in dataclasses.fields(cfg):  # every number field has an interval
        for f in dataclasses.fields(getattr(cfg, stage.name)):
            value = getattr(getattr(cfg, stage.name), f.name)
            numbers = value if isinstance(value, tuple) else (value,)
            if numbers and all(isinstance(v, int | float) and not isinstance(v, bool)
                               for v in numbers):  # fmt: skip
                assert f"{stage.name}.{f.name}" in named, f"{stage.name}.{f.name}"
    for name in ("tiny", "demo", "paper"):
        preset(name)  # built through the same checks
    for dotted, default, interval in fields:
        stage, name = dotted.split(".")
        for bad in _outside(interval):
            value = tuple(bad for _ in default) if isinstance(default, tuple) else bad
            with pytest.raises(ConfigError, match=rf"^{dotted} must be in {re.escape(interval)}"):
                preset("tiny", {dotted: value})
        if isinstance(default, float):
            for bad in (math.nan, math.inf):
                with pytest.raises(ConfigError, match=rf"^{dotted} must be a finite number"):
                    preset("tiny", {dotted: bad})
    assert preset("tiny", {"train.goal_mask_prob": 1}).train.goal_mask_prob == 1.0  # closed
    with pytest.raises(ConfigError, match=r"model.unet_down_dims must be in \[1, inf\)"):
        preset("tiny", {"model.unet_down_dims": "16,0,32"})  # every element of a tuple
    stored = to_dict(preset("tiny"))
    stored["optim"]["lr"] = -1.0
    with pytest.raises(ConfigError, match=r"optim.lr must be in \[0, inf\), got -1.0"):
        from_dict(stored)


def test_method_names_come_from_the_registry():
    for name in METHODS:
        assert preset("tiny", {"train.method": name}).train.method == name
    with pytest.raises(ConfigError, match="train.method must be one of orion, .*got 'orin'"):
        preset("tiny", {"train.method": "orin"})


def test_unknown_fields_and_unreadable_values_name_the_field():
    with pytest.raises(ConfigError, match="config has no field 'objective.num_bin'"):
        preset("tiny", {"objective.num_bin": "5"})
    with pytest.raises(ConfigError, match="'train.steps': cannot read '1.5'"):
        preset("tiny", {"train.steps": "1.5"})
    with pytest.raises(ConfigError, match="'train.curves': cannot read 'maybe'"):
        preset("tiny", {"train.curves": "maybe"})
    # the empty string is evaluate.compute_dtype's "each checkpoint's own", not an error
    assert preset("tiny", {"evaluate.compute_dtype": ""}).evaluate.compute_dtype == ""


def test_a_stored_config_reads_back_and_a_bad_stored_value_is_named():
    cfg = preset("tiny", {"objective.ord_centre": "ordinal", "data.paths": "a,b"})
    assert from_dict(to_dict(cfg)) == cfg
    stored = to_dict(cfg)
    stored["objective"]["ord_centre"] = "median"
    with pytest.raises(ConfigError, match="objective.ord_centre must be one of global, ordinal"):
        from_dict(stored)


def test_the_cli_refuses_a_mistyped_choice_before_any_work(tmp_path, capsys):
    out = tmp_path / "run"
    argv = ["pretrain", "--preset", "tiny", "--out", str(out), "--set", "objective.ord_centre=mean"]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert "objective.ord_centre must be one of global, ordinal, got 'mean'" in err
    assert not out.exists()


def _late_checks():
    """Each text field's check where a program reads it, for configs built in Python (with
    dataclasses.replace, which skips the set-time check): ``dotted -> refuse(value)``."""
    import jax
    import jax.numpy as jnp

    from orion_jax import optim, policy
    from orion_jax.data import gnm
    from orion_jax.evaluate import metrics
    from orion_jax.nn.depthwise import DepthwiseConv
    from orion_jax.nn.efficientnet import _ConvNorm
    from orion_jax.objectives import classes, onc, stats
    from orion_jax.train import sweep

    cfg = preset("tiny")
    rep = dataclasses.replace
    x = jnp.zeros((1, 4, 4, 2))
    key = jax.random.key(0)
    checks = {
        f"model.{name}": (lambda v, n=name: policy.check_config(rep(cfg.model, **{n: v})))
        for name in type(cfg.model).CHOICES
    }
    checks |= {
        "objective.bin_scheme": lambda v: classes.class_edges(rep(cfg.objective, bin_scheme=v)),
        "objective.class_scheme": lambda v: classes.num_classes(rep(cfg.objective, class_scheme=v)),
        "objective.ord_centre": lambda v: onc.orion_loss(
            jnp.zeros((2, 3)),
            jnp.zeros(2, int),
            stats.init_class_stats(3, 3),
            jnp.ones(3),
            num_bins=2,
            ord_centre=v,
        ),
        "optim.schedule": lambda v: optim.lr_at(
            0, base_lr=1.0, warmup_steps=1, total_steps=2, schedule=v
        ),
        "evaluate.jerk_heading": metrics.jerk_metric,
        "train.sweep_mode": lambda v: sweep.variant_step(None, v),
        "data.goal_rule": lambda v: gnm.goal_min_offset(rep(cfg.data, goal_rule=v)),
    }
    # the modules themselves, for a user building the trunk without a ModelConfig
    module_checks = {
        "model.depthwise_grad": lambda v: DepthwiseConv(3, filter_grad=v).init(key, x),
        "model.depthwise_forward": lambda v: DepthwiseConv(3, forward=v).init(key, x),
        "model.trunk_norm": lambda v: _ConvNorm(16, trunk_norm=v).init(key, x),
    }
    return checks, module_checks


def test_late_checks_refuse_with_the_set_time_message():
    """A value that reaches a program without passing config.override (a config built with
    dataclasses.replace) is refused where it is read, with the same message."""
    checks, module_checks = _late_checks()
    fields = {dotted for dotted, _, _ in _listed_fields("CHOICES")}
    # every listed field but these three has a late check: data.source is read by the
    # command; evaluate's two are put over a checkpoint's model.* (with_run_options) by
    # config.override, whose set-time check then names the evaluate.* field
    assert fields - set(checks) == {
        "data.source",
        "evaluate.compute_dtype",
        "evaluate.depthwise_forward",
    }
    from orion_jax.data.gnm import DatasetError
    from orion_jax.objectives import ObjectiveError

    # each module keeps its own error class (all ValueErrors, which the CLI reports)
    kinds = {"objective": ObjectiveError, "data": DatasetError}
    for dotted, refuse in [*checks.items(), *module_checks.items()]:
        with pytest.raises(ConfigError) as set_time:
            preset("tiny", {dotted: "typo"})
        with pytest.raises(ValueError) as late:
            refuse("typo")
        assert set_time.value.args[0] in str(late.value), dotted
        assert type(late.value) is kinds.get(dotted.split(".")[0], ValueError), dotted


def test_a_length_in_steps_turns_off_the_one_in_epochs():
    """The paper preset trains by epochs; an explicit train.steps (optim.warmup_steps) must
    not be replaced by them when training starts. Both set keep their meaning (a resolved
    config holds both, the epochs deciding)."""
    cfg = preset("paper", {"train.steps": 300})
    assert (cfg.train.steps, cfg.train.epochs) == (300, 0.0)
    assert cfg.optim.warmup_epochs == 4.0  # the warm-up is its own length
    cfg = preset("paper", {"optim.warmup_steps": 10})
    assert (cfg.optim.warmup_steps, cfg.optim.warmup_epochs, cfg.train.epochs) == (10, 0.0, 30.0)
    assert preset("paper", {"train.steps": 300, "train.epochs": 0}).train.steps == 300
    assert preset("paper", {"train.epochs": 2}).train.epochs == 2.0
    both = preset("paper", {"train.steps": 300, "train.epochs": 2})
    assert (both.train.steps, both.train.epochs) == (300, 2.0)
