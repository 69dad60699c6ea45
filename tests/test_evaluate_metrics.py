"""Episode metrics and report tables against hand-worked trajectories."""

import json
from types import SimpleNamespace

import numpy as np
import pytest

from orion_jax.evaluate import metrics, report


def test_heading_jerk_hand_worked():
    # Headings (deg) 0, 10, 30, 30, 25: changes 10, 20, 0, 5 -> median 7.5.
    heading = np.radians([0.0, 10.0, 30.0, 30.0, 25.0])
    assert metrics.heading_jerk(heading) == pytest.approx(7.5)


def test_heading_jerk_wraps_across_pi():
    # 179 deg -> -179 deg is a 2 deg turn, not 358; then -179 -> 177 is a 4 deg turn.
    heading = np.radians([179.0, -179.0, 177.0])
    assert metrics.heading_jerk(heading) == pytest.approx(3.0)
    assert metrics.wrap_degrees(np.array([180.0, -180.0, 540.0]))[0] == -180.0


def test_heading_jerk_ignores_inactive_decisions():
    heading = np.radians([0.0, 10.0, 20.0, 90.0, 0.0])
    active = np.array([True, True, True, False, False])
    assert metrics.heading_jerk(heading, active) == pytest.approx(10.0)


def test_two_wall_touches_are_two_collisions():
    touching = np.array([0, 1, 1, 1, 0, 0, 1, 0], bool)
    assert metrics.contact_events(touching) == 2
    assert metrics.contact_events(np.ones(4, bool)) == 1


def test_half_the_nodes_visited_is_progress_half():
    nodes = np.stack([np.arange(6.0), np.zeros(6)], axis=1)  # nodes at x = 0..5
    path = np.stack([np.linspace(-0.2, 2.2, 20), np.full(20, 0.3)], axis=1)
    seen = metrics.visited_nodes(path, nodes, radius=0.5)
    assert seen.tolist() == [True, True, True, False, False, False]
    assert metrics.progress(seen) == pytest.approx(0.5)
    assert metrics.progress(seen, success=True) == 1.0


def test_episode_metrics_success_rule():
    nodes = np.stack([np.arange(5.0), np.zeros(5)], axis=1)
    poses = np.stack([np.linspace(0.5, 3.2, 10), np.zeros(10), np.zeros(10)], axis=1)
    active = np.ones(10, bool)
    row = metrics.episode_metrics(poses, active, 3, nodes, (4.0, 0.0), 1.0, 0.5, (0.0, 0.0))
    assert row["success"] == 1.0 and row["progress"] == 1.0 and row["collisions"] == 3.0
    row = metrics.episode_metrics(poses, active, 0, nodes, (4.0, 0.0), 0.5, 0.5, (0.0, 0.0))
    assert row["success"] == 0.0 and row["progress"] == pytest.approx(0.8)
    # a start within the tolerance of the goal is not a success: it is decided at the
    # decisions (as the rollout's Trace.success), though the start node counts as visited
    away = np.stack([np.linspace(-0.5, -3.0, 10), np.zeros(10), np.zeros(10)], axis=1)
    row = metrics.episode_metrics(away, active, 0, nodes, (0.3, 0.0), 0.5, 0.5, (0.0, 0.0))
    assert row["success"] == 0.0 and row["progress"] == pytest.approx(0.2)


def test_batch_metrics_takes_success_from_the_rollout():
    """The rollout's float32 goal test ended the episode: its verdict is the success, even
    where float64 puts the last pose a rounding step outside the tolerance."""
    nodes = np.stack([np.arange(5.0), np.zeros(5)], axis=1)
    tol = 0.3
    edge = np.float32(4.0) - np.float32(tol)  # a float32 pose on the tolerance's edge
    last = float(np.nextafter(edge, np.float32(0.0)))  # one float32 step outside it
    poses = np.zeros((2, 6, 3))
    poses[:, :, 0] = np.linspace(0.0, last, 6)
    trace = SimpleNamespace(
        poses=poses,
        active=np.ones((2, 6), bool),
        collisions=np.zeros(2),
        start_pose=np.zeros((2, 3)),
        aim=np.zeros((2, 6)),
        success=np.array([True, False]),
    )
    route = SimpleNamespace(
        node_poses=np.c_[nodes, np.zeros(5)], goal_pose=np.array([4.0, 0, 0]), goal_tolerance=tol
    )
    got = metrics.batch_metrics(trace, route, visit_radius=0.5)
    np.testing.assert_array_equal(got["success"], [1.0, 0.0])
    np.testing.assert_array_equal(got["progress"][0], 1.0)
    del trace.success  # without the verdict, float64 judges the poses
    np.testing.assert_array_equal(metrics.batch_metrics(trace, route, 0.5)["success"], [0, 0])


def test_aim_jerk_measures_the_steered_heading_and_picks_the_column():
    """A policy that steers 40 deg left and right in turn while the robot, turn-limited,
    sways by 10 deg: the robot's jerk is 10, the aim's 80; evaluate.jerk_heading picks the
    column (both are in the results), and an unknown value is an error naming the field."""
    t = 12
    yaw = np.radians(np.where(np.arange(t) % 2 == 0, 5.0, -5.0))
    aim = np.radians(np.where(np.arange(t) % 2 == 0, 40.0, -40.0))
    poses = np.stack([np.linspace(0.0, 1.0, t), np.zeros(t), yaw], axis=1)
    nodes = np.array([[0.0, 0.0], [5.0, 0.0]])
    row = metrics.episode_metrics(
        poses, np.ones(t, bool), 0, nodes, (5.0, 0.0), 0.5, 0.5, (0.0, 0.0), aim
    )
    assert row["heading_jerk"] == pytest.approx(10.0) and row["aim_jerk"] == pytest.approx(80.0)
    run = {k: np.full(4, row[k]) for k in row}
    results = report.build_results({"indoor-basic": {"nomad": [run]}}, meta={})
    assert results["routes"]["indoor-basic"]["nomad"]["aim_jerk"]["mean"] == pytest.approx(80.0)
    robot = report.to_markdown(results)
    assert "| 10.00 [10.00, 10.00] |" in robot and "robot's heading" in robot
    results["meta"]["jerk_heading"] = "aim"
    steered = report.to_markdown(results)
    assert "| 80.00 [80.00, 80.00] |" in steered and "10.00 [" not in steered
    assert "steered at" in steered
    results["meta"]["jerk_heading"] = "yaw"
    with pytest.raises(ValueError, match="evaluate.jerk_heading must be one of robot, aim"):
        report.to_markdown(results)
    old = {k: v for k, v in run.items() if k != "aim_jerk"}  # results scored before aim_jerk
    results = report.build_results({"indoor-basic": {"nomad": [old]}}, meta={"jerk_heading": "aim"})
    with pytest.raises(ValueError, match="have no aim_jerk"):
        report.to_markdown(results)


def test_bootstrap_ci_brackets_the_mean_and_shrinks():
    rng = np.random.default_rng(1)
    small = rng.binomial(1, 0.7, 20).astype(float)
    big = rng.binomial(1, 0.7, 2000).astype(float)
    lo_s, hi_s = report.bootstrap_ci(small, seed=0)
    lo_b, hi_b = report.bootstrap_ci(big, seed=0)
    assert lo_s <= small.mean() <= hi_s and lo_b <= big.mean() <= hi_b
    assert hi_b - lo_b < hi_s - lo_s
    # Normal approximation for a proportion: half width ~ 1.96 sqrt(p (1-p) / n).
    half = 1.96 * np.sqrt(big.mean() * (1 - big.mean()) / big.size)
    assert (hi_b - lo_b) / 2 == pytest.approx(half, rel=0.15)
    assert report.bootstrap_ci(small, seed=0) == (lo_s, hi_s)
    assert report.bootstrap_ci(np.full(5, 2.0)) == (2.0, 2.0)


def test_report_tables_and_seed_spread(tmp_path):
    run = lambda sr: {  # noqa: E731
        "success": np.full(10, sr),
        "progress": np.full(10, 0.5),
        "collisions": np.arange(10.0),
        "heading_jerk": np.full(10, 2.0),
    }
    results = report.build_results(
        {"indoor-basic": {"ORION": [run(1.0), run(0.0)], "expert": [run(1.0)]}}, meta={"x": 1}
    )
    cell = results["routes"]["indoor-basic"]["ORION"]
    assert cell["success"]["mean"] == 0.5 and cell["success"]["n"] == 20
    assert cell["success"]["seed_std"] == pytest.approx(np.std([1.0, 0.0], ddof=1))
    assert cell["collisions"]["mean"] == pytest.approx(4.5)
    assert results["environments"] == {"indoor-basic": "Indoor"}  # from the built-in name
    md = report.to_markdown(results)
    assert md.startswith("| Environment | Route | Method | SR (%) ↑ |")
    assert "| Indoor | indoor-basic | ORION | 50.00 [" in md and "± 70.71" in md
    rows = [line for line in md.splitlines() if line.startswith("| ")]
    assert len(rows) == 3 and rows[2].startswith("|  |  | expert |")  # header + two method rows
    json_path, md_path = report.write_report(results, tmp_path)
    saved = json.loads(json_path.read_text())
    assert saved["meta"] == {"x": 1} and saved["environments"] == {"indoor-basic": "Indoor"}
    assert md_path.read_text() == md


def test_table_names_each_routes_environment_where_it_changes():
    """Table 1's first column: Indoor / Outdoor by route, given (a map file's theme) or from a
    built-in name; shown on the first row of each run of routes of one environment."""
    run = {m: np.zeros(4) for m in ("success", "progress", "collisions", "heading_jerk")}
    table = {
        route: {"A": [run], "B": [run]}
        for route in ("indoor-basic", "maps/hall.map", "outdoor-basic", "maps/yard.map")
    }
    given = {"maps/hall.map": "Indoor", "maps/yard.map": "Outdoor"}
    results = report.build_results(table, environments=given)
    assert results["environments"] == {
        "indoor-basic": "Indoor",
        "maps/hall.map": "Indoor",
        "outdoor-basic": "Outdoor",
        "maps/yard.map": "Outdoor",
    }
    rows = [r.split(" | ")[:3] for r in report.to_markdown(results).splitlines()[2:10]]
    assert rows == [
        ["| Indoor", "indoor-basic", "A"],
        ["| ", "", "B"],
        ["| ", "maps/hall.map", "A"],
        ["| ", "", "B"],
        ["| Outdoor", "outdoor-basic", "A"],
        ["| ", "", "B"],
        ["| ", "maps/yard.map", "A"],
        ["| ", "", "B"],
    ]
    # a result tree written before the column existed still renders (from the names)
    old = {"routes": results["routes"], "meta": {}}
    assert "| Outdoor | outdoor-basic | A |" in report.to_markdown(old)
    assert report.route_environment("maps/yard.map") == ""
    with pytest.raises(ValueError, match="environments must be one of"):
        report.build_results(table, environments={"maps/yard.map": "Moon"})
