"""The evaluation protocol end to end: checkpoints x routes x episodes -> results, tables, traces.

Binds the arena (``ArenaEnv``, its expert and topological map) to the pure rollout and runs
each method as one jitted program (:mod:`orion_jax.evaluate.programs`: episodes vmapped,
equal-shape checkpoints vmapped over a leading axis; methods of one network share the
compiled program). With ``evaluate.share_routes`` every route runs through that one program:
the maps' MJX models are padded to one box count and the topological maps to one node count,
and each route's arrays (``arena.World``, the padded ``Route``) are its arguments. The traces
are scored with :mod:`orion_jax.evaluate.metrics` and written as ``results.json`` /
``table.md``.
"""

from __future__ import annotations

import math
import os
import time
import warnings
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np

from orion_jax.arena.config import control_ticks
from orion_jax.evaluate import metrics, report, rollout
from orion_jax.evaluate.methods import (
    Method,
    program_tag,
    split_members,
    stack_methods,
    with_run_options,
)
from orion_jax.evaluate.programs import (  # noqa: F401  (some only re-exported: __all__)
    ProgramCache,
    compile_method,
    deployment_limits,
    episode_keys,
    make_route_evaluator,
    program_cache_key,
    rerun_episodes,
    run_all_routes,
    run_method,
    save_trace,
)
from orion_jax.evaluate.resume import load_route, route_file, route_fingerprints, save_route
from orion_jax.evaluate.routes import map_environment, route_tag, setup_route, setup_routes

# what callers use: the protocol, and the program helpers a rerun or a benchmark needs
__all__ = [
    "ProgramCache",
    "check_protocol",
    "compile_workers",
    "deployment_limits",
    "episode_keys",
    "evaluate",
    "make_route_evaluator",
    "num_decisions",
    "rerun_episodes",
]


def num_decisions(run_cfg: Any) -> int:
    """Decisions in the time limit (paper: 300 s) at the arena's decision rate."""
    return int(round(run_cfg.evaluate.time_limit_s * run_cfg.arena.decision_hz))


def _repeated(items: list[str]) -> list[str]:
    """The items listed more than once, sorted."""
    return sorted({x for x in items if list(items).count(x) > 1})


def _one_per_tag(methods: list[Method], tags: dict, build) -> list:
    """``build(method)`` once per program tag -> one result per method (a tag's methods share
    its first method's)."""
    made: dict = {}
    for m in methods:
        if tags[m.label] not in made:
            made[tags[m.label]] = build(m)
    return [made[tags[m.label]] for m in methods]


def check_protocol(ev: Any) -> None:
    """ValueError naming the field for an ``evaluate`` setting the scoring cannot use (called
    by :func:`evaluate` first, and by the demo before it trains)."""
    metrics.jerk_metric(ev.jerk_heading)
    if not (math.isfinite(ev.visit_radius) and ev.visit_radius >= 0):
        raise ValueError(
            "evaluate.visit_radius must be a finite number >= 0 (0 = the goal tolerance), "
            f"got {ev.visit_radius}"
        )


def check_data_rates(methods: list[Method], decision_hz: float) -> None:
    """Warn for each method trained on data recorded at another rate than the protocol's
    decisions: its context frames, one per ``data.waypoint_spacing`` (k) decisions, are
    then spaced unlike its training frames (e.g. a 4 Hz dataset evaluated with
    ``--set arena.decision_hz=3``). A rate that is not positive is left to the arena's own
    check."""
    if not decision_hz > 0:
        return
    for m in methods:
        if m.data_hz and abs(m.data_hz - decision_hz) > 1e-6 * decision_hz:
            k = m.run_cfg.data.waypoint_spacing
            warnings.warn(
                f"{m.label}: trained on data recorded at {m.data_hz:g} Hz but evaluated at "
                f"arena.decision_hz={decision_hz:g}: its context frames are "
                f"{k / decision_hz:.3g} s apart instead of {k / m.data_hz:.3g} s",
                stacklevel=2,
            )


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
    resume: bool = False,
    log: Any = None,
    cache: ProgramCache | None = None,
) -> dict[str, Any]:
    """Every method on every route; returns the result tree and writes outputs to ``out_dir``.

    ``on_route(setup, nav, keys, traces)`` (optional) sees each route's setup and
    ``{label: [Trace per seed]}`` before the next route is built (the CLI draws
    figures and recordings there, so this module never imports ``viz``).

    With ``out_dir`` each finished route's metrics are kept in ``out_dir/routes/``
    (:mod:`orion_jax.evaluate.resume`); ``resume`` reads the routes kept there under the same
    settings instead of running them again (their ``on_route`` is not called: their figures
    and traces are the ones the earlier run wrote). With ``evaluate.batch_routes`` (every
    route in one call) routes are reused only when all of them are kept. An earlier run's
    ``results.json`` and ``table.md`` in ``out_dir`` are renamed ``results.previous.json`` /
    ``table.previous.md`` as the routes start (:func:`report.set_aside_report`): a run
    killed part-way leaves no table that looks like its own.

    ``log(line)`` (optional, e.g. ``print``) is told as each method finishes a route: the
    route, the method, its episodes and seeds, the seconds it took (its compile included
    where it compiled) and its mean success and progress, as fractions (``orion evaluate``
    prints these to stderr unless ``--no-progress``), and of an earlier table set aside.

    ``cache`` (optional, a :class:`ProgramCache` kept by the caller) lets a later call with
    the same routes, config and navigator settings reuse this call's route setups and jitted
    programs (a notebook evaluating other checkpoints of one network, or the same ones
    again, traces nothing a second time). With a cache the programs compile when first run,
    not ahead in worker threads (an ahead compile is not the jitted function a later call
    finds), and with ``evaluate.share_routes=false`` every route's own programs and setup
    stay in it (without one, a route's are dropped once the next route's are built).
    """
    ev = run_cfg.evaluate
    check_protocol(ev)  # a bad value stops here, before any route runs
    check_data_rates(methods, run_cfg.arena.decision_hz)
    labels = [m.label for m in methods]
    if twice := _repeated(labels):
        raise ValueError(f"methods share the label(s) {twice}: give each table row its own")
    if again := _repeated(routes):
        raise ValueError(f"routes listed more than once: {again}")
    route_tags = [route_tag(r) for r in routes]
    if clash := _repeated(route_tags):  # traces, figures and recordings are named by the tag
        named = [r for r, t in zip(routes, route_tags) if t in clash]
        raise ValueError(
            f"routes {named} would write their outputs under one name ({', '.join(clash)}): "
            "give the map files distinct file names"
        )
    methods = [with_run_options(m, ev) for m in methods]
    given = methods  # before stacking: the routes' fingerprints name each checkpoint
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
    # a ProgramCache: this call's setups and evaluators (the last call's when the key is its)
    same, kept_setups, evaluators = (
        cache.use(program_cache_key(list(routes), run_cfg, nav, share))
        if cache is not None
        else (False, None, {})
    )

    def set_up(name: str, build):
        """``build()``, or what an earlier call of this cache key built under ``name``."""
        if kept_setups is None:  # no cache: nothing outlives its route
            return build()
        found = kept_setups.get(name)
        if found is None:
            found = kept_setups[name] = build()
        return found

    prints: dict[str, str] = {}  # route -> the fingerprint its kept results are filed under
    kept: dict[str, tuple] = {}  # route -> (environment, table) read back (resume)
    if out_dir is not None:
        prints = route_fingerprints(list(routes), given, run_cfg, nav, share)
    if resume and out_dir is not None:
        for name in routes:
            found = load_route(route_file(out_dir, route_tag(name)), prints[name])
            if found is not None:
                kept[name] = found
        if share and ev.batch_routes and len(kept) < len(routes):
            kept = {}  # one call runs every route: reuse all or none
    todo = [n for n in routes if n not in kept]
    # an earlier run's table in out_dir is not this run's: set aside before any route runs
    # (with batch_routes, the first call below runs every route)
    if out_dir is not None:
        moved = [p.name for p in report.set_aside_report(out_dir)]
        if moved and log is not None:
            was = " and ".join(name.replace(".previous", "") for name in moved)
            log(f"moved the earlier run's {was} in {out_dir} to {' and '.join(moved)}")
    # methods of one tag (one network, other params) run one evaluator: one compile
    tags = {m.label: program_tag(m) for m in methods}
    # with shared routes one program per tag (compiled ahead in parallel), else one per
    # route and tag (routes prepared ahead in parallel)
    programs_needed = len(set(tags.values()))
    workers = compile_workers(ev.compile_workers, programs_needed if share else len(routes))
    pool = ThreadPoolExecutor(max_workers=workers)
    if share:
        start = time.perf_counter()
        hit = same and "" in kept_setups
        setups = set_up("", lambda: setup_routes(list(routes), run_cfg))
        timing["setup"] = time.perf_counter() - start
        keys0 = episode_keys(ev.seed, 0, ev.episodes)
        # compile each shared program ahead (once per tag)
        compiled = {}
        if workers > 1 and not ev.batch_routes and todo and cache is None:
            futures = _one_per_tag(
                methods, tags, lambda m: pool.submit(compile_method, m, setups[0], nav, keys0)
            )
            compiled = dict(zip([m.label for m in methods], futures, strict=True))

        def prepare(r: int, name: str):
            keys = episode_keys(ev.seed, r, ev.episodes)
            programs = [
                compiled[m.label].result() if m.label in compiled else None for m in methods
            ]
            return setups[r], keys, programs

        ahead: list = []
        # with batch_routes, each method's episodes of every route in one call
        batched: dict[str, list] = {}
        if ev.batch_routes and todo:
            every_keys = [episode_keys(ev.seed, r, ev.episodes) for r in range(len(routes))]
            for m in methods:
                start = time.perf_counter()
                batched[m.label] = run_all_routes(m, setups, nav, every_keys, evaluators)
                timing[f"all/{m.label}"] = time.perf_counter() - start
    else:
        batched = {}
        # a hit: every route's setup was kept by an earlier call of this key (checked before
        # any worker thread below adds one)
        hit = same and bool(todo) and all(name in kept_setups for name in todo)

        def prepare(r: int, name: str):
            """Route setup + every method's compiled program (run in a worker thread)."""
            setup = set_up(name, lambda: setup_route(name, run_cfg))
            keys = episode_keys(ev.seed, r, ev.episodes)
            if workers == 1 or cache is not None:
                return setup, keys, [None] * len(methods)
            build = lambda m: compile_method(m, setup, nav, keys)  # noqa: E731
            return setup, keys, _one_per_tag(methods, tags, build)

        # with one worker each route is prepared when its turn comes (nothing held ahead)
        ahead = (
            [None if n in kept else pool.submit(prepare, r, n) for r, n in enumerate(routes)]
            if workers > 1
            else []
        )
    failed = False
    done, total = 0, len(todo) * len(labels)  # a progress line per route and label
    try:
        for r, name in enumerate(routes):
            if name in kept:  # finished by an earlier run under the same settings
                environments[name], table[name] = kept[name]
                table[name] = {label: table[name][label] for label in labels}
                continue
            start = time.perf_counter()
            setup, keys, programs = ahead[r].result() if ahead else prepare(r, name)
            timing[f"{name}/setup"] = time.perf_counter() - start
            table[name], by_method = {}, {}
            environments[name] = map_environment(setup)
            radius = ev.visit_radius or float(setup.route.goal_tolerance)
            for method, program in zip(methods, programs):
                start = time.perf_counter()
                if method.label in batched:  # ran with every route ("all/<method>")
                    traces = batched[method.label][r]
                else:
                    traces = run_method(method, setup, nav, keys, program, evaluators)
                seconds = time.perf_counter() - start
                timing[f"{name}/{method.label}"] = seconds
                for label, own in split_members(traces, members[method.label]).items():
                    done += 1
                    by_method[label] = own
                    table[name][label] = [
                        metrics.batch_metrics(t, setup.route, radius) for t in own
                    ]
                    if log is not None:
                        took = (
                            f"ran with every route ({timing[f'all/{method.label}']:.1f} s)"
                            if method.label in batched
                            else f"{seconds:.1f} s"
                        ) + (f" as {method.label}" if len(members[method.label]) > 1 else "")
                        rate, prog = (  # over every episode of every seed, as the table
                            np.mean(np.concatenate([np.ravel(s[key]) for s in table[name][label]]))
                            for key in ("success", "progress")
                        )
                        log(
                            f"[{done}/{total}] {name}: {label}, {ev.episodes} episodes x "
                            f"{len(own)} seed(s), {took}, success {rate:.2f}, progress {prog:.2f}"
                        )
                    if out_dir is not None and keep_traces:
                        for i, t in enumerate(own):
                            stem = f"{route_tag(name)}__{label}__seed{i}.npz"
                            save_trace(Path(out_dir) / "traces" / stem, t)
            table[name] = {label: table[name][label] for label in labels}  # the given order
            by_method = {label: by_method[label] for label in labels}
            if on_route is not None:
                on_route(setup, nav, keys, by_method)
            if out_dir is not None:  # after on_route: a kill while it draws leaves it to do
                path = route_file(out_dir, route_tag(name))
                save_route(path, prints[name], environments[name], table[name])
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
        # "<route>/<method>" is the run alone; with 1 the compile falls in the time of the
        # first method of its tag (with shared routes, on the first route); later methods of
        # one network show their run alone
        "compile_workers": workers,
        # a ProgramCache held this call's route setups (an earlier call of the same routes,
        # config and navigator settings), and with them the programs it had built (a method of
        # a network it has not seen still traces its own)
        "cache_hit": hit,
        "shared_program": share,
        # "all/<method>": the one call of every route (then "<route>/<method>" is ~0)
        "batched_routes": share and ev.batch_routes,
        # routes read back from out_dir/routes/ (resume), not run by this call
        "resumed_routes": [n for n in routes if n in kept],
        "success_rule": "within the goal tolerance at a decision before the time limit",
        "progress_rule": (
            f"nodes passed within {ev.visit_radius:g} m"
            if ev.visit_radius
            else "nodes passed within the goal tolerance"
        )
        + " / all nodes (1 on success)",
        # whose heading the table's H-Jerk column is (results have heading_jerk and aim_jerk)
        "jerk_heading": ev.jerk_heading,
        # the class probe of each method's traces (probe_class), "" for none
        "class_probes": {m.label: m.probe for m in given},
    }
    results = report.build_results(table, meta, ev.seed, ev.bootstrap_resamples, environments)
    if out_dir is not None:
        report.write_report(results, out_dir)
    return results
