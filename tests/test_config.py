"""The config system: dotted overrides, their type coercion, the JSON round trip, and text fields
refused when set (not when a program first reads them)."""

import dataclasses

import pytest

from orion_jax.cli import main
from orion_jax.config import ConfigError, RunConfig, from_dict, preset, to_dict
from orion_jax.train.methods import METHODS


def _choice_fields():
    cfg = RunConfig()
    for stage in dataclasses.fields(cfg):
        node = getattr(cfg, stage.name)
        for name, choices in getattr(type(node), "CHOICES", {}).items():
            yield f"{stage.name}.{name}", getattr(node, name), choices


def test_every_listed_text_field_refuses_other_values_and_takes_its_own():
    fields = list(_choice_fields())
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
