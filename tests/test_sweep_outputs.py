"""What a sweep leaves per variant and in its results table (synthetic batches, 2 steps)."""

import json
import math
import textwrap
from pathlib import Path

import jax
import pytest
from test_train_methods import SyntheticSource, method_cfg

from orion_jax.data.batch import batch_spec
from orion_jax.train import sweep
from orion_jax.train.methods import get_method
from orion_jax.train.state import hyper_for, init_state
from orion_jax.train.steps import make_train_step


def _logged_metric_names(method_name: str) -> set[str]:
    """The metric names one train step returns (traced with eval_shape: nothing compiles)."""
    cfg = method_cfg(method_name)
    method = get_method(method_name)
    state = jax.eval_shape(lambda k: init_state(cfg, method, k), jax.random.PRNGKey(0))
    step = make_train_step(cfg, method)
    _, metrics = jax.eval_shape(step, state, batch_spec(cfg), hyper_for(cfg, method))
    return set(metrics)


@pytest.mark.parametrize("method", ["orion", "nc-etf", "ce", "nomad"])
def test_results_columns_are_metrics_training_logs(method):
    names = _logged_metric_names(method)
    # Each diagnostic column of the results table is a metric of the step; samples_per_s is
    # the sweep's own (measured between logs), the one column the step cannot know.
    missing = [k for k in sweep._DIAG if k not in names and k != "samples_per_s"]
    assert not missing, f"results columns never logged by {method}: {missing}"


@pytest.mark.slow  # cold-compile heavy on the 2-core CI box; ./dev test -m slow runs it
def test_sweep_rows_carry_diagnostics_throughput_and_curves(tmp_path, capsys):
    spec = tmp_path / "sweep.toml"
    spec.write_text(
        textwrap.dedent("""
        preset = "tiny"
        [set]
        "train.epochs" = 1
        "train.log_every" = 1
        [grid]
        method = ["nc-etf"]
        seed = [0, 1]
    """)
    )
    source = SyntheticSource(method_cfg("nc-etf", **{"train.steps": 2}))
    source.samples_per_epoch = 2 * 16  # one epoch = two steps at the tiny batch of 16
    rows = sweep.run_sweep(spec, lambda cfg: source, out_dir=tmp_path / "out", progress=True)
    assert len(rows) == 2
    for row in rows:
        assert row["checkpoint"].endswith("ckpt_00000002.npz")  # the epoch, resolved
        saved = json.loads((Path(row["run_dir"]) / "config.json").read_text())
        assert saved["train"]["steps"] == 2
        for key in sweep._DIAG:
            assert isinstance(row[key], float) and math.isfinite(row[key]), (key, row.get(key))
        assert row["samples_per_s"] > 0
        assert Path(row["curves"]).stat().st_size > 0
        lines = (Path(row["run_dir"]) / "metrics.jsonl").read_text().splitlines()
        logged = [json.loads(ln) for ln in lines]
        assert [r["step"] for r in logged] == [1, 2]
        assert all(r["samples_per_s"] > 0 for r in logged)
    table = (tmp_path / "out" / "results.md").read_text().splitlines()
    header = [c.strip() for c in table[0].strip("|").split("|")]
    for key in sweep._DIAG:
        assert key in header
        col = header.index(key)
        cells = [ln.strip("|").split("|")[col].strip() for ln in table[2:]]
        assert all(cells), (key, cells)  # a value in every variant's row
    assert "sps=" in capsys.readouterr().err  # throughput on the progress bar


def test_results_table_shows_the_loss_weights_where_variants_differ_in_them():
    row = {"method": "orion", "seed": 0, "loss/total": 1.5, "violations": 0}
    rows = [
        row | {"variant": "lambdas=1-1-1", "onc_weights": [1.0, 1.0, 1.0]},
        row | {"variant": "lambdas=1-0-1", "onc_weights": [1.0, 0.0, 1.0]},
    ]
    table = sweep.results_markdown(rows).splitlines()
    assert table[0] == "| variant | method | seed | onc_weights | loss/total | violations |"
    assert table[3] == "| lambdas=1-0-1 | orion | 0 | 1, 0, 1 | 1.5 | 0 |"
    same = [rows[0], rows[0] | {"seed": 1}]  # seeds of one weight vector: no column
    assert "onc_weights" not in sweep.results_markdown(same)


def test_sweep_data_flag_wins_over_data_paths_in_the_grid_and_stage2(tmp_path):
    """``orion sweep --data`` replaces ``data.paths`` wherever the sweep file set it: in
    ``[set]``, as a grid axis, or in ``[stage2].set`` (the command line wins); without it the
    file's paths stay."""
    spec_file = tmp_path / "sweep.toml"
    spec_file.write_text(
        textwrap.dedent("""
        preset = "tiny"
        [set]
        "data.paths" = ["set.npz"]
        [grid]
        method = ["orion"]
        seed = [0, 1]
        "data.paths" = [["grid-a.npz"], ["grid-b.npz"]]
        [stage2.set]
        "data.paths" = ["stage2.npz"]
    """)
    )
    spec, kept = sweep.load_sweep(spec_file)
    assert sorted({v.cfg.data.paths for v in kept}) == [("grid-a.npz",), ("grid-b.npz",)]
    spec, variants = sweep.load_sweep(spec_file, data="cli.npz")
    assert len(variants) == 4 and {v.cfg.data.paths for v in variants} == {("cli.npz",)}
    for v in variants:  # the stage-1 results stage 2 starts from
        (tmp_path / v.name).mkdir(parents=True)
        (tmp_path / v.name / "result.json").write_text(json.dumps({"checkpoint": "s1.npz"}))
    second = sweep.stage2_variants(spec["stage2"], variants, tmp_path)
    assert {v.cfg.data.paths for v in second} == {("stage2.npz",)}
    assert [v.encoder_from for v in second] == [v.name for v in variants]  # finished() reads it
    assert {v.cfg.data.paths for v in sweep.with_data(second, "cli.npz")} == {("cli.npz",)}


def test_a_bad_stage2_table_stops_the_sweep_before_stage_1(tmp_path):
    """``[stage2]`` is checked when the file is read: a stage-1 method, a mistyped field, or
    a method its classes cannot train (nc-joint on the REPO classes of an nc-etf stage 1)
    names the variant and the problem, with nothing trained."""
    spec_file = tmp_path / "sweep.toml"
    head = 'preset = "tiny"\n[set]\n"objective.class_scheme" = "repo"\n[grid]\n'
    head += 'method = ["nc-etf"]\nseed = [0]\n'
    cases = {
        '[stage2]\nmethod = "nc-joint"\n': "needs objective.class_scheme='ordinal'",
        '[stage2]\nmethod = "orion"\n': "'orion' is not a stage-2 method",
        '[stage2.set]\n"optim.schedule" = "cosin"\n': "optim.schedule must be one of",
    }
    for table, message in cases.items():
        spec_file.write_text(head + table)
        with pytest.raises(ValueError, match=rf"\[stage2\] of method=nc-etf_seed=0: .*{message}"):
            sweep.load_sweep(spec_file)
    spec_file.write_text(head + '[stage2]\nmethd = "nomad"\n')  # a mistyped key
    with pytest.raises(
        ValueError, match=r"\[stage2\] takes `method` and a `set` table, got \['methd'\]"
    ):
        sweep.load_sweep(spec_file)
    spec_file.write_text(head + '[stage2]\nset = "train.steps=3"\n')  # set must be a table
    with pytest.raises(ValueError, match=r"a `set` table, got set = 'train.steps=3'"):
        sweep.load_sweep(spec_file)
    spec_file.write_text(head + '[stage2.set]\n"train.steps" = 0\n')  # no length
    with pytest.raises(ValueError, match=r"\[stage2\] of .*train.steps is 0 and train.epochs 0"):
        sweep.load_sweep(spec_file)
    spec_file.write_text(head + '[stage2]\nmethod = "nomad"\n')
    spec, variants = sweep.load_sweep(spec_file)  # nomad takes REPO classes (statistics only)
    assert spec["stage2"]["method"] == "nomad" and len(variants) == 1


def test_stage2_of_a_balanced_stage_1_trains_on_uniform_batches(tmp_path):
    """Class-balanced batches are stage 1's (NC-ETF's): a ``[set]`` ``data.balanced`` does not
    carry over to the stage-2 runs unless ``[stage2] set`` names it; a steps override there
    turns off the epochs of the paper preset."""
    from orion_jax.train.grid import stage2_config

    spec_file = tmp_path / "sweep.toml"
    head = 'preset = "paper"\n[set]\n"data.balanced" = true\n[grid]\nmethod = ["nc-etf"]\n'
    spec_file.write_text(head + '[stage2.set]\n"train.steps" = 5\n')
    spec, (variant,) = sweep.load_sweep(spec_file)
    assert variant.cfg.data.balanced
    cfg = stage2_config(spec["stage2"], variant)
    assert not cfg.data.balanced and cfg.data.goal_rule == "nomad"
    assert (cfg.train.steps, cfg.train.epochs) == (5, 0.0)
    spec_file.write_text(head + '[stage2.set]\n"data.balanced" = true\n')
    spec, (variant,) = sweep.load_sweep(spec_file)
    assert stage2_config(spec["stage2"], variant).data.balanced


@pytest.mark.parametrize(
    "name", sorted(p.name for p in (Path(__file__).parents[1] / "experiments/sweeps").iterdir())
)
def test_every_shipped_sweep_file_loads(name, tmp_path):
    """The paper-table sweeps parse and build every variant, their [stage2] included (what
    `orion sweep` checks before anything trains); the Table 1 encoders train balanced."""
    from orion_jax.train.grid import stage2_config

    spec, variants = sweep.load_sweep(Path(__file__).parents[1] / "experiments/sweeps" / name)
    assert variants and spec["out_dir"] == f"runs/{Path(name).stem}"
    for v in variants:
        if "stage2" in spec:
            assert get_method(v.cfg.train.method).stage == 1
            assert not stage2_config(spec["stage2"], v).data.balanced
    if name == "table1_methods.toml":
        assert all(v.cfg.data.balanced for v in variants)
    if name == "baselines.toml":
        assert sorted({v.cfg.train.method for v in variants}) == ["nc-joint", "nomad", "vint"]
        assert all(v.cfg.data.goal_rule == "nomad" and v.cfg.optim.lr == 1e-3 for v in variants)


def test_the_command_line_goes_over_the_sweep_file(tmp_path, capsys):
    """``orion sweep --preset/--set/--stage2-set`` turn a shipped demo-size sweep into the
    paper's recipe without editing it: the preset is replaced, and the overrides go over
    ``[set]`` and ``[stage2] set`` key by key (given with the file's train.steps, epochs win)."""
    from orion_jax.cli import build_parser, main
    from orion_jax.config import parse_overrides
    from orion_jax.train.grid import stage2_config

    shipped = Path(__file__).parents[1] / "experiments" / "sweeps" / "table3_loss_ablation.toml"
    args = build_parser().parse_args(
        ["sweep", str(shipped), "--preset", "paper", "--set", "train.epochs=30"]
        + ["--stage2-set", "train.epochs=30", "--stage2-set", "optim.lr=1e-4"]
    )
    spec, variants = sweep.load_sweep(
        args.file, None, args.preset, parse_overrides(args.set), parse_overrides(args.stage2_set)
    )
    assert len(variants) == 15
    for v in variants:
        assert (v.cfg.model.image_size, v.cfg.train.batch_size) == (96, 256)  # paper sizes
        assert (v.cfg.train.epochs, v.cfg.optim.pretrain_lr) == (30.0, 1e-5)
        second = stage2_config(spec["stage2"], v)
        assert (second.train.epochs, second.optim.lr, second.optim.warmup_epochs) == (
            30.0,
            1e-4,
            4.0,
        )
    spec, (plain, *_) = sweep.load_sweep(shipped)  # the file as shipped: demo, 300 steps
    assert (plain.cfg.model.image_size, plain.cfg.train.steps, plain.cfg.train.epochs) == (
        32,
        300,
        0.0,
    )
    single = tmp_path / "one.toml"
    single.write_text('preset = "tiny"\n[grid]\nmethod = ["orion"]\n')
    with pytest.raises(ValueError, match=r"one.toml: --stage2-set given, but .* no \[stage2\]"):
        sweep.load_sweep(single, stage2_overrides={"train.steps": "3"})
    code = main(["--compile-cache", "off", "sweep", str(single), "--set", "train.bogus=1"])
    assert code == 2 and "config has no field 'train.bogus'" in capsys.readouterr().err


def test_a_finished_variant_is_reused_only_under_its_own_settings(tmp_path, capsys):
    """A restart skips a finished variant only when its final checkpoint's config and loss
    weights are the ones asked now; a length in epochs (resolved into steps of its data) is
    not a difference. Its checkpoint is found in its own folder whatever result.json's path;
    one kept over frames of its dataset rendered again says so."""
    import dataclasses

    import numpy as np

    from orion_jax.config import override, to_dict
    from orion_jax.train import checkpoint as ckpt
    from orion_jax.train.run_state import hyper_meta

    spec_file = tmp_path / "sweep.toml"
    spec_file.write_text(
        'preset = "tiny"\n[set]\n"train.epochs" = 2\n[grid]\nmethod = ["orion"]\n'
        "lambdas = [[1.0, 1.0, 1.0]]\n"
    )
    _, (v,) = sweep.load_sweep(spec_file)
    out = tmp_path / "out"
    assert not sweep.finished(v, out)
    resolved = dataclasses.replace(v.cfg, train=dataclasses.replace(v.cfg.train, steps=7))
    d = out / v.name
    ckpt.save_checkpoint(
        d / "ckpt_00000007.npz",
        {"w": np.zeros(2)},
        config=to_dict(resolved),
        meta={"hyper": hyper_meta(v.hyper)},
    )
    (d / "result.json").write_text(json.dumps({"checkpoint": "elsewhere/ckpt_00000007.npz"}))
    assert sweep.finished(v, out)
    for text, field in (
        ("lambdas = [[1.0, 1.0, 1.0]]", None),
        ('"train.epochs" = 2', "train.epochs: was 2.0, now 3.0"),
    ):
        changed = spec_file.read_text()
        if field is None:  # the same name, other traced weights: only the meta tells
            _, (w,) = sweep.load_sweep(spec_file)
            w = dataclasses.replace(w, hyper=w.hyper._replace(lr_scale=0.5))
            want = "hyper lr_scale: was 1.0, now 0.5"
        else:
            spec_file.write_text(changed.replace(text, '"train.epochs" = 3'))
            _, (w,) = sweep.load_sweep(spec_file)
            want = field
        with pytest.raises(ckpt.CheckpointError, match=rf"{v.name}.*{want}.* another --out"):
            sweep.finished(w, out)
    # a [stage2] variant's encoder path moves with its sweep folder: not a difference; an
    # encoder the user named is compared as the file it names
    given = dataclasses.replace(v, cfg=override(v.cfg, {"train.init_encoder": "new/s1.npz"}))
    moved = dataclasses.replace(given, encoder_from="method=orion_s1")
    stored = override(resolved, {"train.init_encoder": "old/s1.npz"})
    ckpt.save_checkpoint(
        d / "ckpt_00000007.npz",
        {"w": np.zeros(2)},
        config=to_dict(stored),
        meta={"hyper": hyper_meta(v.hyper)},
    )
    assert sweep.finished(moved, out)
    with pytest.raises(ckpt.CheckpointError, match=r"train.init_encoder: was .*old/s1.npz"):
        sweep.finished(given, out)
    # the same data files holding other data (tracks collected again): refused; the data's
    # digest is asked for only when a finished variant's checkpoint has one to compare
    ckpt.save_checkpoint(
        d / "ckpt_00000007.npz",
        {"w": np.zeros(2)},
        config=to_dict(resolved),
        meta={"hyper": hyper_meta(v.hyper), "data_digest": "ab" * 20},
    )
    asked = []
    assert sweep.finished(v, out, lambda: asked.append(1) or "ab" * 20) and asked == [1]
    with pytest.raises(ckpt.CheckpointError, match=r"the training data: .* now cdcdcdcdcdcd"):
        sweep.finished(v, out, lambda: "cd" * 20)
    assert not sweep.finished(
        dataclasses.replace(v, name="unfinished"), out, lambda: pytest.fail("digest asked")
    )
    # a finished variant kept over frames rendered again (same trajectories) is said
    from types import SimpleNamespace

    final = d / "ckpt_00000007.npz"
    for then, said in (("ef" * 20, True), ("01" * 20, False)):
        ckpt.save_checkpoint(
            final,
            {"w": np.zeros(2)},
            config=to_dict(resolved),
            meta={"hyper": hyper_meta(v.hyper), "data_digest": "ab" * 20, "frames_digest": then},
        )
        data = SimpleNamespace(data_digest="ab" * 20, frames_digest="01" * 20)
        sweep._run_groups([v], lambda cfg, data=data: data, out, False, None)
        note = f"note: the frames of data.paths differ from the ones {final} trained on"
        assert (note in capsys.readouterr().out) == said
    assert f"its finished result is kept (delete {d} to train it on these)" in (
        sweep.frames_changed(final, SimpleNamespace(frames_digest="23" * 20), reused=True)
    )
    (d / "result.json").write_text("{")
    with pytest.raises(ckpt.CheckpointError, match=r"result.json does not parse"):
        sweep.finished(v, out)


def test_lambdas_are_refused_for_a_method_with_fixed_weights(tmp_path):
    """A loss ablation fixes its term weights and nomad trains none: a grid of lambdas over
    them would train another loss under the method's name."""
    spec_file = tmp_path / "sweep.toml"
    for method, words in (
        ("cdnv", r"fixes its own weights \(1, 0, 0\)"),
        ("nomad", "trains no ORION terms"),
    ):
        spec_file.write_text(
            f'preset = "tiny"\n[grid]\nmethod = ["{method}"]\nlambdas = [[1.0, 1.0, 1.0]]\n'
        )
        with pytest.raises(ValueError, match=rf"method '{method}' {words}"):
            sweep.load_sweep(spec_file)
    spec_file.write_text('preset = "tiny"\n[grid]\nmethod = ["orion"]\nlambdas = [[1, 2]]\n')
    with pytest.raises(ValueError, match=r"each lambdas entry is 3 weights .*got \[1, 2\]"):
        sweep.load_sweep(spec_file)
    with pytest.raises(ValueError, match=r"sweep file .* is a folder: give the .toml file"):
        sweep.load_sweep(tmp_path)
    spec_file.write_text('preset = "tiny"\n[grid]\nmethod = ["orion"]\nlambdas = [[1, 0, 1]]\n')
    (variant,) = sweep.load_sweep(spec_file)[1]
    assert [float(w) for w in variant.hyper.onc_weights] == [1.0, 0.0, 1.0]


def _header_commands(text: str) -> list[tuple[list[str], str]]:
    """The ``orion ...`` command lines of a sweep file's header comment as (argv after
    ``orion``, the line as written); a trailing ``\\`` joins the next comment line, and a
    ``#`` after the command is its own comment."""
    import shlex

    lines = [ln[1:].strip() for ln in text.splitlines() if ln.startswith("#")]
    commands, i = [], 0
    while i < len(lines):
        if lines[i].startswith("orion "):
            joined = lines[i]
            while joined.endswith("\\") and i + 1 < len(lines):
                i += 1
                joined = joined[:-1] + " " + lines[i]
            commands.append((shlex.split(joined, comments=True)[1:], joined))
        i += 1
    return commands


def _written_checkpoints(root: Path) -> dict[str, tuple[str, int]]:
    """Every final checkpoint the shipped sweeps write (as shipped), made as empty files
    under ``root`` -> {its path relative to root: (its evaluation row label, its stage)}."""
    from orion_jax.evaluate.methods import checkpoint_label
    from orion_jax.train.grid import stage2_variants

    written = {}

    def make(out: Path, variants) -> None:
        for v in variants:
            path = out / v.name / f"ckpt_{v.cfg.train.steps:08d}.npz"
            (root / path).parent.mkdir(parents=True, exist_ok=True)
            (root / path).touch()
            (root / path).with_name("result.json").write_text(json.dumps({"checkpoint": str(path)}))
            label = checkpoint_label({"cell": v.cell}, v.cfg.train.method)
            written[str(path)] = (label, get_method(v.cfg.train.method).stage)

    for spec_file in sorted((Path(__file__).parents[1] / "experiments/sweeps").glob("*.toml")):
        spec, variants = sweep.load_sweep(spec_file)
        out = Path(spec["out_dir"])
        make(out, variants)
        if "stage2" in spec:  # each starts from its stage-1 variant's checkpoint, made above
            make(out, stage2_variants(spec["stage2"], variants, root / out))
    return written


@pytest.mark.parametrize(
    "name",
    sorted(p.name for p in (Path(__file__).parents[1] / "experiments/sweeps").glob("*.toml")),
)
def test_the_commands_in_a_sweep_header_read_what_the_sweeps_write(name, tmp_path):
    """A shipped sweep's header draws its table with ``orion evaluate`` / ``orion geometry``
    lines: each parses, names built-in routes, and each checkpoint pattern globs final
    checkpoints the shipped sweeps write (a navigation table's only policies, no stage-1
    encoder), every row pooling the same number of seeds."""
    import glob
    import re

    from orion_jax.arena.registry import MAPS
    from orion_jax.cli import build_parser

    shipped = Path(__file__).parents[1] / "experiments/sweeps"
    written = _written_checkpoints(tmp_path)
    commands = _header_commands((shipped / name).read_text())
    assert [c[0] for c, _ in commands].count("sweep") >= 1, f"{name}: no orion sweep line"
    assert {"evaluate", "geometry"} & {c[0] for c, _ in commands}, f"{name}: draws no table"
    for command, line in commands:
        # the shell expands the patterns (orion does not): a quoted one would reach orion
        # as a file name
        quoted = re.findall(r"""(["'])[^"'\s]*[*?][^"'\s]*\1""", line)
        assert not quoted, f"{name}: a quoted pattern the shell would not expand in {line}"
        args = build_parser().parse_args(command)
        if command[0] == "sweep":
            assert Path(args.file).name in {p.name for p in shipped.iterdir()}, command
            continue
        if command[0] == "evaluate":
            unknown = set(args.routes.split(",")) - set(MAPS)
            assert not unknown, f"{name}: unknown routes {unknown}"
        rows: dict[str, int] = {}
        for pattern in args.checkpoints:
            found = sorted(glob.glob(pattern, root_dir=tmp_path))
            assert found, f"{name}: {pattern} matches no checkpoint the sweeps write"
            for path in found:
                label, stage = written[path]
                if command[0] == "evaluate":
                    assert stage == 2, f"{name}: {pattern} matches the encoder {path}"
                rows[label] = rows.get(label, 0) + 1
        if command[0] == "evaluate":  # geometry reads each checkpoint on its own
            assert len(set(rows.values())) == 1, f"{name}: rows of unequal seeds {rows}"
