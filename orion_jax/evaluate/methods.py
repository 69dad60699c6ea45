"""The rows of an evaluation table: methods from checkpoints (their seeds), and the baselines.

A :class:`Method` is a label, a policy kind, per-seed params and the action statistics;
checkpoints of one method label are its training seeds (stacked where their shapes agree).
Methods whose networks agree in everything the evaluator compiles (:func:`stack_methods`)
run as one: their checkpoints stacked on the same leading axis as seeds.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import jax
import numpy as np

from orion_jax.evaluate.config import evaluated_model

# Expert cruise speed (m/s) of the demonstrations: with the decision rate it gives the
# metres per frame when neither the checkpoint nor the config names the waypoint spacing.
_EXPERT_SPEED = 0.8


@dataclass(frozen=True)
class Method:
    """One row of the table: a label, a policy kind, and per-seed params (None without a model).

    ``run_cfg`` is the checkpoint's own config (for a baseline, the protocol's): evaluation
    reads its model values from it (network shapes, diffusion schedule), never deployment
    settings, which come from the protocol config (``programs.deployment_limits``).
    """

    label: str
    kind: str
    run_cfg: Any
    params: list[Any] | None
    action_stats: Any
    spacing: float
    data_hz: float | None = None  # frame rate of the training data (checkpoint meta), if known
    # the class probe of its traces' probe_class (evaluate.probes): "" (none), "nearest class
    # mean" (its class statistics) or "linear (FILE)" (fitted by orion geometry)
    probe: str = ""


def waypoint_spacing(run_cfg: Any, meta: dict | None) -> float:
    """Metres per decoded waypoint unit: ``evaluate.metric_waypoint_spacing`` when set, else
    the metres between frames (checkpoint meta, else ``data.metric_spacing``, else expert
    speed / decision rate) times the frames between waypoints (``data.waypoint_spacing``: the
    training targets were divided by both, REFERENCE sec. 1)."""
    if run_cfg.evaluate.metric_waypoint_spacing > 0:
        return float(run_cfg.evaluate.metric_waypoint_spacing)
    if meta and meta.get("metric_waypoint_spacing"):
        per_frame = float(meta["metric_waypoint_spacing"])
    elif run_cfg.data.metric_spacing:
        per_frame = float(run_cfg.data.metric_spacing[0])
    else:
        per_frame = _EXPERT_SPEED / run_cfg.arena.decision_hz
    return per_frame * run_cfg.data.waypoint_spacing


def checkpoint_label(meta: dict, method: str) -> str:
    """A checkpoint's default table label: its method, or for a sweep checkpoint its grid
    cell without the seed (``meta["cell"]``): the seeds of one cell are one method's seeds,
    other cells (e.g. stage-2 runs from different stage-1 encoders) rows of their own."""
    return str(meta.get("cell") or method)


def checkpoint_labels(paths: list[str], label: str | list[str] | None) -> list[str | None]:
    """One table label per checkpoint (None: its default, :func:`checkpoint_label`) from
    ``label``: None, one label for every checkpoint, or a list of one per checkpoint."""
    if label is None or isinstance(label, str):
        return [label] * len(paths)
    labels = list(label)
    if len(labels) == 1:
        return labels * len(paths)
    if len(labels) != len(paths):
        raise ValueError(
            f"--label given {len(labels)} times for {len(paths)} checkpoints: give it once "
            "(every checkpoint) or once per checkpoint, in their order"
        )
    return labels


def load_methods(
    paths: list[str],
    label: str | list[str] | None = None,
    linear_probes: list[str] | None = None,
) -> list[Method]:
    """Checkpoints -> methods; checkpoints of the same method label are its training seeds
    (:func:`checkpoint_label`, or ``label``: one for all, or one per checkpoint,
    :func:`checkpoint_labels`), checked to be distinct runs of one network trained alike
    (``evaluate.seeds.check_seeds``). Stage-1 checkpoints (an encoder without a policy)
    are refused.

    The class probe of the traces is each checkpoint's nearest class mean, or with
    ``linear_probes`` (files ``orion geometry`` wrote, ``--linear-probe``) the linear probe
    fitted on its weights, which every checkpoint must then have (ProbeError naming it)."""
    from orion_jax.config import from_dict
    from orion_jax.diffusion import ActionStats, action_stats_from_config
    from orion_jax.evaluate.probes import load_probe_files, probe_for
    from orion_jax.evaluate.seeds import Run, check_seeds
    from orion_jax.objectives import num_classes
    from orion_jax.train.checkpoint import load_checkpoint
    from orion_jax.train.methods import checkpoint_stage

    fitted = load_probe_files(linear_probes or [])
    rule = f"linear ({', '.join(map(str, linear_probes))})" if linear_probes else ""
    groups: dict[str, list[Run]] = {}  # label -> its seeds' runs
    for path, given in zip(paths, checkpoint_labels(paths, label), strict=True):
        if not Path(path).is_file():
            raise FileNotFoundError(f"orion evaluate: no checkpoint file {path}")
        ckpt = load_checkpoint(path)
        if checkpoint_stage(ckpt.meta) == 1:
            raise ValueError(
                f"{path} is a stage-1 checkpoint (the goal encoder alone); orion evaluate "
                f"drives stage-2 policies: train one from it with orion train --init-encoder "
                f"{path}"
            )
        cfg = from_dict(ckpt.config)
        name = given or checkpoint_label(ckpt.meta, ckpt.meta.get("method") or cfg.train.method)
        params = ckpt.state["ema_params"] if "ema_params" in ckpt.state else ckpt.state["params"]
        if linear_probes:
            dims = (cfg.model.encoding_size, num_classes(cfg.objective))
            params = {**params, "nc_probe": probe_for(fitted, params, path, dims)}
        elif (probe := class_probe(ckpt.state)) is not None:
            params = {**params, "nc_probe": probe}
        stats = ActionStats(*(ckpt.action_stats or action_stats_from_config(cfg.diffusion)))
        step = int(np.asarray(ckpt.state["step"])) if "step" in ckpt.state else None
        groups.setdefault(name, []).append(Run(cfg, params, stats, ckpt.meta, path, step))
    methods = []
    for name, runs in groups.items():
        check_seeds(name, runs)
        if len({"nc_probe" in r.params for r in runs}) > 1:  # stacked seeds need one structure
            runs = [
                r._replace(params={k: v for k, v in r.params.items() if k != "nc_probe"})
                for r in runs
            ]
        first = runs[0]
        spacing = waypoint_spacing(first.cfg, first.meta)
        # the seeds' data rate (check_seeds refused seeds that name two): any that names one
        rate = next((float(r.meta["data_hz"]) for r in runs if r.meta.get("data_hz")), None)
        params = [r.params for r in runs]
        probe = (rule or "nearest class mean") if "nc_probe" in first.params else ""
        methods.append(Method(name, "model", first.cfg, params, first.stats, spacing, rate, probe))
    return methods


def class_probe(state: dict) -> dict | None:
    """The nearest-class-mean probe (``evaluate.probes.nearest_mean_probe``, linear) of a
    checkpoint's class statistics (every training method keeps them at the NC site; a stage-2
    run from a stage-1 encoder goes on from that encoder's); None when fewer than two classes
    were ever seen."""
    from orion_jax.evaluate.probes import nearest_mean_probe

    stats = state.get("class_stats")
    if stats is None:
        return None
    count = np.asarray(stats["count"])
    if int((count > 0).sum()) < 2:
        return None
    return nearest_mean_probe(np.asarray(stats["mean"]), count > 0)


def baseline_method(kind: str, run_cfg: Any) -> Method:
    """The expert (upper bound) or random (lower bound) method; no checkpoint needed."""
    from orion_jax.diffusion import action_stats_from_config

    stats = action_stats_from_config(run_cfg.diffusion)
    # one frame per waypoint whatever data.waypoint_spacing the protocol config (in the CLI
    # the first checkpoint's) holds: a baseline's row must not depend on the checkpoints
    own = replace(run_cfg, data=replace(run_cfg.data, waypoint_spacing=1))
    return Method(kind, kind, run_cfg, None, stats, waypoint_spacing(own, None))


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

    try:  # either check names the evaluate.* field the user set, not the model.* one
        cfg = override(method.run_cfg, {f"model.{k}": v for k, v in changes.items()})
        check_config(cfg.model)
    except ValueError as err:
        given = ", ".join(f"evaluate.{k}={v!r}" for k, v in changes.items())
        raise ValueError(f"{given}: {err}") from None
    return replace(method, run_cfg=cfg)


def _signature(tree: Any) -> tuple:
    """A pytree's structure and each leaf's (shape, dtype), hashable; read without copying
    device arrays to the host."""
    leaves, treedef = jax.tree_util.tree_flatten(tree)
    return treedef, tuple((np.shape(x), _dtype(x)) for x in leaves)


def _dtype(x: Any) -> str:
    """A leaf's dtype (``np.result_type`` for Python scalars)."""
    return str(x.dtype) if hasattr(x, "dtype") else str(np.result_type(x))


def same_shapes(trees: list[Any]) -> bool:
    """Whether the pytrees have one structure and equal leaf shapes and dtypes (so stack)."""
    shapes = [_signature(t) for t in trees]
    return all(s == shapes[0] for s in shapes[1:])


def _compiled_in(method: Method) -> tuple:
    """The policy kind, network (:func:`evaluated_model`) and diffusion configs, action
    statistics, waypoint spacing and context stride (``data.waypoint_spacing``, the frames
    between context frames) of ``method``: what its evaluator compiles in."""
    stats = tuple(tuple(np.asarray(a, np.float64).ravel().tolist()) for a in method.action_stats)
    cfg = method.run_cfg
    model = evaluated_model(cfg.model)
    stride = int(cfg.data.waypoint_spacing)
    return (method.kind, model, cfg.diffusion, stats, float(method.spacing), stride)


def program_key(method: Method) -> tuple | None:
    """What the evaluator of ``method`` compiles in, besides its params' shapes
    (:func:`_compiled_in`); None for a baseline, which has no params to stack."""
    if method.params is None:
        return None
    return _compiled_in(method)


def program_tag(method: Method) -> tuple:
    """A hashable tag of the jitted evaluator ``method`` runs: :func:`program_key` and the
    structure, shapes and dtypes of each seed's params; a baseline's holds its label and what
    its evaluator compiles in (the sampler's shapes and the action statistics, which a
    ``runner.ProgramCache`` keeps programs by across calls). Methods with one tag run one
    evaluator, and so one compiled program, each with its own params."""
    key = program_key(method)
    if key is None:
        return ("baseline", method.label, _compiled_in(method))
    return (key, tuple(_signature(p) for p in method.params))


def stack_methods(methods: list[Method]) -> list[tuple[Method, tuple[Method, ...]]]:
    """Methods grouped into the programs that run them: (program method, its members).

    Methods with params whose evaluators would compile the same program (:func:`program_key`)
    and whose params all have one shape join one program method, labelled "a+b" (with "+"
    appended while another method has that label), whose params are every member's seeds in
    order; others (baselines, or a network that differs) are their own program. The order is
    the first member's. :func:`split_members` turns the program's per-seed traces back into
    each member's.
    """
    groups: list[tuple[tuple | None, list[Method]]] = []  # (program key, members)
    for m in methods:
        key = program_key(m)
        for k, g in groups:
            if key is not None and k == key and same_shapes(g[0].params + m.params):
                g.append(m)
                break
        else:
            groups.append((key, [m]))
    programs, taken = [], {m.label for m in methods}
    for _, g in groups:
        if len(g) == 1:
            programs.append((g[0], (g[0],)))
            continue
        label = "+".join(m.label for m in g)
        while label in taken:  # a given label may already read "a+b": programs need their own
            label += "+"
        taken.add(label)
        params = [p for m in g for p in m.params]
        programs.append((replace(g[0], label=label, params=params), tuple(g)))
    return programs


def split_members(traces: list[Any], members: tuple[Method, ...]) -> dict[str, list[Any]]:
    """A program's per-seed traces -> {member label: its seeds' traces}."""
    out, start = {}, 0
    for m in members:
        n = len(m.params or [None])
        out[m.label] = traces[start : start + n]
        start += n
    if start != len(traces):
        raise ValueError(f"{len(traces)} traces for members with {start} seeds in all")
    return out
