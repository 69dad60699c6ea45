"""The evaluation protocol on the real arena: expert / random baselines, a tiny policy, the CLI."""

import dataclasses
import json

import cv2
import jax
import numpy as np
import pytest

from orion_jax.config import preset, to_dict
from orion_jax.evaluate import runner
from orion_jax.evaluate.methods import Method, baseline_method, with_run_options

SHORT_MAP = """name: short-corridor
cell_size: 1.0
theme: office
goal_tolerance: 1.0
##########
#>......G#
#........#
##########
"""


def _cfg(**over):
    base = {"arena.image_size": 16, "arena.texture_size": 16, "evaluate.episodes": 2}
    return preset("tiny", {**base, **over})


@pytest.fixture(scope="module")
def short_map(tmp_path_factory):
    path = tmp_path_factory.mktemp("maps") / "short.map"
    path.write_text(SHORT_MAP)
    return str(path)


@pytest.mark.slow  # cold-compile heavy on the 2-core CI box; ./dev test -m slow runs it
def test_expert_succeeds_on_a_user_map(short_map, tmp_path):
    cfg = _cfg(**{"evaluate.time_limit_s": 15.0})
    res = runner.evaluate([baseline_method("expert", cfg)], [short_map], cfg, tmp_path)
    cell = res["routes"][short_map]
    assert cell["expert"]["success"]["mean"] == 1.0
    assert cell["expert"]["progress"]["mean"] == 1.0
    assert cell["expert"]["collisions"]["mean"] == 0.0
    saved = json.loads((tmp_path / "results.json").read_text())
    assert saved["routes"][short_map]["expert"]["success"]["ci"] == [1.0, 1.0]
    assert "| expert |" in (tmp_path / "table.md").read_text()


@pytest.mark.slow  # ~170 s cold on the 2-core CI box; run with ./dev test -m slow
def test_shared_and_per_route_programs_in_threads_give_the_same_table(short_map, tmp_path):
    """One program for every route (padded maps and node lists) or one per route, compiled
    ahead in worker threads or not: the same numbers."""
    other = tmp_path / "other.map"
    # longer (more nodes), another theme (textures), a distractor: padded when shared
    other.write_text(
        "name: other-corridor\ncell_size: 1.0\ntheme: city\ngoal_tolerance: 1.0\n"
        + "#" * 16
        + "\n#G.....o......<#\n#..............#\n"
        + "#" * 16
        + "\n"
    )
    routes = [short_map, str(other)]
    out = {}
    # per-route programs compiled in this thread, and the shared program compiled ahead in
    # a worker thread: two runs that differ in both, so each choice is covered once
    for share, workers in ((False, 1), (True, 2)):
        over = {"evaluate.share_routes": share, "evaluate.compile_workers": workers}
        cfg = _cfg(**{"evaluate.time_limit_s": 6.0, **over})
        methods = [baseline_method(k, cfg) for k in ("expert", "random")]
        res = runner.evaluate(methods, routes, cfg)
        out[share, workers] = {r: res["routes"][r] for r in routes}
        assert set(res["meta"]["seconds"]) >= {f"{r}/setup" for r in routes}
        assert res["meta"]["shared_program"] == share
    # padded maps add far-away boxes to the contact arrays: float sums in another order, so
    # the same events and rates, and continuous metrics equal to float precision
    flat = [jax.tree_util.tree_leaves(out[key]) for key in ((False, 1), (True, 2))]
    assert len(flat[0]) == len(flat[1])
    np.testing.assert_allclose(np.asarray(flat[0], float), np.asarray(flat[1], float), rtol=1e-5)
    assert res["meta"]["compile_workers"] == 2
    # a route that cannot be built surfaces its own error, raised in the worker thread
    with pytest.raises(FileNotFoundError, match="no-such-route"):
        runner.evaluate(methods, [str(other), "no-such-route"], cfg)
    assert runner.compile_workers(3, 2) == 2 and runner.compile_workers(1, 4) == 1
    assert 1 <= runner.compile_workers(0, 4) <= 4
    with pytest.raises(ValueError, match="evaluate.compile_workers"):
        runner.compile_workers(-1, 4)
    for r in routes:  # the table tells the two baselines apart
        cell = out[True, 2][r]
        assert cell["random"]["progress"]["mean"] < cell["expert"]["progress"]["mean"], cell
    # every route's episodes side by side in one call of the shared program: the same table
    cfg = _cfg(**{"evaluate.time_limit_s": 6.0, "evaluate.batch_routes": True})
    lines = []
    res = runner.evaluate([baseline_method("random", cfg)], routes, cfg, log=lines.append)
    assert res["meta"]["batched_routes"] and "all/random" in res["meta"]["seconds"]
    # a progress line per route, which names the one call the episodes ran in
    assert len(lines) == len(routes) and lines[0].startswith(f"[1/{len(routes)}] {routes[0]}: ")
    assert all("ran with every route (" in line for line in lines), lines
    got = jax.tree_util.tree_leaves({r: res["routes"][r]["random"] for r in routes})
    want = jax.tree_util.tree_leaves({r: out[True, 2][r]["random"] for r in routes})
    np.testing.assert_allclose(np.asarray(got, float), np.asarray(want, float), rtol=1e-5)


def test_the_expert_names_a_route_without_its_path(short_map):
    """A route's expert reads its planned path from the route; a route built without one
    (``rollout.Route(..., expert_path=None)``) is an error naming the route."""
    from orion_jax.arena import EnvParams
    from orion_jax.evaluate.routes import setup_route

    setup = setup_route(short_map, _cfg())
    assert int(setup.route.expert_path.length) == len(setup.env.route.waypoints)
    init, step = setup.expert
    state = setup.env.reset(jax.random.key(0), EnvParams())
    with pytest.raises(ValueError, match="short.map.*expert_path"):
        step(state, init(jax.random.key(1)), None)


def test_evaluation_run_options_override_the_checkpoint_and_name_bad_values():
    cfg = _cfg()
    model = Method("m", "model", cfg, [{}], None, 0.2)

    def ev(**kw):
        return dataclasses.replace(cfg.evaluate, **kw)

    assert with_run_options(model, ev()) is model
    assert with_run_options(model, ev()).run_cfg.model.compute_dtype == "float32"
    bf = with_run_options(model, ev(compute_dtype="bfloat16", depthwise_forward="taps"))
    assert bf.run_cfg.model.compute_dtype == "bfloat16" and bf.params == model.params
    assert bf.run_cfg.model.depthwise_forward == "taps"
    expert = baseline_method("expert", cfg)
    assert with_run_options(expert, ev(compute_dtype="bfloat16")) is expert  # no model
    with pytest.raises(ValueError, match="evaluate.compute_dtype='fp8'"):
        with_run_options(model, ev(compute_dtype="fp8"))
    with pytest.raises(ValueError, match="evaluate.depthwise_forward='cudnn'"):
        with_run_options(model, ev(depthwise_forward="cudnn"))


def test_expert_succeeds_on_every_builtin_route():
    """The expert through the navigator loop, all four built-in routes through one shared
    program (each route's planned path is an argument, like its world and nodes): it reaches
    every goal, visits every node and touches nothing."""
    cfg = _cfg(**{"evaluate.time_limit_s": 300.0, "evaluate.episodes": 2})
    routes = list(cfg.evaluate.routes)
    res = runner.evaluate([baseline_method("expert", cfg)], routes, cfg)
    assert res["meta"]["shared_program"] and len(routes) == 4
    for route in routes:
        cell = res["routes"][route]["expert"]
        assert cell["success"]["mean"] == 1.0, route
        assert cell["progress"]["mean"] == 1.0, route
        assert cell["collisions"]["mean"] == 0.0, route


@pytest.mark.slow
def test_cli_tiny_checkpoint_and_random_with_media(short_map, tmp_path):
    from orion_jax.cli import main
    from orion_jax.diffusion import action_stats_from_config
    from orion_jax.policy import init_policy
    from orion_jax.train.checkpoint import save_checkpoint

    cfg = _cfg()
    params = init_policy(jax.random.key(0), cfg.model)
    ckpt = save_checkpoint(
        tmp_path / "ckpt.npz",
        {"params": params, "ema_params": params},
        config=to_dict(cfg),
        action_stats=action_stats_from_config(cfg.diffusion),
        meta={"method": "tiny-nomad"},
    )
    out = tmp_path / "eval"
    argv = [
        "evaluate",
        str(ckpt),
        "--routes",
        short_map,
        "--episodes",
        "2",
        "--out",
        str(out),
        "--set",
        "evaluate.time_limit_s=2.0",
        "--trace",
        "--record",
        "1",
        "--policy",
        "random",
    ]
    assert main(argv) == 0
    res = json.loads((out / "results.json").read_text())
    assert res["meta"]["decisions_per_episode"] == 8
    assert set(res["routes"][short_map]) == {"tiny-nomad", "random"}
    tag = "short"
    trace = np.load(out / "traces" / f"{tag}__tiny-nomad__seed0.npz")
    assert trace["poses"].shape == (2, 8, 3) and trace["candidates"].shape == (2, 8, 8, 8, 2)
    video = out / "episodes" / f"{tag}__tiny-nomad__ep001.mp4"
    cap = cv2.VideoCapture(str(video))
    assert int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) == 8
    assert (out / "episodes" / f"{tag}__tiny-nomad__ep001.rrd").stat().st_size > 1000
    assert (out / f"topdown_{tag}.png").exists()


def test_cli_checks_record_ids_and_rerun_before_any_route_runs(tmp_path, capsys, monkeypatch):
    """A bad ``--record`` id, or rerun missing for the recordings, is named before the first
    route runs (either used to stop the run after it, with no results written)."""
    import sys

    from orion_jax.cli import main

    out = tmp_path / "eval"
    argv = ["evaluate", "--preset", "tiny", "--policy", "random", "--episodes", "2"]
    argv += ["--routes", "indoor-basic", "--out", str(out)]
    assert main([*argv, "--record", "0,5"]) == 2
    assert "--record [5]: episodes run from 0 to 1" in capsys.readouterr().err
    assert main([*argv, "--record", "first"]) == 2
    assert "--record 'first': give episode ids" in capsys.readouterr().err
    monkeypatch.setitem(sys.modules, "rerun", None)  # as if rerun-sdk were not installed
    assert main([*argv, "--record", "1"]) == 2
    assert "needs the Python package 'rerun'" in capsys.readouterr().err
    assert main([*argv, "--label", "mine"]) == 2  # a label with no checkpoint to name
    assert "--label names checkpoints' rows" in capsys.readouterr().err
    assert main([*argv, "--linear-probe", "geo/linear_probes.npz"]) == 2
    assert "--linear-probe reads checkpoints' encoders" in capsys.readouterr().err
    assert not out.exists()


def test_a_program_cache_serves_a_later_call_of_the_same_routes_and_config(tmp_path, monkeypatch):
    """With a ProgramCache, a second call of the same routes and config sets nothing up and
    builds no evaluator again, shared routes or not; another config, or a map file whose
    bytes changed under the same name, is another key; a call interrupted while setting up
    leaves nothing that a later call trips on."""
    from orion_jax.evaluate import programs, rollout

    path = tmp_path / "short.map"
    path.write_text(SHORT_MAP)
    routes = [str(path), "indoor-basic"]
    built, set_up = [], []
    make, one, every = programs.make_route_evaluator, runner.setup_route, runner.setup_routes
    broken = [True]

    def counted_make(method, route_setup, *args, **kw):
        built.append(route_setup.name if route_setup.shared_fns is None else "shared")
        return make(method, route_setup, *args, **kw)

    def counted_one(name, run_cfg, *args, **kw):
        set_up.append(name)
        return one(name, run_cfg, *args, **kw)

    def counted_every(names, run_cfg):
        if broken.pop() if broken else False:  # the first call is interrupted here
            raise KeyboardInterrupt
        set_up.append("shared")
        return every(names, run_cfg)

    monkeypatch.setattr(programs, "make_route_evaluator", counted_make)
    monkeypatch.setattr(runner, "setup_route", counted_one)
    monkeypatch.setattr(runner, "setup_routes", counted_every)
    cache = runner.ProgramCache()

    def run(**over):
        cfg = _cfg(**{"evaluate.time_limit_s": 1.0, **over})
        return runner.evaluate([baseline_method("random", cfg)], routes, cfg, cache=cache)

    with pytest.raises(KeyboardInterrupt):
        run()
    first, again = run(), run()  # no KeyError from the interrupted call's key
    assert (built, set_up) == (["shared"], ["shared"])
    assert not first["meta"]["cache_hit"] and again["meta"]["cache_hit"]
    np.testing.assert_equal(again["routes"], first["routes"])
    # a program per route (another key: set up again): every route's own is kept, not only
    # the last route's
    built.clear()
    own = [run(**{"evaluate.share_routes": False}) for _ in range(2)]
    assert sorted(built) == sorted(routes) and sorted(set_up[1:]) == sorted(routes)
    assert [r["meta"]["cache_hit"] for r in own] == [False, True]
    # the key holds the map files' bytes and the whole config
    cfg, nav = _cfg(), rollout.NavConfig(4, 4, 5, 0.5)
    key = programs.program_cache_key(routes, cfg, nav, True)
    assert programs.program_cache_key(routes, _cfg(**{"evaluate.seed": 1}), nav, True) != key
    path.write_text(SHORT_MAP.replace("office", "warehouse"))  # the same name, other bytes
    assert programs.program_cache_key(routes, cfg, nav, True) != key
