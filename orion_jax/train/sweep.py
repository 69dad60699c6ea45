"""Sweeps: the variants of a sweep file (:mod:`orion_jax.train.grid`) trained group by group;
variants that share shapes train as one vmapped program.

Groups run one after another, and all variants of a group see the same batches. A
variant whose ``result.json`` exists is skipped on restart; an unfinished group resumes
from its partial checkpoint (:func:`partial_dir`, every ``train.ckpt_every`` steps).
"""

from __future__ import annotations

import hashlib
import json
import shutil
from dataclasses import replace
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from orion_jax.atomic import write_text
from orion_jax.choices import check_choice
from orion_jax.config import to_dict
from orion_jax.train import checkpoint as ckpt
from orion_jax.train.config import SWEEP_MODES
from orion_jax.train.divergence import check_finite
from orion_jax.train.grid import (  # finished: sweep.finished, as the tests and README name it
    Variant,
    finished,
    group_variants,
    load_sweep,
    stage2_variants,
    variant_checkpoint,
    with_data,
)
from orion_jax.train.loop import class_coverage_warning
from orion_jax.train.methods import get_method
from orion_jax.train.metric_log import MetricLog, SampleRate, scalar_metrics, write_json
from orion_jax.train.run_state import (
    frames_changed,
    hyper_meta,
    load_encoder_into,
    local_copy,
    resume_mismatch,
    source_meta,
    state_to_tree,
    tree_to_state,
)
from orion_jax.train.state import hyper_for, init_state, program_config
from orion_jax.train.steps import make_train_step
from orion_jax.versions import package_versions


def variant_step(step, mode: str):
    """``(states [V], batch, hypers [V]) -> (states, metrics [V])`` from a one-variant step.

    ``vmap`` batches the variants; ``map`` loops over them inside the program (lax.map).
    """
    check_choice("train.sweep_mode", mode, SWEEP_MODES)
    if mode == "vmap":
        return jax.vmap(step, in_axes=(0, None, 0))

    def mapped(states, batch, hypers):
        return jax.lax.map(lambda sh: step(sh[0], batch, sh[1]), (states, hypers))

    return mapped


def resolve_group(group: list[Variant], source: Any) -> list[Variant]:
    """The variants with ``train.epochs`` / ``optim.warmup_epochs`` turned into steps of the
    group's data (``sources.resolve_epochs``), their Hyper's length and warm-up to match."""
    from orion_jax.train.sources import resolve_epochs

    out = []
    for v in group:
        cfg = resolve_epochs(v.cfg, source)
        if cfg is not v.cfg:
            fresh = hyper_for(cfg, get_method(cfg.train.method))
            hyper = v.hyper._replace(total_steps=fresh.total_steps, warmup_steps=fresh.warmup_steps)
            v = replace(v, cfg=cfg, hyper=hyper)
        out.append(v)
    return out


def train_group(
    group: list[Variant],
    source: Any,
    out_dir: Path,
    progress: bool = True,
    mesh: Any = None,
    partial: Path | None = None,
) -> list[dict]:
    """Train the variants of one group together: one compiled step over the variant axis.

    With a ``mesh`` (``train.sharding.data_mesh()``) the variants' states are replicated over
    its devices; pair it with a ``ShardedSource`` so each batch is split along the data axis.
    ``partial`` is the folder of the group's partial checkpoints (default
    :func:`partial_dir` of ``group``; a sweep passes its whole group's, so the unfinished
    variants of a group cut short while finishing resume from it).
    """
    group = resolve_group(group, source)
    cfg = group[0].cfg
    method = get_method(cfg.train.method)
    keys = [jax.random.PRNGKey(v.cfg.train.seed) for v in group]
    if any(v.cfg.train.init_encoder for v in group):  # stage 2 after stage 1: one encoder each
        singles = [
            load_encoder_into(init_state(v.cfg, method, k), v.cfg.train.init_encoder)
            for v, k in zip(group, keys)
        ]
        state = jax.tree.map(lambda *xs: jnp.stack([jnp.asarray(x) for x in xs]), *singles)
    else:
        state = jax.vmap(lambda k: init_state(cfg, method, k))(jnp.stack(keys))
    hyper = jax.tree.map(lambda *xs: jnp.stack(xs), *[v.hyper for v in group])
    partial = partial or partial_dir(out_dir, group)
    ckpt.remove_stale_temps(partial)
    latest = ckpt.latest_checkpoint(partial)
    if latest is None:  # a group of other variants left unfinished is named, not resumed
        for note in other_partials(out_dir, partial, [v.name for v in group]):
            print(note, flush=True)
    else:
        state = _resume_group(latest, state, group, getattr(source, "data_digest", None))
        print(f"{len(group)} variants: resuming from {latest}", flush=True)
        if note := frames_changed(latest, source):
            print(note, flush=True)
    start = int(np.asarray(state.step).reshape(-1)[0])
    if mesh is not None:
        from orion_jax.train.sharding import replicate

        state, hyper = replicate(state, mesh), replicate(hyper, mesh)
    step_fn = jax.jit(
        variant_step(make_train_step(program_config(cfg), method), cfg.train.sweep_mode),
        donate_argnums=0,
    )
    dirs = [out_dir / v.name for v in group]
    loggers = []
    for d, v in zip(dirs, group):
        d.mkdir(parents=True, exist_ok=True)
        ckpt.remove_stale_temps(d)  # a final checkpoint, or a run file, a kill cut short
        write_json(d / "config.json", to_dict(v.cfg))
        loggers.append(MetricLog(d / "metrics.jsonl", start))
    meta = {
        "variants": [
            {"name": v.name, "config": to_dict(v.cfg), "hyper": hyper_meta(v.hyper)} for v in group
        ],
        **source_meta(source),
    }
    from tqdm.auto import tqdm

    total = cfg.train.steps
    bar = tqdm(total=total, initial=start, desc=f"{len(group)} variants", disable=not progress)
    metrics, last_rows = {}, [{} for _ in group]
    names = [v.name for v in group]
    pending = None  # the previous step's metrics, checked one step late (the device stays busy)

    def kept():  # the group's last good checkpoint, named when it diverges
        return ckpt.latest_checkpoint(partial) if partial.is_dir() else None

    rate = SampleRate(cfg.train.batch_size)
    for step in range(start, total):
        state, metrics = step_fn(state, source.batch(step), hyper)
        if pending is not None:
            check_finite(*pending, names, kept)
        pending = (step, metrics)
        done = step + 1
        logs = done % cfg.train.log_every == 0 or done == total
        rate.stepped(step == start, logs, metrics)
        if logs:
            check_finite(step, metrics, names, kept)
            host = jax.device_get(metrics)  # waits for the device: the interval's time is real
            # Samples one variant trained on per second; the group trains len(group) at once.
            per_variant = rate.lap()
            for i, lg in enumerate(loggers):
                row = jax.tree.map(lambda a, i=i: np.asarray(a)[i], host)
                last_rows[i] = {"step": done, **scalar_metrics(row), "samples_per_s": per_variant}
                lg.write(last_rows[i])
            loss = np.mean(np.asarray(host["loss/total"]))
            bar.set_postfix(loss=f"{loss:.4g}", sps=f"{per_variant * len(group):.0f}")
        if done % cfg.train.ckpt_every == 0 and done < total:  # after its log row
            check_finite(step, metrics, names, kept)  # the partial checkpoint stays good
            for lg in loggers:  # the rows of its steps on disk first
                lg.sync()
            tree = jax.tree.map(local_copy, state_to_tree(state))
            path = ckpt.checkpoint_path(partial, done)
            ckpt.save_checkpoint(path, tree, config=to_dict(cfg), meta=meta)
            ckpt.prune_checkpoints(partial, keep=2)
        bar.update(1)
    bar.close()
    for lg in loggers:  # before the final checkpoints, as before each partial one
        lg.sync()
    rows = _finish_group(group, state, last_rows, dirs, source)
    shutil.rmtree(partial, ignore_errors=True)  # each variant has its final checkpoint now
    return rows


def partial_dir(out_dir: Path, group: list[Variant]) -> Path:
    """Where a group's unfinished training keeps its checkpoints (every ``train.ckpt_every``
    steps, the stacked state of all its variants): named by its variants, so a restart
    asking for the same variants resumes there; removed once the group finishes."""
    names = json.dumps(sorted(v.name for v in group))
    return Path(out_dir) / f"_partial_{hashlib.sha1(names.encode()).hexdigest()[:12]}"


def other_partials(out_dir: Path, partial: Path, names: list[str]) -> list[str]:
    """A note for each partial folder in ``out_dir`` but ``partial`` whose newest checkpoint
    holds any of the variants ``names``: a group cut short before variants were added to or
    removed from the sweep file, which this group (named by its variants) does not resume."""
    notes = []
    for folder in sorted(Path(out_dir).glob("_partial_*")):
        latest = ckpt.latest_checkpoint(folder) if folder != Path(partial) else None
        if latest is None:
            continue
        try:
            theirs = [row["name"] for row in ckpt.read_header(latest)["meta"].get("variants", [])]
        except (ckpt.CheckpointError, OSError, KeyError, TypeError, AttributeError) as err:
            notes.append(f"note: {latest} does not read as a sweep group's checkpoint ({err})")
            continue
        if shared := [n for n in theirs if n in names]:
            notes.append(
                f"note: {folder} holds an unfinished group of {len(theirs)} variants at "
                f"{latest.name} ({', '.join(theirs)}), {len(shared)} of them in this group "
                f"of {len(names)}: the variants differ, so it is not resumed and this group "
                f"starts at step 0 (delete {folder} once it is no longer needed)"
            )
    return notes


def _resume_group(path: Path, state: Any, group: list[Variant], data_digest=None) -> Any:
    """The stacked state of ``group``'s variants from a partial checkpoint, each variant's
    row found by its name (the checkpoint may hold more variants, in another order), refused
    (naming the variant and field) where a variant's settings, or the data
    (``data_digest``), are no longer the ones it was trained with."""
    header = ckpt.read_header(path)
    rows = header["meta"].get("variants", [])
    names = [row["name"] for row in rows]
    stored = dict(zip(names, rows))
    for v in group:
        if v.name not in stored:
            raise ckpt.CheckpointError(f"{path} holds no variant {v.name!r}")
        row = stored[v.name]
        meta = {k: header["meta"].get(k) for k in ("data_dir", "data_digest")}
        meta["hyper"] = row["hyper"]
        if changed := resume_mismatch(row["config"], meta, v.cfg, v.hyper, (), data_digest):
            raise ckpt.CheckpointError(
                f"cannot resume sweep variant {v.name!r} from {path}: its settings differ "
                f"from the ones it was trained with: {'; '.join(changed)}. Restore the "
                f"sweep file, or delete {path.parent} to train the group from step 0"
            )
    template = jax.tree.map(
        lambda a: jax.ShapeDtypeStruct((len(names), *np.shape(a)[1:]), a.dtype),
        state_to_tree(state),
    )
    order = np.array([names.index(v.name) for v in group])
    loaded = ckpt.load_checkpoint(path, template=template).state
    return tree_to_state(jax.tree.map(lambda a: np.asarray(a)[order], loaded))


def _finish_group(group, state, last_rows, dirs, source) -> list[dict]:
    """Per variant: the final checkpoint, its training curves and ``result.json`` (the row of
    the results table: the last logged metrics, samples_per_s of the last log interval)."""
    from orion_jax.train.curves import plot_metrics  # matplotlib only when it draws

    rows = []
    stats = getattr(source, "action_stats", None)
    # on the host once: indexing each device leaf per variant would run (and compile) a
    # slice per leaf shape
    host = jax.tree.map(lambda a: np.asarray(local_copy(a)), state)
    for i, (v, d) in enumerate(zip(group, dirs)):
        single = jax.tree.map(lambda a, i=i: a[i], host)
        path = ckpt.checkpoint_path(d, v.cfg.train.steps)
        method = get_method(v.cfg.train.method)
        meta = {
            "method": method.name,
            "stage": method.stage,
            "variant": v.name,
            "cell": v.cell,
            **source_meta(source),
            "hyper": hyper_meta(v.hyper),
            "versions": package_versions(),
        }
        ckpt.save_checkpoint(
            path, state_to_tree(single), config=to_dict(v.cfg), action_stats=stats, meta=meta
        )
        # the variant's one checkpoint: any other there is an earlier sweep's (other steps),
        # which would outrank it as the folder's latest
        if old := ckpt.clear_checkpoints(d, keep=path):
            print(f"{d}: removed {len(old)} checkpoint(s) of an earlier sweep", flush=True)
        curves = plot_metrics(d / "metrics.jsonl", d / "curves.png") if v.cfg.train.curves else ""
        if warning := class_coverage_warning(single.class_stats.count, v.cfg, method):
            print(f"{v.name}: {warning}", flush=True)
        final = {k: x for k, x in last_rows[i].items() if k != "step"}
        row = {
            "variant": v.name,
            "method": v.cfg.train.method,
            "seed": v.cfg.train.seed,
            "onc_weights": np.asarray(v.hyper.onc_weights).tolist(),
            **final,
            "checkpoint": str(path),
            "curves": str(curves),
            "run_dir": str(d),
        }
        write_json(d / "result.json", row)
        rows.append(row)
    return rows


def run_sweep(
    path: str | Path,
    make_source,
    out_dir: str | Path | None = None,
    progress=True,
    mesh: Any = None,
    data: str | None = None,
    preset_name: str | None = None,
    overrides: dict[str, Any] | None = None,
    stage2_overrides: dict[str, Any] | None = None,
) -> list[dict]:
    """Run every unfinished variant of a sweep file; write ``results.json`` and ``results.md``.

    ``make_source(cfg)`` gives a variant group's batches (each variant's config already has
    its stage's goal rule, and ``data`` as its ``data.paths`` when given). With a ``mesh``
    every group's batches are split over its devices (one host). ``preset_name``,
    ``overrides`` and ``stage2_overrides`` go over the file's (:func:`grid.load_sweep`); a
    variant finished under other settings is refused (:func:`finished`)."""
    spec, variants = load_sweep(path, data, preset_name, overrides, stage2_overrides)
    out = Path(out_dir or spec.get("out_dir") or Path("runs") / Path(path).stem)
    out.mkdir(parents=True, exist_ok=True)
    _run_groups(variants, make_source, out, progress, mesh)
    if "stage2" in spec:
        second = with_data(stage2_variants(spec["stage2"], variants, out), data)
        _run_groups(second, make_source, out, progress, mesh)
        variants = variants + second  # one row per trained variant, stage 1 then stage 2
    rows = [json.loads((out / v.name / "result.json").read_text()) for v in variants]
    for row in rows:
        row["sweep_dir"] = str(out)
    write_text(out / "results.md", results_markdown(rows))
    write_json(out / "results.json", rows)  # last, as evaluate's results.json
    return rows


def _run_groups(variants: list[Variant], make_source, out: Path, progress: bool, mesh) -> None:
    for group in group_variants(variants):
        made = []  # the group's one source, made when first needed (its variants share data)

        def source(group=group, made=made):
            if not made:
                made.append(make_source(group[0].cfg))
            return made[0]

        def digest(source=source):
            return getattr(source(), "data_digest", None)

        todo = [v for v in group if not finished(v, out, digest)]
        if made:  # the data was read to check a finished variant: its frames are compared too
            left = {v.name for v in todo}
            for kept in (variant_checkpoint(out, v.name) for v in group if v.name not in left):
                if note := frames_changed(kept, made[0], reused=True):
                    print(note, flush=True)
        if todo:
            batches = source()
            if mesh is not None:
                from orion_jax.train.sharding import ShardedSource

                batches = ShardedSource(batches, mesh)
            partial = partial_dir(out, group)  # the whole group's, whichever part is left
            train_group(todo, batches, out, progress=progress, mesh=mesh, partial=partial)


def results_markdown(rows: list[dict]) -> str:
    """One table row per variant: final losses, NC diagnostics and training throughput (and
    the loss weights, where the variants' differ)."""
    cols = ["variant", "method", "seed"]
    if len({json.dumps(r.get("onc_weights")) for r in rows}) > 1:
        cols.append("onc_weights")
    losses = sorted({k for r in rows for k in r if k.startswith("loss/")})
    extra = losses + [k for k in _DIAG if any(k in r for r in rows)]
    lines = ["| " + " | ".join(cols + extra) + " |", "|" + "---|" * (len(cols) + len(extra))]
    for r in rows:
        cells = [_cell(r.get(c, "")) for c in cols] + [_num(r.get(c)) for c in extra]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


# Columns from the metrics every train step logs (``objectives.nc_diagnostics`` without nc1,
# which training leaves out for its compile time) and the sweep's own throughput.
_DIAG = ("violations", "cdnv_running", "etf_cos_gap", "orth_var", "feature_norm", "samples_per_s")


def _cell(v: Any) -> str:
    return ", ".join(f"{x:g}" for x in v) if isinstance(v, list) else str(v)


def _num(v: Any) -> str:
    return "" if v is None else f"{v:.4g}" if isinstance(v, float) else str(v)
