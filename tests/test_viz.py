"""Overlays, videos and rerun recordings are written, readable and geometrically right."""

import types

import cv2
import numpy as np
import pytest

from orion_jax.viz import figures, overlays


def test_projection_matches_the_arena_camera_rays():
    import jax.numpy as jnp

    from orion_jax.arena import camera
    from orion_jax.arena.config import ArenaConfig

    cfg = ArenaConfig(image_size=32)
    origin, dirs = camera.camera_rays(cfg, jnp.array([0.0, 0.0, 0.0]))
    origin, dirs = np.asarray(origin, np.float64), np.asarray(dirs, np.float64)
    for row, col in [(20, 5), (28, 16), (17, 30)]:
        d = dirs[row, col]
        hit = origin + d * (-origin[2] / d[2])  # where this pixel's ray meets the floor
        uv, vis = overlays.project_ground(hit[None, :2], 32, cfg.hfov_deg, cfg.camera_height)
        assert vis[0]
        assert np.allclose(uv[0], [col + 0.5, row + 0.5], atol=1e-3)


def test_project_ground_hand_worked():
    # 90 deg fov, 100 px: focal 50. A point 2 m ahead, 1 m left, camera 1 m up.
    uv, vis = overlays.project_ground(np.array([[2.0, 1.0], [-1.0, 0.0]]), 100, 90.0, 1.0)
    assert np.allclose(uv[0], [50 - 25, 50 + 25]) and vis.tolist() == [True, False]


def _fake_trace(steps=6, samples=8):
    rng = np.random.default_rng(0)
    poses = np.stack([np.linspace(0.5, 3, steps), np.zeros(steps), np.zeros(steps)], 1)
    return types.SimpleNamespace(
        frames=rng.integers(0, 255, (1, steps, 16, 16, 3), dtype=np.uint8),
        poses=poses[None],
        start_pose=np.zeros((1, 3)),
        candidates=np.cumsum(np.abs(rng.normal(0.2, 0.1, (1, steps, samples, 8, 2))), axis=-2),
        active=np.ones((1, steps), bool),
        distance=np.linspace(5, 1, steps)[None],  # predicted, unlike the metric distance
        subgoal=np.array([[1, 1, 2, 3, 4, 4]])[:, :steps],
        collisions_t=np.array([[0, 0, 1, 1, 1, 2]]),
    )


ROUTE = {
    "node_xy": np.stack([np.arange(5.0), np.zeros(5)], 1),
    "goal_xy": np.array([4.0, 0.0]),
    "goal_tolerance": 1.0,
}
CAMERA = {"hfov_deg": 100.0, "camera_height": 0.6}
WALLS = figures.walls_from_boxes(np.array([[2.0, 1.5, 3.0, 0.1], [2.0, -1.5, 3.0, 0.1]]))


def test_mp4_is_written_and_readable(tmp_path):
    path = figures.episode_video(tmp_path / "ep.mp4", _fake_trace(), 0, ROUTE, CAMERA, 4.0, WALLS)
    cap = cv2.VideoCapture(str(path))
    count = 0
    while True:
        ok, frame = cap.read()
        if not ok:
            break
        count += 1
        assert frame.shape[0] == 240  # first-person 16 px x 4, resized to the top-down height
    assert count == 6


def test_mp4_refuses_bad_frames_and_keeps_the_old_video_when_frames_go_missing(
    tmp_path, monkeypatch
):
    """Float or grey frames are refused by index before anything is written; a file that
    reads back short of frames (VideoWriter.write reports nothing) is an error, and the
    earlier video stays in place."""
    from orion_jax.viz import overlays

    frames = [np.full((16, 16, 3), 40 * i, np.uint8) for i in range(3)]
    path = overlays.write_mp4(frames, tmp_path / "v.mp4", 4.0)
    assert overlays.video_frame_count(path) == 3
    before = path.read_bytes()
    with pytest.raises(ValueError, match=r"frame 1 .* float64"):
        overlays.write_mp4([frames[0], frames[1] / 255.0], path, 4.0)
    with pytest.raises(ValueError, match="frame 0"):
        overlays.write_mp4([frames[0][..., 0]], path, 4.0)
    monkeypatch.setattr(overlays, "video_frame_count", lambda p: 2)
    with pytest.raises(OSError, match="holds 2 frames of the 3"):
        overlays.write_mp4(frames[::-1], path, 4.0)
    assert path.read_bytes() == before
    assert sorted(q.name for q in tmp_path.iterdir()) == ["v.mp4"]  # no temp file left


def test_video_and_recording_show_the_class_probe(tmp_path, monkeypatch):
    """The supplement's linear-probe figure: each decision's probe class is written on the
    first-person frame (where the trace has one, >= 0), and logged as a timeline."""
    from orion_jax.viz import overlays

    trace = _fake_trace()
    trace.probe_class = np.array([[1, 1, -1, 2, 5, 5]])
    names = ["FR", "NR", "S", "NL", "FL", "OOV"]
    said = []
    real = overlays.draw_label
    monkeypatch.setattr(
        overlays, "draw_label", lambda img, text: said.append(text) or real(img, text)
    )
    figures.episode_video(tmp_path / "a.mp4", trace, 0, ROUTE, CAMERA, 4.0, WALLS, names)
    assert said == ["probe: 1 NR", "probe: 1 NR", "probe: 2 S", "probe: 5 OOV", "probe: 5 OOV"]
    said.clear()
    figures.episode_video(tmp_path / "b.mp4", trace, 0, ROUTE, CAMERA, 4.0, WALLS)  # no names
    assert said == []
    img = np.zeros((40, 120, 3), np.uint8)
    assert real(img, "probe: 1 NR").any()  # drawn in place
    from orion_jax.viz.recording import recording_scalars

    path = figures.episode_recording(tmp_path / "ep.rrd", trace, 0, ROUTE, CAMERA, 4.0, WALLS)
    assert recording_scalars(path, "/scalars/probe_class").tolist() == [1, 1, 2, 5, 5]


def test_video_path_ends_where_its_candidates_start(tmp_path, monkeypatch):
    """Decision t's candidates leave from the pose before it (start_pose, then poses[t-1]):
    the top-down path drawn with them ends there, as the rerun recording's does."""
    drawn = []
    real = overlays.draw_topdown

    def spy(view, walls, node_xy, paths, cands, *rest):
        drawn.append((paths["robot"][-1].copy(), cands.copy()))
        return real(view, walls, node_xy, paths, cands, *rest)

    monkeypatch.setattr(overlays, "draw_topdown", spy)
    trace = _fake_trace()
    trace.start_pose = np.array([[0.2, 0.0, 0.0]])
    figures.episode_video(tmp_path / "ep.mp4", trace, 0, ROUTE, CAMERA, 4.0, WALLS)
    before = np.concatenate([trace.start_pose, trace.poses[0]])
    for t, (end, cands) in enumerate(drawn):
        assert np.allclose(end, before[t, :2]), t
        # heading 0: a candidate's world points are its robot-frame points from that pose
        assert np.allclose(cands, trace.candidates[0, t] + before[t, :2]), t


def test_candidates_are_drawn_on_the_frame():
    frame = np.zeros((16, 16, 3), np.uint8)
    cands = np.stack([np.stack([np.linspace(0.5, 4, 8), np.zeros(8)], 1)] * 2)
    img = overlays.draw_candidates(frame, cands, 100.0, 0.6, followed=0, scale=4)
    assert img.shape == (64, 64, 3)
    lit = np.argwhere(img.sum(-1) > 0)
    assert len(lit) > 0 and np.all(np.abs(lit[:, 1] - 32) <= 3)  # straight ahead: centre column
    assert tuple(img[lit[0][0], lit[0][1]]) == overlays.FOLLOWED


def test_topdown_and_route_figure(tmp_path, monkeypatch):
    """The top-down image draws the walls; the route figure draws each method's path under
    its name, in a colour of its own, beside the route's nodes."""
    from matplotlib.axes import Axes

    view = overlays.TopDown((0, -2, 5, 2), size=200)
    img = overlays.draw_topdown(
        view, WALLS, ROUTE["node_xy"], {"a": np.zeros((3, 2))}, None, ROUTE["goal_xy"], 1.0
    )
    assert img.shape == (200, 200, 3) and (img == 90).all(-1).any()  # walls drawn
    drawn, real_plot = [], Axes.plot

    def plot(self, *args, **kwargs):
        drawn.append((args, kwargs))
        return real_plot(self, *args, **kwargs)

    monkeypatch.setattr(Axes, "plot", plot)
    paths = {"NoMaD": np.array([[0.0, 0.0], [1.0, 0.5], [2.0, 0.4]]), "ORION": np.ones((3, 2))}
    png = figures.route_comparison(
        tmp_path / "f.png", ROUTE["node_xy"], ROUTE["goal_xy"], 1.0, paths, WALLS
    )
    assert cv2.imread(str(png)) is not None
    lines = {kw.get("label"): (a, kw) for a, kw in drawn}
    for name, xy in paths.items():
        args, kw = lines[name]
        np.testing.assert_array_equal(args[0], xy[:, 0])
        np.testing.assert_array_equal(args[1], xy[:, 1])
    assert lines["NoMaD"][1]["color"] != lines["ORION"][1]["color"]
    np.testing.assert_array_equal(lines["route nodes"][0][0], np.asarray(ROUTE["node_xy"])[:, 0])


# Hand-worked: decision t is taken at the pose before it, x = 0, 0.5, ..., 2.5 on y = 0
# (start pose, then the fake poses), toward the subgoal nodes x = 1, 1, 2, 3, 4, 4.
SUBGOAL_METRES = [1.0, 0.5, 1.0, 1.5, 2.0, 1.5]


def test_subgoal_distances_hand_worked():
    poses = np.array([[0.0, 0.0, 0.3], [3.0, 0.0, 0.0], [1.0, 1.0, 2.0]])
    nodes = np.array([[3.0, 4.0], [0.0, 0.0], [1.0, 1.0]])
    got = figures.subgoal_distances(poses, np.array([0, 0, 2]), nodes)
    assert np.allclose(got, [5.0, 4.0, 0.0])  # a 3-4-5 triangle, 4 m along y, on the node


def test_recording_is_fed_the_metric_distance_to_the_subgoal(tmp_path, monkeypatch):
    """``scalars/distance_to_subgoal`` is world metres to the subgoal node; the distance head's
    prediction goes to its own timeline (no rerun needed: the data handed over is checked)."""
    from orion_jax.viz import recording

    fed = {}

    def capture(path, episode, route, camera, fps, walls=None):
        fed.update(episode)
        return path

    monkeypatch.setattr(recording, "record_episode", capture)
    figures.episode_recording(tmp_path / "ep.rrd", _fake_trace(), 0, ROUTE, CAMERA, 4.0, WALLS)
    assert np.allclose(fed["subgoal_distance"], SUBGOAL_METRES)
    assert np.allclose(fed["predicted_distance"], np.linspace(5, 1, 6))
    assert "distance" not in fed


def test_rerun_recording_is_loadable(tmp_path):
    from orion_jax.viz.recording import recording_entities, recording_scalars

    path = figures.episode_recording(
        tmp_path / "ep.rrd", _fake_trace(), 0, ROUTE, CAMERA, 4.0, WALLS
    )
    assert path.stat().st_size > 1000
    names = recording_entities(path)
    for entity in (
        "/camera",
        "/camera/candidates",
        "/topdown/path",
        "/topdown/candidates",
        "/scalars/distance_to_subgoal",
        "/scalars/predicted_distance",
        "/scalars/heading_deg",
        "/scalars/collisions",
    ):
        assert entity in names
    metric = recording_scalars(path, "/scalars/distance_to_subgoal")
    assert np.allclose(metric, SUBGOAL_METRES)
    predicted = recording_scalars(path, "/scalars/predicted_distance")
    assert np.allclose(predicted, np.linspace(5, 1, 6))


def test_turned_walls_are_outlined_at_their_yaw(tmp_path):
    """rerun's Boxes2D cannot turn a box: a wall with a yaw is drawn as its turned outline,
    not as the axis-aligned box it would otherwise be."""
    from orion_jax.viz.recording import wall_outlines

    outline = wall_outlines(np.array([[1.0, 2.0, 2.0, 0.5, np.pi / 2]]))[0]
    assert outline.shape == (5, 2) and np.allclose(outline[0], outline[-1])
    want = [[0.5, 4.0], [0.5, 0.0], [1.5, 0.0], [1.5, 4.0]]  # 1 m wide, 4 m long, upright
    assert np.allclose(outline[:4], want)
    assert np.allclose(wall_outlines(WALLS)[0, :4], [[5, 1.6], [-1, 1.6], [-1, 1.4], [5, 1.4]])
    from orion_jax.viz.recording import recording_entities

    turned = np.array([[2.0, 0.0, 3.0, 0.1, 0.3]])
    path = figures.episode_recording(
        tmp_path / "ep.rrd", _fake_trace(), 0, ROUTE, CAMERA, 4.0, turned
    )
    assert "/topdown/walls" in recording_entities(path)


def test_training_curves_put_the_nc_diagnostics_after_the_losses(tmp_path):
    """A stage-1 log's ordinal violations (its target) get a panel: the losses first, then
    the NC diagnostics, then the rest by name."""
    import json

    from orion_jax.train.curves import _panel_order, plot_metrics

    row = {"step": 1, "a_extra": 1.0, "samples_per_s": 5.0, "lr": 1e-3, "grad_norm": 2.0}
    row |= {"violations": 2, "cdnv_running": 1.0, "feature_norm": 3.0, "zz": 0.0}
    row |= {f"loss/{k}": 1.0 for k in ("total", "cdnv", "ord", "orth")}
    keys = sorted((k for k in row if k != "step"), key=_panel_order)
    assert keys[:4] == ["loss/cdnv", "loss/ord", "loss/orth", "loss/total"]
    assert keys[4:7] == ["violations", "cdnv_running", "feature_norm"]
    assert keys[-2:] == ["a_extra", "zz"]
    log = tmp_path / "metrics.jsonl"
    log.write_text("".join(json.dumps({**row, "step": s}) + "\n" for s in (1, 2)))
    assert cv2.imread(str(plot_metrics(log, tmp_path / "curves.png"))) is not None
