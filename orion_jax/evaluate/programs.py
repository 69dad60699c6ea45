"""The jitted programs of the evaluation protocol: one method on one route (or every shared route).

Builds each method's evaluator from its policy and the route's env functions, stacks a
method's seeds (or :func:`methods.stack_methods`' checkpoints) on a leading axis where their
shapes agree, compiles ahead for :func:`runner.evaluate`'s worker threads, and calls the
program per route, or on every route at once (``evaluate.batch_routes``).
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from orion_jax.arena.config import control_ticks
from orion_jax.atomic import write_npz
from orion_jax.config import to_dict
from orion_jax.evaluate import rollout
from orion_jax.evaluate.config import evaluated_model
from orion_jax.evaluate.methods import Method, program_tag, same_shapes
from orion_jax.evaluate.policies import Limits, make_policy
from orion_jax.evaluate.resume import map_file_hash
from orion_jax.evaluate.routes import RouteSetup


class KeptPrograms(dict):
    """Jitted evaluators by tag (:func:`_evaluator`) kept across calls: a
    :class:`ProgramCache`'s, from which no route's own programs are dropped."""


@dataclass
class ProgramCache:
    """What :func:`runner.evaluate` built (route setups and jitted evaluators), kept for a
    later call in the same process with the same routes, protocol config and navigator
    settings, so that call neither sets the routes up again nor traces its programs again.

    Pass one object to successive calls (``evaluate(..., cache=c)``). A call whose routes,
    map files' bytes, config or navigator settings (``keep_traces`` among them) differ from
    the last one's (``key``) empties it first; methods of another network, or seeds of
    another count, add programs of their own beside the kept ones. ``hits`` counts the calls
    whose key matched the one before. It holds device arrays (every route's world and node
    images) and compiled programs (with ``evaluate.share_routes=false``, every route's own)
    until it is dropped.
    """

    key: str | None = None
    setups: dict[str, Any] = field(default_factory=dict)  # "" -> shared setups; name -> own
    evaluators: KeptPrograms = field(default_factory=KeptPrograms)
    hits: int = 0

    def use(self, key: str) -> tuple[bool, dict[str, Any], KeptPrograms]:
        """(whether the key is the last call's, the setups, the evaluators) for a call of
        ``key``; emptied first when it is another. The caller keeps the two dicts it got, so
        a worker thread of an interrupted earlier call can only write into that call's."""
        same = key == self.key
        if same:
            self.hits += 1
        else:
            self.key, self.setups, self.evaluators = key, {}, KeptPrograms()
        return same, self.setups, self.evaluators


def program_cache_key(routes: list[str], run_cfg: Any, nav: rollout.NavConfig, shared: bool) -> str:
    """The :class:`ProgramCache` key of a call: its routes (with each map file's bytes),
    whether they share a program, the whole config and the navigator settings."""
    doc = {
        "routes": list(routes),
        "map_files": [map_file_hash(n) for n in routes],
        "shared": shared,
        "config": to_dict(run_cfg),
        "nav": nav._asdict(),
    }
    text = json.dumps(doc, sort_keys=True, default=str)
    return hashlib.sha1(text.encode()).hexdigest()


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
    # built from the network as evaluation sees it, so methods of one program_key compile
    # one program whatever their training-only fields say
    cfg = replace(method.run_cfg, model=evaluated_model(method.run_cfg.model))
    lim = deployment_limits(method, setup.run_cfg)
    pol = make_policy(method.kind, cfg, method.action_stats, lim, setup.expert)
    model = (
        rollout.model_fns_from_policy(cfg.model, cfg.data.waypoint_spacing)
        if pol.uses_model
        else None
    )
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
    the jitted evaluators (:func:`_evaluator`), so methods of one network and every shared
    route reuse one program."""

    def evaluator(stack: bool):
        return _evaluator(method, setup, nav, stack, evaluators, stack)

    return _seed_calls(method, evaluator, route_args(method, setup, keys))


def _evaluator(
    method, setup, nav, stack: bool, evaluators: dict | None, use, route_axis: bool = False
) -> Any:
    """:func:`make_route_evaluator`, kept in ``evaluators`` (when given) for ``use`` and the
    method's :func:`program_tag`, so methods of one network (other params) share it.

    On shared routes the entry serves every route (each passes its own world), so one dict
    serves one set of routes set up together (one :func:`runner.evaluate` call); a route's
    own program is kept under the route's name until another route's own is asked for (so a
    long list of routes does not keep every route's programs alive), except in a
    :class:`KeptPrograms` (a :class:`ProgramCache`'s), which keeps them all.
    """
    if evaluators is None:
        return make_route_evaluator(method, setup, nav, stack, route_axis)
    place = None if shares(setup) else setup.name
    if not isinstance(evaluators, KeptPrograms):  # a ProgramCache's keeps every route's
        for old in [tag for tag in evaluators if tag[0] not in (None, place)]:
            del evaluators[old]
    tag = (place, program_tag(method), use)
    if tag not in evaluators:
        evaluators[tag] = make_route_evaluator(method, setup, nav, stack, route_axis)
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
    method: Method,
    setups: list[RouteSetup],
    nav: rollout.NavConfig,
    keys: list[jax.Array],
    evaluators: dict | None = None,
) -> list[list[Any]]:
    """Every shared route's episodes of a method in one call (``evaluate.batch_routes``).

    The padded routes, worlds and episode keys are stacked on a route axis; returns, per
    route, the list of per-seed host traces (as :func:`run_method` does for one route).
    ``evaluators`` as in :func:`_method_program`.
    """
    if not all(shares(s) for s in setups):
        raise ValueError("run_all_routes needs routes set up together (setup_routes)")
    routes, worlds = _stack([s.padded_route for s in setups]), _stack([s.world for s in setups])

    def evaluator(stack: bool):
        return _evaluator(method, setups[0], nav, stack, evaluators, ("all", stack), True)

    fn, calls, split, _ = _seed_calls(method, evaluator, (routes, jnp.stack(keys), worlds))
    per_seed = split([jax.device_get(fn(*args)) for args in calls])  # each [R, E, ...]
    return [
        [jax.tree_util.tree_map(lambda x, r=r: x[r], t) for t in per_seed]
        for r in range(len(setups))
    ]


def compile_method(method: Method, setup: RouteSetup, nav: rollout.NavConfig, keys: jax.Array):
    """The compiled evaluator of a method on one route (what :func:`run_method` would compile;
    on shared routes, the program of every route).

    Lowering and compiling are thread-safe, so :func:`runner.evaluate` builds several of these at
    once in worker threads while earlier work runs. Returns None where the seeds' shapes
    differ (each then compiles on first use).
    """
    fn, calls, _, shared = _method_program(method, setup, nav, keys)
    return fn.lower(*calls[0]).compile() if shared else None


def rerun_episodes(
    method: Method,
    setup: RouteSetup,
    nav: rollout.NavConfig,
    keys: jax.Array,
    evaluators: dict | None = None,
):
    """The chosen episodes again with frames and candidates kept (first seed) -> host Trace.

    On shared routes each route's own world and padded route are passed; ``evaluators``
    (optional) keeps the jitted rerun programs, so every shared route and every method of
    one network reuse one.
    """
    nav = nav._replace(keep_candidates=True, keep_frames=True)
    params = None if method.params is None else method.params[0]
    run = _evaluator(method, setup, nav, False, evaluators, "rerun")
    return jax.device_get(run(params, *route_args(method, setup, keys)))


def save_trace(path: Path, trace: Any) -> Path:
    """Write one method's batched trace (poses, chosen node, candidates, ...) as npz."""
    arrays = {k: np.asarray(v) for k, v in trace._asdict().items() if np.asarray(v).size}
    return write_npz(path, arrays, compressed=True)
