"""The rows of an evaluation table: methods from checkpoints (their seeds), and the baselines.

A :class:`Method` is a label, a policy kind, per-seed params and the action statistics;
checkpoints of one method label are its training seeds (stacked where their shapes agree).
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

# Expert cruise speed (m/s) of the demonstrations: with the decision rate it gives the
# metres per frame when neither the checkpoint nor the config names the waypoint spacing.
_EXPERT_SPEED = 0.8


@dataclass(frozen=True)
class Method:
    """One row of the table: a label, a policy kind, and per-seed params (None without a model).

    ``run_cfg`` is the checkpoint's own config (for a baseline, the protocol's): evaluation
    reads its model values from it (network shapes, diffusion schedule), never deployment
    settings, which come from the protocol config (``runner.deployment_limits``).
    """

    label: str
    kind: str
    run_cfg: Any
    params: list[Any] | None
    action_stats: Any
    spacing: float


def waypoint_spacing(run_cfg: Any, meta: dict | None) -> float:
    """Metres per decoded waypoint unit: config, else checkpoint meta, else expert speed / rate."""
    if run_cfg.evaluate.metric_waypoint_spacing > 0:
        return float(run_cfg.evaluate.metric_waypoint_spacing)
    if meta and meta.get("metric_waypoint_spacing"):
        return float(meta["metric_waypoint_spacing"])
    if run_cfg.data.metric_spacing:
        return float(run_cfg.data.metric_spacing[0])
    return _EXPERT_SPEED / run_cfg.arena.decision_hz


def load_methods(paths: list[str], label: str | None = None) -> list[Method]:
    """Checkpoints -> methods; checkpoints of the same method label are its training seeds."""
    from orion_jax.config import from_dict
    from orion_jax.diffusion import ActionStats, action_stats_from_config
    from orion_jax.train.checkpoint import load_checkpoint

    groups: dict[str, list] = {}
    for path in paths:
        if not Path(path).is_file():
            raise FileNotFoundError(f"orion evaluate: no checkpoint file {path}")
        ckpt = load_checkpoint(path)
        cfg = from_dict(ckpt.config)
        name = label or ckpt.meta.get("method") or cfg.train.method
        params = ckpt.state["ema_params"] if "ema_params" in ckpt.state else ckpt.state["params"]
        probe = class_probe(ckpt.state)
        if probe is not None:
            params = {**params, "nc_probe": probe}
        stats = ckpt.action_stats or action_stats_from_config(cfg.diffusion)
        groups.setdefault(name, []).append((cfg, params, ActionStats(*stats), ckpt.meta))
    methods = []
    for name, runs in groups.items():
        cfg, _, stats, meta = runs[0]
        if any(r[0].model != cfg.model for r in runs):
            raise ValueError(f"checkpoints of method {name!r} have different model configs")
        if len({"nc_probe" in r[1] for r in runs}) > 1:  # stacked seeds need one structure
            runs = [
                (c, {k: v for k, v in p.items() if k != "nc_probe"}, s, m) for c, p, s, m in runs
            ]
        spacing = waypoint_spacing(cfg, meta)
        methods.append(Method(name, "model", cfg, [r[1] for r in runs], stats, spacing))
    return methods


def class_probe(state: dict) -> dict | None:
    """Nearest-class-mean probe {"mean" [C, D], "valid" [C]} from a checkpoint's class
    statistics (every training method keeps them at the NC site; a stage-2 run from a stage-1
    encoder goes on from that encoder's); None when fewer than two classes were ever seen."""
    stats = state.get("class_stats")
    if stats is None:
        return None
    count = np.asarray(stats["count"])
    if int((count > 0).sum()) < 2:
        return None
    return {"mean": np.asarray(stats["mean"], np.float32), "valid": count > 0}


def baseline_method(kind: str, run_cfg: Any) -> Method:
    """The expert (upper bound) or random (lower bound) method; no checkpoint needed."""
    from orion_jax.diffusion import action_stats_from_config

    stats = action_stats_from_config(run_cfg.diffusion)
    return Method(kind, kind, run_cfg, None, stats, waypoint_spacing(run_cfg, None))


# the model fields evaluation may set over what a checkpoint says: neither changes the
# parameters, only how the same network is computed
RUN_OPTIONS = ("compute_dtype", "depthwise_forward")


def with_run_options(method: Method, ev: Any) -> Method:
    """The method with ``evaluate.compute_dtype`` / ``evaluate.depthwise_forward`` of ``ev``
    (an EvalConfig) put over its checkpoint's model config; "" leaves a field as saved."""
    changes = {
        name: getattr(ev, name)
        for name in RUN_OPTIONS
        if getattr(ev, name) and getattr(method.run_cfg.model, name) != getattr(ev, name)
    }
    if not changes or method.params is None:
        return method
    from orion_jax.config import override
    from orion_jax.policy import check_config

    cfg = override(method.run_cfg, {f"model.{k}": v for k, v in changes.items()})
    try:
        check_config(cfg.model)
    except ValueError as err:
        given = ", ".join(f"evaluate.{k}={v!r}" for k, v in changes.items())
        raise ValueError(f"{given}: {err}") from None
    return replace(method, run_cfg=cfg)
