"""Run length and learning-rate recipe per stage: epochs -> steps, stage-1 rate and warm-up, the
train commands' method defaults, and the CLI's data parallelism."""

import json
import os
import subprocess
import sys
from argparse import Namespace
from concurrent.futures import ThreadPoolExecutor
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from orion_jax.cli import main
from orion_jax.config import ConfigError, override, preset
from orion_jax.train.commands import stage_method
from orion_jax.train.loop import train
from orion_jax.train.methods import get_method
from orion_jax.train.sources import ArenaSource, resolve_epochs, stage_config
from orion_jax.train.state import hyper_for

REPO = Path(__file__).resolve().parents[1]


class _Source:
    """Only what the epoch arithmetic reads."""

    def __init__(self, n):
        self.samples_per_epoch = n


def test_epochs_become_steps_of_the_sources_data():
    cfg = preset("tiny", {"train.batch_size": 64, "train.epochs": 2.5, "optim.warmup_epochs": 1})
    run = resolve_epochs(cfg, _Source(1000))  # 1000 // 64 = 15 steps per epoch
    assert run.train.steps == 38 and run.optim.warmup_steps == 15
    assert resolve_epochs(run, _Source(1000)) == run  # resolving again changes nothing
    # without epoch fields the config is returned as is, even for a source without a size
    plain = preset("tiny")
    assert resolve_epochs(plain, object()) is plain
    with pytest.raises(ValueError, match="samples_per_epoch"):
        resolve_epochs(cfg, object())
    negative = replace(cfg, train=replace(cfg.train, epochs=-1.0))  # past the set-time check
    with pytest.raises(ValueError, match="config field 'train.epochs' must be >= 0, got -1"):
        resolve_epochs(negative, _Source(1000))
    no_length = override(cfg, {"train.steps": 0})  # turns the epochs off
    with pytest.raises(ValueError, match=r"train.steps is 0 and train.epochs 0: .* no length"):
        resolve_epochs(no_length, _Source(1000))
    # fewer samples than one batch still makes an epoch one step
    assert resolve_epochs(cfg, _Source(10)).train.steps == 2


def test_paper_preset_follows_the_papers_recipe_per_stage():
    cfg = resolve_epochs(preset("paper"), _Source(256 * 40))  # 40 steps per epoch
    assert cfg.train.steps == 30 * 40
    s1 = hyper_for(stage_config(cfg, 1), get_method("orion"))
    s2 = hyper_for(stage_config(cfg, 2), get_method("nomad"))
    # stage 1: lr 1e-5, cosine only; stage 2: lr 1e-4 after a 4-epoch warm-up
    np.testing.assert_allclose([float(s1.base_lr), float(s1.warmup_steps)], [1e-5, 0])
    np.testing.assert_allclose([float(s2.base_lr), float(s2.warmup_steps)], [1e-4, 160])
    assert float(s1.total_steps) == float(s2.total_steps) == 1200
    assert cfg.optim.clip_norm == 0.0  # NoMaD trains unclipped (clipping: False)
    # presets without a stage-1 rate use optim.lr in both stages, warm-up included
    demo = preset("demo")
    d1 = hyper_for(demo, get_method("orion"))
    np.testing.assert_allclose([float(d1.base_lr), float(d1.warmup_steps)], [demo.optim.lr, 20])


@pytest.fixture(scope="module")
def tracks(tiny_tracks):
    return tiny_tracks


def test_a_run_by_epochs_trains_the_resolved_steps_with_warm_up(tracks, tmp_path):
    cfg = stage_config(
        preset(
            "tiny",
            {
                "train.batch_size": 64,
                "train.log_every": 1,
                "train.ckpt_every": 100,
            },
        ),
        1,
    )
    source = ArenaSource(cfg, tracks)
    per_epoch = source.samples_per_epoch // 64
    assert per_epoch >= 3
    epochs = 3 / per_epoch + 1e-6  # three steps
    cfg = override(cfg, {"train.epochs": epochs, "optim.warmup_epochs": 2 / per_epoch + 1e-6})
    result = train(cfg, source, run_dir=tmp_path / "run", progress=False)
    assert int(result.state.step) == 3
    saved = json.loads((tmp_path / "run" / "config.json").read_text())
    assert saved["train"]["steps"] == 3 and saved["optim"]["warmup_steps"] == 2
    rows = [json.loads(ln) for ln in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    lrs = [r["lr"] for r in rows]
    # warm-up over two updates (0, lr/2), then the cosine from the full rate
    np.testing.assert_allclose(lrs, [0.0, cfg.optim.lr / 2, cfg.optim.lr], rtol=1e-6)


def _args(stage, method=None, overrides=()):
    return Namespace(stage=stage, method=method, overrides=list(overrides))


def test_each_train_command_trains_its_own_stage(capsys):
    assert stage_method(_args(1)) == "orion"
    assert stage_method(_args(2)) == "nomad"  # `orion train` alone trains NoMaD
    assert stage_method(_args(2, overrides=["train.method=vint"])) == "vint"
    assert stage_method(_args(1, "cdnv", ["train.method=ce"])) == "cdnv"  # --method wins
    with pytest.raises(ConfigError, match="stage-1 method.*orion pretrain"):
        stage_method(_args(2, overrides=["train.method=orion"]))
    with pytest.raises(ConfigError, match="stage-2 method.*orion train"):
        stage_method(_args(1, overrides=["train.method=nomad"]))
    # from the command line: a clear error before anything runs
    assert main(["train", "--preset", "tiny", "--set", "train.method=cdnv"]) == 2
    assert "stage-1 method" in capsys.readouterr().err
    assert main(["pretrain", "--preset", "tiny", "--steps", "2", "--epochs", "1"]) == 2
    assert "--steps or --epochs" in capsys.readouterr().err


def test_a_stage_one_checkpoint_that_is_not_one_stops_train_before_any_data(tmp_path, capsys):
    junk = tmp_path / "junk.npz"
    junk.write_bytes(b"not a zip file")
    cut = tmp_path / "cut.npz"
    cut.write_bytes(b"PK\x03\x04 and then nothing")  # an archive cut short
    for path, why in (
        (tmp_path / "missing.npz", "does not exist"),
        (junk, "is not an .npz archive (it starts b'not '): not a checkpoint"),
        (cut, "is truncated or corrupt"),
    ):
        argv = ["train", "--preset", "tiny", "--init-encoder", str(path), "--out", str(tmp_path)]
        assert main(argv) == 2
        out, err = capsys.readouterr()
        assert f"checkpoint {path} {why}" in err
        assert out == ""  # no plan line: it stopped before the data and the tracks
    assert not (tmp_path / "config.json").exists()
    # a resume that finds a checkpoint to continue from does not read the encoder again
    from orion_jax.train.commands import _check_init_encoder

    run = tmp_path / "run"
    run.mkdir()
    cfg = preset("tiny", {"train.out_dir": str(run), "train.init_encoder": "gone.npz"})
    with pytest.raises(FileNotFoundError, match="checkpoint gone.npz does not exist"):
        _check_init_encoder(cfg, Namespace(stage=2, resume=True))  # nothing to resume yet
    (run / "ckpt_00000002.npz").write_bytes(b"")
    _check_init_encoder(cfg, Namespace(stage=2, resume=True))
    with pytest.raises(FileNotFoundError):
        _check_init_encoder(cfg, Namespace(stage=2, resume=False))
    _check_init_encoder(cfg, Namespace(stage=1, resume=False))  # stage 1 has no encoder to load
    # a stage-2 checkpoint, and one of the run folder's own checkpoints, are refused at once
    import numpy as np

    from orion_jax.config import to_dict
    from orion_jax.train.checkpoint import CheckpointError, save_checkpoint

    stage2 = save_checkpoint(
        tmp_path / "s2.npz",
        {"params": {"w": np.zeros(2, np.float32)}},
        config=to_dict(cfg),
        meta={"method": "nomad", "stage": 2},
    )
    cfg = preset("tiny", {"train.out_dir": str(run), "train.init_encoder": str(stage2)})
    with pytest.raises(CheckpointError, match=r"s2\.npz is a stage-2 checkpoint \(method 'nomad'"):
        _check_init_encoder(cfg, Namespace(stage=2, resume=False))
    inside = preset(
        "tiny", {"train.out_dir": str(run), "train.init_encoder": str(run / "ckpt_00000002.npz")}
    )
    with pytest.raises(CheckpointError, match="is a checkpoint of this run's folder"):
        _check_init_encoder(inside, Namespace(stage=2, resume=True))


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _two_processes(commands: list[list[str]]) -> list[tuple[int, str, str]]:
    """(return code, stdout, stderr) of ``orion`` run as processes 0 and 1 of one
    ``jax.distributed`` run on CPU (one device each), ``commands[i]`` the arguments of
    process i."""
    port = _free_port()
    procs = []
    for rank, cmd_args in enumerate(commands):
        env = dict(
            os.environ,
            JAX_PLATFORMS="cpu",
            JAX_COORDINATOR_ADDRESS=f"127.0.0.1:{port}",
            JAX_NUM_PROCESSES=str(len(commands)),
            JAX_PROCESS_ID=str(rank),
        )
        env.pop("JAX_CPU_COLLECTIVES_IMPLEMENTATION", None)  # Gloo is the default we set
        env.pop("XLA_FLAGS", None)
        cmd = [sys.executable, "-m", "orion_jax.cli", *cmd_args]
        procs.append(
            subprocess.Popen(
                cmd, env=env, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
            )
        )
    try:  # read both at once: a process blocked on a full pipe would stall the other
        with ThreadPoolExecutor(len(procs)) as pool:
            outs = list(pool.map(lambda p: p.communicate(timeout=900), procs))
    finally:  # a timeout (or a failure) leaves no process behind
        for p in procs:
            if p.poll() is None:
                p.kill()
    return [(p.returncode, out, err) for p, (out, err) in zip(procs, outs, strict=True)]


@pytest.mark.slow  # ~90 s on the 2-core box; run with ./dev test -m slow
def test_pretrain_over_two_processes_matches_one_device(tracks, tmp_path):
    """Multi-host: two CPU processes, one device each, started through ``jax.distributed``
    (the JAX_COORDINATOR_ADDRESS / JAX_NUM_PROCESSES / JAX_PROCESS_ID variables) train as
    one data-parallel run; process 0 writes the run, whose parameters and losses are those
    of one device."""
    from orion_jax.arena import save_tracks

    tpath = save_tracks(tmp_path / "tracks.npz", tracks)
    args = ["pretrain", "--preset", "tiny", "--steps", "2", "--set", "train.batch_size=64"]
    args += ["--set", "train.log_every=1", "--no-progress", "--data", str(tpath)]
    outs = _two_processes([[*args, "--out", str(tmp_path / "multi")]] * 2)
    for rc, _, err in outs:
        assert rc == 0, err[-3000:]
    assert "data-parallel over 2 devices" in outs[0][1]
    assert "orion" not in outs[1][1]  # only process 0 reports and writes (Gloo may talk)
    assert main([*args, "--out", str(tmp_path / "one")]) == 0
    multi = np.load(tmp_path / "multi" / "ckpt_00000002.npz")
    one = np.load(tmp_path / "one" / "ckpt_00000002.npz")
    assert sorted(multi.files) == sorted(one.files)
    for k in one.files:
        if one[k].dtype.kind == "f":
            np.testing.assert_allclose(multi[k], one[k], rtol=1e-4, atol=1e-6, err_msg=k)
    rows = [
        [json.loads(r) for r in (tmp_path / run / "metrics.jsonl").read_text().splitlines()]
        for run in ("multi", "one")
    ]
    for a, b in zip(*rows, strict=True):
        assert a["loss/total"] == pytest.approx(b["loss/total"], rel=1e-4)


@pytest.mark.slow  # ~2 min on the 2-core box; run with ./dev test -m slow
def test_two_processes_resume_from_process_zeros_checkpoint(tracks, tmp_path):
    """Multi-host resume without a shared file system: process 1 writes to (and finds) no
    checkpoint, yet both continue from process 0's (here its step-2 checkpoint, the step-4
    one removed as if the run had been killed before it), ending where the uninterrupted
    run did; a resume process 0 refuses stops both, process 1 naming process 0's reason
    (rather than the two starting from different steps, or one waiting forever)."""
    from orion_jax.arena import save_tracks

    tpath = save_tracks(tmp_path / "tracks.npz", tracks)
    args = ["pretrain", "--preset", "tiny", "--set", "train.batch_size=64", "--no-progress"]
    args += ["--set", "train.log_every=1", "--set", "train.ckpt_every=2", "--steps", "4"]
    args += ["--data", str(tpath)]
    zero, one = tmp_path / "zero", tmp_path / "one"
    outs = [[*args, "--out", str(zero)], [*args, "--out", str(one)]]
    first = _two_processes(outs)
    assert [rc for rc, _, _ in first] == [0, 0], first[1][2][-3000:]
    assert not one.exists() or not list(one.iterdir())  # process 1 writes nothing
    whole = dict(np.load(zero / "ckpt_00000004.npz"))
    (zero / "ckpt_00000004.npz").unlink()
    again = _two_processes([[*o, "--resume"] for o in outs])
    assert [rc for rc, _, _ in again] == [0, 0], again[1][2][-3000:]
    assert f"resuming from {zero / 'ckpt_00000002.npz'}" in again[0][1]
    resumed = np.load(zero / "ckpt_00000004.npz")
    for k, v in whole.items():
        if v.dtype.kind == "f":
            np.testing.assert_allclose(resumed[k], v, rtol=1e-5, atol=1e-7, err_msg=k)
    rows = [json.loads(r)["step"] for r in (zero / "metrics.jsonl").read_text().splitlines()]
    assert rows == [1, 2, 3, 4]
    refused = _two_processes([[*o, "--resume", "--set", "train.seed=1"] for o in outs])
    assert all(rc != 0 for rc, _, _ in refused)
    assert "train.seed: was 0, now 1" in refused[0][2]
    assert "process 0 could not start the run" in refused[1][2]
    assert "train.seed: was 0, now 1" in refused[1][2]


@pytest.mark.slow  # ~80 s on the 2-core CI box; run with ./dev test -m slow
def test_pretrain_command_shards_over_two_devices(tracks, tmp_path):
    from orion_jax.arena import save_tracks

    tpath = save_tracks(tmp_path / "tracks.npz", tracks)
    env = dict(
        os.environ, JAX_PLATFORMS="cpu", XLA_FLAGS="--xla_force_host_platform_device_count=2"
    )
    run = tmp_path / "run"
    cmd = [sys.executable, "-m", "orion_jax.cli", "pretrain", "--preset", "tiny", "--steps", "2"]
    cmd += ["--set", "train.batch_size=64", "--set", "train.log_every=1", "--no-progress"]
    cmd += ["--data", str(tpath), "--out", str(run)]
    proc = subprocess.run(cmd, env=env, cwd=REPO, capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "orion (stage 1): 2 steps at batch 64, lr 0.001, warm-up 0 steps" in proc.stdout
    assert "data-parallel over 2 devices" in proc.stdout
    assert (run / "ckpt_00000002.npz").exists()
    rows = (run / "metrics.jsonl").read_text().splitlines()
    assert [json.loads(r)["step"] for r in rows] == [1, 2]
    # a sweep splits its groups' batches over the devices too
    spec = tmp_path / "sweep.toml"
    spec.write_text(
        'preset = "tiny"\n[set]\n"train.steps" = 2\n"train.batch_size" = 64\n'
        "[grid]\nseed = [0, 1]\n"
    )
    cmd = [sys.executable, "-m", "orion_jax.cli", "sweep", str(spec), "--no-progress"]
    cmd += ["--data", str(tpath), "--out", str(tmp_path / "sweep")]
    proc = subprocess.run(cmd, env=env, cwd=REPO, capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "sweep: data-parallel over 2 devices" in proc.stdout
    result = json.loads((tmp_path / "sweep" / "results.json").read_text())
    assert [r["seed"] for r in result] == [0, 1]
    assert all(np.isfinite(r["loss/total"]) for r in result)
