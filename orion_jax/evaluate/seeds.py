"""Which checkpoints of one table label can be that method's training seeds: distinct runs
of one evaluated network, trained alike but for their seeds (:func:`check_seeds`)."""

from __future__ import annotations

from dataclasses import fields
from pathlib import Path
from typing import Any, NamedTuple

from orion_jax.config import NOT_TRAINED_ON, files_named, flatten
from orion_jax.evaluate.config import evaluated_model

# Config fields that may differ between the training seeds of one method: the seeds
# themselves, where a run wrote its files, and how a run was computed (the same maths and
# the same evaluated network; fields that change the evaluated program, such as
# model.trunk_norm, are compared with the network). ``train.init_encoder`` is a path per
# seed; whether a run had one is compared. A run length in epochs resolves to steps per
# run (data.seed can change the data's size), so train.steps is then not compared.
SEED_FREE = NOT_TRAINED_ON | {"train.seed", "data.seed", "train.init_encoder"}
# fields naming files, compared as resolved paths (one file named relatively and absolutely)
_PATHS = ("data.paths", "data.split_file")
# sections of a checkpoint's config that describe its training (evaluate.* is deployment)
_TRAINED = ("train", "optim", "objective", "data", "model", "diffusion", "arena")


class Run(NamedTuple):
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
    fa, fb = flatten(a), flatten(b)
    free = set(SEED_FREE)
    if lengths_in_epochs(a, b):
        free.add("train.steps")
    if a.optim.warmup_epochs > 0 and a.optim.warmup_epochs == b.optim.warmup_epochs:
        free.add("optim.warmup_steps")
    for k in _PATHS:
        fa[k], fb[k] = files_named(fa[k]), files_named(fb[k])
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


def check_seeds(name: str, runs: list[Run]) -> None:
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
        rates = first.meta.get("data_hz"), run.meta.get("data_hz")
        if None not in rates and rates[0] != rates[1]:  # data recorded at other frame rates
            apart.append(f"data_hz: {rates[0]} vs {rates[1]}")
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
                "only in their seeds, outputs and how they were computed (evaluate.seeds."
                "SEED_FREE). Give each run its own label (--label once per checkpoint) or "
                "evaluate it in a call of its own"
            )


def _hyper_differences(a: Run, b: Run) -> list[str]:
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


def _final(run: Run) -> bool:
    """Whether a checkpoint was saved at its run's last step."""
    return run.step is not None and run.step == run.cfg.train.steps
