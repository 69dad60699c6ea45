"""The disk source: decode JPEGs on background threads into :class:`Batch` es, with prefetch.

Determinism: the epoch's samples and goals are fixed up front from (seed, epoch) by
``samplers``; worker threads only decode and label fixed slices of that plan, and batches are
yielded in plan order, so the stream is the same for any thread count.
"""

from __future__ import annotations

import collections
import dataclasses
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from orion_jax.data import labels, samplers
from orion_jax.data.batch import Batch
from orion_jax.data.frames import decode_jpeg
from orion_jax.data.gnm import SampleIndex, build_index, pose_at


def centre_crop(image: np.ndarray, aspect: float) -> np.ndarray:
    """The largest centred crop of ``image`` [H, W, C] whose width / height is ``aspect``."""
    h, w = image.shape[:2]
    if w > h * aspect:
        cw = int(round(h * aspect))
        x0 = (w - cw) // 2
        return image[:, x0 : x0 + cw]
    ch = int(round(w / aspect))
    y0 = (h - ch) // 2
    return image[y0 : y0 + ch]


def load_frame(path: str | Path, image_size: int, aspect: float) -> np.ndarray:
    """One JPEG -> RGB uint8 [S, S, 3]: centre crop to ``aspect``, then area resize."""
    image = cv2.resize(
        centre_crop(decode_jpeg(path), aspect),
        (image_size, image_size),
        interpolation=cv2.INTER_AREA,
    )
    return np.ascontiguousarray(image[..., ::-1])


@dataclasses.dataclass(frozen=True)
class DiskSource:
    """A split of datasets on disk with everything needed to label it (see ``disk_source``)."""

    index: SampleIndex
    data: Any  # DataConfig
    objective: Any  # ObjectiveConfig
    diffusion: Any  # DiffusionConfig
    edges: np.ndarray  # [K+1] class edges, radians


def disk_source(cfg: Any, split: str = "train", edges: np.ndarray | None = None) -> DiskSource:
    """The disk source of ``split`` for a RunConfig; pass the train split's ``edges`` to label a
    test split with k-means bins fitted on train."""
    index = build_index(cfg.data, split)
    if edges is None:
        edges = samplers.index_edges(index, cfg.data, cfg.objective)
    return DiskSource(index, cfg.data, cfg.objective, cfg.diffusion, np.asarray(edges))


def epoch_plan(source: DiskSource, batch_size: int, epoch: int, seed: int | None = None):
    """The fixed sample plan of one epoch (uniform or class-balanced per ``data.balanced``)."""
    seed = source.data.seed if seed is None else seed
    if source.data.balanced:
        return samplers.balanced_plan(
            source.index, batch_size, seed, epoch, source.data, source.objective, source.edges
        )
    return samplers.uniform_plan(
        source.index, batch_size, seed, epoch, source.data.waypoint_spacing
    )


def plan_labels(source: DiskSource, plan: samplers.SamplePlan) -> dict[str, np.ndarray]:
    """Labels of every sample of a plan (or a slice of one), from poses only."""
    idx, ws, n = source.index, source.data.waypoint_spacing, source.data.len_traj_pred
    future_t = plan.t[:, None] + ws * np.arange(1, n + 1)
    late = (future_t[:, -1] >= idx.traj_len[plan.traj]) | (
        plan.goal_t >= idx.traj_len[plan.goal_traj]
    )
    if late.any():
        i = int(np.flatnonzero(late)[0])
        # the trajectory that is too short: the anchor's (waypoints) or the goal's
        short = plan.traj[i] if future_t[i, -1] >= idx.traj_len[plan.traj[i]] else plan.goal_traj[i]
        raise ValueError(f"plan reaches past the end of {idx.traj_dirs[short]}")
    out = labels.sample_labels(
        pose=pose_at(idx, plan.traj, plan.t),
        future_xy=pose_at(idx, plan.traj[:, None], future_t)[..., :2],
        goal_pose=pose_at(idx, plan.goal_traj, plan.goal_t),
        offset=plan.offset,
        negative=plan.negative,
        scale=idx.scale[plan.traj],
        data_cfg=source.data,
        obj_cfg=source.objective,
        edges=source.edges,
        diffusion_cfg=source.diffusion,
    )
    return {k: np.asarray(v) for k, v in out.items()}


def _frame_path(idx: SampleIndex, traj: int, t: int) -> str:
    return f"{idx.traj_dirs[traj]}/{int(t)}.jpg"


def assemble_batch(source: DiskSource, plan: samplers.SamplePlan) -> Batch:
    """Decode and label one batch (a slice of a plan) into a host :class:`Batch`."""
    d, idx = source.data, source.index
    steps = d.waypoint_spacing * np.arange(-d.context_size, 1)  # oldest first
    decoded: dict[str, np.ndarray] = {}  # a frame in several samples' contexts decodes once

    def frame(traj, t):
        path = _frame_path(idx, traj, t)
        if path not in decoded:
            decoded[path] = load_frame(path, d.image_size, d.aspect)
        return decoded[path]

    obs = np.stack([[frame(tr, t + s) for s in steps] for tr, t in zip(plan.traj, plan.t)])
    goal = np.stack([frame(tr, t) for tr, t in zip(plan.goal_traj, plan.goal_t)])
    lab = plan_labels(source, plan)
    return Batch(
        obs=obs,
        goal=goal,
        actions=lab["actions"].astype(np.float32),
        distance=lab["distance"].astype(np.float32),
        angle=lab["angle"].astype(np.float32),
        label=lab["label"].astype(np.int32),
        action_mask=lab["action_mask"].astype(bool),
        goal_mask=np.zeros(len(plan.t), bool),
        negative=np.asarray(plan.negative, bool),
        dataset_id=idx.traj_dataset[plan.traj].astype(np.int32),
        traj_id=np.asarray(plan.traj, np.int32),
    )


def iterate_epoch(
    source: DiskSource,
    batch_size: int,
    epoch: int = 0,
    num_threads: int | None = None,
    prefetch: int | None = None,
    seed: int | None = None,
    start_batch: int = 0,
    drop_last: bool = False,
) -> Iterator[Batch]:
    """The batches of one epoch in plan order; ``num_threads`` decoders (0 = this thread) keep
    ``num_threads + prefetch`` batches in flight. ``start_batch`` skips the first batches
    without decoding them; ``drop_last`` leaves out a final short batch (fixed jit shapes)."""
    slices = _epoch_slices(source, batch_size, epoch, seed, drop_last)[start_batch:]
    threads = source.data.num_threads if num_threads is None else num_threads
    ahead = source.data.prefetch if prefetch is None else prefetch
    if threads <= 0:
        for s in slices:
            yield assemble_batch(source, s)
        return
    pool = ThreadPoolExecutor(max_workers=threads, thread_name_prefix="orion-decode")
    pending: collections.deque = collections.deque()
    ended = False
    try:
        for s in slices:
            pending.append(pool.submit(assemble_batch, source, s))
            if len(pending) >= threads + ahead:
                yield pending.popleft().result()
        while pending:
            yield pending.popleft().result()
        ended = True
    finally:
        # a consumer that stops early, a decode error or Ctrl-C does not wait for the batches
        # being decoded (they finish on their threads, which then exit) nor start the rest
        pool.shutdown(wait=ended, cancel_futures=True)


def _epoch_slices(source: DiskSource, batch_size: int, epoch: int, seed, drop_last: bool) -> list:
    plan = epoch_plan(source, batch_size, epoch, seed)
    slices = [
        samplers.SamplePlan(*(a[i : i + batch_size] for a in plan))
        for i in range(0, len(plan.t), batch_size)
    ]
    if drop_last:
        slices = [s for s in slices if len(s.t) == batch_size]
    return slices


def iterate_batches(
    source: DiskSource,
    batch_size: int,
    seed: int | None = None,
    start_step: int = 0,
    drop_last: bool = False,
    **kw,
):
    """Endless batches, epoch after epoch (each with its own plan), from global batch
    ``start_step`` on: the same sequence as iterating from 0 and dropping that many."""
    if start_step and not drop_last:
        raise ValueError("iterate_batches: start_step needs drop_last=True (equal epoch lengths)")
    # either plan is num_samples // batch_size whole batches (samplers): counted, not built
    per_epoch = source.index.num_samples // batch_size if drop_last else 0
    if drop_last and per_epoch == 0:
        raise ValueError(f"iterate_batches: an epoch holds fewer than {batch_size} samples")
    epoch, skip = divmod(start_step, per_epoch) if per_epoch else (0, 0)
    while True:
        yield from iterate_epoch(
            source, batch_size, epoch, seed=seed, start_batch=skip, drop_last=drop_last, **kw
        )
        epoch, skip = epoch + 1, 0
