"""The protocol's plumbing on the arena: recorded reruns, deployment settings, Table 1 columns."""

from dataclasses import replace
from pathlib import Path

import jax
import numpy as np
import pytest

from orion_jax.config import preset
from orion_jax.evaluate import report, runner
from orion_jax.evaluate.methods import baseline_method, program_tag

# Two small maps that differ in start, heading, size and theme (one indoor, one outdoor), so an
# episode run in the wrong one starts and moves elsewhere.
NORTH_MAP = """name: north-hall
cell_size: 1.0
theme: office
goal_tolerance: 1.0
#########
#>.....G#
#.......#
#########
"""
SOUTH_MAP = """name: south-street
cell_size: 1.0
theme: city
goal_tolerance: 1.0
############
#..........#
#G........<#
#..........#
############
"""


def _cfg(**over):
    base = {
        "arena.image_size": 16,
        "arena.texture_size": 16,
        "evaluate.episodes": 2,
        "evaluate.time_limit_s": 2.0,
    }
    return preset("tiny", {**base, **over})


@pytest.fixture(scope="module")
def two_maps(tmp_path_factory):
    folder = tmp_path_factory.mktemp("maps")
    (folder / "north.map").write_text(NORTH_MAP)
    (folder / "south.map").write_text(SOUTH_MAP)
    return [str(folder / "north.map"), str(folder / "south.map")]


@pytest.mark.slow  # cold-compile heavy on the 2-core CI box; ./dev test -m slow runs it
def test_recorded_reruns_on_shared_routes_happen_in_their_own_route(two_maps):
    """``--record`` reruns each route's episodes with frames kept: on the shared program the
    second route's rerun must drive the second route's world, as its batched episodes did."""
    cfg = _cfg()
    method = baseline_method("random", cfg)
    batched, rerun, programs = {}, {}, {}

    def on_route(setup, nav, keys, by_method):
        batched[setup.name] = by_method["random"][0]
        rerun[setup.name] = runner.rerun_episodes(method, setup, nav, keys, programs)

    res = runner.evaluate([method], two_maps, cfg, on_route=on_route)
    assert res["meta"]["shared_program"]
    starts = [batched[name].start_pose for name in two_maps]
    assert np.linalg.norm(starts[0][:, :2] - starts[1][:, :2], axis=-1).min() > 3.0
    for name in two_maps:
        want, got = batched[name], rerun[name]
        np.testing.assert_allclose(got.start_pose, want.start_pose, atol=1e-5)
        np.testing.assert_allclose(got.poses, want.poses, atol=1e-4)
        assert np.array_equal(got.closest, want.closest)
        assert got.frames.shape == (2, 8, 16, 16, 3)
    # the two routes' recorded first frames show different scenes
    first = [rerun[name].frames[0, 0].astype(float) for name in two_maps]
    assert np.abs(first[0] - first[1]).mean() > 1.0
    # one rerun program served both routes (kept for every shared route, not by route name)
    assert list(programs) == [(None, program_tag(method), "rerun")]
    # Table 1's environment column from each map's theme (office indoor, city outdoor)
    assert res["environments"] == dict(zip(two_maps, ["Indoor", "Outdoor"], strict=True))
    assert f"| Outdoor | {two_maps[1]} | random |" in report.to_markdown(res)


def _tiny_checkpoint(path, cfg, **meta):
    """A random-init tiny NoMaD saved as a checkpoint with ``cfg`` as its training config
    (``meta``: more of its meta)."""
    from orion_jax.config import to_dict
    from orion_jax.diffusion import action_stats_from_config
    from orion_jax.policy import init_policy
    from orion_jax.train.checkpoint import save_checkpoint

    params = init_policy(jax.random.key(0), cfg.model)
    return save_checkpoint(
        path,
        {"params": params, "ema_params": params},
        config=to_dict(cfg),
        action_stats=action_stats_from_config(cfg.diffusion),
        meta={"method": "tiny-nomad", **meta},
    )


def test_a_rate_unlike_the_training_datas_is_warned(tmp_path):
    """A checkpoint's meta names its data's frame rate; evaluating at another decision rate
    spaces its context frames (one per data.waypoint_spacing decisions) unlike its training
    frames, and says so."""
    import warnings

    from orion_jax.config import override
    from orion_jax.evaluate.methods import load_methods

    (method,) = load_methods([str(_tiny_checkpoint(tmp_path / "c.npz", _cfg(), data_hz=4.0))])
    assert method.data_hz == 4.0
    said = r"tiny-nomad: trained on data recorded at 4 Hz but evaluated at arena.decision_hz=3"
    with pytest.warns(UserWarning, match=said + r": .* are 0.333 s apart instead of 0.25 s"):
        runner.check_data_rates([method], 3.0)
    spaced = replace(method, run_cfg=override(method.run_cfg, {"data.waypoint_spacing": 2}))
    with pytest.warns(UserWarning, match=r"0.667 s apart instead of 0.5 s"):
        runner.check_data_rates([spaced], 3.0)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        runner.check_data_rates([method, replace(method, data_hz=None)], 4.0)
        runner.check_data_rates([method], 0.0)  # a bad rate is the arena check's to name
    # evaluate() itself warns, before any route is built (the repeated label stops it there)
    at_3hz = override(method.run_cfg, {"arena.decision_hz": 3.0})
    with pytest.warns(UserWarning, match=said), pytest.raises(ValueError, match="share the"):
        runner.evaluate([method, method], ["indoor-basic"], at_3hz)


def test_deployment_overrides_reach_a_checkpoints_controller(two_maps, tmp_path):
    """Decision rate, speed limits and waypoint index are the protocol's, not the checkpoint's:
    every command is the PD controller of the protocol's limits on the followed candidate."""
    from orion_jax.evaluate.methods import load_methods

    trained = _cfg()  # the checkpoint's own deployment: 4 Hz, 1 m/s, 1.5 rad/s, waypoint 2
    ckpt = _tiny_checkpoint(tmp_path / "ckpt.npz", trained)
    deploy = {
        "arena.decision_hz": 2.0,
        "arena.max_speed": 0.3,
        "arena.max_omega": 0.7,
        "evaluate.waypoint_index": 4,
        "evaluate.episodes": 1,
    }
    protocol = _cfg(**deploy, **{"evaluate.stack_methods": True})
    (method,) = load_methods([str(ckpt)])
    assert method.run_cfg.arena.max_speed == trained.arena.max_speed  # the checkpoint's config
    lim = runner.deployment_limits(method, protocol)
    assert (lim.dt, lim.max_v, lim.max_omega, lim.waypoint_index) == (0.5, 0.3, 0.7, 4)
    assert lim.spacing == method.spacing  # a model value: stays the checkpoint's
    # a second method of the same network (other params) runs in the same program, its
    # checkpoint stacked with the first (evaluate.stack_methods): both get the protocol's limits
    other = replace(method, label="other", params=[_scaled(method.params[0], 1.3)])
    traces = {}

    def on_route(setup, nav, keys, by_method):
        traces.update({label: tr[0] for label, tr in by_method.items()})

    lines = []
    res = runner.evaluate(
        [other, method],
        two_maps[:1],
        protocol,
        keep_traces=True,
        on_route=on_route,
        log=lines.append,
    )
    assert res["meta"]["decisions_per_episode"] == 4  # 2 s at 2 Hz
    assert res["meta"]["stacked_methods"] == [["other", "tiny-nomad"]]
    # a progress line per label, each naming the one program both ran as
    assert [line.split(",")[0] for line in lines] == [
        f"[1/2] {two_maps[0]}: other",
        f"[2/2] {two_maps[0]}: tiny-nomad",
    ], lines
    assert all(" s as other+tiny-nomad, success " in line for line in lines), lines
    assert list(res["routes"][two_maps[0]]) == ["other", "tiny-nomad"]  # the order given
    assert not np.allclose(traces["other"].candidates, traces["tiny-nomad"].candidates)
    for tr in traces.values():
        wp = np.asarray(tr.candidates[:, :, 0, 4])  # [E, T, 2] the protocol's waypoint
        dx, dy = wp[..., 0], wp[..., 1]
        beside = np.abs(dx) < 1e-3
        v = np.where(beside, 0.0, np.clip(dx / 0.5, 0.0, 0.3))
        omega = np.where(beside, np.sign(dy) * np.pi / 1.0, np.arctan2(dy, dx) / 0.5)
        omega = np.clip(np.where(beside & (np.abs(dy) < 1e-3), 0.0, omega), -0.7, 0.7)
        np.testing.assert_allclose(tr.command[..., 0], v, atol=1e-5)
        np.testing.assert_allclose(tr.command[..., 1], omega, atol=1e-5)


def _scaled(params, factor):
    """Float leaves times ``factor``: another checkpoint of the same network."""
    return jax.tree_util.tree_map(
        lambda x: x * factor if np.issubdtype(np.asarray(x).dtype, np.floating) else x, params
    )


class _Stop(Exception):
    """An evaluation killed after its first route."""


def test_an_interrupted_evaluation_resumes_with_the_finished_routes(
    two_maps, tmp_path, monkeypatch
):
    """Each finished route's metrics are kept in OUT/routes/ (after its on_route: a kill while
    drawing leaves the route to do); ``resume`` reads those of the same settings back,
    running only the rest (here in a worker thread), and gives the uninterrupted table to
    the bit. Other settings, another route list, another method's params or other package
    source files are another fingerprint."""
    from orion_jax.evaluate.resume import load_route, route_file, route_fingerprints
    from orion_jax.evaluate.routes import route_tag

    cfg = _cfg(**{"evaluate.compile_workers": 1, "evaluate.share_routes": False})
    methods = [baseline_method("random", cfg)]
    whole = runner.evaluate(methods, two_maps, cfg, tmp_path / "whole")
    ran, kill, nav_of = [], [True], {}

    def killed_on_second(setup, nav, keys, by_method):
        ran.append(setup.name)
        nav_of["nav"] = nav
        if kill[0] and setup.name == two_maps[1]:
            raise _Stop

    out = tmp_path / "cut"
    out.mkdir()  # an earlier run's table there is set aside as the routes start, not left
    earlier = (tmp_path / "whole" / "results.json").read_text()  # to pass for the cut run's
    (out / "results.json").write_text(earlier)
    (out / "table.md").write_text("| an earlier table |\n")
    said = []
    with pytest.raises(_Stop):
        runner.evaluate(methods, two_maps, cfg, out, on_route=killed_on_second, log=said.append)
    assert ran == two_maps
    assert not (out / "results.json").exists() and not (out / "table.md").exists()
    assert (out / "results.previous.json").read_text() == earlier
    assert (out / "table.previous.md").read_text() == "| an earlier table |\n"
    assert said[0] == (
        f"moved the earlier run's results.json and table.md in {out} to results.previous.json "
        "and table.previous.md"
    )
    assert [p.name for p in (out / "routes").iterdir()] == [f"{route_tag(two_maps[0])}.json"]
    ran.clear()
    kill[0] = False
    ahead = replace(cfg, evaluate=replace(cfg.evaluate, compile_workers=2))  # scheduling only
    lines = []
    res = runner.evaluate(
        methods, two_maps, ahead, out, on_route=killed_on_second, resume=True, log=lines.append
    )
    assert ran == [two_maps[1]] and res["meta"]["resumed_routes"] == [two_maps[0]]
    # the kept route is not counted: one line per method of the route that ran
    assert [line.split(":")[0] for line in lines] == [
        f"[{i + 1}/{len(methods)}] {two_maps[1]}" for i in range(len(methods))
    ], lines
    assert res["routes"] == whole["routes"] and res["environments"] == whole["environments"]
    # the other H-Jerk column (and compile workers) only redraws the table from kept routes,
    # also for a baseline, whose own config is the protocol's
    aim = replace(cfg, evaluate=replace(cfg.evaluate, jerk_heading="aim", compile_workers=2))
    redrawn = runner.evaluate(
        [baseline_method("random", aim)], two_maps, aim, out, on_route=killed_on_second, resume=True
    )
    assert ran == [two_maps[1]] and redrawn["meta"]["resumed_routes"] == two_maps
    assert "steered at" in report.to_markdown(redrawn)
    nav = nav_of["nav"]
    base = route_fingerprints(two_maps, methods, cfg, nav, False)
    assert route_fingerprints(two_maps, methods, ahead, nav, False) == base
    seed = replace(cfg, evaluate=replace(cfg.evaluate, seed=1))
    assert route_fingerprints(two_maps, methods, seed, nav, False)[two_maps[0]] != base[two_maps[0]]
    alone = route_fingerprints(two_maps[:1], methods, cfg, nav, False)
    assert alone[two_maps[0]] != base[two_maps[0]]  # another route list
    from orion_jax.evaluate.methods import load_methods

    (model,) = load_methods([str(_tiny_checkpoint(tmp_path / "ckpt.npz", cfg))])
    other = replace(model, params=[_scaled(model.params[0], 1.3)])
    first = two_maps[0]
    prints = {route_fingerprints(two_maps, [m], cfg, nav, False)[first] for m in (model, other)}
    assert len(prints) == 2  # the same network, other weights
    from orion_jax import versions

    monkeypatch.setattr(versions, "source_digest", lambda: "edited")
    assert route_fingerprints(two_maps, methods, cfg, nav, False)[first] != base[first]
    monkeypatch.undo()
    path = route_file(out, route_tag(two_maps[0]))
    assert load_route(path, base[two_maps[0]]) is not None and load_route(path, "x") is None
    for cut in ('{"fingerprint": ', "[1, 2]"):  # cut short, or not a route file: named
        path.write_text(cut)
        with pytest.raises(ValueError, match="do not parse"):
            load_route(path, base[two_maps[0]])


def test_the_source_digest_follows_the_python_files(tmp_path):
    """:func:`versions.tree_digest` changes with a Python file's bytes or path, not with
    other files (compiled ones, dot-files such as a dangling editor lock); the package's own
    digest is that of its folder, taken at import."""
    from orion_jax import versions

    (tmp_path / "sub").mkdir()
    (tmp_path / "a.py").write_text("x = 1\n")
    (tmp_path / "sub" / "b.py").write_text("y = 2\n")
    first = versions.tree_digest(tmp_path)
    (tmp_path / "notes.txt").write_text("not code")
    (tmp_path / "__pycache__").mkdir()
    (tmp_path / "__pycache__" / "a.cpython-311.pyc").write_bytes(b"compiled")
    (tmp_path / ".#a.py").symlink_to(tmp_path / "gone")  # an editor's lock file, dangling
    (tmp_path / ".hidden").mkdir()
    (tmp_path / ".hidden" / "c.py").write_text("z = 0\n")
    assert versions.tree_digest(tmp_path) == first
    (tmp_path / "sub" / "b.py").write_text("y = 3\n")
    edited = versions.tree_digest(tmp_path)
    assert edited != first
    (tmp_path / "sub" / "b.py").rename(tmp_path / "b.py")
    assert versions.tree_digest(tmp_path) not in (first, edited)
    package = Path(versions.__file__).resolve().parent
    assert versions.source_digest() == versions.tree_digest(package)
