"""The training loop: resolved config, JSONL log, progress bar, checkpoints, resume, NaN stop."""

from __future__ import annotations

import os
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import jax
import numpy as np

from orion_jax.config import RunConfig, to_dict
from orion_jax.train import checkpoint as ckpt
from orion_jax.train.divergence import TrainingDiverged, check_finite  # noqa: F401 (its old home)
from orion_jax.train.methods import Method, configure_for_method, get_method
from orion_jax.train.metric_log import MetricLog, SampleRate, scalar_metrics, write_json
from orion_jax.train.run_state import (
    EARLIER_RUN,
    PENDING_EARLIER_RUN,
    check_encoder_outside,
    frames_changed,
    hyper_meta,
    load_encoder_into,
    local_copy,
    resume_mismatch,
    set_aside_earlier_run,
    source_meta,
    state_to_tree,
    tree_to_state,
)
from orion_jax.train.sharding import computed_on_process_zero, json_from_process_zero
from orion_jax.train.state import Hyper, TrainState, hyper_for, init_state
from orion_jax.train.steps import jitted_train_step
from orion_jax.versions import package_versions


@dataclass
class TrainResult:
    """What a finished run leaves behind."""

    state: TrainState
    run_dir: Path
    checkpoint: Path
    last_metrics: dict[str, float]


def train(
    cfg: RunConfig,
    source: Any,
    *,
    run_dir: str | os.PathLike | None = None,
    resume: bool = False,
    hyper: Hyper | None = None,
    progress: bool = True,
    stop_after: int | None = None,
    mesh: Any = None,
) -> TrainResult:
    """Train one variant for ``cfg.train.steps`` steps on ``source.batch(step)``.

    ``train.epochs`` / ``optim.warmup_epochs`` are turned into steps of ``source``'s data first
    (``sources.resolve_epochs``; the resolved config is the one saved). ``stop_after`` ends
    the run early (after that many steps of this call), as an interruption would, leaving the
    last checkpoint; ``resume`` continues from it. Process 0 alone writes logs and
    checkpoints (multi-host). With a ``mesh`` (``train.sharding.data_mesh()``) the state is
    replicated over its devices; pair it with a ``ShardedSource`` to split each batch.
    """
    from orion_jax.train.sources import resolve_epochs

    cfg = resolve_epochs(configure_for_method(cfg), source)
    method: Method = get_method(cfg.train.method)
    run_dir = Path(run_dir or cfg.train.out_dir)
    writer = jax.process_index() == 0  # one host writes logs and checkpoints
    if hyper is None:
        hyper = hyper_for(cfg, method)
    elif cfg.train.epochs > 0 or cfg.optim.warmup_epochs > 0:
        resolved = hyper_for(cfg, method)
        hyper = hyper._replace(total_steps=resolved.total_steps, warmup_steps=resolved.warmup_steps)
    if method.stage == 2 and cfg.train.init_encoder:
        check_encoder_outside(cfg.train.init_encoder, run_dir)
    state = init_state(cfg, method, jax.random.PRNGKey(cfg.train.seed))
    digest = getattr(source, "data_digest", None)  # the trajectories, checked on resume
    state, latest = _starting_state(state, cfg, method, hyper, run_dir, resume, digest)
    if writer and latest is not None and (note := frames_changed(latest, source)):
        print(note, flush=True)
    if writer:
        ckpt.remove_stale_temps(run_dir)
    # an earlier run's files, moved out of this run's way (run_state.set_aside_earlier_run)
    fresh = writer and latest is None
    set_aside, moved = set_aside_earlier_run(run_dir) if fresh else (None, False)
    if moved:
        print(
            f"{run_dir}: moved an earlier run's checkpoints, log and config.json to "
            f"{set_aside}/ (deleted once this run writes its first checkpoint; --resume "
            "continues a run instead)",
            flush=True,
        )
    elif set_aside is not None:
        print(
            f"{set_aside}/ holds an earlier run a fresh start set aside; it is deleted once "
            "this run writes its first checkpoint",
            flush=True,
        )
    if writer:  # after the resume check, so a refused resume leaves the run's config.json
        run_dir.mkdir(parents=True, exist_ok=True)
        write_json(run_dir / "config.json", to_dict(cfg))
    if mesh is not None:
        from orion_jax.train.sharding import replicate

        state, hyper = replicate(state, mesh), replicate(hyper, mesh)
    start = int(state.step)
    logger = MetricLog(run_dir / "metrics.jsonl", start if latest else 0) if writer else None
    step_fn = jitted_train_step(cfg, method)
    meta = {"method": method.name, "stage": method.stage, **source_meta(source)}
    meta |= {"hyper": hyper_meta(hyper), "versions": package_versions()}
    stats = getattr(source, "action_stats", None)

    def save(st: TrainState) -> Path:
        nonlocal set_aside
        path = ckpt.checkpoint_path(run_dir, int(st.step))
        if writer:
            logger.sync()  # the rows up to this step are on disk before the checkpoint is
            tree = jax.tree.map(local_copy, state_to_tree(st))
            ckpt.save_checkpoint(path, tree, config=to_dict(cfg), action_stats=stats, meta=meta)
            ckpt.prune_checkpoints(run_dir, keep=2)
            if set_aside is not None:  # this run has a checkpoint of its own now
                shutil.rmtree(set_aside, ignore_errors=True)
                set_aside = None
        return path

    total = cfg.train.steps
    end = total if stop_after is None else min(total, start + stop_after)
    bar = _progress(progress and writer, start, total, method.name)
    last_path, last_metrics = latest, {}

    def kept():  # this run's last good checkpoint (saved or resumed from), named if it diverges
        return last_path

    pending = None  # metrics of the previous step, read one step late to keep the device busy
    rate = SampleRate(cfg.train.batch_size)
    for step in range(start, end):
        batch = source.batch(step)
        state, metrics = step_fn(state, batch, hyper)
        if pending is not None:
            check_finite(*pending, kept=kept)
        pending = (step, metrics)
        done = step + 1
        logs = done % cfg.train.log_every == 0 or done == end
        rate.stepped(step == start, logs, metrics)
        if logs:
            check_finite(*pending, kept=kept)
            row = {"step": done, **scalar_metrics(metrics), "samples_per_s": rate.lap()}
            if logger is not None:
                logger.write(row)
            last_metrics = row
            bar.set_postfix(loss=f"{row['loss/total']:.4g}", sps=f"{row['samples_per_s']:.0f}")
        if done % cfg.train.ckpt_every == 0 or done == end:
            check_finite(*pending, kept=kept)
            last_path = save(state)
        bar.update(1)
    bar.close()
    if last_path is None:
        last_path = save(state)
    if not last_metrics and latest is not None:  # resumed where it had ended: its last row
        last_metrics = json_from_process_zero(logger.last_row() if logger is not None else {})
    if writer:
        if cfg.train.curves:
            _plot_curves(run_dir)
        counts = np.asarray(local_copy(state.class_stats.count))
        if warning := class_coverage_warning(counts, cfg, method):
            print(warning, flush=True)
    return TrainResult(state, run_dir, Path(last_path), last_metrics)


def _starting_state(
    state: TrainState,
    cfg: RunConfig,
    method: Method,
    hyper: Hyper,
    run_dir: Path,
    resume: bool,
    data_digest: str | None = None,
) -> tuple[TrainState, Path | None]:
    """(state, checkpoint resumed from or None): the run's last checkpoint when ``resume``
    finds one (refused, naming the fields, when its settings or its data, ``data_digest``,
    differ), else ``state`` with the stage-1 encoder loaded into it when the config names one.

    With several processes, process 0 alone reads (and checks) the checkpoint or the
    encoder, against its own working directory, and every process starts from its state
    (``sharding.computed_on_process_zero``), so the hosts cannot start from different steps;
    a refusal on process 0 stops every process (the others name process 0's reason)."""
    encoder = cfg.train.init_encoder if method.stage == 2 else ""

    def restored() -> tuple[TrainState, Path | None]:
        latest = ckpt.latest_checkpoint(run_dir) if resume else None
        aside, pending = run_dir / EARLIER_RUN, run_dir / PENDING_EARLIER_RUN
        if resume and pending.is_dir():  # a set-aside cut short: the log went first
            raise ckpt.CheckpointError(
                f"{pending}/ holds part of an earlier run that a fresh start was moving "
                "aside when it stopped (its log among them): move its files back into "
                f"{run_dir} to resume that run, or start without --resume (which finishes "
                "the move and deletes it at the new run's first checkpoint)"
            )
        if resume and latest is None and ckpt.latest_checkpoint(aside) is not None:
            raise ckpt.CheckpointError(
                f"no checkpoint in {run_dir} to resume, but {aside}/ holds an earlier run a "
                f"fresh start set aside: move its files back into {run_dir} to resume it, or "
                "start without --resume (which deletes it at the new run's first checkpoint)"
            )
        if resume and latest is None:  # a mistyped run folder would start over unnoticed
            print(f"no checkpoint in {run_dir} to resume; starting at step 0", flush=True)
        if latest is None:
            return (load_encoder_into(state, encoder) if encoder else state), None
        header = ckpt.read_header(latest)  # settings first: a shape error would hide them
        changed = resume_mismatch(header["config"], header["meta"], cfg, hyper, (), data_digest)
        if changed:
            raise ckpt.CheckpointError(
                f"cannot resume from {latest}: this run's settings differ from the ones it "
                "was trained with, so the resumed run would not continue that run: "
                + "; ".join(changed)
                + ". Give the same command as the first run (its config.json is in "
                f"{run_dir}) on the data it trained on, or train into another --out"
            )
        loaded = ckpt.load_checkpoint(latest, template=state_to_tree(state)).state
        print(f"resuming from {latest}", flush=True)
        return tree_to_state(loaded), latest

    if jax.process_count() == 1 or not (resume or encoder):  # nothing read: the same anywhere
        return restored()

    def on_process_zero():
        tree, latest = restored()
        return jax.tree.map(local_copy, tree), None if latest is None else str(latest)

    started, latest = computed_on_process_zero(
        on_process_zero,
        jax.tree.map(lambda x: np.asarray(local_copy(x)), state),
        lambda why: ckpt.CheckpointError(f"process 0 could not start the run: {why}"),
    )
    return started, None if latest is None else Path(latest)


def class_coverage_warning(counts: Any, cfg: RunConfig, method: Any) -> str | None:
    """A warning when a run with NC losses saw fewer than two of the K direction classes
    (``counts`` [C], the running class statistics' counts): its ordinal and CDNV terms had
    nothing to order or separate and are exactly 0, which reads like a perfect result."""
    if method.family not in ("onc", "nc-etf", "nc-joint"):  # ce and plain stage 2: none
        return None
    if cfg.objective.class_scheme != "ordinal":
        return None
    k = cfg.objective.num_bins
    seen = np.asarray(counts)[:k] > 0
    if int(seen.sum()) >= 2:
        return None
    return (
        f"warning: the training batches held {int(seen.sum())} of the {k} direction classes "
        f"(class counts {np.asarray(counts).astype(int).tolist()}): the NC terms had nothing "
        "to order or separate; check objective.num_bins / objective.bin_scheme against the "
        "data (orion data stats --stage 1)"
    )


def _progress(enabled: bool, start: int, total: int, name: str):
    from tqdm.auto import tqdm

    return tqdm(
        total=total, initial=start, desc=name, disable=not enabled, unit="step", dynamic_ncols=True
    )


def _plot_curves(run_dir: Path) -> None:
    from orion_jax.train.curves import plot_metrics

    path = run_dir / "metrics.jsonl"
    if path.exists() and path.stat().st_size:
        plot_metrics(path, run_dir / "curves.png")
