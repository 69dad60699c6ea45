"""Every evaluated method behind one interface: trajectories or a command per decision.

A :class:`Policy` is a name plus pure per-episode ``init`` / ``act`` (and ``track``) functions::

    init(key) -> pstate
    act(params, z [D], env_state, pstate, key, route) -> (command [2] = (v, omega),
                                                         candidates [S, H, 2] m, pstate)
    track(candidates, decided_at [3], pose [3], elapsed s) -> command [2]
    aim(candidates) -> robot-frame bearing (rad) of the followed waypoint

``track`` is what a control rate faster than the decision rate (``arena.control_hz``) runs at
each control tick: the followed waypoint re-targeted from the current pose
(:func:`controller.tracking_control`); at the decision's own pose it is ``act``'s command.
The expert has none: its follower steers at the decision rate and its command is held.
``aim`` is what ``evaluate.jerk_heading=aim`` measures heading jerk on (the direction the
policy chose, before the Husky's turn-rate limit); the expert has none either (its aim is
then its heading after the decision).

``z`` is the navigator's context for the subgoal (ignored by expert and random);
``route`` the episode's ``rollout.Route`` (traced; the expert follows its ``expert_path``,
the others ignore it); ``pstate`` is the policy's own memory (the expert's follower
state, an empty array for the others); candidates are robot-frame waypoints in metres
(sample 0 is the one followed) and are what the overlays draw.

- ``diffusion``: NoMaD, ``num_samples`` trajectories x T denoising steps (REFERENCE sec. 6);
- ``regression``: ViNT's waypoint head (one candidate);
- ``expert``: the arena's privileged path follower (upper bound);
- ``random``: uniform normalised deltas through the same decoding (lower bound).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from orion_jax.evaluate.controller import pd_control, tracking_control, waypoint_bearing

POLICY_KINDS = ("model", "diffusion", "regression", "expert", "random")


class Policy(NamedTuple):
    """A method: ``uses_model`` says whether it needs params and the localiser's distance head."""

    name: str
    uses_model: bool
    init: Callable[[jax.Array], Any]
    act: Callable[..., tuple[jax.Array, jax.Array, Any]]
    track: Callable[..., jax.Array] | None = None  # None: the command is held per decision
    aim: Callable[[jax.Array], jax.Array] | None = None  # None: no waypoint (the expert)


def _stateless(key: jax.Array) -> jax.Array:
    return jnp.zeros((0,))


class Limits(NamedTuple):
    """What turns a waypoint into a command: decision period, Husky limits, waypoint index."""

    dt: float
    max_v: float
    max_omega: float
    waypoint_index: int
    spacing: float  # metres per waypoint-spacing unit of the decoded actions
    tick: float = 0.0  # control period (s) when the controller runs faster than decisions


def _decode(nactions: jax.Array, stats: Any, spacing: float) -> jax.Array:
    from orion_jax.diffusion import unnormalize_actions

    return unnormalize_actions(nactions, stats) * spacing


def _followed(cands: jax.Array, lim: Limits) -> jax.Array:
    """The waypoint the controller follows: sample 0's at ``waypoint_index`` [2]."""
    return cands[0, lim.waypoint_index]


def _command(cands: jax.Array, lim: Limits) -> jax.Array:
    return pd_control(_followed(cands, lim), lim.dt, lim.max_v, lim.max_omega)


def _aim(lim: Limits) -> Callable[[jax.Array], jax.Array]:
    """``aim`` for the waypoint policies: the bearing of sample 0's waypoint, robot frame,
    read as :func:`controller.pd_control` reads it (a waypoint at the origin, which stops
    the robot, aims straight ahead)."""

    def aim(cands):
        return waypoint_bearing(_followed(cands, lim))

    return aim


def _tracker(lim: Limits) -> Callable[..., jax.Array]:
    """``track`` for the waypoint policies: sample 0's waypoint, re-targeted at each tick."""
    tick = lim.tick if lim.tick > 0 else lim.dt

    def track(cands, decided_at, pose, elapsed):
        return tracking_control(
            _followed(cands, lim), decided_at, pose, elapsed, lim.dt, tick, lim.max_v, lim.max_omega
        )

    return track


def diffusion_policy(model_cfg: Any, diff_cfg: Any, stats: Any, lim: Limits) -> Policy:
    """NoMaD: DDPM samples conditioned on z, follow sample 0's waypoint ``waypoint_index``."""
    from orion_jax import policy

    def act(params, z, env_state, pstate, key, route):
        nact = policy.sample_actions(params, model_cfg, diff_cfg, z[None], key)[0]
        cands = _decode(nact, stats, lim.spacing)
        return _command(cands, lim), cands, pstate

    return Policy("diffusion", True, _stateless, act, _tracker(lim), _aim(lim))


def regression_policy(model_cfg: Any, stats: Any, lim: Limits) -> Policy:
    """ViNT: the regression head's waypoints (normalised deltas) decoded like NoMaD's."""
    from orion_jax import policy

    def act(params, z, env_state, pstate, key, route):
        cands = _decode(policy.predict_actions(params, model_cfg, z[None]), stats, lim.spacing)
        return _command(cands, lim), cands, pstate

    return Policy("regression", True, _stateless, act, _tracker(lim), _aim(lim))


def random_policy(stats: Any, lim: Limits, num_samples: int, horizon: int) -> Policy:
    """Lower bound: uniform normalised deltas in [-1, 1], decoded and controlled as a sample."""

    def act(params, z, env_state, pstate, key, route):
        nact = jax.random.uniform(key, (num_samples, horizon, 2), minval=-1.0, maxval=1.0)
        cands = _decode(nact, stats, lim.spacing)
        return _command(cands, lim), cands, pstate

    return Policy("random", False, _stateless, act, _tracker(lim), _aim(lim))


def expert_policy(
    expert_init: Callable[[jax.Array], Any],
    expert_step: Callable[[Any, Any, Any], tuple[jax.Array, Any]],
    horizon: int,
) -> Policy:
    """Upper bound: ``expert_step(env_state, pstate, path) -> ((v, omega), pstate)`` on the true
    state, ``path`` being the route's ``expert_path`` (traced, so routes share the program)."""

    def act(params, z, env_state, pstate, key, route):
        command, pstate = expert_step(env_state, pstate, route.expert_path)
        return jnp.asarray(command, jnp.float32), jnp.zeros((1, horizon, 2)), pstate

    return Policy("expert", False, expert_init, act)


def make_policy(
    kind: str,
    run_cfg: Any,
    stats: Any,
    lim: Limits,
    expert: tuple[Callable, Callable] | None = None,
) -> Policy:
    """The policy named ``kind`` (``model`` picks diffusion or regression from model.policy)."""
    if kind == "model":
        kind = {"nomad": "diffusion", "vint": "regression"}.get(run_cfg.model.policy, "")
        if not kind:
            raise ValueError(f"model.policy {run_cfg.model.policy!r} is not 'nomad' or 'vint'")
    if kind == "diffusion":
        return diffusion_policy(run_cfg.model, run_cfg.diffusion, stats, lim)
    if kind == "regression":
        return regression_policy(run_cfg.model, stats, lim)
    if kind == "random":
        return random_policy(stats, lim, run_cfg.diffusion.num_samples, run_cfg.model.horizon)
    if kind == "expert":
        if expert is None:
            raise ValueError("the expert policy needs the arena's expert (init, step) functions")
        return expert_policy(*expert, run_cfg.model.horizon)
    raise ValueError(f"unknown policy {kind!r}; choose one of {', '.join(POLICY_KINDS)}")
