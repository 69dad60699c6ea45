"""Disk source (NoMaD/GNM layout): labels from hand-worked poses, bad input, determinism."""

from __future__ import annotations

import dataclasses
import json
import math
import pickle
import re
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from orion_jax.config import override, preset
from orion_jax.data import frames as frame_files
from orion_jax.data import gnm, loader, samplers, splits
from orion_jax.data.gnm import DatasetError

SPACING = 0.5  # metres per frame in the hand-built dataset
T = 14  # frames per trajectory; context 3 + 8 waypoints needs 12
DELTA = math.radians(10.0)  # left arc: heading change per frame
RADIUS = SPACING / DELTA


def _straight():
    i = np.arange(T)
    return np.stack([SPACING * i, 0 * i], 1), np.zeros(T)


def _left_arc():
    th = DELTA * np.arange(T)
    return np.stack([RADIUS * np.sin(th), RADIUS * (1 - np.cos(th))], 1), th


def _right_turn():
    # Frames 0..5 drive along +x to (2.5, 0); from frame 6 on it drives along -y, facing -y.
    i = np.arange(T)
    x = np.where(i <= 5, SPACING * i, 2.5)
    y = np.where(i <= 5, 0.0, -SPACING * (i - 5))
    return np.stack([x, y], 1), np.where(i <= 5, 0.0, -math.pi / 2)


def _write_traj(folder: Path, pos, yaw, tag: int):
    folder.mkdir(parents=True)
    with open(folder / "traj_data.pkl", "wb") as f:
        pickle.dump({"position": pos, "yaw": yaw}, f)
    for t in range(len(pos)):
        img = np.zeros((24, 32, 3), np.uint8)  # 4:3, so the centre crop keeps it whole
        img[..., 2] = (10 * t + 5) % 256  # red (BGR on disk) encodes the frame
        img[..., 1] = 60 * tag  # green encodes the trajectory
        cv2.imwrite(str(folder / f"{t}.jpg"), img, [cv2.IMWRITE_JPEG_QUALITY, 100])


def make_dataset(root: Path) -> Path:
    root.mkdir(parents=True)
    (root / "dataset.json").write_text(json.dumps({"metric_waypoint_spacing": SPACING}))
    for tag, (name, fn) in enumerate(
        [("a_straight", _straight), ("b_left", _left_arc), ("c_right", _right_turn)]
    ):
        _write_traj(root / name, *fn(), tag)
    return root


def _cfg(root, tmp_path, **kw):
    over = {
        "data.paths": str(root),
        "data.cache_dir": str(tmp_path / "cache"),
        "data.split_ratio": "1.0",
        "data.image_size": "16",
    }
    over.update({f"data.{k}": str(v) for k, v in kw.items()})
    return preset("tiny", over)


@pytest.fixture
def dataset(tmp_path):
    return make_dataset(tmp_path / "ds")


def _plan(traj, t, offset, goal_traj=None, goal_t=None):
    traj, t, offset = (np.asarray(a, np.int64) for a in (traj, t, offset))
    goal_traj = traj if goal_traj is None else np.asarray(goal_traj, np.int64)
    goal_t = t + offset if goal_t is None else np.asarray(goal_t, np.int64)
    return samplers.SamplePlan(traj, t, goal_traj, goal_t, offset, offset == 0)


def _norm(dx, dy):
    """Hand-normalised delta with NoMaD's stats min [-2.5, -4], max [5, 4]."""
    return [2 * (dx + 2.5) / 7.5 - 1, 2 * (dy + 4) / 8 - 1]


def test_index_rows_follow_context_and_prediction(dataset, tmp_path):
    idx = gnm.build_index(_cfg(dataset, tmp_path).data, "train")
    # t in [3, 14 - 8) = 3, 4, 5; largest goal offset min(20, 13 - t).
    assert idx.rows[idx.rows[:, 0] == 0].tolist() == [[0, 3, 10], [0, 4, 9], [0, 5, 8]]
    assert idx.num_samples == 9 and idx.min_offset == 0
    assert np.allclose(idx.scale, SPACING)


def test_labels_by_hand(dataset, tmp_path):
    cfg = _cfg(dataset, tmp_path, goal_rule="orion")
    src = loader.disk_source(cfg)
    # straight t=3 off 5; left arc t=3 off 3/4/10; right turn t=3 off 6 and off 3.
    plan = _plan([0, 1, 1, 1, 2, 2], [3, 3, 3, 3, 3, 3], [5, 3, 4, 10, 6, 3])
    lab = loader.plan_labels(src, plan)
    want = np.array([_norm(1, 0)] * 8)
    assert np.allclose(lab["actions"][0], want, atol=1e-5)
    # Right turn at (1.5, 0): waypoints (1,0) (2,0) (2,-1) ... (2,-6) in spacing units.
    turn = [_norm(1, 0), _norm(1, 0)] + [_norm(0, -1)] * 6
    assert np.allclose(lab["actions"][4], turn, atol=1e-5)
    # Left arc, seen from any frame: k steps ahead at (R sin kD, R (1 - cos kD)) / spacing.
    k = np.arange(1, 9)
    wp = np.stack([RADIUS * np.sin(k * DELTA), RADIUS * (1 - np.cos(k * DELTA))], 1) / SPACING
    d = np.diff(wp, axis=0, prepend=0 * wp[:1])
    assert np.allclose(lab["actions"][1], [_norm(*x) for x in d], atol=1e-5)
    # Angles: straight 0; arc k D / 2 (inscribed angle); right turn atan2(-2, 1), atan2(-0.5, 1).
    angles = [0, 15, 20, 50, math.degrees(math.atan2(-2, 1)), math.degrees(math.atan2(-0.5, 1))]
    assert np.allclose(np.rad2deg(lab["angle"]), angles, atol=1e-4)
    # K = 5 bins of 36 deg over [-90, 90): [-90,-54) 0, [-54,-18) 1, [-18,18) 2, [18,54) 3, 4.
    assert lab["label"].tolist() == [2, 2, 3, 3, 0, 1]
    assert lab["distance"].tolist() == [5, 3, 4, 10, 6, 3]
    assert lab["action_mask"].tolist() == [True, False, True, True, True, False]


def test_host_labels_run_no_device_program(dataset, tmp_path):
    """The disk loader labels in its threads with numpy (``arrays.array_module``): on a GPU
    machine a jnp call there would be a small device program per batch. The transfer guard
    refuses any host-to-device copy, also on the CPU backend."""
    import jax

    plan = _plan([0, 1, 2, 2], [3, 3, 3, 4], [5, 3, 6, 3])
    for scheme in ("ordinal", "repo"):
        cfg = override(
            _cfg(dataset, tmp_path, goal_rule="orion"), {"objective.class_scheme": scheme}
        )
        src = loader.disk_source(cfg)
        with jax.transfer_guard("disallow"):
            lab = loader.plan_labels(src, plan)
            batch = loader.assemble_batch(src, plan)  # decoding and labelling a whole batch
        assert type(batch.obs) is np.ndarray and np.array_equal(batch.label, lab["label"])
        assert all(type(v) is np.ndarray for v in lab.values()), scheme
        assert lab["actions"].dtype == np.float32 and lab["label"].dtype == np.int32


def test_negative_goal(dataset, tmp_path):
    src = loader.disk_source(_cfg(dataset, tmp_path))
    # A negative (offset 0, a frame of the straight line): distance 20, out of view, no actions.
    lab = loader.plan_labels(src, _plan([1, 1], [3, 3], [10, 0], goal_traj=[1, 0], goal_t=[13, 7]))
    assert lab["distance"].tolist() == [10, 20] and lab["label"].tolist() == [3, 5]
    assert lab["action_mask"].tolist() == [True, False]
    assert np.isclose(lab["angle"][1], -math.pi)
    # The negative keeps its own trajectory's actions (the straight-ahead arc).
    assert np.allclose(lab["actions"][0], lab["actions"][1])
    # and its batch names the trajectory of its observation frames, not of its goal
    batch = loader.assemble_batch(
        src, _plan([1, 1], [3, 3], [10, 0], goal_traj=[1, 0], goal_t=[13, 7])
    )
    assert batch.traj_id.tolist() == [1, 1] and batch.traj_id.dtype == np.int32
    assert batch.negative.tolist() == [False, True]


def test_plan_past_the_trajectory_end_raises(dataset, tmp_path):
    src = loader.disk_source(_cfg(dataset, tmp_path))
    with pytest.raises(ValueError, match="past the end"):
        loader.plan_labels(src, _plan([1], [3], [11]))
    # a goal past its trajectory's end names that trajectory, not the anchor's
    with pytest.raises(ValueError, match="past the end of .*a_straight"):
        loader.plan_labels(src, _plan([1], [3], [0], goal_traj=[0], goal_t=[T]))


def test_left_arc_beyond_view_is_out_of_view(tmp_path):
    root = tmp_path / "ds"
    root.mkdir()
    (root / "dataset.json").write_text(json.dumps({"metric_waypoint_spacing": SPACING}))
    th = DELTA * np.arange(30)
    pos = np.stack([RADIUS * np.sin(th), RADIUS * (1 - np.cos(th))], 1)
    _write_traj(root / "arc", pos, th, 0)
    src = loader.disk_source(_cfg(root, tmp_path, goal_rule="orion"))
    lab = loader.plan_labels(src, _plan([0, 0], [3, 3], [12, 19]))  # 60 deg; 95 deg: behind
    assert np.allclose(np.rad2deg(lab["angle"]), [60, 95], atol=1e-4)
    assert lab["label"].tolist() == [4, 5]


def test_batch_images_in_order(dataset, tmp_path):
    src = loader.disk_source(_cfg(dataset, tmp_path))
    batch = loader.assemble_batch(src, _plan([2], [4], [3]))
    assert batch.obs.shape == (1, 4, 16, 16, 3) and batch.obs.dtype == np.uint8
    red = batch.obs[0, :, :, :, 0].mean(axis=(1, 2))  # RGB after decoding
    assert np.allclose(red, [15, 25, 35, 45], atol=3)  # frames 1..4, oldest first
    assert (
        abs(batch.goal[0, ..., 0].mean() - 75) < 3 and abs(batch.goal[0, ..., 1].mean() - 120) < 3
    )
    assert batch.dataset_id.tolist() == [0] and not batch.goal_mask.any()


def test_a_frame_in_several_samples_decodes_once_per_batch(dataset, tmp_path, monkeypatch):
    """Samples one frame apart share most of their context frames (and a goal may be one of
    them): each distinct frame of a batch is decoded once, and the batch is the one decoded
    frame by frame."""
    src = loader.disk_source(_cfg(dataset, tmp_path))
    plan = _plan([1, 1, 1], [3, 4, 5], [3, 1, 0])
    alone = [loader.assemble_batch(src, _plan([1], [t], [o])) for t, o in [(3, 3), (4, 1), (5, 0)]]
    decoded = []
    real = loader.decode_jpeg
    monkeypatch.setattr(loader, "decode_jpeg", lambda path: (decoded.append(path), real(path))[1])
    batch = loader.assemble_batch(src, plan)
    # contexts 0..3, 1..4, 2..5 and goals 6, 5, 5: frames 0..6, once each
    assert sorted(Path(p).name for p in decoded) == [f"{i}.jpg" for i in range(7)]
    np.testing.assert_array_equal(batch.obs, np.concatenate([b.obs for b in alone]))
    np.testing.assert_array_equal(batch.goal, np.concatenate([b.goal for b in alone]))


def test_a_split_too_short_for_any_goal_says_why(dataset, tmp_path):
    """Under ORION's rule a goal at least min_goal_dist waypoints ahead: trajectories too
    short for one give no sample, named with the fields at the index, not at the first
    batch; a split with fewer samples than a batch is named when its source is built."""
    cfg = _cfg(dataset, tmp_path, goal_rule="orion", min_goal_dist=T - 2, max_goal_dist=T - 2)
    with pytest.raises(DatasetError, match=r"gives no sample: its 3 trajectories \(at most 14 fr"):
        gnm.build_index(cfg.data, "train")
    from orion_jax.config import override
    from orion_jax.train.sources import DiskBatchSource

    run = override(_cfg(dataset, tmp_path), {"train.batch_size": 1000})
    with pytest.raises(DatasetError, match=r"the train split of .* gives \d+ samples, fewer than"):
        DiskBatchSource(run)


def test_a_decode_error_does_not_wait_for_the_batches_in_flight(dataset, tmp_path, monkeypatch):
    """A batch that fails reaches the consumer at once: the loader does not wait for the
    other threads' batches (Ctrl-C neither); they finish on their own and their threads
    exit. A DiskBatchSource that met the error starts its loader again at the next step."""
    import threading

    before = set(threading.enumerate())  # threads other tests left are not this test's
    src = loader.disk_source(_cfg(dataset, tmp_path))
    started, release, done = (threading.Event() for _ in range(3))
    waited_out = []
    real = loader.assemble_batch

    def assemble(source, plan):
        if plan.t[0] == first_t:
            started.wait(timeout=10)  # fail once the other batch is decoding
            raise DatasetError("frame 0 is bad")
        started.set()
        waited_out.append(not release.wait(timeout=10))
        done.set()
        return real(source, plan)

    first_t = loader._epoch_slices(src, 4, 0, None, False)[0].t[0]
    monkeypatch.setattr(loader, "assemble_batch", assemble)
    batches = loader.iterate_epoch(src, 4, num_threads=2, prefetch=0)
    with pytest.raises(DatasetError, match="frame 0 is bad"):
        next(batches)
    release.set()  # before the fix, next() waited here for the second batch: 10 s, then on
    assert done.wait(timeout=30) and waited_out == [False]
    monkeypatch.setattr(loader, "assemble_batch", real)

    from orion_jax.config import override
    from orion_jax.train.sources import DiskBatchSource

    run = override(_cfg(dataset, tmp_path), {"train.batch_size": 4})
    failing = DiskBatchSource(run)
    calls = []

    def once(source, plan):
        calls.append(1)
        if len(calls) == 1:
            raise DatasetError("a bad frame")
        return real(source, plan)

    monkeypatch.setattr(loader, "assemble_batch", once)
    with pytest.raises(DatasetError, match="a bad frame"):
        failing.batch(0)
    again = failing.batch(1)  # before the fix: a bare StopIteration
    monkeypatch.setattr(loader, "assemble_batch", real)
    fresh = DiskBatchSource(run)
    np.testing.assert_array_equal(again.obs, fresh.batch(1).obs)
    # close() stops a loader's threads (they exit once their batch is done); the next batch
    # starts it again
    batches.close()
    fresh.close()
    failing.close()

    def decoders():
        return [t for t in set(threading.enumerate()) - before if t.name.startswith("orion-")]

    for _ in range(200):
        if not decoders():
            break
        threading.Event().wait(0.05)
    assert not decoders()
    np.testing.assert_array_equal(failing.batch(2).obs, fresh.batch(2).obs)
    failing.close()
    fresh.close()


def test_centre_crop():
    img = np.arange(24 * 40).reshape(24, 40)
    out = loader.centre_crop(img, 4 / 3)
    assert out.shape == (24, 32) and out[0, 0] == 4
    tall = loader.centre_crop(img.T, 4 / 3)  # 40 x 24 -> 18 rows from row 11
    assert tall.shape == (18, 24) and tall[0, 0] == img.T[11, 0]


def _break(dataset, kind):
    d = dataset / "b_left"
    if kind == "pkl":
        (d / "traj_data.pkl").unlink()
        return "b_left/traj_data.pkl", FileNotFoundError
    if kind == "missing":
        (d / "13.jpg").unlink()
        return "b_left/13.jpg: missing image; traj_data.pkl has 14 positions", DatasetError
    if kind == "extra":
        (d / f"{T}.jpg").write_bytes((d / "0.jpg").read_bytes())
        return f"b_left: {T + 1} images but traj_data.pkl has {T} positions", DatasetError
    if kind == "truncated":
        data = (d / "7.jpg").read_bytes()
        (d / "7.jpg").write_bytes(data[: len(data) // 2])
        return "b_left/7.jpg", DatasetError
    if kind == "garbage":
        (d / "2.jpg").write_bytes(b"not a jpeg at all")
        return "b_left/2.jpg", DatasetError
    if kind == "nan":
        pos, yaw = _left_arc()
        pos[4, 1] = np.nan
        with open(d / "traj_data.pkl", "wb") as f:
            pickle.dump({"position": pos, "yaw": yaw}, f)
        return "NaN/inf pose at frames [4]", DatasetError
    if kind == "padded":  # a common export layout: 000000.jpg, 000001.jpg, ...
        for t in range(T):
            (d / f"{t}.jpg").rename(d / f"{t:06d}.jpg")
        return "b_left/000000.jpg: frames are named 0.jpg, 1.jpg", DatasetError
    if kind == "yaw2d":  # T values, but not one per frame
        pos, yaw = _left_arc()
        with open(d / "traj_data.pkl", "wb") as f:
            pickle.dump({"position": pos, "yaw": yaw.reshape(T // 2, 2)}, f)
        return f"yaw must be [T] or [T, 1], not of shape ({T // 2}, 2)", DatasetError
    if kind in ("flat", "yaw"):
        pos, yaw = _left_arc()
        data = {"position": pos[:, 0], "yaw": yaw} if kind == "flat" else {"position": pos}
        data |= {"yaw": yaw[:-1]} if kind == "yaw" else {}
        with open(d / "traj_data.pkl", "wb") as f:
            pickle.dump(data, f)
        if kind == "flat":
            return f"position must be [T, 2] (x, y), not of shape ({T},)", DatasetError
        return f"position has {T} rows but yaw {T - 1} values", DatasetError
    assert kind == "short"
    for t in range(8, T):
        (d / f"{t}.jpg").unlink()
    with open(d / "traj_data.pkl", "wb") as f:
        pickle.dump({"position": _left_arc()[0][:8], "yaw": _left_arc()[1][:8]}, f)
    return "b_left: 8 frames, shorter than context + prediction (12", DatasetError


@pytest.mark.parametrize(
    "kind",
    [
        "pkl",
        "missing",
        "extra",
        "truncated",
        "garbage",
        "nan",
        "short",
        "padded",
        "flat",
        "yaw",
        "yaw2d",
    ],
)
def test_bad_input_names_the_file(dataset, tmp_path, kind, capsys):
    needle, err = _break(dataset, kind)
    with pytest.raises(err) as info:
        gnm.build_index(_cfg(dataset, tmp_path).data, "train")
    assert needle in str(info.value)
    idx = gnm.build_index(_cfg(dataset, tmp_path, skip_bad=True).data, "train")
    assert [Path(p).name for p, _ in idx.skipped] == ["b_left"]
    assert needle in idx.skipped[0][1] and "b_left" in capsys.readouterr().out
    assert sorted(Path(p).name for p in idx.traj_dirs) == ["a_straight", "c_right"]
    if kind == "nan":  # a report of the data says what was skipped, and why
        from orion_jax.data.stats import format_stats, index_stats

        report = format_stats(index_stats(idx, _cfg(dataset, tmp_path, skip_bad=True)))
        assert "skipped (data.skip_bad): 1 trajectory\n" in report and needle in report


def test_dataset_folders_empty_or_listed_twice_are_refused(dataset, tmp_path):
    """A dataset folder with no trajectory folders (a copy that failed) is refused among
    others, not dropped; one folder listed twice is refused, and so are two folders of one
    name holding trajectories of one name (a split file's DATASET/TRAJ would name both);
    two folders of one name with other trajectories are two datasets."""
    empty = tmp_path / "empty"
    empty.mkdir()
    (empty / "dataset.json").write_text("{}")
    with pytest.raises(DatasetError, match=re.escape(f"dataset folder {empty} holds no traj")):
        gnm.build_index(_cfg(f"{dataset},{empty}", tmp_path, skip_bad=True).data, "train")
    with pytest.raises(DatasetError, match=re.escape(f"data.paths: {dataset} is listed twice")):
        gnm.build_index(_cfg(f"{dataset},{dataset}", tmp_path).data, "train")
    again = dataset.parent / ".." / dataset.parent.name / dataset.name
    with pytest.raises(DatasetError, match=re.escape(f"{dataset} and {again} are one folder")):
        gnm.build_index(_cfg(f"{dataset},{again}", tmp_path).data, "train")
    twin = tmp_path / "other" / dataset.name
    shutil.copytree(dataset, twin)
    said = f"{dataset / 'a_straight'} and {twin / 'a_straight'} are both trajectory"
    with pytest.raises(DatasetError, match=re.escape(said)):
        gnm.build_index(_cfg(f"{dataset},{twin}", tmp_path).data, "train")
    for sub in twin.iterdir():
        if sub.is_dir():
            sub.rename(twin / f"{sub.name}_2")
    both = gnm.build_index(_cfg(f"{dataset},{twin}", tmp_path).data, "train")
    assert len(both.traj_dirs) == 6


def test_padding_after_the_end_marker_is_accepted(dataset, tmp_path):
    """NUL or newline padding after a frame's end marker (up to jpeg.TAIL bytes) is not a
    truncated JPEG: the index builds and the frame decodes as before."""
    path = dataset / "a_straight" / "3.jpg"
    before = loader.load_frame(path, 16, 4 / 3)
    path.write_bytes(path.read_bytes() + b"\x00" * 512 + b"\n")
    assert len(gnm.build_index(_cfg(dataset, tmp_path).data, "train").traj_dirs) == 3
    np.testing.assert_array_equal(loader.load_frame(path, 16, 4 / 3), before)


def test_a_stray_padded_file_beside_every_frame_is_left_alone(dataset, tmp_path):
    """Zero-padded names are refused only in place of frames: a whole trajectory with one
    stray 00.jpg beside its 0.jpg ... loads as before."""
    d = dataset / "b_left"
    (d / "00.jpg").write_bytes((d / "0.jpg").read_bytes())
    idx = gnm.build_index(_cfg(dataset, tmp_path).data, "train")
    assert "b_left" in {Path(p).name for p in idx.traj_dirs}
    (d / "7.jpg").unlink()  # a frame missing beside the stray file: the frame is named
    with pytest.raises(DatasetError, match=r"b_left/7\.jpg: missing image"):
        gnm.build_index(_cfg(dataset, tmp_path).data, "train")


def test_decode_check_finds_an_image_whose_markers_are_intact(dataset, tmp_path, capsys):
    """A JPEG with its start and end markers but a body opencv cannot decode passes the
    marker check; ``data.decode_check`` decodes every image while indexing and makes it a
    bad trajectory: an error naming the frame, or skipped with ``skip_bad``."""
    bad = dataset / "c_right" / "9.jpg"
    bad.write_bytes(b"\xff\xd8" + b"not an image body" * 8 + b"\xff\xd9")
    assert len(gnm.build_index(_cfg(dataset, tmp_path).data, "train").traj_dirs) == 3
    with pytest.raises(DatasetError, match=r"c_right/9\.jpg: JPEG markers intact but the"):
        gnm.build_index(_cfg(dataset, tmp_path, decode_check=True).data, "train")
    idx = gnm.build_index(_cfg(dataset, tmp_path, decode_check=True, skip_bad=True).data)
    assert [Path(p).name for p, _ in idx.skipped] == ["c_right"]
    assert "c_right/9.jpg" in capsys.readouterr().out
    with pytest.raises(DatasetError, match=r"c_right/9\.jpg"):  # what training would meet
        loader.load_frame(bad, 16, 4 / 3)


def test_decode_check_decodes_each_trajectory_once(dataset, tmp_path, monkeypatch):
    """Decoded trajectories are remembered (``gnm.decoded_record``): the index of another
    goal rule decodes nothing, an edited trajectory is decoded again, and a bad image found
    after an earlier clean pass is still an error."""
    decoded = []
    real = frame_files.decode_jpeg
    counted = lambda path: (decoded.append(path), real(path))[1]  # noqa: E731
    monkeypatch.setattr(frame_files, "decode_jpeg", counted)
    gnm.build_index(_cfg(dataset, tmp_path, decode_check=True).data, "train")
    frames = sum(len(list(d.glob("*.jpg"))) for d in dataset.iterdir() if d.is_dir())
    assert len(decoded) == frames
    trajectories = [d for d in dataset.iterdir() if d.is_dir()]
    assert len(list((tmp_path / "cache" / "decoded").iterdir())) == len(trajectories)
    decoded.clear()
    gnm.build_index(_cfg(dataset, tmp_path, decode_check=True, goal_rule="orion").data)
    assert decoded == []  # another index, the same files: nothing decoded again
    bad = dataset / "b_left" / "2.jpg"
    bad.write_bytes(b"\xff\xd8" + b"not an image body" * 8 + b"\xff\xd9")
    with pytest.raises(DatasetError, match=r"b_left/2\.jpg: JPEG markers intact"):
        gnm.build_index(_cfg(dataset, tmp_path, decode_check=True).data, "train")
    assert {p.parent.name for p in decoded} == {"b_left"}  # only the edited trajectory


def test_truncated_jpeg_at_decode_time(dataset):
    path = dataset / "a_straight" / "3.jpg"
    path.write_bytes(path.read_bytes()[:-40])
    with pytest.raises(DatasetError, match="a_straight/3.jpg"):
        loader.load_frame(path, 16, 4 / 3)


def test_ratio_split_is_stable_and_differs_between_datasets(tmp_path):
    """The seeded ratio split ranks each dataset's trajectories by a hash of its name: two
    datasets of one size get different test sets, and adding a trajectory moves at most one
    other between the splits."""

    def split(names_by_dataset, part, seed=0):
        paths = ",".join(str(tmp_path / d) for d in names_by_dataset)
        over = {"data.paths": paths, "data.split_ratio": "0.7", "data.split_seed": str(seed)}
        cfg = preset("tiny", over).data
        trajs = [
            (i, f"{d}/{n}", None, [])
            for i, (d, names) in enumerate(names_by_dataset.items())
            for n in names
        ]
        return {t[1] for t in splits.select_split(trajs, cfg, part)}

    names = [f"traj_{i:02d}" for i in range(20)]
    test = split({"a": names, "b": names}, "test")
    a_test = {n.split("/")[1] for n in test if n.startswith("a/")}
    b_test = {n.split("/")[1] for n in test if n.startswith("b/")}
    assert len(a_test) == len(b_test) == 6 and a_test != b_test
    assert split({"a": names}, "test", seed=1) != {f"a/{n}" for n in a_test}
    for extra in ("traj_20", "traj_21", "aaa"):
        grown = split({"a": names + [extra]}, "test")
        before = {f"a/{n}" for n in a_test}
        assert len(before ^ (grown - {f"a/{extra}"})) <= 1, (before, grown)
        train = split({"a": names + [extra]}, "train")
        assert not train & grown and len(train | grown) == 21


def test_goal_distances_that_give_no_real_goal_are_refused(dataset, tmp_path):
    with pytest.raises(DatasetError, match="data.max_goal_dist must be >= 1, got 0"):
        gnm.build_index(_cfg(dataset, tmp_path, max_goal_dist=0).data, "train")
    with pytest.raises(DatasetError, match=r"data.min_goal_dist must be in 1..data.max_goal"):
        gnm.build_index(_cfg(dataset, tmp_path, goal_rule="orion", min_goal_dist=0).data, "all")


def test_dataset_metadata_rate_and_bad_files(tmp_path):
    root = tmp_path / "ds"
    root.mkdir()
    assert gnm.dataset_rate(root) is None  # no metadata file
    (root / "dataset.json").write_text(json.dumps({"metric_waypoint_spacing": 0.2}))
    assert gnm.dataset_rate(root) is None  # a GNM dataset that does not say its rate
    (root / "dataset.json").write_text(
        json.dumps({"metric_waypoint_spacing": 0.2, "decision_hz": 4})
    )
    assert gnm.dataset_rate(root) == 4.0
    (root / "dataset.json").write_text(json.dumps({"decision_hz": "fast"}))
    with pytest.raises(DatasetError, match=r"dataset.json: decision_hz must be a positive number"):
        gnm.dataset_rate(root)
    data_cfg = _cfg(root, tmp_path).data
    for bad in ("true", "Infinity", "NaN", "-0.2"):  # JSON's true is no spacing of 1 m
        (root / "dataset.json").write_text(f'{{"metric_waypoint_spacing": {bad}}}')
        with pytest.raises(DatasetError, match="metric_waypoint_spacing must be a positive"):
            gnm.dataset_spacing(root, data_cfg, 0)
    given = dataclasses.replace(data_cfg, metric_spacing=(0.0,))
    with pytest.raises(DatasetError, match=r"data.metric_spacing\[0\] \(for .*ds\) must be a"):
        gnm.dataset_spacing(root, given, 0)
    (root / "dataset.json").write_text('{"decision_hz": true}')
    with pytest.raises(DatasetError, match="decision_hz must be a positive number, not True"):
        gnm.dataset_rate(root)
    (root / "dataset.json").write_text('{"metric_waypoint_spacing": 0.2')  # cut short
    with pytest.raises(DatasetError, match=r"ds/dataset.json: does not parse as JSON"):
        gnm.dataset_spacing(root, _cfg(root, tmp_path).data, 0)
    (root / "dataset.json").write_text("[0.2]")
    with pytest.raises(DatasetError, match=r"dataset.json: holds list, not a mapping"):
        gnm.dataset_rate(root)


def test_a_dataset_is_named_by_its_folder_however_its_path_is_spelled(
    dataset, tmp_path, monkeypatch
):
    """'.' and a link name the dataset as its folder does: split files and the ratio split
    read the same names."""
    names = lambda path: sorted(t[1] for t in gnm._scan(_cfg(path, tmp_path).data))  # noqa: E731
    want = names(dataset)
    assert want[0].startswith("ds/")
    monkeypatch.chdir(dataset)
    assert names(".") == want
    (tmp_path / "link").symlink_to(dataset)
    assert names(tmp_path / "link") == want


def test_empty_split_and_split_file(dataset, tmp_path):
    with pytest.raises(DatasetError, match=r"split 'test'.*is empty: data.split_ratio = 1.0 of 3"):
        gnm.build_index(_cfg(dataset, tmp_path).data, "test")
    split = tmp_path / "train.txt"
    split.write_text("a_straight\nds/c_right\n")
    cfg = _cfg(dataset, tmp_path, split_file=split)
    test = gnm.build_index(cfg.data, "test")
    assert [Path(p).name for p in test.traj_dirs] == ["b_left"]
    split.write_text("nope\n")
    with pytest.raises(DatasetError, match="train.txt: unknown trajectories"):
        gnm.build_index(_cfg(dataset, tmp_path, split_file=split).data, "train")


def test_index_cache_rebuilds_on_any_change(dataset, tmp_path, monkeypatch, capsys):
    cache = tmp_path / "cache"
    a = gnm.build_index(_cfg(dataset, tmp_path).data, "train")
    saves = []
    real_save = gnm._save_cached
    monkeypatch.setattr(gnm, "_save_cached", lambda *args: saves.append(args) or real_save(*args))
    again = gnm.build_index(_cfg(dataset, tmp_path).data, "train")
    assert saves == [] and len(list(cache.glob("*.npz"))) == 1  # second call read the cache
    np.testing.assert_array_equal(again.poses, a.poses)
    # a cached index cut short (or not one at all) is named and built again in its place
    (entry,) = cache.glob("*.npz")
    for broken in (entry.read_bytes()[:100], b"not an index"):
        entry.write_bytes(broken)
        capsys.readouterr()
        rebuilt = gnm.build_index(_cfg(dataset, tmp_path).data, "train")
        said = capsys.readouterr().out
        assert f"{entry}: the cached sample index does not read" in said, said
        np.testing.assert_array_equal(rebuilt.poses, a.poses)
        assert gnm._load_cached(entry) is not None  # the rebuilt one took its place
    saves.clear()
    b = gnm.build_index(_cfg(dataset, tmp_path, len_traj_pred=5).data, "train")
    assert b.num_samples == a.num_samples + 9  # 3 more t per trajectory
    pos, yaw = _straight()
    with open(dataset / "a_straight" / "traj_data.pkl", "wb") as f:
        pickle.dump({"position": pos * 2, "yaw": yaw}, f)
    c = gnm.build_index(_cfg(dataset, tmp_path).data, "train")
    assert len(list(cache.glob("*.npz"))) == 3 and np.allclose(c.poses[:T, 0], 2 * pos[:, 0])


def test_cached_index_serves_another_working_directory(dataset, tmp_path, monkeypatch):
    """One dataset named by two relative paths (from two working directories) shares one cached
    index, whose frame paths must hold from either."""
    monkeypatch.chdir(tmp_path)
    first = next(loader.iterate_epoch(loader.disk_source(_cfg("ds", tmp_path)), 4, num_threads=0))
    (tmp_path / "notebooks").mkdir()
    monkeypatch.chdir(tmp_path / "notebooks")
    src = loader.disk_source(_cfg("../ds", tmp_path))
    assert len(list((tmp_path / "cache").glob("*.npz"))) == 1  # the same cache entry
    again = next(loader.iterate_epoch(src, 4, num_threads=0))
    assert np.array_equal(again.obs, first.obs) and np.array_equal(again.goal, first.goal)


def test_same_batches_for_any_thread_count(dataset, tmp_path):
    src = loader.disk_source(_cfg(dataset, tmp_path))
    one = list(loader.iterate_epoch(src, 4, epoch=1, num_threads=1))
    four = list(loader.iterate_epoch(src, 4, epoch=1, num_threads=4, prefetch=1))
    assert len(one) == len(four) == 2
    for x, y in zip(one, four):
        for name in ("obs", "goal", "actions", "distance", "label", "dataset_id"):
            assert np.array_equal(getattr(x, name), getattr(y, name))
    other = next(loader.iterate_epoch(src, 4, epoch=2, num_threads=0))
    assert not np.array_equal(other.distance, one[0].distance)


def test_iterate_batches_from_a_step_equals_skipping(dataset, tmp_path):
    """What ``--resume`` relies on: batch k of a restarted stream is batch k of the first.
    The epoch length it skips by is counted, not planned: either plan's whole batches."""
    for balanced in ("false", "true"):
        cfg = _cfg(dataset, tmp_path, balanced=balanced)
        counted = loader.disk_source(cfg)
        for size in (3, 4, 5):
            slices = loader._epoch_slices(counted, size, 0, None, drop_last=True)
            assert len(slices) == counted.index.num_samples // size, (balanced, size)
    src = loader.disk_source(_cfg(dataset, tmp_path))
    stream = loader.iterate_batches(src, 4, num_threads=0, drop_last=True)
    first = [next(stream) for _ in range(5)]  # crosses an epoch boundary (2 batches / epoch)
    restarted = loader.iterate_batches(src, 4, start_step=3, num_threads=0, drop_last=True)
    for want in first[3:]:
        got = next(restarted)
        for name in ("obs", "goal", "actions", "distance", "label"):
            assert np.array_equal(getattr(got, name), getattr(want, name))
    with pytest.raises(ValueError, match="drop_last"):
        next(loader.iterate_batches(src, 4, start_step=1))


def test_balanced_batches_hold_every_class(dataset, tmp_path):
    cfg = _cfg(dataset, tmp_path, goal_rule="orion", balanced=True)
    src = loader.disk_source(cfg)
    rows, offsets = gnm.goal_pairs(src.index)
    present = set(
        samplers.pair_classes(src.index, rows, offsets, cfg.data, cfg.objective, src.edges).tolist()
    )
    # Arc goals reach 50 deg (class 3), the right turn -83 deg (class 0); nothing beyond 54.
    assert present == {0, 1, 2, 3}
    plan = loader.epoch_plan(src, 5, epoch=0)
    lab = loader.plan_labels(src, plan)["label"].reshape(-1, 5)
    assert lab.shape[0] == src.index.num_samples // 5
    for row in lab:
        assert set(row.tolist()) == present
    assert (plan.offset >= 3).all() and not plan.negative.any()
    # NoMaD's rule: negatives are no class of the balance; each batch holds the uniform rule's
    # share of them, rounded to a whole count, and the other slots hold every class evenly
    cfg = _cfg(dataset, tmp_path, goal_rule="nomad", balanced=True)
    src = loader.disk_source(cfg)
    rows, offsets = gnm.goal_pairs(src.index)
    classes = samplers.pair_classes(src.index, rows, offsets, cfg.data, cfg.objective, src.edges)
    present = set(classes[offsets != 0].tolist())  # the classes of NoMaD's real goals
    rate = samplers.negative_rate(src.index.rows[:, 2], 0)
    assert rate == pytest.approx(np.mean(1 / (src.index.rows[:, 2] + 1)))
    batch, seen = 9, 0  # one batch per epoch; ~0.1 of a batch is negatives
    for epoch in range(8):
        plan = loader.epoch_plan(src, batch, epoch=epoch)
        row, neg = loader.plan_labels(src, plan)["label"], plan.negative
        assert neg.sum() in (math.floor(rate * batch), math.ceil(rate * batch))
        assert (plan.offset[neg] == 0).all() and (plan.goal_traj != plan.traj)[neg].all()
        _, counts = np.unique(row[~neg], return_counts=True)
        assert len(counts) == len(present) and counts.max() - counts.min() <= 1, counts
        seen += int(neg.sum())
    assert seen > 0


def test_batch_spec_matches_a_loaded_batch(dataset, tmp_path):
    from orion_jax.data import batch_spec, check_batch

    cfg = _cfg(dataset, tmp_path)
    src = loader.disk_source(cfg)
    batch = next(loader.iterate_epoch(src, 4, num_threads=0))
    check_batch(batch, batch_spec(cfg.data, 4))
    assert batch_spec(cfg).obs.shape == (cfg.train.batch_size, 4, 16, 16, 3)
    with pytest.raises(ValueError, match="field 'obs'"):
        check_batch(batch, batch_spec(cfg.data, 5))


def test_stats_command(dataset, tmp_path, capsys):
    from orion_jax.cli import main

    png = tmp_path / "h.png"
    rc = main(
        [
            "data",
            "stats",
            str(dataset),
            "--num-bins",
            "3",
            "--out",
            str(png),
            "--set",
            f"data.cache_dir={tmp_path / 'cache'}",
            "--set",
            "data.split_ratio=1.0",
            "--stage",
            "1",
        ]
    )
    out = capsys.readouterr().out
    assert rc == 0 and png.stat().st_size > 1000
    # 9 samples; offsets 3..max(10, 9, 8) each -> 8 + 7 + 6 = 21 pairs per trajectory.
    assert "goal pairs: 63 (goal rule orion: stage 1's pairs" in out
    assert "class 3:" in out and "class 4:" not in out


def test_stats_count_negatives_apart_from_the_classes(dataset, tmp_path):
    """Under the NoMaD rule each sample row's offset-0 pair is a negative: counted on its own
    line, not in the out-of-view class (training keeps negatives out of the NC statistics)."""
    from orion_jax.data import gnm
    from orion_jax.data.stats import format_stats, index_stats

    cfg = _cfg(dataset, tmp_path, goal_rule="nomad")
    index = gnm.build_index(cfg.data, "train")
    stats = index_stats(index, cfg)
    assert stats.negatives == index.rows.shape[0] > 0  # one offset-0 pair per sample row
    assert int(stats.class_counts.sum()) + stats.negatives == stats.pairs
    assert f"negatives: {stats.negatives} (goals of other trajectories" in format_stats(stats)
    orion = _cfg(dataset, tmp_path, goal_rule="orion")
    stage1 = index_stats(gnm.build_index(orion.data, "train"), orion)
    assert stage1.negatives == 0 and "negatives:" not in format_stats(stage1)
