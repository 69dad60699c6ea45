"""The evaluation protocol end to end: checkpoints x routes x episodes -> results, tables, traces.

Binds the arena (``ArenaEnv``, its expert and topological map) to the pure
rollout and runs each method as one jitted program (episodes vmapped, equal-shape
checkpoints vmapped over a leading axis). With ``evaluate.share_routes`` every route
runs through that one program: the maps' MJX models are padded to one box count and the
topological maps to one node count, and each route's arrays (``arena.World``, the padded
``Route``) are its arguments. The traces are scored with :mod:`orion_jax.evaluate.metrics`
and written as ``results.json`` / ``table.md``.
"""

from __future__ import annotations

import os
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from orion_jax.arena.config import control_ticks
from orion_jax.atomic import write_npz
from orion_jax.evaluate import metrics, report, rollout
from orion_jax.evaluate.methods import (
    Method,
    same_shapes,
    split_members,
    stack_methods,
    with_run_options,
)
from orion_jax.evaluate.policies import Limits, make_policy
from orion_jax.evaluate.routes import (
    RouteSetup,
    map_environment,
    route_tag,
    setup_route,
    setup_routes,
)


def num_decisions(run_cfg: Any) -> int:
    """Decisions in the time limit (paper: 300 s) at the arena's decision rate."""
    return int(round(run_cfg.evaluate.time_limit_s * run_cfg.arena.decision_hz))


def shares(setup: RouteSetup) -> bool:
    """Whether ``setup``'s route runs through the shared program: it does for every method
    when the routes were set up together (the expert reads its path from the route)."""
    return setup.shared_fns is not None


def deployment_limits(method: Method, run_cfg: Any) -> Limits:
    """The controller's limits of ``method`` deployed under the protocol config ``run_cfg``.

    Decision period, speed limits and waypoint index are the protocol's (what the command line
    or the caller set, and what the arena env was built with), never a checkpoint's own
    config; metres per waypoint unit stay the method's (what its training data meant) unless
    ``evaluate.metric_waypoint_spacing`` sets them.
    """
    ev = run_cfg.evaluate
    dt = 1.0 / run_cfg.arena.decision_hz
    return Limits(
        dt=dt,
        max_v=run_cfg.arena.max_speed,
        max_omega=run_cfg.arena.max_omega,
        waypoint_index=ev.waypoint_index,
        spacing=ev.metric_waypoint_spacing if ev.metric_waypoint_spacing > 0 else method.spacing,
        tick=dt / control_ticks(run_cfg.arena),
    )


def make_route_evaluator(
    method: Method,
    setup: RouteSetup,
    nav: rollout.NavConfig,
    stacked: bool,
    route_axis: bool = False,
):
    """Jitted evaluator of one method on one route (see :func:`rollout.make_evaluator`); on
    shared routes the program of every route (called with the route's padded route and
    world; with ``route_axis``, of every route at once: see :func:`run_all_routes`).

    The network (and its action statistics) is the method's; the deployment limits are the
    protocol's, ``setup.run_cfg`` (:func:`deployment_limits`).
    """
    cfg = method.run_cfg
    lim = deployment_limits(method, setup.run_cfg)
    pol = make_policy(method.kind, cfg, method.action_stats, lim, setup.expert)
    model = rollout.model_fns_from_policy(cfg.model) if pol.uses_model else None
    fns = setup.shared_fns if shares(setup) else setup.fns
    return rollout.make_evaluator(
        pol, fns, model, nav, lim.dt, stacked_params=stacked, route_axis=route_axis
    )


def episode_keys(seed: int, route_index: int, episodes: int) -> jax.Array:
    """Seeded episode keys [E] of one route (the same for every method: paired comparison)."""
    return jax.random.split(jax.random.fold_in(jax.random.key(seed), route_index), episodes)


def _stack(trees: list[Any]) -> Any:
    """Equal-shape pytrees stacked on a new leading axis."""
    return jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *trees)


def _seed_calls(method: Method, evaluator: Any, args: tuple):
    """(jitted evaluator, its argument tuples, split, shared) running every seed of ``method``
    with ``args`` after the params; ``evaluator(stacked)`` builds the jitted evaluator.

    ``split(outputs)`` turns the evaluator's outputs (one per argument tuple) into the list of
    per-seed traces; ``shared`` says one compiled program runs every argument tuple (false only
    for seeds whose params differ in shape and so cannot be stacked either).
    """
    if method.params is None:
        return evaluator(False), [(None, *args)], list, True
    if len(method.params) > 1 and same_shapes(method.params):
        seeds = len(method.params)

        def split(outs):
            return [jax.tree_util.tree_map(lambda x, i=i: x[i], outs[0]) for i in range(seeds)]

        return evaluator(True), [(_stack(method.params), *args)], split, True
    calls = [(p, *args) for p in method.params]
    return evaluator(False), calls, list, len(calls) == 1


def _method_program(
    method: Method,
    setup: RouteSetup,
    nav: rollout.NavConfig,
    keys: jax.Array,
    evaluators: dict | None = None,
):
    """:func:`_seed_calls` for a method's seeds on one route. ``evaluators`` (optional) keeps
    each method's jitted evaluator of shared routes, so every route reuses the first route's
    compiled program."""

    def evaluator(stack: bool):
        return _evaluator(method, setup, nav, stack, evaluators, (method.label, stack))

    return _seed_calls(method, evaluator, route_args(method, setup, keys))


def _evaluator(method, setup, nav, stack: bool, evaluators: dict | None, tag) -> Any:
    """:func:`make_route_evaluator`, kept in ``evaluators`` under ``tag`` on shared routes
    (every route reuses the first route's program); built afresh otherwise."""
    if not shares(setup) or evaluators is None:
        return make_route_evaluator(method, setup, nav, stack)
    if tag not in evaluators:
        evaluators[tag] = make_route_evaluator(method, setup, nav, stack)
    return evaluators[tag]


def route_args(method: Method, setup: RouteSetup, keys: jax.Array) -> tuple:
    """The evaluator's arguments after the params: (route, keys) on the route's own program,
    (padded route, keys, the route's world) on the shared one (whose env functions, called
    without a world, would drive the first route's map)."""
    if shares(setup):
        return setup.padded_route, keys, setup.world
    return setup.route, keys


def run_method(
    method: Method,
    setup: RouteSetup,
    nav: rollout.NavConfig,
    keys: jax.Array,
    compiled=None,
    evaluators: dict | None = None,
):
    """Traces of every seed of a method on one route -> list of host Trace [E, ...].

    ``compiled`` (optional) is the program :func:`compile_method` built for these arguments;
    ``evaluators`` as in :func:`_method_program`.
    """
    fn, calls, split, shared = _method_program(method, setup, nav, keys, evaluators)
    if compiled is not None and shared:
        fn = compiled
    return split([jax.device_get(fn(*args)) for args in calls])


def run_all_routes(
    method: Method, setups: list[RouteSetup], nav: rollout.NavConfig, keys: list[jax.Array]
) -> list[list[Any]]:
    """Every shared route's episodes of a method in one call (``evaluate.batch_routes``).

    The padded routes, worlds and episode keys are stacked on a route axis; returns, per
    route, the list of per-seed host traces (as :func:`run_method` does for one route).
    """
    if not all(shares(s) for s in setups):
        raise ValueError("run_all_routes needs routes set up together (setup_routes)")
    routes, worlds = _stack([s.padded_route for s in setups]), _stack([s.world for s in setups])

    def evaluator(stack: bool):
        return make_route_evaluator(method, setups[0], nav, stack, route_axis=True)

    fn, calls, split, _ = _seed_calls(method, evaluator, (routes, jnp.stack(keys), worlds))
    per_seed = split([jax.device_get(fn(*args)) for args in calls])  # each [R, E, ...]
    return [
        [jax.tree_util.tree_map(lambda x, r=r: x[r], t) for t in per_seed]
        for r in range(len(setups))
    ]


def compile_method(method: Method, setup: RouteSetup, nav: rollout.NavConfig, keys: jax.Array):
    """The compiled evaluator of a method on one route (what :func:`run_method` would compile;
    on shared routes, the program of every route).

    Lowering and compiling are thread-safe, so :func:`evaluate` builds several of these at
    once in worker threads while earlier work runs. Returns None where the seeds' shapes
    differ (each then compiles on first use).
    """
    fn, calls, _, shared = _method_program(method, setup, nav, keys)
    return fn.lower(*calls[0]).compile() if shared else None


def compile_workers(setting: int, routes: int) -> int:
    """Threads that prepare routes ahead: the setting, or for 0 one per 4 CPU cores (<= 4)."""
    if setting < 0:
        raise ValueError(f"evaluate.compile_workers must be >= 0 (0 = auto), got {setting}")
    auto = min(4, (os.cpu_count() or 1) // 4)
    return max(1, min(routes, setting or auto))


def evaluate(
    methods: list[Method],
    routes: list[str],
    run_cfg: Any,
    out_dir: str | Path | None = None,
    keep_traces: bool = False,
    on_route: Any = None,
) -> dict[str, Any]:
    """Every method on every route; returns the result tree and writes outputs to ``out_dir``.

    ``on_route(setup, nav, keys, traces)`` (optional) sees each route's setup and
    ``{label: [Trace per seed]}`` before the next route is built (the CLI draws
    figures and recordings there, so this module never imports ``viz``).
    """
    ev = run_cfg.evaluate
    labels = [m.label for m in methods]
    twice = sorted({label for label in labels if labels.count(label) > 1})
    if twice:
        raise ValueError(f"methods share the label(s) {twice}: give each table row its own")
    methods = [with_run_options(m, ev) for m in methods]
    # with evaluate.stack_methods, methods whose networks agree run as one program, their
    # checkpoints stacked like seeds
    stacks = stack_methods(methods) if ev.stack_methods else [(m, (m,)) for m in methods]
    members = {p.label: group for p, group in stacks}
    seeds = {m.label: len(m.params or [None]) for m in methods}
    methods = [p for p, _ in stacks]
    nav = rollout.NavConfig(
        num_decisions=num_decisions(run_cfg),
        window_before=ev.window_before,
        window_after=ev.window_after,
        close_threshold=ev.close_threshold,
        keep_candidates=keep_traces,
        episode_chunk=ev.episode_chunk,
        decision_block=ev.decision_block,
    )
    table: dict[str, dict[str, list]] = {}
    environments: dict[str, str] = {}  # route -> "Indoor" / "Outdoor" (Table 1's column)
    timing: dict[str, float] = {}
    share = ev.share_routes and len(routes) > 1
    # with shared routes one program per method (compiled ahead in parallel), else one per
    # route and method (routes prepared ahead in parallel)
    workers = compile_workers(ev.compile_workers, len(methods) if share else len(routes))
    evaluators: dict = {}
    pool = ThreadPoolExecutor(max_workers=workers)
    if share:
        start = time.perf_counter()
        setups = setup_routes(list(routes), run_cfg)
        timing["setup"] = time.perf_counter() - start
        keys0 = episode_keys(ev.seed, 0, ev.episodes)
        # compile each method's shared program ahead
        compiled = {
            m.label: pool.submit(compile_method, m, setups[0], nav, keys0)
            for m in methods
            if workers > 1 and not ev.batch_routes
        }

        def prepare(r: int, name: str):
            keys = episode_keys(ev.seed, r, ev.episodes)
            programs = [
                compiled[m.label].result() if m.label in compiled else None for m in methods
            ]
            return setups[r], keys, programs

        ahead: list = []
        # with batch_routes, each method's episodes of every route in one call
        batched: dict[str, list] = {}
        if ev.batch_routes:
            every_keys = [episode_keys(ev.seed, r, ev.episodes) for r in range(len(routes))]
            for m in methods:
                start = time.perf_counter()
                batched[m.label] = run_all_routes(m, setups, nav, every_keys)
                timing[f"all/{m.label}"] = time.perf_counter() - start
    else:
        batched = {}

        def prepare(r: int, name: str):
            """Route setup + every method's compiled program (run in a worker thread)."""
            setup = setup_route(name, run_cfg)
            keys = episode_keys(ev.seed, r, ev.episodes)
            programs = [
                compile_method(m, setup, nav, keys) if workers > 1 else None for m in methods
            ]
            return setup, keys, programs

        # with one worker each route is prepared when its turn comes (nothing held ahead)
        ahead = [pool.submit(prepare, r, n) for r, n in enumerate(routes)] if workers > 1 else []
    failed = False
    try:
        for r, name in enumerate(routes):
            start = time.perf_counter()
            setup, keys, programs = ahead[r].result() if ahead else prepare(r, name)
            timing[f"{name}/setup"] = time.perf_counter() - start
            table[name], by_method = {}, {}
            environments[name] = map_environment(setup)
            radius = float(setup.route.goal_tolerance)
            for method, program in zip(methods, programs):
                start = time.perf_counter()
                if method.label in batched:  # ran with every route ("all/<method>")
                    traces = batched[method.label][r]
                else:
                    traces = run_method(method, setup, nav, keys, program, evaluators)
                timing[f"{name}/{method.label}"] = time.perf_counter() - start
                for label, own in split_members(traces, members[method.label]).items():
                    by_method[label] = own
                    table[name][label] = [
                        metrics.batch_metrics(t, setup.route, radius) for t in own
                    ]
                    if out_dir is not None and keep_traces:
                        for i, t in enumerate(own):
                            stem = f"{route_tag(name)}__{label}__seed{i}.npz"
                            save_trace(Path(out_dir) / "traces" / stem, t)
            table[name] = {label: table[name][label] for label in labels}  # the given order
            by_method = {label: by_method[label] for label in labels}
            if on_route is not None:
                on_route(setup, nav, keys, by_method)
            if ahead:
                ahead[r] = None  # drop this route's programs and arrays
    except BaseException:
        failed = True
        raise
    finally:
        # a failing route cancels the compiles not yet started and does not wait for the
        # running ones (they finish in the background and are dropped)
        pool.shutdown(wait=not failed, cancel_futures=True)
    meta = {
        "episodes": ev.episodes,
        "decisions_per_episode": nav.num_decisions,
        "decision_hz": run_cfg.arena.decision_hz,
        # the low-level controller's rate: decision_hz when one command is held per decision
        "control_hz": run_cfg.arena.decision_hz * control_ticks(run_cfg.arena),
        "routes": list(routes),
        "methods": labels,
        "seeds_per_method": {label: seeds[label] for label in labels},
        "seconds": timing,
        # methods that ran as one program (evaluate.stack_methods), timed as "<route>/a+b"
        "stacked_methods": [[m.label for m in g] for _, g in stacks if len(g) > 1],
        # with workers > 1, "<route>/setup" includes waiting for that route's compile and
        # "<route>/<method>" is the run alone; with 1 the compile falls in the method's time
        # (with shared routes, in the first route's)
        "compile_workers": workers,
        "shared_program": share,
        # "all/<method>": the one call of every route (then "<route>/<method>" is ~0)
        "batched_routes": share and ev.batch_routes,
        "success_rule": "within the goal tolerance at a decision before the time limit",
        "progress_rule": "nodes passed within the goal tolerance / all nodes (1 on success)",
    }
    results = report.build_results(table, meta, ev.seed, ev.bootstrap_resamples, environments)
    if out_dir is not None:
        report.write_report(results, out_dir)
    return results


def rerun_episodes(
    method: Method,
    setup: RouteSetup,
    nav: rollout.NavConfig,
    keys: jax.Array,
    evaluators: dict | None = None,
):
    """The chosen episodes again with frames and candidates kept (first seed) -> host Trace.

    On shared routes each route's own world and padded route are passed; ``evaluators``
    (optional) keeps the method's jitted rerun program, so every shared route reuses it.
    """
    nav = nav._replace(keep_candidates=True, keep_frames=True)
    params = None if method.params is None else method.params[0]
    run = _evaluator(method, setup, nav, False, evaluators, (method.label, "rerun"))
    return jax.device_get(run(params, *route_args(method, setup, keys)))


def save_trace(path: Path, trace: Any) -> Path:
    """Write one method's batched trace (poses, chosen node, candidates, ...) as npz."""
    arrays = {k: np.asarray(v) for k, v in trace._asdict().items() if np.asarray(v).size}
    return write_npz(path, arrays, compressed=True)
