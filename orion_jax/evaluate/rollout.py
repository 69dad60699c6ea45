"""Closed-loop episodes: one ``lax.scan`` over decisions, vmapped over episodes (and checkpoints).

Per decision (REFERENCE sec. 6)::

    observe -> encode the new frame once into the ring buffer of context features
            -> localise over the node window -> policy.act on the subgoal's context
            -> PD controller (inside the policy; again at each control tick when
               arena.control_hz is faster) -> env.step (MJX physics substeps)

After the robot reaches the goal the environment state is frozen, so the
trace's final collision count and poses are the episode's; decisions after
that are marked inactive.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from orion_jax.evaluate import navigator
from orion_jax.evaluate.batching import chunked_vmap, decision_loop, pad_to, tie_to
from orion_jax.evaluate.policies import Policy
from orion_jax.evaluate.probes import probe_label


class EnvFns(NamedTuple):
    """The arena as pure per-episode functions.

    Each of reset / step / observe takes the ``world`` first: the evaluator's ``world``
    argument, a pytree of the map's arrays (``arena.World``), or None for the map the
    functions were bound to. Passing worlds lets maps of equal shapes share one program.
    """

    reset: Callable[[Any, jax.Array], Any]  # world, key -> state (start, lighting, distractors)
    step: Callable[[Any, Any, jax.Array], Any]  # world, state, (v, omega) -> state one decision on
    observe: Callable[[Any, Any], jax.Array]  # world, state -> [H, W, 3] uint8
    pose: Callable[[Any], jax.Array]  # state -> [3] (x, y, yaw)
    collisions: Callable[[Any], jax.Array]  # state -> cumulative contact events (scalar)
    # world, state, control(pose [3], elapsed s) -> [2] -> state one decision on, the
    # controller asked again at each of the decision's control_ticks ticks
    step_control: Callable[[Any, Any, Callable], Any] | None = None
    control_ticks: int = 1


class Route(NamedTuple):
    """A topological route as arrays (a pytree, so it can be a traced argument)."""

    node_images: jax.Array  # [N, H, W, 3] uint8
    node_poses: jax.Array  # [N, 3]
    goal_pose: jax.Array  # [3]
    goal_tolerance: jax.Array  # scalar metres
    node_spacing: jax.Array  # scalar metres between consecutive nodes
    # int32 nodes of the route when node_images / node_poses are padded past them (routes
    # padded to one length share a program); None: all of them
    num_nodes: Any = None
    # the expert's privileged path (``arena.RoutePath``, padded like the nodes when routes
    # share a program); None where no expert runs
    expert_path: Any = None


class ModelFns(NamedTuple):
    """The policy network's per-decision functions with params passed explicitly."""

    encode_obs: Callable  # params, frames [B, H, W, 3] -> [B, D]
    encode_goal: Callable  # params, obs [B, H, W, 3], goal [B, H, W, 3] -> [B, D]
    aggregate_context: Callable  # params, obs_feats [B, T, D], goal [B, D], mask [B] -> [B, D]
    predict_distance: Callable  # params, z [B, D] -> [B]
    context_frames: int  # T = context_size + 1
    feature_dim: int
    # decisions between the context frames the model sees (the training data's
    # data.waypoint_spacing: frames between context frames): the ring buffer keeps
    # (T - 1) * stride + 1 per-decision features and the model reads every stride-th
    context_stride: int = 1
    # params, goal feats [B, D], z [B, D] -> NC-site features [B, D] (the class probe's input)
    nc_features: Callable | None = None


class NavConfig(NamedTuple):
    """Static navigator settings (Python values fixed at trace time)."""

    num_decisions: int
    window_before: int
    window_after: int
    close_threshold: float
    keep_candidates: bool = False
    keep_frames: bool = False
    # episodes vmapped at once; more run as a sequential map over equal chunks (0 = all at
    # once). Bounds memory: each episode localises over its whole node window every decision.
    episode_chunk: int = 0
    # decisions per block of the early-exit loop: blocks run while any episode (of a chunk)
    # is still going, so a batch that has reached the goal stops; 0 = one scan over the
    # whole time limit. The trace and the metrics are the same either way.
    decision_block: int = 0


class Trace(NamedTuple):
    """One episode's record; every field gains a leading episode axis under vmap."""

    start_pose: jax.Array  # [3]
    poses: jax.Array  # [T, 3] after each decision
    active: jax.Array  # [T] bool, the decision happened before the goal was reached
    closest: jax.Array  # [T] int32
    subgoal: jax.Array  # [T] int32
    distance: jax.Array  # [T] predicted (or oracle) distance to the closest node
    probe_class: jax.Array  # [T] int32 class-probe label of the subgoal features, -1 if none
    collisions_t: jax.Array  # [T] cumulative contact events
    command: jax.Array  # [T, 2] (v, omega)
    # [T] world heading (rad) the decision steered at: the pose's yaw plus the followed
    # waypoint's bearing (policies without a waypoint: the yaw after the decision)
    aim: jax.Array
    candidates: jax.Array  # [T, S, 8, 2] robot-frame metres, or [T, 0] when not kept
    frames: jax.Array  # [T, H, W, 3] uint8, or [T, 0] when not kept
    success: jax.Array  # bool
    success_time: jax.Array  # seconds at the decision that reached the goal, else inf
    collisions: jax.Array  # contact events up to the end of the episode


def model_fns_from_policy(model_cfg: Any, context_stride: int = 1) -> ModelFns:
    """Bind ``orion_jax.policy``'s functions to a model config; ``context_stride`` as in
    :class:`ModelFns` (the checkpoint's ``data.waypoint_spacing``)."""
    if context_stride < 1:
        raise ValueError(f"data.waypoint_spacing must be >= 1, got {context_stride}")
    from orion_jax import policy

    return ModelFns(
        encode_obs=lambda p, f: policy.encode_obs(p, model_cfg, f),
        encode_goal=lambda p, o, g: policy.encode_goal(p, model_cfg, o, g),
        aggregate_context=lambda p, o, g, m: policy.aggregate_context(p, model_cfg, o, g, m),
        predict_distance=lambda p, z: policy.predict_distance(p, model_cfg, z),
        context_frames=model_cfg.context_size + 1,
        feature_dim=model_cfg.encoding_size,
        nc_features=lambda p, g, z: policy.nc_features(p, model_cfg, g, z),
        context_stride=int(context_stride),
    )


def pad_route(route: Route, nodes: int) -> Route:
    """``route`` with its nodes padded to ``nodes`` (the last repeated) and ``num_nodes`` set,
    so routes of different lengths share one program (the window never reaches the padding).
    """
    n = route.node_poses.shape[0]
    if nodes < n:
        raise ValueError(f"cannot pad a route of {n} nodes to {nodes}")
    return route._replace(
        node_images=pad_to(route.node_images, nodes),
        node_poses=pad_to(route.node_poses, nodes),
        num_nodes=jnp.int32(n),
    )


def _push(ring: jax.Array, feat: jax.Array, first: jax.Array) -> jax.Array:
    """Append the newest feature (oldest first); the first decision fills the whole buffer."""
    rolled = jnp.concatenate([ring[1:], feat[None]], axis=0)
    return jnp.where(first, jnp.broadcast_to(feat, ring.shape), rolled)


def _localise(model, params, route, nav, frame, ring, pose, closest):
    """Window distances -> (Localisation, the subgoal's context z [D], class probe label).

    The probe label is ``params["nc_probe"]``'s class (:mod:`orion_jax.evaluate.probes`: the
    nearest mean of the checkpoint's class statistics, or a fitted linear probe) of the
    NC-site features for the subgoal; -1 without a probe.
    """
    n = route.node_poses.shape[0] if route.num_nodes is None else route.num_nodes
    nodes, valid = navigator.window(closest, n, nav.window_before, nav.window_after)
    none = jnp.int32(-1)
    if model is None:
        dist = navigator.oracle_distances(pose, route.node_poses[nodes], route.node_spacing)
        return navigator.localise(dist, nodes, valid, nav.close_threshold), jnp.zeros((1,)), none
    dist, z, goal_feats = navigator.model_distances(
        lambda o, g: model.encode_goal(params, o, g),
        lambda o, g, m: model.aggregate_context(params, o, g, m),
        lambda zz: model.predict_distance(params, zz),
        frame,
        ring[:: model.context_stride],  # oldest first, the newest frame last
        route.node_images[nodes],
    )
    loc = navigator.localise(dist, nodes, valid, nav.close_threshold)
    z_sub = z[loc.subgoal_slot]
    probe = none
    if isinstance(params, dict) and "nc_probe" in params and model.nc_features is not None:
        feats = model.nc_features(params, goal_feats[loc.subgoal_slot][None], z_sub[None])[0]
        probe = probe_label(feats, params["nc_probe"])
    return loc, z_sub, probe


def _step(env: EnvFns, policy: Policy, world, state, decided_at, command, cands):
    """One decision from ``state`` (its pose ``decided_at``): ``command`` held, or re-targeted
    at each control tick (control_hz)."""
    if env.control_ticks == 1 or policy.track is None or env.step_control is None:
        return env.step(world, state, command)

    def control(pose, elapsed):
        return policy.track(cands, decided_at, pose, elapsed)

    return env.step_control(world, state, control)


def run_episode(
    policy: Policy,
    env: EnvFns,
    model: ModelFns | None,
    nav: NavConfig,
    dt: float,
    params: Any,
    route: Route,
    key: jax.Array,
    world: Any = None,
) -> Trace:
    """One closed-loop episode (pure; vmap over ``key`` for many episodes) in ``world``
    (None: the map ``env`` is bound to)."""
    key_reset, key_loop = jax.random.split(key)
    state0 = env.reset(world, key_reset)
    if model is not None:
        kept = (model.context_frames - 1) * model.context_stride + 1
        ring0 = jnp.zeros((kept, model.feature_dim))
    else:
        ring0 = jnp.zeros((1, 1))
    key_policy, key_loop = jax.random.split(key_loop)
    carry0 = (state0, ring0, jnp.int32(0), jnp.bool_(False), policy.init(key_policy))
    # batched from the first decision over episodes (key) and stacked checkpoints (params)
    carry0 = tie_to(carry0, jax.random.key_data(key), params)

    def _decide(carry, xs):
        state, ring, closest, done, pstate = carry
        t, key_t = xs
        # Expert and random never look: skip the render unless frames are recorded.
        looks = model is not None or nav.keep_frames
        frame = env.observe(world, state) if looks else None
        if model is not None:
            ring = _push(ring, model.encode_obs(params, frame[None])[0], t == 0)
        decided_at = env.pose(state)
        loc, z, probe = _localise(model, params, route, nav, frame, ring, decided_at, closest)
        command, cands, pstate = policy.act(params, z, state, pstate, key_t, route)
        stepped = _step(env, policy, world, state, decided_at, command, cands)
        # Freeze the world once the goal is reached: the episode is over.
        state = jax.tree_util.tree_map(lambda a, b: jnp.where(done, a, b), state, stepped)
        pose = env.pose(state)
        reached = navigator.goal_reached(pose, route.goal_pose, route.goal_tolerance)
        aim = decided_at[2] + policy.aim(cands) if policy.aim is not None else pose[2]
        out = {
            "poses": pose,
            "active": ~done,
            "closest": loc.closest,
            "subgoal": loc.subgoal,
            "distance": loc.distance,
            "probe_class": probe,
            "collisions_t": env.collisions(state),
            "command": command,
            "aim": aim,
            "candidates": cands if nav.keep_candidates else jnp.zeros((0,)),
            "frames": frame if nav.keep_frames else jnp.zeros((0,), jnp.uint8),
            "newly": reached & ~done,
        }
        return (state, ring, loc.closest, done | reached, pstate), out

    steps = jnp.arange(nav.num_decisions)
    xs = (steps, jax.random.split(key_loop, nav.num_decisions))
    (last, _, _, done, _), out = decision_loop(
        _decide, carry0, xs, nav.num_decisions, nav.decision_block, lambda c: c[3]
    )
    first_hit = jnp.argmax(out["newly"])
    return Trace(
        start_pose=env.pose(state0),
        poses=out["poses"],
        active=out["active"],
        closest=out["closest"],
        subgoal=out["subgoal"],
        distance=out["distance"],
        probe_class=out["probe_class"],
        collisions_t=out["collisions_t"],
        command=out["command"],
        aim=out["aim"],
        candidates=out["candidates"],
        frames=out["frames"],
        success=done,
        success_time=jnp.where(done, (first_hit + 1) * dt, jnp.inf),
        collisions=env.collisions(last),
    )


def make_evaluator(
    policy: Policy,
    env: EnvFns,
    model: ModelFns | None,
    nav: NavConfig,
    dt: float,
    stacked_params: bool = False,
    route_axis: bool = False,
) -> Callable[..., Trace]:
    """Jitted ``(params, route, keys [E], world=None) -> Trace [E, ...]`` (``[C, E, ...]`` if
    stacked).

    With ``stacked_params`` the params carry a leading checkpoint axis C and
    every checkpoint runs the same E episodes (paired comparison), in chunks of
    ``nav.episode_chunk // C`` (at least 1), so that no more than ``nav.episode_chunk``
    episodes run at once while C is at most that. ``route`` and ``world``
    are traced, so every route (padded to one node count) and world of equal shapes runs
    through the one compiled program. With ``route_axis`` they carry a leading route axis R
    (stacked), ``keys`` is [R, E] and the trace [R, E, ...]: the episodes of every route
    run side by side, in chunks of ``nav.episode_chunk`` over all R * E of them.
    """

    def episodes(params, route, keys, world=None, chunk=nav.episode_chunk):
        if route_axis:
            return _route_batch(params, route, keys, world, chunk)

        def one(k):
            return run_episode(policy, env, model, nav, dt, params, route, k, world)

        return chunked_vmap(one, keys, chunk)

    def _route_batch(params, routes, keys, worlds, chunk):
        r, e = keys.shape[:2]
        flat = keys.reshape((r * e,) + keys.shape[2:])

        def one(x):
            i, k = x
            pick = lambda t: jax.tree_util.tree_map(lambda a: a[i], t)  # noqa: E731
            return run_episode(policy, env, model, nav, dt, params, pick(routes), k, pick(worlds))

        out = chunked_vmap(one, (jnp.repeat(jnp.arange(r), e), flat), chunk)
        return jax.tree_util.tree_map(lambda y: y.reshape((r, e) + y.shape[1:]), out)

    if stacked_params:

        def per_checkpoint(params, route, keys, world=None):
            # nav.episode_chunk bounds the episodes simulated at once over every checkpoint:
            # C checkpoints run their chunks of episode_chunk // C side by side
            c = jax.tree_util.tree_leaves(params)[0].shape[0]
            chunk = max(1, nav.episode_chunk // c) if nav.episode_chunk else 0
            return jax.vmap(lambda p: episodes(p, route, keys, world, chunk))(params)

        return jax.jit(per_checkpoint)
    return jax.jit(episodes)
