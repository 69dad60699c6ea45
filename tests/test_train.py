"""Two-stage training on tiny arena data: learning, resume, NaN stop, sweeps, sharding."""

import json
import os
import subprocess
import sys
import textwrap
from dataclasses import replace
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from orion_jax.config import from_dict, override, preset
from orion_jax.train import checkpoint as ckpt
from orion_jax.train.divergence import TrainingDiverged
from orion_jax.train.loop import train
from orion_jax.train.methods import get_method
from orion_jax.train.probe import nc_probe, probe_features
from orion_jax.train.sources import ArenaSource, stage_config
from orion_jax.train.state import init_state
from orion_jax.train.sweep import run_sweep

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="session")
def tracks(tiny_tracks):
    """Expert tracks on one procedural map (conftest: collected once per test run)."""
    return tiny_tracks


# Learning rate and run length are traced (Hyper), so every stage-1 test below runs the same
# compiled step (batch 64), and both stage-2 tests another one: the compile cache serves them.
S1_BATCH = 64


def _cfg(stage, tmp_path, **changes):
    base = {"train.out_dir": str(tmp_path / "run"), "train.log_every": 2, "train.ckpt_every": 4}
    if stage == 1:
        base["train.batch_size"] = S1_BATCH
    base.update(changes)
    return stage_config(override(preset("tiny"), base), stage)


def _assert_close_norm(got, want, tol=1e-3):
    """Equal up to float reassociation: Adam's g / sqrt(v) magnifies last-bit differences of
    near-zero gradients element-wise, so compare each parameter leaf by relative norm."""
    err = np.linalg.norm(got - want) / max(np.linalg.norm(want), 1e-12)
    assert err < tol, f"relative difference {err:.2e}"


def _rows(run_dir):
    return [json.loads(ln) for ln in (Path(run_dir) / "metrics.jsonl").read_text().splitlines()]


def test_stage1_orion_reaches_zero_violations(tracks, tmp_path):
    """ORION's stage 1 orders every direction class on the ordinal axis. The batches are
    class-balanced (``data.balanced``): the tiny tracks mostly drive straight (uniform probe
    batches held 226 straight-ahead samples of 256 and none far left), so uniform batches
    leave the side classes a dozen samples or fewer and 60 steps do not order them."""
    changes = {"train.steps": 60, "train.batch_size": 64, "train.log_every": 10}
    cfg = _cfg(1, tmp_path, **changes, **{"optim.lr": 3e-3, "data.balanced": True})
    source = ArenaSource(cfg, tracks)
    before = nc_probe(
        init_state(cfg, get_method("orion"), jax.random.PRNGKey(0)).params,
        cfg,
        source,
        range(1000, 1004),
    )
    result = train(cfg, source, progress=False)
    # Fresh statistics of the trained encoder on batches it was not trained on.
    after = nc_probe(result.state.params, cfg, source, range(1000, 1004))
    seen = after["counts"][: cfg.objective.num_bins] > 0
    assert seen.all(), after["counts"]  # balanced probe batches: every direction class
    assert after["violations"] == 0, after["projections"]
    assert np.all(np.diff(after["projections"][seen]) > 0)
    # within-class spread leaves the directions across the axis (scale-free: the features
    # grow in training; 5.2 -> 0.25 measured) and the classes tighten (CDNV 11.1 -> 0.94)
    ratio = [p["orth_var"] / p["along_var"] for p in (before, after)]
    assert ratio[1] < 0.2 * ratio[0], ratio
    assert after["cdnv_running"] < 0.5 * before["cdnv_running"]
    rows = _rows(result.run_dir)
    assert rows[-1]["loss/total"] < rows[0]["loss/total"]
    for name in ("config.json", "metrics.jsonl", "curves.png"):
        assert (result.run_dir / name).stat().st_size > 0
    assert ckpt.latest_checkpoint(result.run_dir) == result.checkpoint


def test_stage2_loss_falls_and_loads_stage1_encoder(tiny_stage2_run, tracks):
    from orion_jax.train.state import hyper_for
    from orion_jax.train.steps import jitted_train_step

    r1, result = tiny_stage2_run
    rows = _rows(result.run_dir)
    assert np.mean([r["loss/action"] for r in rows[-2:]]) < rows[0]["loss/action"]
    loaded = ckpt.load_checkpoint(result.checkpoint)
    # The noise-prediction MSE of the trained EMA weights on batches training never drew, at
    # one key (the same noise, timesteps and goal masks), against the untrained weights':
    # well under half of it (1.70 -> 0.29 measured, 2026-12-21).
    cfg = from_dict(loaded.config)
    method = get_method("nomad")
    start = init_state(cfg, method, jax.random.PRNGKey(cfg.train.seed))
    source, hyper = ArenaSource(cfg, tracks), hyper_for(cfg, method)

    step = jitted_train_step(cfg, method)  # the run's own program: its loss is of the params
    # it is given, before their update

    def action_loss(params):
        losses = []
        for s in (5000, 5001):
            state = start._replace(params=params, key=jax.random.PRNGKey(s))
            _, metrics = step(jax.tree.map(jnp.array, state), source.batch(s), hyper)
            losses.append(float(metrics["loss/action"]))
        return np.mean(losses)

    untrained, trained = action_loss(start.params), action_loss(loaded.state["ema_params"])
    assert untrained > 0.8 and trained < 0.5 * untrained, (untrained, trained)
    assert loaded.action_stats is not None and loaded.meta["method"] == "nomad"
    # The stage-1 encoder's class statistics come with it (the evaluator's class probe), and
    # stage 2 goes on merging its own batches into them (as statistics, for its diagnostics).
    s1 = ckpt.load_checkpoint(r1.checkpoint).state["class_stats"]
    s2 = loaded.state["class_stats"]
    assert (s2["count"] >= s1["count"]).all() and s2["count"].sum() > s1["count"].sum()
    assert "violations" in rows[-1] and "cdnv_running" in rows[-1]
    from orion_jax.evaluate.methods import class_probe

    probe = class_probe(loaded.state)
    assert probe is not None
    seen = (probe["bias"] > -1e29).tolist()  # classes never seen can never be the label
    assert seen == (s2["count"] > 0).tolist()
    assert class_probe({"class_stats": {"count": np.array([0.0, 5.0]), "mean": 0}}) is None
    # The evaluator scales decoded waypoints by the training data's spacing, read from here.
    assert loaded.meta["metric_waypoint_spacing"] == pytest.approx(tracks.metric_waypoint_spacing)
    assert loaded.meta["data_hz"] == tracks.decision_hz  # ... and warns at another rate
    # a stage-2 checkpoint is no stage-1 encoder: loading it as one is refused, naming it
    from orion_jax.train.run_state import load_encoder_into

    blank = init_state(from_dict(loaded.config), get_method("nomad"), jax.random.PRNGKey(0))
    with pytest.raises(ckpt.CheckpointError, match=r"is a stage-2 checkpoint \(method 'nomad'"):
        load_encoder_into(blank, result.checkpoint)


def test_first_log_interval_is_timed_after_the_compiling_step(tracks, tmp_path, monkeypatch):
    """samples_per_s leaves the first step (it compiles) out of its interval: on a clock
    that ticks once per reading, the first interval (steps 1-2) counts one step over one
    tick, the next two."""
    from types import SimpleNamespace

    from orion_jax.train import metric_log

    ticks = iter(range(1000))
    monkeypatch.setattr(
        metric_log, "time", SimpleNamespace(perf_counter=lambda: float(next(ticks)))
    )
    cfg = _cfg(1, tmp_path, **{"train.steps": 8, "train.ckpt_every": 4})  # log every 2
    train(cfg, ArenaSource(cfg, tracks), run_dir=tmp_path / "c", progress=False, stop_after=4)
    rates = [r["samples_per_s"] for r in _rows(tmp_path / "c")]
    assert rates == [S1_BATCH * 1.0, S1_BATCH * 2.0]  # was [2 B, 2 B]: compile counted in


def test_resume_gives_the_same_parameters(tracks, tmp_path, capsys):
    cfg = _cfg(1, tmp_path, **{"train.steps": 8, "train.ckpt_every": 4})
    source = ArenaSource(cfg, tracks)
    straight = train(cfg, source, run_dir=tmp_path / "a", progress=False)
    train(cfg, source, run_dir=tmp_path / "b", progress=False, stop_after=4)  # "killed" at step 4
    with open(tmp_path / "b" / "metrics.jsonl", "a") as log:  # ... while appending a row
        log.write('{"step": 5, "loss/tot')
    capsys.readouterr()
    resumed = train(cfg, source, run_dir=tmp_path / "b", progress=False, resume=True)
    said = capsys.readouterr().out
    assert f"resuming from {tmp_path / 'b' / 'ckpt_00000004.npz'}" in said
    assert "metrics.jsonl: dropping its cut-short last line 3" in said
    for a, b in zip(jax.tree.leaves(straight.state.params), jax.tree.leaves(resumed.state.params)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert [r["step"] for r in _rows(tmp_path / "b")] == [2, 4, 6, 8]
    # resuming a finished run trains nothing and reports its last logged row
    again = train(cfg, source, run_dir=tmp_path / "b", progress=False, resume=True)
    assert again.last_metrics == _rows(tmp_path / "b")[-1] and again.last_metrics["step"] == 8
    assert again.checkpoint == tmp_path / "b" / "ckpt_00000008.npz"
    # --resume of a folder with no checkpoint (a mistyped --out) says so and starts over
    cfg = _cfg(1, tmp_path, **{"train.steps": 1})
    train(cfg, source, run_dir=tmp_path / "c", progress=False, resume=True)
    said = capsys.readouterr().out
    assert f"no checkpoint in {tmp_path / 'c'} to resume; starting at step 0" in said
    # resuming with other trained-on settings is refused, naming each field, and leaves the
    # run's config.json as the first run wrote it; log and checkpoint cadence may change
    before = (tmp_path / "b" / "config.json").read_text()
    other = override(cfg, {"train.steps": 8, "optim.lr": 3e-4, "train.log_every": 4})
    with pytest.raises(ckpt.CheckpointError) as err:
        train(other, source, run_dir=tmp_path / "b", progress=False, resume=True)
    assert "optim.lr: was 0.001, now 0.0003" in str(err.value)
    assert "log_every" not in str(err.value)
    assert (tmp_path / "b" / "config.json").read_text() == before
    # a fresh (not resumed) run in that folder: the earlier run's checkpoints, log and config
    # move to earlier-run/ before it writes its own, so one killed before its first
    # checkpoint leaves none that --resume would continue with this run's rows for its
    # history (and no higher steps to outrank its own), yet the earlier run is not lost;
    # the temp file of a checkpoint a kill cut short goes
    capsys.readouterr()
    earlier_rows = _rows(tmp_path / "b")
    stale = tmp_path / "b" / ".ckpt_00000012.npz.k1ll3d.tmp"
    stale.write_bytes(b"PK half a checkpoint")

    class Killed(Exception):
        pass

    class KilledAtStep3:
        def __init__(self, inner):
            self.inner = inner

        def __getattr__(self, name):
            return getattr(self.inner, name)

        def batch(self, step):
            if step == 3:
                raise Killed
            return self.inner.batch(step)

    long = _cfg(1, tmp_path, **{"train.steps": 8, "train.ckpt_every": 4})  # b's settings
    with pytest.raises(Killed):
        train(long, KilledAtStep3(source), run_dir=tmp_path / "b", progress=False)
    aside = tmp_path / "b" / "earlier-run"
    assert f"moved an earlier run's checkpoints, log and config.json to {aside}/" in (
        capsys.readouterr().out
    )
    assert ckpt.latest_checkpoint(tmp_path / "b") is None and not stale.exists()
    assert [r["step"] for r in _rows(tmp_path / "b")] == [2]  # this run's, not the earlier's
    assert ckpt.latest_checkpoint(aside) == aside / "ckpt_00000008.npz"
    assert _rows(aside) == earlier_rows and (aside / "config.json").read_text() == before
    # --resume there finds no checkpoint of its own: it names the run set aside instead of
    # starting over (which would delete it), and an encoder in it is refused for stage 2
    with pytest.raises(ckpt.CheckpointError, match=r"earlier-run/ holds an earlier run a fresh"):
        train(long, source, run_dir=tmp_path / "b", progress=False, resume=True)
    # a set-aside cut short (the log moved, a checkpoint not yet) is not resumed from the
    # checkpoint left behind, which would start a log without the earlier rows
    pending, left = tmp_path / "b" / ".earlier-run.pending", tmp_path / "b" / "ckpt_00000008.npz"
    os.replace(aside, pending)
    os.replace(pending / left.name, left)
    with pytest.raises(ckpt.CheckpointError, match=r"\.earlier-run\.pending/ holds part of an"):
        train(long, source, run_dir=tmp_path / "b", progress=False, resume=True)
    assert (pending / "metrics.jsonl").exists() and left.exists()
    os.replace(left, pending / left.name)
    os.replace(pending, aside)
    from orion_jax.train.run_state import check_encoder_outside

    with pytest.raises(ckpt.CheckpointError, match=r"\(an earlier run set aside there\)"):
        check_encoder_outside(aside / "ckpt_00000008.npz", tmp_path / "b")
    check_encoder_outside(tmp_path / "b" / "stage1" / "ckpt_00000008.npz", tmp_path / "b")
    # a shorter fresh run there says the earlier run is still set aside, and ends on its
    # own checkpoint, whose writing deletes it
    capsys.readouterr()
    short = _cfg(1, tmp_path, **{"train.steps": 2, "train.ckpt_every": 2})
    fresh = train(short, source, run_dir=tmp_path / "b", progress=False)
    assert f"{aside}/ holds an earlier run a fresh start set aside" in capsys.readouterr().out
    assert fresh.checkpoint.exists() and ckpt.latest_checkpoint(tmp_path / "b") == fresh.checkpoint
    assert not aside.exists()
    # the data it trained on, by content: the same tracks read back from a file are the same
    # data; tracks collected again (other poses) under the same settings are not, and its
    # resume is refused before any step
    from orion_jax.arena.tracks import load_tracks, save_tracks

    back = load_tracks(save_tracks(tmp_path / "tracks.npz", tracks))
    assert ArenaSource(short, back).data_digest == source.data_digest
    moved = replace(tracks, poses=np.asarray(tracks.poses) + np.float32(0.01))
    said = r"the training data: the tracks given \(with no data.paths"
    with pytest.raises(ckpt.CheckpointError, match=said):
        train(short, ArenaSource(short, moved), run_dir=tmp_path / "b", resume=True)


def test_an_earlier_run_set_aside_by_a_start_killed_part_way_is_finished_next_time(tmp_path):
    """Setting an earlier run aside moves its log first and its checkpoints last, into a
    pending folder that replaces earlier-run/ at the end: a start killed part way (some
    checkpoints moved, or all but not renamed) is completed by the next start, whole."""
    from orion_jax.train.run_state import set_aside_earlier_run

    run = tmp_path / "R"
    pending = run / ".earlier-run.pending"
    pending.mkdir(parents=True)
    (pending / "metrics.jsonl").write_text("{}\n")  # moved before the kill
    (pending / "ckpt_00000002.npz").write_bytes(b"2")
    (run / "ckpt_00000004.npz").write_bytes(b"4")  # not yet
    (run / "earlier-run").mkdir()  # an older run set aside, which this one replaces
    (run / "earlier-run" / "ckpt_00000009.npz").write_bytes(b"9")
    aside, moved = set_aside_earlier_run(run)
    assert moved and aside == run / "earlier-run" and not pending.exists()
    assert sorted(p.name for p in aside.iterdir()) == [
        "ckpt_00000002.npz",
        "ckpt_00000004.npz",
        "metrics.jsonl",
    ]
    assert not ckpt.latest_checkpoint(run)
    os.replace(aside, pending)  # every file moved, killed before the rename
    assert set_aside_earlier_run(run) == (aside, True) and (aside / "metrics.jsonl").exists()
    assert set_aside_earlier_run(run) == (aside, False)  # nothing left to move: kept


def test_resume_mismatch_compares_data_files_and_sweep_weights(tmp_path, monkeypatch):
    """Relative data paths are compared as the files they name: the same relative path
    from another working directory is another file; traced loss weights count too."""
    from orion_jax.config import to_dict
    from orion_jax.train.run_state import hyper_meta, resume_mismatch
    from orion_jax.train.state import hyper_for

    files = {"data.paths": "tracks.npz", "train.init_encoder": "s1.npz"}
    cfg = override(_cfg(1, tmp_path), files)
    method = get_method(cfg.train.method)
    hyper = hyper_for(cfg, method)
    first, other = tmp_path / "first", tmp_path / "other"
    first.mkdir(), other.mkdir()
    meta = {"data_dir": str(first), "hyper": hyper_meta(hyper)}
    monkeypatch.chdir(first)
    assert resume_mismatch(to_dict(cfg), meta, cfg, hyper) == []
    absolute = override(cfg, {"data.paths": str(first / "tracks.npz")})
    assert resume_mismatch(to_dict(cfg), meta, absolute, hyper) == []  # the same file
    monkeypatch.chdir(other)
    data, encoder = resume_mismatch(to_dict(cfg), meta, cfg, hyper)
    assert data.startswith("data.paths: was [") and str((other / "tracks.npz").resolve()) in data
    assert encoder == (
        f"train.init_encoder: was {str((first / 's1.npz').resolve())!r}, "
        f"now {str((other / 's1.npz').resolve())!r}"
    )
    heavier = hyper._replace(onc_weights=hyper.onc_weights * 2)
    monkeypatch.chdir(first)
    (line,) = resume_mismatch(to_dict(cfg), meta, cfg, heavier)
    assert line.startswith("hyper onc_weights: was")
    # the files named hold other data now (the source's digest): a change; a checkpoint
    # or a source without a digest compares none
    (line,) = resume_mismatch(
        to_dict(cfg), {**meta, "data_digest": "a" * 40}, cfg, hyper, (), "b" * 40
    )
    assert line.startswith("the training data: data.paths names files that now hold other")
    assert resume_mismatch(to_dict(cfg), {**meta, "data_digest": "a" * 40}, cfg, hyper) == []
    assert resume_mismatch(to_dict(cfg), meta, cfg, hyper, (), "b" * 40) == []
    # other files named: that line alone (other files hold other data, of course)
    elsewhere = override(cfg, {"data.paths": "other.npz"})
    digests = ({**meta, "data_digest": "a" * 40}, elsewhere, hyper, (), "b" * 40)
    (line,) = resume_mismatch(to_dict(cfg), *digests)
    assert line.startswith("data.paths: was")
    # a checkpoint from before meta.data_dir: its relative paths are read here
    assert resume_mismatch(to_dict(cfg), {"hyper": meta["hyper"]}, cfg, hyper) == []
    # where a run writes and how it computes may change (config.NOT_TRAINED_ON)
    moved = override(cfg, {"data.cache_dir": str(other), "data.num_threads": 1})
    assert resume_mismatch(to_dict(cfg), meta, moved, hyper) == []
    # fields an older checkpoint lacks are not compared
    stored = to_dict(cfg)
    del stored["train"]["sweep_mode"]
    assert resume_mismatch(stored, meta, cfg, hyper) == []


def test_runs_differing_in_traced_values_share_one_step_and_keep_their_own(
    tracks, tmp_path, monkeypatch
):
    """The jitted step is built from ``program_config``: two runs at other learning rates,
    lengths and folders reuse it (no second trace), yet each trains at its own rate. A run
    with ``train.curves`` off needs no matplotlib (the GPU benchmarks' machine has none)."""
    from orion_jax.train.steps import jitted_train_step

    a = _cfg(1, tmp_path / "a", **{"train.steps": 2, "optim.lr": 1e-3})
    b = _cfg(
        1,
        tmp_path / "b",
        **{"train.steps": 3, "optim.lr": 4e-3, "train.seed": 5, "train.curves": False},
    )
    method = get_method("orion")
    assert jitted_train_step(a, method) is jitted_train_step(b, method)
    other = _cfg(1, tmp_path / "c", **{"objective.lambda_ord": 0.5, "train.batch_size": 32})
    assert jitted_train_step(other, method) is not jitted_train_step(a, method)
    source = ArenaSource(a, tracks)
    ra = train(a, source, progress=False)
    monkeypatch.setitem(sys.modules, "matplotlib", None)  # import matplotlib now fails
    rb = train(b, source, progress=False)
    assert (ra.run_dir / "curves.png").is_file() and not (rb.run_dir / "curves.png").exists()
    # cosine schedule from the run's own rate over its own length (step 1 of 2 and of 3)
    assert _rows(ra.run_dir)[0]["lr"] == pytest.approx(1e-3 * 0.5, rel=1e-4)
    assert _rows(rb.run_dir)[0]["lr"] == pytest.approx(4e-3 * 0.75, rel=1e-4)


class _PoisonedSource:
    """A source whose batch at one step carries NaN action labels."""

    def __init__(self, inner, bad_step):
        self.inner, self.bad_step = inner, bad_step
        self.action_stats = inner.action_stats

    def batch(self, step):
        b = self.inner.batch(step)
        if step == self.bad_step:
            b = b.replace(actions=b.actions * np.nan)
        return b


def test_nan_loss_stops_and_keeps_last_good_checkpoint(tracks, tmp_path):
    cfg = _cfg(2, tmp_path, **{"train.method": "nomad", "train.steps": 8, "train.ckpt_every": 2})
    source = _PoisonedSource(ArenaSource(cfg, tracks), bad_step=4)
    with pytest.raises(TrainingDiverged, match=r"'action'.*step 5; the last good .*_00000004"):
        train(cfg, source, progress=False)
    last = ckpt.latest_checkpoint(tmp_path / "run")
    assert last.name == "ckpt_00000004.npz"
    state = ckpt.load_checkpoint(last).state
    assert all(np.isfinite(np.asarray(x)).all() for x in jax.tree.leaves(state["params"]))


def _three_lambda_sweep(steps: int, ckpt_every: int | None = None) -> str:
    """A stage-1 ORION sweep file over three lambda vectors at the tiny size (batch 64, a log
    row every 2 steps), so the sweep tests share one compiled group step."""
    every = "" if ckpt_every is None else f'"train.ckpt_every" = {ckpt_every}\n'
    return (
        'preset = "tiny"\n[set]\n'
        f'"train.steps" = {steps}\n"train.batch_size" = 64\n"train.log_every" = 2\n{every}'
        '[grid]\nmethod = ["orion"]\n'
        "lambdas = [[1.0, 1.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 1.0]]\n"
    )


def test_vmapped_sweep_equals_separate_runs(tracks, tmp_path, monkeypatch):
    from types import SimpleNamespace

    from orion_jax.train import metric_log

    # a clock that ticks once per reading: the first log interval leaves the compiling step out
    # (the sweep's rate is loop's, metric_log.SampleRate, which reads the clock)
    ticks = iter(range(1000))
    clock = SimpleNamespace(perf_counter=lambda: float(next(ticks)))
    monkeypatch.setattr(metric_log, "time", clock)
    sweep = tmp_path / "sweep.toml"
    sweep.write_text(_three_lambda_sweep(steps=4))
    cfg0 = stage_config(
        preset("tiny", {"train.steps": 4, "train.log_every": 2, "train.batch_size": S1_BATCH}), 1
    )
    from orion_jax.arena import save_tracks
    from orion_jax.viz.geometry_io import load_encoder

    source = ArenaSource(cfg0, tracks)
    data = str(save_tracks(tmp_path / "tracks.npz", tracks))  # as `orion sweep --data` gives it
    out = tmp_path / "out"
    rows = run_sweep(sweep, lambda cfg: source, out_dir=out, progress=False, data=data)
    assert len(rows) == 3
    assert (out / "results.md").exists()
    for row in rows:  # steps 1-2 count one step over one tick, steps 3-4 two
        assert [r["samples_per_s"] for r in _rows(out / row["variant"])] == [64.0, 128.0]
    saved = ckpt.load_checkpoint(rows[0]["checkpoint"])
    assert saved.meta["metric_waypoint_spacing"] == pytest.approx(tracks.metric_waypoint_spacing)
    assert saved.meta["stage"] == 1 and saved.meta["method"] == "orion"
    assert saved.meta["cell"] == rows[0]["variant"]  # no seed in this grid: the whole name
    assert saved.meta["versions"]["jax"] == jax.__version__
    # the variant's loss weights (traced, not in its config) are in its meta: evaluation
    # tells its seeds from another weight vector's by them
    assert saved.meta["hyper"]["onc_weights"] == [1.0, 1.0, 1.0]
    assert ckpt.load_checkpoint(rows[1]["checkpoint"]).meta["hyper"]["onc_weights"] == [1, 0, 0]
    np.testing.assert_allclose(saved.meta["class_edges"], source.edges)
    # each variant's config says what it trained on: the --data tracks, stage 1's goal rule
    # (so orion geometry reads a sweep checkpoint as it reads an `orion pretrain` one)
    for written in (json.loads((out / rows[0]["variant"] / "config.json").read_text()),
                    saved.config):  # fmt: skip
        assert written["data"]["paths"] == [data] and written["data"]["goal_rule"] == "orion"
    enc = load_encoder(rows[0]["checkpoint"])
    assert (enc.stage, enc.weights, enc.cfg.data.paths) == (1, "params", (data,))
    from orion_jax.train.methods import get_method
    from orion_jax.train.state import hyper_for

    for row, lam in zip(rows, ([1.0, 1.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 1.0])):
        hyper = hyper_for(cfg0, get_method("orion"), onc_weights=tuple(lam))
        single = train(
            cfg0, source, run_dir=tmp_path / f"single-{lam}", hyper=hyper, progress=False
        )
        swept = ckpt.load_checkpoint(row["checkpoint"]).state["params"]
        # Compare the functions the encoders compute. The NC losses are invariant to a shift
        # of all features, so the last projection bias has an exactly-zero gradient whose
        # float noise Adam normalises to +-lr steps; centring the features removes that.
        feats_ref, _ = probe_features(single.state.params, cfg0, source, range(100, 102))
        feats_got, _ = probe_features(swept, cfg0, source, range(100, 102))
        _assert_close_norm(feats_got - feats_got.mean(0), feats_ref - feats_ref.mean(0))
        assert row["loss/total"] == pytest.approx(single.last_metrics["loss/total"], rel=1e-3)
    # A restart skips the finished variants: the source is asked for the digest of its data
    # (which they trained on), but for no batch, and no checkpoint is rewritten
    written = [Path(r["checkpoint"]).stat().st_mtime_ns for r in rows]

    class NoBatches:
        data_digest = source.data_digest

        def batch(self, step):
            raise AssertionError("a finished variant was trained again")

    def no_source(cfg):
        return NoBatches()

    again = run_sweep(sweep, no_source, out_dir=out, progress=False, data=data)
    assert [r["checkpoint"] for r in again] == [r["checkpoint"] for r in rows]
    assert [Path(r["checkpoint"]).stat().st_mtime_ns for r in rows] == written
    # ... but not under settings they did not train with: the variant and field are named
    with pytest.raises(ckpt.CheckpointError, match=r"finished in .* optim.weight_decay: was"):
        run_sweep(sweep, no_source, out, False, data=data, overrides={"optim.weight_decay": "0.5"})
    with pytest.raises(ckpt.CheckpointError, match=r"under other settings .* data.paths: was"):
        run_sweep(sweep, no_source, out_dir=out, progress=False)  # without --data
    assert [Path(r["checkpoint"]).stat().st_mtime_ns for r in rows] == written


def test_sweep_divergence_names_the_step_and_the_variant(tracks, tmp_path):
    """A group's metrics are checked every step (one step late, as a single run's are), so the
    step named is the one that diverged, not the next log step, and so is the variant."""
    sweep = tmp_path / "sweep.toml"
    text = _three_lambda_sweep(steps=4).replace("[0.0, 1.0, 1.0]]", "[inf, 1.0, 1.0]]")
    sweep.write_text(text.replace('"train.log_every" = 2', '"train.log_every" = 4'))
    cfg0 = stage_config(preset("tiny", {"train.batch_size": S1_BATCH}), 1)
    source = ArenaSource(cfg0, tracks)
    with pytest.raises(TrainingDiverged, match=r"not finite at step 1 in sweep variant '.*inf"):
        run_sweep(sweep, lambda cfg: source, out_dir=tmp_path / "out", progress=False)
    # an earlier sweep's checkpoint in a variant's folder (other steps) goes when its group
    # starts again: it would outrank the one the group writes when it finishes
    # an earlier sweep's checkpoint in a variant's folder stays while the group has not
    # finished (it goes once the variant's own is written: the interrupted-sweep test)
    stale = next((tmp_path / "out").glob("*/config.json")).parent / "ckpt_00000999.npz"
    stale.write_bytes(b"")
    with pytest.raises(TrainingDiverged):
        run_sweep(sweep, lambda cfg: source, out_dir=tmp_path / "out", progress=False)
    assert stale.exists()


@pytest.mark.parametrize("command", ["pretrain", "sweep", "demo"])
def test_the_cli_reports_a_diverged_run_without_a_traceback(command, monkeypatch, capsys, tmp_path):
    """Every command that trains: a run stopped by a non-finite loss prints the step, the term
    and the last good checkpoint as one line, and exits with 3; any other RuntimeError keeps
    its traceback."""
    from orion_jax import pipeline
    from orion_jax.cli import main
    from orion_jax.train import loop, sources
    from orion_jax.train import sweep as sweep_module

    def diverges(*args, **kwargs):
        raise TrainingDiverged("loss term 'cdnv' is not finite at step 2; no checkpoint was")

    monkeypatch.setattr(sources, "make_source", lambda cfg: object())
    for module, name in ((loop, "train"), (sweep_module, "run_sweep"), (pipeline, "run_pipeline")):
        monkeypatch.setattr(module, name, diverges)
    sweep_file = tmp_path / "s.toml"
    sweep_file.write_text('preset = "tiny"\n[grid]\nmethod = ["orion"]\n')
    args = {
        "pretrain": ["pretrain", "--preset", "tiny", "--steps", "3"],
        "sweep": ["sweep", str(sweep_file)],
        "demo": ["demo", "--preset", "tiny", "--out", str(tmp_path / "d")],
    }[command]
    assert main(["--compile-cache", "off", *args]) == 3
    err = capsys.readouterr().err
    assert err.startswith(f"orion {command}: training diverged: loss term 'cdnv' is not finite")
    assert "Traceback" not in err

    def breaks(*args, **kwargs):
        raise RuntimeError("a bug, not a stop")

    for module, name in ((loop, "train"), (sweep_module, "run_sweep"), (pipeline, "run_pipeline")):
        monkeypatch.setattr(module, name, breaks)
    with pytest.raises(RuntimeError, match="a bug, not a stop"):
        main(["--compile-cache", "off", *args])


def test_a_run_of_no_length_is_refused_before_any_data(capsys, tmp_path):
    from orion_jax.cli import main
    from orion_jax.pipeline import run_pipeline

    argv = ["--compile-cache", "off", "pretrain", "--preset", "tiny", "--set", "train.steps=0"]
    assert main(argv) == 2
    assert "train.steps is 0 and train.epochs 0: the run has no length" in capsys.readouterr().err
    with pytest.raises(ValueError, match="train.steps is 0 and train.epochs 0"):
        run_pipeline(preset("tiny", {"train.steps": 0}), tmp_path / "d", progress=False)
    assert not (tmp_path / "d").exists()  # before the tracks


def test_divergence_names_each_variants_own_term():
    """The variant named is the first that diverged, with its own first bad term; a finite
    loss with a non-finite gradient norm stops too (it would write NaN params)."""
    from orion_jax.train.divergence import check_finite

    nan, inf = float("nan"), float("inf")
    metrics = {"loss/cdnv": np.array([1.0, nan]), "loss/total": np.array([1.0, nan])}
    metrics["grad_norm"] = np.array([inf, nan])
    with pytest.raises(TrainingDiverged, match=r"^grad_norm is not finite at step 3 in .*'a'"):
        check_finite(2, metrics, ["a", "b"])
    metrics["grad_norm"] = np.array([1.0, nan])
    with pytest.raises(
        TrainingDiverged, match=r"loss term 'cdnv' is not finite at step 3 in .*'b'"
    ):
        check_finite(2, metrics, ["a", "b"])
    with pytest.raises(TrainingDiverged, match=r"^grad_norm .* step 1; no checkpoint was written"):
        check_finite(0, {"loss/total": np.float32(1.0), "grad_norm": np.float32(nan)})
    with pytest.raises(TrainingDiverged, match=r"step 1; the last good checkpoint is r/c.npz$"):
        check_finite(0, {"grad_norm": np.float32(nan)}, kept=lambda: "r/c.npz")
    check_finite(0, {"loss/total": np.float32(1.0), "grad_norm": np.float32(2.0)})


class _Killed(Exception):
    """What the interrupted sweep below dies of (as a killed process would, mid-group)."""


class _DiesAt:
    """A source that dies when asked for batch ``step`` (the rest is the wrapped source's)."""

    def __init__(self, source, step):
        self._source, self._step = source, step

    def __getattr__(self, name):
        return getattr(self._source, name)

    def batch(self, step):
        if step == self._step:
            raise _Killed(step)
        return self._source.batch(step)


def test_interrupted_sweep_group_resumes_to_the_same_parameters(
    tracks, tmp_path, capsys, monkeypatch
):
    """A group killed mid-way keeps its stacked state every train.ckpt_every steps; the
    restart continues from there (its logs cut back to the checkpoint) and ends with the
    parameters an uninterrupted sweep ends with. Changed settings are refused first."""
    text = _three_lambda_sweep(steps=8, ckpt_every=4)
    sweep = tmp_path / "sweep.toml"
    sweep.write_text(text)
    cfg0 = stage_config(preset("tiny", {"train.batch_size": S1_BATCH}), 1)
    source = ArenaSource(cfg0, tracks)
    straight = run_sweep(sweep, lambda cfg: source, out_dir=tmp_path / "a", progress=False)
    out = tmp_path / "b"
    with pytest.raises(_Killed):
        run_sweep(sweep, lambda cfg: _DiesAt(source, 6), out_dir=out, progress=False)
    (partial,) = out.glob("_partial_*")
    assert [p.name for p in partial.iterdir()] == ["ckpt_00000004.npz"]
    name = straight[0]["variant"]
    assert [r["step"] for r in _rows(out / name)] == [2, 4, 6]
    # the sweep file edited in between: the partial group is refused, naming what changed
    edited = text.replace('"train.log_every" = 2', '"optim.lr" = 3e-4\n"train.log_every" = 2')
    sweep.write_text(edited)
    with pytest.raises(ckpt.CheckpointError, match=r"optim.lr: was 0.001, now 0.0003"):
        run_sweep(sweep, lambda cfg: source, out_dir=out, progress=False)
    # the grid listed in another order: each variant's row is found by its name
    reordered = "[[0.0, 1.0, 1.0], [1.0, 1.0, 1.0], [1.0, 0.0, 0.0]]"
    sweep.write_text(text.replace("[[1.0, 1.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 1.0]]", reordered))
    capsys.readouterr()
    asked = []

    class Counted(_DiesAt):
        def batch(self, step):
            asked.append(step)
            return super().batch(step)

    stale = out / name / "ckpt_00000999.npz"  # an earlier sweep's, of other steps
    stale.write_bytes(b"")
    resumed = run_sweep(sweep, lambda cfg: Counted(source, -1), out_dir=out, progress=False)
    assert not stale.exists()  # gone once the variant's own checkpoint is written
    assert asked == [4, 5, 6, 7]  # only the steps after the checkpoint
    assert f"resuming from {partial / 'ckpt_00000004.npz'}" in capsys.readouterr().out
    assert not partial.exists()  # every variant has its final checkpoint now
    assert [r["step"] for r in _rows(out / name)] == [2, 4, 6, 8]
    assert [r["variant"] for r in resumed] == [straight[i]["variant"] for i in (2, 0, 1)]
    resumed = sorted(resumed, key=lambda r: [x["variant"] for x in straight].index(r["variant"]))
    for a, b in zip(straight, resumed):
        pa = ckpt.load_checkpoint(a["checkpoint"]).state["params"]
        pb = ckpt.load_checkpoint(b["checkpoint"]).state["params"]
        for x, y in zip(jax.tree.leaves(pa), jax.tree.leaves(pb)):
            np.testing.assert_array_equal(x, y)
        assert b["loss/total"] == a["loss/total"]
    # cut short while finishing (one variant has its result.json): the other two resume from
    # the whole group's partial checkpoint, not from step 0
    import orion_jax.train.sweep as sweep_module

    out = tmp_path / "c"
    real_write = sweep_module.write_json

    def dies_on_second_result(path, obj):
        if path.name == "result.json" and list(out.glob("*/result.json")):
            raise _Killed("finishing")
        real_write(path, obj)

    sweep.write_text(text)
    monkeypatch.setattr(sweep_module, "write_json", dies_on_second_result)
    with pytest.raises(_Killed):
        run_sweep(sweep, lambda cfg: source, out_dir=out, progress=False)
    monkeypatch.undo()
    # (the run finished its steps: its last partial checkpoint is step 4 of 8)
    asked.clear()
    again = run_sweep(sweep, lambda cfg: Counted(source, -1), out_dir=out, progress=False)
    assert asked == [4, 5, 6, 7] and not list(out.glob("_partial_*"))
    for a, b in zip(straight, again):  # two variants in the program, not three: float noise
        assert b["loss/total"] == pytest.approx(a["loss/total"], rel=1e-5)


def test_a_partial_group_of_other_variants_is_named_not_resumed(tmp_path):
    """A group cut short, then the sweep file edited to add or drop a variant: the new
    group (named by its variants) starts over, and the old folder is named with its variants."""
    from orion_jax.train.sweep import other_partials

    out = tmp_path / "out"
    old, mine = out / "_partial_aaa", out / "_partial_bbb"
    rows = [{"name": n} for n in ("v0", "v1", "v2")]
    ckpt.save_checkpoint(
        ckpt.checkpoint_path(old, 4), {"s": np.zeros(3)}, config={}, meta={"variants": rows}
    )
    ckpt.save_checkpoint(
        ckpt.checkpoint_path(out / "_partial_ccc", 2),
        {"s": np.zeros(1)},
        config={},
        meta={"variants": [{"name": "x"}]},
    )
    (out / "_partial_ddd").mkdir()  # empty: nothing to say
    (notes,) = other_partials(out, mine, ["v0", "v2"])
    assert (
        f"{old} holds an unfinished group of 3 variants at ckpt_00000004.npz (v0, v1, v2)" in notes
    )
    assert "2 of them in this group of 2" in notes and f"delete {old}" in notes
    assert other_partials(out, old, ["v0"]) == []  # its own folder is the one it resumes
    (old / "ckpt_00000004.npz").write_bytes(b"junk")
    (notes,) = other_partials(out, mine, ["v0"])
    assert "ckpt_00000004.npz does not read as a sweep group's checkpoint" in notes


def test_sweep_modes_agree_and_unknown_mode_is_named():
    from orion_jax.train.sweep import variant_step

    def step(state, batch, hyper):  # a stand-in with the train step's signature
        new = {"w": state["w"] - hyper * batch.sum() * state["w"]}
        return new, {"loss": (new["w"] ** 2).sum()}

    states = {"w": jnp.arange(6.0).reshape(3, 2)}
    hypers, batch = jnp.array([0.1, 0.2, 0.3]), jnp.ones(4)
    a = jax.jit(variant_step(step, "vmap"))(states, batch, hypers)
    b = jax.jit(variant_step(step, "map"))(states, batch, hypers)
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-6)
    with pytest.raises(ValueError, match="train.sweep_mode"):
        variant_step(step, "pmap")


_SHARD_SCRIPT = """
import os, sys, json
import jax, numpy as np
from orion_jax import jitcache
jitcache.enable()  # the test run's cache (ORION_JAX_COMPILE_CACHE, set by conftest.py)
from orion_jax.config import from_dict, override, preset
from orion_jax.train.loop import train
from orion_jax.train.sharding import ShardedSource, data_mesh
from orion_jax.train.sources import ArenaSource, stage_config
from orion_jax.arena import load_tracks
tracks = load_tracks(sys.argv[1])
cfg = stage_config(override(preset("tiny"), {"train.steps": 3, "train.log_every": 1,
                                             "train.batch_size": 64}), 1)
src = ArenaSource(cfg, tracks)
ndev = len(jax.devices())
mesh = data_mesh()
res = train(cfg, ShardedSource(src, mesh), run_dir=sys.argv[2], mesh=mesh, progress=False)
np.savez(sys.argv[3], *[np.asarray(x) for x in jax.tree.leaves(res.state.params)])
print("devices", ndev)
"""


def test_two_device_sharding_matches_one_device(tracks, tmp_path):
    from orion_jax.arena import save_tracks

    cfg = _cfg(1, tmp_path, **{"train.steps": 3, "train.log_every": 1})
    single = train(cfg, ArenaSource(cfg, tracks), run_dir=tmp_path / "run1", progress=False)
    tpath = save_tracks(tmp_path / "tracks.npz", tracks)
    script = tmp_path / "shard.py"
    script.write_text(_SHARD_SCRIPT)
    env = dict(
        os.environ, JAX_PLATFORMS="cpu", XLA_FLAGS="--xla_force_host_platform_device_count=2"
    )
    out = tmp_path / "params2.npz"
    proc = subprocess.run(
        [sys.executable, str(script), str(tpath), str(tmp_path / "run2"), str(out)],
        env=env,
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=900,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "devices 2" in proc.stdout
    sharded = np.load(out)
    treedef = jax.tree.structure(single.state.params)
    assert treedef.num_leaves == len(sharded.files)
    params2 = jax.tree.unflatten(treedef, [sharded[f"arr_{i}"] for i in range(len(sharded.files))])
    # Same function computed (see the sweep test for why features, centred, not raw leaves).
    source = ArenaSource(cfg, tracks)
    f1, _ = probe_features(single.state.params, cfg, source, range(100, 102))
    f2, _ = probe_features(params2, cfg, source, range(100, 102))
    _assert_close_norm(f2 - f2.mean(0), f1 - f1.mean(0))


@pytest.mark.slow
def test_sweep_with_stage2_chain_trains_from_each_encoder(tracks, tmp_path):
    sweep = tmp_path / "chain.toml"
    sweep.write_text(
        textwrap.dedent("""
        preset = "tiny"
        [set]
        "train.steps" = 2
        "train.batch_size" = 64
        "optim.lr" = 1e-2
        [grid]
        method = ["orion", "cdnv"]
        [stage2]
        method = "nomad"
        set = { "train.steps" = 2, "train.batch_size" = 16, "optim.lr" = 1e-3 }
    """)
    )
    sources = {}

    def source_for(cfg):
        key = (cfg.train.batch_size, cfg.data.goal_rule)
        if key not in sources:
            sources[key] = ArenaSource(cfg, tracks)
        return sources[key]

    rows = run_sweep(sweep, source_for, out_dir=tmp_path / "out", progress=False)
    assert [r["method"] for r in rows] == ["orion", "cdnv", "nomad", "nomad"]
    for enc_row, pol_row in zip(rows[:2], rows[2:]):
        encoder = ckpt.load_checkpoint(enc_row["checkpoint"]).state["params"]["goal_encoder"]
        policy = ckpt.load_checkpoint(pol_row["checkpoint"])
        assert policy.config["train"]["init_encoder"] == enc_row["checkpoint"]
        # each stage's config and meta say what it trained on (the goal rule of its stage)
        assert (policy.meta["stage"], policy.config["data"]["goal_rule"]) == (2, "nomad")
        assert policy.meta["cell"] == f"nomad (method={enc_row['method']})"
        first = ckpt.load_checkpoint(enc_row["checkpoint"])
        assert (first.meta["stage"], first.config["data"]["goal_rule"]) == (1, "orion")
        # Stage 1 moved the encoder ~10x farther from the shared initialisation (lr 1e-2) than
        # two stage-2 steps at lr 1e-3 can: the stage-2 encoder must sit next to stage 1's.
        s1 = _flat(encoder)
        s2 = _flat(policy.state["params"]["goal_encoder"])
        method = get_method(enc_row["method"])
        init = _flat(init_state(preset("tiny"), method, jax.random.PRNGKey(0)).params)
        assert np.linalg.norm(s2 - s1) < 0.5 * np.linalg.norm(s2 - init)


def _flat(tree):
    return np.concatenate([np.ravel(np.asarray(x)) for x in jax.tree.leaves(tree)])


def test_main_job_checks_its_routes_and_steps_before_training(tmp_path):
    """``orion demo`` with a mistyped route, zero steps, frames of another size than the
    arena renders or an evaluate setting scoring cannot use fails at once, not after its
    tracks and two training stages."""
    from orion_jax.pipeline import run_pipeline

    out = tmp_path / "demo"
    with pytest.raises(FileNotFoundError, match="no map named 'indoor-basci'"):
        run_pipeline(preset("tiny"), out, routes=("indoor-basci",), progress=False)
    with pytest.raises(ValueError, match="stage1_steps must be >= 1"):
        run_pipeline(preset("tiny"), out, stage1_steps=0, progress=False)
    with pytest.raises(ValueError, match="arena.image_size 16 != data.image_size 24"):
        run_pipeline(preset("tiny", {"data.image_size": 24}), out, progress=False)
    with pytest.raises(ValueError, match="evaluate.jerk_heading must be one of"):
        tiny = preset("tiny")  # built in Python: --set refuses the value when it is set
        bad = replace(tiny, evaluate=replace(tiny.evaluate, jerk_heading="yaw"))
        run_pipeline(bad, out, progress=False)
    assert not out.exists()


@pytest.mark.slow
def test_main_job_at_tiny_size_reports_every_stage_and_resumes_to_the_same_summary(
    tmp_path, capsys
):
    """``orion demo``'s pipeline end to end at the tiny preset (2 + 1 steps): its five
    reports, a progress line per evaluated method on stderr whose success and progress are
    the table's means, summary.json as returned; resumed, no stage trains again and the
    evaluation is read back to the same table."""
    import re

    from orion_jax.pipeline import run_pipeline

    out, said = tmp_path / "demo", []
    kw = dict(stage1_steps=2, stage2_steps=1, routes=("indoor-basic",))
    first = run_pipeline(preset("tiny"), out, progress=True, log=said.append, **kw)
    assert [line[:5] for line in said] == [f"[{i}/5]" for i in range(1, 6)]
    assert "stage 1 ORION, 2 steps (class-balanced)" in said[1]
    assert "| indoor-basic | orion+nomad |" in said[3] and "| expert |" in said[3]
    err = capsys.readouterr().err.replace("\r", "\n")
    told = re.findall(
        r"^  \[(\d)/3\] indoor-basic: (\S+), 2 episodes x 1 seed\(s\), [\d.]+ s, "
        r"success ([\d.]+), progress ([\d.]+)$",
        err,
        re.M,
    )
    table = first["evaluation"]["routes"]["indoor-basic"]
    assert [t[:2] for t in told] == [("1", "orion+nomad"), ("2", "expert"), ("3", "random")]
    for _, label, rate, prog in told:
        assert float(rate) == pytest.approx(table[label]["success"]["mean"], abs=0.005)
        assert float(prog) == pytest.approx(table[label]["progress"]["mean"], abs=0.005)
    saved = json.loads((out / "summary.json").read_text())
    assert saved["stage1_probe"] == pytest.approx(first["stage1_probe"])
    assert saved["stage2_checkpoint"] == first["stage2_checkpoint"]
    again = run_pipeline(preset("tiny"), out, progress=False, resume=True, log=[].append, **kw)
    printed = capsys.readouterr()
    assert printed.out.count("resuming from") == 2
    assert again["evaluation"]["meta"]["resumed_routes"] == ["indoor-basic"]  # read back
    assert again["stage2_checkpoint"] == first["stage2_checkpoint"]
    assert again["evaluation"]["routes"] == first["evaluation"]["routes"]


def test_frames_of_another_size_than_the_arena_renders_are_refused_before_any_work(
    tmp_path, capsys, monkeypatch
):
    """``data.image_size`` apart from ``arena.image_size`` (the arena renders the training
    frames) is refused by ``orion pretrain`` before it collects tracks or writes a file."""
    from orion_jax.cli import main

    argv = ["pretrain", "--preset", "tiny", "--set", "data.image_size=24", "--steps", "1"]
    monkeypatch.chdir(tmp_path)  # the tracks cache and run folder are relative: none may appear
    assert main([*argv, "--out", "s1", "--no-progress"]) == 2
    assert "arena.image_size 16 != data.image_size 24" in capsys.readouterr().err
    assert sorted(p.name for p in tmp_path.iterdir()) == []


def test_class_coverage_warning_names_a_run_that_saw_one_direction_class():
    from orion_jax.train.loop import class_coverage_warning

    cfg = preset("tiny")  # K = 5 bins + OOV
    one = np.array([0, 32, 0, 0, 0, 3])
    said = class_coverage_warning(one, cfg, get_method("orion"))
    assert "held 1 of the 5 direction classes" in said and "[0, 32, 0, 0, 0, 3]" in said
    assert class_coverage_warning(np.array([0, 3, 29, 0, 0, 0]), cfg, get_method("orion")) is None
    assert class_coverage_warning(one, cfg, get_method("nomad")) is None  # no NC terms
    assert class_coverage_warning(one, cfg, get_method("nc-joint")) is not None
    assert class_coverage_warning(one, cfg, get_method("ce")) is None  # cross-entropy only
