"""Closed-loop evaluation: navigator, controller, policies, batched rollout, metrics, reports.

Light modules are imported here; the arena-bound driver lives in
:mod:`orion_jax.evaluate.runner` (imported on use, it pulls in MuJoCo).
"""

from orion_jax.evaluate.controller import pd_control
from orion_jax.evaluate.metrics import (
    METRICS,
    batch_metrics,
    contact_events,
    episode_metrics,
    heading_jerk,
    progress,
    success,
    visited_nodes,
    wrap_degrees,
)
from orion_jax.evaluate.navigator import (
    Localisation,
    goal_reached,
    localise,
    model_distances,
    oracle_distances,
    robot_to_world,
    window,
)
from orion_jax.evaluate.policies import POLICY_KINDS, Limits, Policy, make_policy
from orion_jax.evaluate.report import (
    bootstrap_ci,
    build_results,
    route_environment,
    summarize,
    to_markdown,
    write_report,
)
from orion_jax.evaluate.rollout import (
    EnvFns,
    ModelFns,
    NavConfig,
    Route,
    Trace,
    make_evaluator,
    model_fns_from_policy,
    run_episode,
)

__all__ = [
    "METRICS",
    "POLICY_KINDS",
    "EnvFns",
    "Limits",
    "Localisation",
    "ModelFns",
    "NavConfig",
    "Policy",
    "Route",
    "Trace",
    "batch_metrics",
    "bootstrap_ci",
    "build_results",
    "contact_events",
    "episode_metrics",
    "goal_reached",
    "heading_jerk",
    "localise",
    "make_evaluator",
    "make_policy",
    "model_distances",
    "model_fns_from_policy",
    "oracle_distances",
    "pd_control",
    "progress",
    "robot_to_world",
    "route_environment",
    "run_episode",
    "success",
    "summarize",
    "to_markdown",
    "visited_nodes",
    "window",
    "wrap_degrees",
    "write_report",
]
