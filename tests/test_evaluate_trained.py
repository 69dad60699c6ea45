"""A tiny policy trained for a few steps runs the full closed loop of the protocol on CPU."""

import math
from dataclasses import replace

import jax
import numpy as np
import pytest

from orion_jax.config import preset
from orion_jax.evaluate import programs, runner
from orion_jax.evaluate.methods import load_methods

# A small office corridor with a turn: the loop is the protocol's on any map, and a small one
# keeps the MJX contact arrays (and so the compile) small.
TURN_MAP = """name: turn
cell_size: 1.0
theme: office
goal_tolerance: 1.0
#######
#>...##
####.##
####G##
#######
"""


def test_tiny_trained_policy_runs_the_full_loop(tiny_stage2_run, tmp_path, monkeypatch):
    """Expert tracks -> stage 1 -> 60 stage-2 NoMaD steps -> checkpoint (conftest's
    tiny_stage2_run) -> closed-loop evaluation on a user map (2 episodes): finite metrics in
    their ranges, the same again for the same seed (and for a second method of one network,
    which shares the jitted evaluator)."""
    _, result = tiny_stage2_run
    assert math.isfinite(result.last_metrics["loss/total"])
    cfg = preset("tiny", {"evaluate.episodes": 2, "evaluate.time_limit_s": 3.0})
    (method,) = load_methods([str(result.checkpoint)], "tiny-trained")

    route = str(tmp_path / "turn.map")
    (tmp_path / "turn.map").write_text(TURN_MAP)
    first = runner.evaluate([method], [route], cfg, tmp_path / "eval")
    cell = first["routes"][route]["tiny-trained"]
    assert first["meta"]["decisions_per_episode"] == 12  # 3 s at 4 Hz
    assert first["environments"] == {route: "Indoor"}
    for name in ("success", "progress", "collisions", "heading_jerk"):
        stats = cell[name]
        assert stats["n"] == 2 and np.isfinite([stats["mean"], *stats["ci"]]).all(), name
        assert stats["ci"][0] <= stats["mean"] <= stats["ci"][1], name
    assert 0.0 <= cell["success"]["mean"] <= 1.0 and 0.0 <= cell["progress"]["mean"] <= 1.0
    assert cell["collisions"]["mean"] >= 0.0
    assert 0.0 <= cell["heading_jerk"]["mean"] <= 180.0
    assert (tmp_path / "eval" / "table.md").read_text().startswith("| Environment | Route |")
    # the same seed again, beside a second method of the same network (its float params
    # scaled): one jitted evaluator (one trace and compile) serves both, each with its own
    # params, and the first method's row is the first run's
    built, poses = [], {}

    def make_route_evaluator(method, *args):
        built.append(method.label)
        return real_make(method, *args)

    def keep(setup, nav, keys, by_method):
        poses.update({label: tr[0].poses for label, tr in by_method.items()})
        traces.update({label: (setup, tr[0]) for label, tr in by_method.items()})

    traces = {}

    real_make = programs.make_route_evaluator
    monkeypatch.setattr(programs, "make_route_evaluator", make_route_evaluator)
    twin = replace(
        method,
        label="twin",
        params=[
            jax.tree_util.tree_map(lambda x: x * 1.3 if x.dtype.kind == "f" else x, p)
            for p in method.params
        ],
    )
    again = runner.evaluate([method, twin], [route], cfg, on_route=keep)
    assert built == ["tiny-trained"]
    assert again["routes"][route]["tiny-trained"] == first["routes"][route]["tiny-trained"]
    assert not np.allclose(poses["twin"], poses["tiny-trained"])
    # the table is its episodes' metrics: recomputed from the traces the loop drove
    setup, trace = traces["tiny-trained"]
    from orion_jax.evaluate import metrics

    per_episode = metrics.batch_metrics(trace, setup.route, float(setup.route.goal_tolerance))
    for name in ("success", "progress", "collisions", "heading_jerk"):
        assert cell[name]["mean"] == pytest.approx(float(np.mean(per_episode[name]))), name
    moved = np.linalg.norm(np.asarray(trace.poses)[:, -1, :2] - trace.start_pose[:, :2], axis=-1)
    assert moved.min() > 0.1, f"the robot stayed where it started: {moved}"

    with pytest.raises(ValueError, match="share the label"):
        runner.evaluate([method, method], [route], cfg)
    with pytest.raises(ValueError, match="routes listed more than once"):
        runner.evaluate([method], [route, route], cfg)
    # two map files of one file name would overwrite each other's traces and figures
    clash = [str(tmp_path / d / "route.txt") for d in ("a", "b")]
    with pytest.raises(ValueError, match=r"would write their outputs under one name \(route\)"):
        runner.evaluate([method], clash, cfg)


@pytest.mark.slow  # a stacked program of its own, ~60 s cold on the 2-core box
def test_stacked_methods_give_each_row_as_it_runs_alone(tiny_stage2_run, tmp_path):
    """Two methods of one network (the second's params scaled) run in one program
    (evaluate.stack_methods): each method's traces and row are the ones it gets alone."""
    _, result = tiny_stage2_run
    over = {"evaluate.episodes": 2, "evaluate.time_limit_s": 3.0, "evaluate.stack_methods": True}
    cfg = preset("tiny", over)
    (method,) = load_methods([str(result.checkpoint)], "tiny-trained")
    other = replace(
        method,
        label="scaled",
        # float leaves scaled (the class probe's boolean mask stays)
        params=[
            jax.tree_util.tree_map(lambda x: x * 1.3 if x.dtype.kind == "f" else x, p)
            for p in method.params
        ],
    )
    route = str(tmp_path / "turn.map")
    (tmp_path / "turn.map").write_text(TURN_MAP)
    traces = {}

    def evaluate(methods):
        def keep(setup, nav, keys, by_method):
            traces.update({(len(methods), k): v[0] for k, v in by_method.items()})

        return runner.evaluate(methods, [route], cfg, on_route=keep)

    alone = {m.label: evaluate([m])["routes"][route][m.label] for m in (method, other)}
    both = evaluate([other, method])
    assert both["meta"]["stacked_methods"] == [["scaled", "tiny-trained"]]
    assert list(both["routes"][route]) == ["scaled", "tiny-trained"]  # the order given
    assert not np.allclose(traces[(1, "scaled")].poses, traces[(1, "tiny-trained")].poses)
    for label, ref in alone.items():
        np.testing.assert_allclose(traces[(2, label)].poses, traces[(1, label)].poses, atol=1e-4)
        for name in ("success", "progress", "collisions", "heading_jerk"):
            got = both["routes"][route][label][name]["mean"]
            np.testing.assert_allclose(got, ref[name]["mean"], atol=1e-3, err_msg=name)
