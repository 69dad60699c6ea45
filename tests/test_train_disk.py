"""Training and the geometry probe on GNM folders on disk (``data.source=disk``), the data
users bring: the arena's tiny tracks exported in the NoMaD/GNM layout and read back."""

from __future__ import annotations

import json
import math
import re
from pathlib import Path

import numpy as np
import pytest

from orion_jax.config import override, preset


@pytest.fixture(scope="module")
def gnm_folder(tiny_tracks, tmp_path_factory):
    """The tiny tracks (3 episodes, one map) rendered into a GNM dataset folder."""
    from orion_jax.arena import ArenaEnv
    from orion_jax.arena.collect import write_gnm_dataset

    cfg = preset("tiny").arena
    envs = [
        ArenaEnv.from_name(name, cfg, seed)
        for name, seed in zip(tiny_tracks.map_names, tiny_tracks.map_seeds)
    ]
    return write_gnm_dataset(tmp_path_factory.mktemp("gnm") / "ds", tiny_tracks, envs)


def _disk(folder, tmp_path, **extra):
    changes = {
        "data.source": "disk",
        "data.paths": str(folder),
        "data.cache_dir": str(tmp_path / "index"),
        "data.split_ratio": 0.67,  # 2 of the 3 trajectories train, 1 is the test split
    }
    return override(preset("tiny"), changes | extra)


def test_test_split_holds_other_trajectories_labelled_with_the_train_edges(gnm_folder, tmp_path):
    from orion_jax.train.sources import DiskBatchSource, make_source

    cfg = _disk(gnm_folder, tmp_path, **{"objective.bin_scheme": "kmeans"})
    train, test = make_source(cfg), make_source(cfg, "test")
    assert isinstance(test, DiskBatchSource) and test.split == "test"
    assert len(train.inner.index.traj_dirs) == 2 and len(test.inner.index.traj_dirs) == 1
    assert not set(train.inner.index.traj_dirs) & set(test.inner.index.traj_dirs)
    # k-means bins fitted on the train split label both (the test split's own would differ)
    from orion_jax.data import disk_source
    from orion_jax.objectives.classes import equal_angle_edges

    np.testing.assert_array_equal(test.inner.edges, train.inner.edges)
    assert not np.allclose(
        train.inner.edges, equal_angle_edges(cfg.objective.num_bins, cfg.objective.fov_deg)
    )
    assert not np.allclose(disk_source(cfg, "test").edges, train.inner.edges)
    batch = test.batch(0)
    assert batch.obs.shape[0] == cfg.train.batch_size
    # the data's digest (a checkpoint's meta) is of the trajectories read, not of the source
    assert make_source(cfg).data_digest == train.data_digest != test.data_digest
    # given edges (a checkpoint's) label either split
    mine = np.linspace(-1.2, 1.2, cfg.objective.num_bins + 1)
    np.testing.assert_array_equal(make_source(cfg, "test", mine).edges, mine)
    with pytest.raises(ValueError, match="split must be one of"):
        make_source(cfg, "val")
    with pytest.raises(ValueError, match=r"class edges of shape \(3,\) for objective.num_bins"):
        make_source(cfg, "train", mine[:3])


def test_a_resume_over_frames_written_again_says_so(gnm_folder, tmp_path, capsys):
    """A copy of the dataset elsewhere (other paths, other file times) has the digests of
    the original; one frame encoded again (other bytes, same poses) changes the frames'
    digest, not the trajectories': a --resume over it goes on and says so (a frame repaired
    after it stopped a run is the user's choice), one over the unchanged frames says nothing."""
    import shutil

    import cv2

    from orion_jax.train import train
    from orion_jax.train.sources import make_source

    copy = tmp_path / "copy" / gnm_folder.name
    shutil.copytree(gnm_folder, copy, copy_function=shutil.copy)  # new mtimes
    original = make_source(_disk(gnm_folder, tmp_path))
    cfg = _disk(copy, tmp_path, **{"train.steps": 3, "train.ckpt_every": 1, "train.batch_size": 16})
    copied = make_source(cfg)
    assert copied.data_digest == original.data_digest
    assert copied.frames_digest == original.frames_digest
    run = tmp_path / "run"
    train(cfg, copied, run_dir=run, progress=False, stop_after=1)
    train(cfg, make_source(cfg), run_dir=run, progress=False, stop_after=1, resume=True)
    assert "frames of data.paths differ" not in capsys.readouterr().out
    frame = Path(copied.inner.index.traj_dirs[0]) / "3.jpg"  # a train trajectory's
    before = frame.stat().st_size
    cv2.imwrite(str(frame), cv2.imread(str(frame)), [cv2.IMWRITE_JPEG_QUALITY, 30])
    assert frame.stat().st_size != before  # the re-encode is other bytes
    again = make_source(cfg)
    assert again.data_digest == original.data_digest  # the same trajectories
    assert again.frames_digest != original.frames_digest
    train(cfg, again, run_dir=run, progress=False, resume=True)
    out = capsys.readouterr().out
    assert f"note: the frames of data.paths differ from the ones {run / 'ckpt_00000002.npz'}" in out
    assert (run / "ckpt_00000003.npz").exists()


def test_pretraining_on_gnm_folders_then_geometry_on_their_test_split(
    gnm_folder, tmp_path, capsys, monkeypatch
):
    from orion_jax.cli import main
    from orion_jax.train.checkpoint import load_checkpoint, save_checkpoint
    from orion_jax.train.sources import make_source

    run = tmp_path / "s1"
    sets = [
        "--set", "data.source=disk",
        "--set", "data.split_ratio=0.67",
        "--set", f"data.cache_dir={tmp_path / 'index'}",
        "--set", "train.batch_size=16",
    ]  # fmt: skip
    argv = ["pretrain", "--preset", "tiny", "--data", str(gnm_folder), *sets, "--steps", "2"]
    assert main([*argv, "--no-progress", "--out", str(run)]) == 0
    rows = [json.loads(r) for r in (run / "metrics.jsonl").read_text().splitlines()]
    assert rows[-1]["step"] == 2 and math.isfinite(rows[-1]["loss/total"])
    ckpt = run / "ckpt_00000002.npz"
    saved = load_checkpoint(ckpt)
    cfg = _disk(gnm_folder, tmp_path)
    np.testing.assert_allclose(saved.meta["class_edges"], make_source(cfg).edges)
    import mujoco

    assert saved.meta["versions"]["mujoco"] == mujoco.__version__  # the install it ran on
    assert saved.meta["hyper"]["lr_scale"] == 1.0 and len(saved.meta["hyper"]["onc_weights"]) == 3
    capsys.readouterr()

    # the checkpoint's data config is the disk one: geometry probes its test split by default
    out = tmp_path / "geo"
    assert main(["geometry", str(ckpt), "--probe-steps", "1", "--out", str(out)]) == 0
    assert f"probe batches: GNM folders {gnm_folder}, test split" in capsys.readouterr().out
    doc = json.loads((out / "geometry.json").read_text())
    assert doc["probe_data"] == f"GNM folders {gnm_folder}, test split"
    assert doc["versions"] == saved.meta["versions"]
    assert sum(doc["class_counts"]) == 16
    # the probe labels follow the checkpoint's class edges, not ones fitted to the probed data:
    # with the last bin over [-1.1, 1.5] rad, every sample but the sharpest turns is in it
    # (the equal bins above put next to none there)
    edges = [-1.5, -1.4, -1.3, -1.2, -1.1, 1.5]
    narrow = save_checkpoint(
        tmp_path / "narrow.npz",
        saved.state,
        config=saved.config,
        meta=saved.meta | {"class_edges": edges},
    )
    out = tmp_path / "geo-narrow"
    assert main(["geometry", str(narrow), "--probe-steps", "1", "--out", str(out)]) == 0
    counts = json.loads((out / "geometry.json").read_text())["class_counts"]
    assert counts[4] >= 14 and sum(counts) == 16, counts
    assert doc["class_counts"][4] <= 2, doc["class_counts"]
    # a checkpoint whose training folder has moved: named as its config's, before any work
    moved = saved.config | {"data": saved.config["data"] | {"paths": [str(tmp_path / "gone")]}}
    lost = save_checkpoint(tmp_path / "lost.npz", saved.state, config=moved, meta=saved.meta)
    capsys.readouterr()
    argv = ["geometry", str(lost), "--probe-steps", "1", "--out", str(tmp_path / "g3")]
    assert main(argv) == 2
    assert re.search(r"lost\.npz: its config's data\.paths .*gone", capsys.readouterr().err)
    # relative data paths are found where the run read them (meta data_dir), from anywhere
    assert saved.meta["data_dir"] == str(Path.cwd())
    relative = saved.config | {"data": saved.config["data"] | {"paths": [gnm_folder.name]}}
    meta = saved.meta | {"data_dir": str(gnm_folder.parent)}
    there = save_checkpoint(tmp_path / "rel.npz", saved.state, config=relative, meta=meta)
    monkeypatch.chdir(tmp_path)  # no "ds" here
    out = tmp_path / "geo-rel"
    assert main(["geometry", str(there), "--probe-steps", "1", "--out", str(out)]) == 0
    assert json.loads((out / "geometry.json").read_text())["class_counts"] == doc["class_counts"]


def test_held_out_arena_maps_are_other_seeds_with_their_own_cache(
    tiny_tracks, tmp_path, monkeypatch
):
    """The arena's test split: expert tracks on procedural maps from seed 10000 on, cached
    apart from the training maps' (the collection itself is stubbed with the tiny tracks)."""
    import orion_jax.arena as arena
    from orion_jax.train import sources

    collected = []

    def collect(envs, episodes, key, **kw):
        collected.append([e.map.name for e in envs])
        return tiny_tracks

    monkeypatch.setattr(arena, "collect_episodes", collect)
    cfg = preset("tiny")
    sources.held_out_tracks(cfg, tmp_path, maps=1, episodes=1)
    sources.default_tracks(cfg, tmp_path, maps=1, episodes=1)
    sources.held_out_tracks(cfg, tmp_path, maps=1, episodes=1)  # from its cache file
    assert collected == [["procedural-10000"], ["procedural-0"]]
    assert len(list(tmp_path.glob("tracks-*.npz"))) == 2
    assert sources.describe_source(cfg, "test") == (
        "expert tracks on the held-out procedural maps 10000-10003"
    )
    assert sources.describe_source(cfg) == "expert tracks on the procedural training maps 0-3"


@pytest.mark.slow  # two real expert collections on the CPU
def test_held_out_maps_are_collected_on_scenes_training_never_saw(tmp_path):
    """The arena's test split collected for real (the default tier stubs it): expert tracks
    on procedural map 10000, whose boxes are not map 0's, finite and moving, which render
    into batches like the training maps'."""
    from orion_jax.arena import ArenaEnv
    from orion_jax.train import sources

    cfg = preset("tiny")
    held = sources.held_out_tracks(cfg, tmp_path, maps=1, episodes=2)
    train = sources.default_tracks(cfg, tmp_path, maps=1, episodes=2)
    assert (list(held.map_names), list(held.map_seeds)) == (["procedural-10000"], [10000])
    assert (list(train.map_names), list(train.map_seeds)) == (["procedural-0"], [0])
    scenes = [ArenaEnv.from_name(f"procedural-{s}", cfg.arena, s).scene for s in (0, 10000)]
    a, b = (np.asarray(s.box_center) for s in scenes)
    assert a.shape != b.shape or not np.allclose(a, b)
    for poses, n in zip(held.poses, held.lengths):
        path = poses[:n, :2]
        assert np.isfinite(path).all() and np.linalg.norm(path[-1] - path[0]) > 1.0
    batch = sources.ArenaSource(cfg, held, sources.ArenaSource(cfg, train).edges).batch(0)
    assert batch.obs.shape[0] == cfg.train.batch_size and np.isfinite(batch.angle).all()


def test_locate_data_paths_finds_relative_paths_where_the_run_read_them(tmp_path, monkeypatch):
    from orion_jax.train.sources import locate_data_paths

    run = tmp_path / "project"
    (run / "data").mkdir(parents=True)
    (run / "data" / "split.txt").write_text("")
    here = tmp_path / "elsewhere"
    (here / "local").mkdir(parents=True)
    monkeypatch.chdir(here)
    absolute = str(tmp_path / "abs")
    changes = {"data.paths": f"data,local,{absolute}", "data.split_file": "data/split.txt"}
    cfg = override(preset("tiny"), changes)
    found = locate_data_paths(cfg, str(run))
    # found under the run's folder -> that absolute path; not there -> as given (read here);
    # absolute -> untouched
    assert found.data.paths == (str(run / "data"), "local", absolute)
    assert found.data.split_file == str(run / "data" / "split.txt")
    assert locate_data_paths(cfg, None) == cfg  # an old checkpoint: no data_dir
    bare = override(preset("tiny"), {"data.paths": "data"})
    assert locate_data_paths(bare, str(run)).data.split_file == ""  # none stays none


def test_a_gnm_folder_given_to_the_arena_source_says_which_source_reads_it(gnm_folder):
    from orion_jax.train.sources import make_source

    cfg = override(preset("tiny"), {"data.paths": str(gnm_folder)})  # data.source: arena
    with pytest.raises(ValueError, match=r"pose-track \.npz .*--set data\.source=disk"):
        make_source(cfg)
