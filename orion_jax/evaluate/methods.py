"""The rows of an evaluation table: methods from checkpoints (their seeds), and the baselines.

A :class:`Method` is a label, a policy kind, per-seed params and the action statistics;
checkpoints of one method label are its training seeds (stacked where their shapes agree).
Methods whose networks agree in everything the evaluator compiles (:func:`stack_methods`)
run as one: their checkpoints stacked on the same leading axis as seeds.
"""

from __future__ import annotations

from dataclasses import dataclass, fields, replace
from pathlib import Path
from typing import Any, NamedTuple

import jax
import numpy as np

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


def waypoint_spacing(run_cfg: Any, meta: dict | None) -> float:
    """Metres per decoded waypoint unit: config, else checkpoint meta, else expert speed / rate."""
    if run_cfg.evaluate.metric_waypoint_spacing > 0:
        return float(run_cfg.evaluate.metric_waypoint_spacing)
    if meta and meta.get("metric_waypoint_spacing"):
        return float(meta["metric_waypoint_spacing"])
    if run_cfg.data.metric_spacing:
        return float(run_cfg.data.metric_spacing[0])
    return _EXPERT_SPEED / run_cfg.arena.decision_hz


def checkpoint_label(meta: dict, method: str) -> str:
    """A checkpoint's default table label: its method, or for a sweep checkpoint its grid
    cell without the seed (``meta["cell"]``): the seeds of one cell are one method's seeds,
    other cells (e.g. stage-2 runs from different stage-1 encoders) rows of their own."""
    return str(meta.get("cell") or method)


# Config fields that may differ between the training seeds of one method: the seeds
# themselves, where a run wrote its files, and how a run was computed (the same maths and
# the same evaluated network; fields that change the evaluated program, such as
# model.trunk_norm, are compared with the network). ``train.init_encoder`` is a path per
# seed; whether a run had one is compared. A run length in epochs resolves to steps per
# run (data.seed can change the data's size), so train.steps is then not compared.
SEED_FREE = frozenset(
    {
        "train.seed",
        "data.seed",
        "train.out_dir",
        "train.init_encoder",
        "train.log_every",
        "train.ckpt_every",
        "train.sweep_mode",
        "data.num_threads",
        "data.prefetch",
        "data.cache_dir",
        "diffusion.sampler_unroll",
        "model.depthwise_grad",
        "model.remat",
    }
)
# fields naming files, compared as resolved paths (one file named relatively and absolutely)
_PATHS = ("data.paths", "data.split_file")
# sections of a checkpoint's config that describe its training (evaluate.* is deployment)
_TRAINED = ("train", "optim", "objective", "data", "model", "diffusion", "arena")


class _Run(NamedTuple):
    """One checkpoint of a method: its config, policy params, action stats, meta, file, and
    the training step it was saved at (None when its state has no step)."""

    cfg: Any
    params: Any
    stats: Any
    meta: dict
    path: str
    step: int | None


def training_differences(a: Any, b: Any) -> list[str]:
    """``"field: x vs y"`` for each training setting in which two run configs differ, the
    :data:`SEED_FREE` fields left out (an init encoder is compared by its presence)."""
    from orion_jax.config import flatten

    fa, fb = flatten(a), flatten(b)
    free = set(SEED_FREE)
    if lengths_in_epochs(a, b):
        free.add("train.steps")
    if a.optim.warmup_epochs > 0 and a.optim.warmup_epochs == b.optim.warmup_epochs:
        free.add("optim.warmup_steps")
    for k in _PATHS:
        fa[k], fb[k] = _resolved(fa[k]), _resolved(fb[k])
    out = [
        f"{k}: {fa[k]!r} vs {fb.get(k)!r}"
        for k in fa
        if k.split(".")[0] in _TRAINED and k not in free and fa[k] != fb.get(k)
    ]
    if bool(a.train.init_encoder) != bool(b.train.init_encoder):
        said = {True: "a stage-1 encoder", False: "none"}
        out.append(
            f"train.init_encoder: {said[bool(a.train.init_encoder)]} vs "
            f"{said[bool(b.train.init_encoder)]}"
        )
    return out


def lengths_in_epochs(a: Any, b: Any) -> bool:
    """Whether two runs set one length in epochs (their ``train.steps`` then resolved from
    their own data's size, so they are compared by epochs and their last checkpoints)."""
    return a.train.epochs > 0 and a.train.epochs == b.train.epochs


def _resolved(paths: Any) -> Any:
    """Path text(s) as absolute paths (relative ones against the working directory)."""
    if isinstance(paths, (list, tuple)):
        return [_resolved(p) for p in paths]
    return str(Path(paths).resolve()) if paths else paths


def _check_seeds(name: str, runs: list[_Run]) -> None:
    """ValueError naming both files where two checkpoints of one label cannot be two training
    seeds of one method: one file twice, one training seed twice (e.g. two checkpoints of one
    run), runs trained otherwise (:func:`training_differences`, e.g. other steps or loss
    weights), or checkpoints saved at other training steps."""
    seen: dict = {}
    for run in runs:
        where = Path(run.path).resolve()
        if where in seen:
            raise ValueError(f"checkpoint {run.path} is given twice for method {name!r}")
        seen[where] = run.path
    by_seed: dict = {}
    for run in runs:
        if (seed := run.cfg.train.seed) in by_seed:
            raise ValueError(
                f"checkpoints {by_seed[seed]} and {run.path} are both seed {seed} of method "
                f"{name!r}: a method's checkpoints are its training seeds, one run each (pass "
                "one checkpoint per run, or evaluate the others in a call of their own)"
            )
        by_seed[seed] = run.path
    first = runs[0]
    net = evaluated_model(first.cfg.model)  # seeds run one program: one network as evaluated
    for run in runs[1:]:
        if (other := evaluated_model(run.cfg.model)) != net:
            differ = [
                f"model.{k.name} ({getattr(net, k.name)!r} vs {getattr(other, k.name)!r})"
                for k in fields(net)
                if getattr(other, k.name) != getattr(net, k.name)
            ]
            raise ValueError(
                f"checkpoints of method {name!r} are its seeds but differ "
                f"in {', '.join(differ)}: {first.path} against {run.path}"
            )
        if run.cfg.arena.image_size != first.cfg.arena.image_size:
            raise ValueError(
                f"checkpoints of method {name!r} are its seeds but differ in arena.image_size: "
                f"{first.path} has {first.cfg.arena.image_size}, {run.path} "
                f"{run.cfg.arena.image_size}"
            )
        apart = training_differences(first.cfg, run.cfg) + _hyper_differences(first, run)
        if first.meta.get("method") != run.meta.get("method"):
            apart.insert(0, f"method: {first.meta.get('method')!r} vs {run.meta.get('method')!r}")
        if lengths_in_epochs(first.cfg, run.cfg):  # steps per run: only each run's last
            if not (_final(first) and _final(run)):
                apart.append(
                    f"saved at step: {first.step} of {first.cfg.train.steps} vs {run.step} of "
                    f"{run.cfg.train.steps} (a length in epochs: only each run's last "
                    "checkpoint compares)"
                )
        elif first.step != run.step:
            apart.append(f"saved at step: {first.step} vs {run.step}")
        if apart:
            raise ValueError(
                f"checkpoints {first.path} and {run.path} are seeds of method {name!r} but "
                f"were not trained alike ({'; '.join(apart)}): seeds of one method differ "
                "only in their seeds, outputs and how they were computed (evaluate.methods."
                "SEED_FREE). Give each run its own label (--label once per checkpoint) or "
                "evaluate it in a call of its own"
            )


def _hyper_differences(a: _Run, b: _Run) -> list[str]:
    """The traced hyperparameters two checkpoints' metas record (a sweep variant's loss
    weights and learning-rate scale are there, not in its config) where they differ; for
    checkpoints written before session 19 (no ``hyper``), their sweep cells when both have
    one."""
    ha, hb = a.meta.get("hyper"), b.meta.get("hyper")
    if ha is not None and hb is not None:
        return [f"hyper.{k}: {ha[k]} vs {hb.get(k)}" for k in ha if ha[k] != hb.get(k)]
    ca, cb = a.meta.get("cell"), b.meta.get("cell")
    if ca and cb and ca != cb:
        return [f"cell: {ca!r} vs {cb!r}"]
    return []


def _final(run: _Run) -> bool:
    """Whether a checkpoint was saved at its run's last step."""
    return run.step is not None and run.step == run.cfg.train.steps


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


def load_methods(paths: list[str], label: str | list[str] | None = None) -> list[Method]:
    """Checkpoints -> methods; checkpoints of the same method label are its training seeds
    (:func:`checkpoint_label`, or ``label``: one for all, or one per checkpoint,
    :func:`checkpoint_labels`), checked to be distinct runs of one network trained alike
    (:func:`_check_seeds`). Stage-1 checkpoints (an encoder without a policy) are refused."""
    from orion_jax.config import from_dict
    from orion_jax.diffusion import ActionStats, action_stats_from_config
    from orion_jax.train.checkpoint import load_checkpoint
    from orion_jax.train.methods import checkpoint_stage

    groups: dict[str, list[_Run]] = {}  # label -> its seeds' runs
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
        probe = class_probe(ckpt.state)
        if probe is not None:
            params = {**params, "nc_probe": probe}
        stats = ActionStats(*(ckpt.action_stats or action_stats_from_config(cfg.diffusion)))
        step = int(np.asarray(ckpt.state["step"])) if "step" in ckpt.state else None
        groups.setdefault(name, []).append(_Run(cfg, params, stats, ckpt.meta, path, step))
    methods = []
    for name, runs in groups.items():
        _check_seeds(name, runs)
        if len({"nc_probe" in r.params for r in runs}) > 1:  # stacked seeds need one structure
            runs = [
                r._replace(params={k: v for k, v in r.params.items() if k != "nc_probe"})
                for r in runs
            ]
        first = runs[0]
        spacing = waypoint_spacing(first.cfg, first.meta)
        methods.append(
            Method(name, "model", first.cfg, [r.params for r in runs], first.stats, spacing)
        )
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


# the model fields only training reads: dropout and drop-connect rates (the evaluator runs the
# network deterministically), and how the backward pass is computed (filter gradients,
# rematerialisation); checkpoints that differ only in these run one compiled evaluator
TRAIN_ONLY = ("drop_connect", "encoder_dropout", "dropout", "depthwise_grad", "remat")


def evaluated_model(model_cfg: Any) -> Any:
    """``model_cfg`` with the :data:`TRAIN_ONLY` fields at their defaults: what evaluation
    compiles of a network."""
    defaults = type(model_cfg)()
    return replace(model_cfg, **{k: getattr(defaults, k) for k in TRAIN_ONLY})


def program_key(method: Method) -> tuple | None:
    """What the evaluator of ``method`` compiles in, besides its params' shapes: the policy
    kind, network (:func:`evaluated_model`) and diffusion configs, action statistics and
    waypoint spacing (None for a baseline, which has no params to stack)."""
    if method.params is None:
        return None
    stats = tuple(tuple(np.asarray(a, np.float64).ravel().tolist()) for a in method.action_stats)
    cfg = method.run_cfg
    return (method.kind, evaluated_model(cfg.model), cfg.diffusion, stats, float(method.spacing))


def program_tag(method: Method) -> tuple:
    """A hashable tag of the jitted evaluator ``method`` runs: :func:`program_key` and the
    structure, shapes and dtypes of each seed's params (a baseline's tag holds its label).
    Methods with one tag run one evaluator, and so one compiled program, each with its own
    params."""
    key = program_key(method)
    if key is None:
        return ("baseline", method.label)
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
