"""The arena source: batches rendered on device from expert pose tracks, no files read.

Same goal rules (``samplers.offset_from_uniform``; negatives from another map where the
tracks have several, see :func:`negative_elsewhere`), same sample
rows (``gnm.sample_rows``) and same label functions (``labels.sample_labels``, in jnp here) as
the disk source, so an arena episode exported to the GNM layout and read back gives the same
actions and labels for the same (track, t, goal) choices. Each sample draws its own
``random_render_params``; its context frames and goal image share them (one episode's look).
"""

from __future__ import annotations

from functools import partial
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from orion_jax.data import labels, samplers
from orion_jax.data.batch import Batch
from orion_jax.data.gnm import goal_min_offset, row_offset_pairs, sample_rows


class ArenaTracks(NamedTuple):
    """Expert pose tracks on device.

    poses [N, T, 3] float32 (x, y, yaw; padded past each length), lengths [N] int32,
    map_ids [N] int32 (index into the stacked scenes), rows [S, 3] int32 (track, t, largest
    goal offset) as ``gnm.sample_rows`` gives them, scale [] metric spacing x waypoint spacing.
    """

    poses: jax.Array
    lengths: jax.Array
    map_ids: jax.Array
    rows: jax.Array
    scale: jax.Array


def track_spacing(poses: np.ndarray, lengths: np.ndarray) -> float:
    """Mean distance (metres) between consecutive frames of the tracks."""
    steps = [np.linalg.norm(np.diff(p[:n, :2], axis=0), axis=-1) for p, n in zip(poses, lengths)]
    return float(np.concatenate(steps).mean())


def make_tracks(
    poses: np.ndarray,
    lengths: np.ndarray,
    map_ids: np.ndarray,
    data_cfg: Any,
    metric_spacing: float | None = None,
) -> ArenaTracks:
    """Host tracks (poses [N, T, 3], lengths [N], map ids [N]) -> :class:`ArenaTracks`.

    ``metric_spacing`` defaults to the tracks' mean step length; an exported copy must carry the
    same value as its ``metric_waypoint_spacing`` for the labels to agree.
    """
    poses, lengths = np.asarray(poses, np.float64), np.asarray(lengths, np.int64)
    need = (data_cfg.context_size + data_cfg.len_traj_pred) * data_cfg.waypoint_spacing + 1
    short = np.flatnonzero(lengths < need)
    if short.size:
        raise ValueError(f"tracks {short[:5].tolist()} are shorter than {need} frames")
    if not np.isfinite(poses[np.arange(poses.shape[1]) < lengths[:, None]]).all():
        raise ValueError("tracks hold NaN/inf poses")
    rows = [
        np.concatenate([np.full((len(r), 1), i), r], axis=1)
        for i, r in enumerate(sample_rows(int(n), data_cfg) for n in lengths)
    ]
    spacing = track_spacing(poses, lengths) if metric_spacing is None else metric_spacing
    return ArenaTracks(
        poses=jnp.asarray(poses, jnp.float32),
        lengths=jnp.asarray(lengths, jnp.int32),
        map_ids=jnp.asarray(map_ids, jnp.int32),
        rows=jnp.asarray(np.concatenate(rows), jnp.int32),
        scale=jnp.float32(spacing * data_cfg.waypoint_spacing),
    )


def draw_plan(key: jax.Array, tracks: ArenaTracks, batch_size: int, data_cfg: Any):
    """(track, t, goal track, goal t, offset, negative) [B] each, by the configured goal rule."""
    k_row, k_off, k_tr, k_t = jax.random.split(key, 4)
    row = tracks.rows[jax.random.randint(k_row, (batch_size,), 0, tracks.rows.shape[0])]
    traj, t, max_off = row[:, 0], row[:, 1], row[:, 2]
    offset = samplers.offset_from_uniform(
        jax.random.uniform(k_off, (batch_size,)), goal_min_offset(data_cfg), max_off
    )
    return _with_goals((k_tr, k_t), tracks, traj, t, offset, data_cfg)


def negative_elsewhere(u_traj, u_t, traj, tracks: ArenaTracks) -> tuple[jax.Array, jax.Array]:
    """A negative goal (track, frame) from elsewhere: a track on another map, any frame.

    Every episode on one map follows that map's one planned route, so "another track" of the
    same map shows the anchor's own route, perhaps a few steps ahead, under the negative's
    label (distance 20, no action). With one map only there is no elsewhere, and the goal is
    another track's frame (``samplers.negative_from_uniform``, the disk source's rule).
    """
    other_map = tracks.map_ids[None, :] != tracks.map_ids[traj][:, None]  # [B, N]
    count = other_map.sum(axis=1)
    pick = jnp.minimum((u_traj * count).astype(jnp.int32), jnp.maximum(count - 1, 0))
    # the pick-th track of another map: the first whose running count passes pick
    foreign = jnp.argmax(jnp.cumsum(other_map, axis=1) > pick[:, None], axis=1)
    same_map_traj, _ = samplers.negative_from_uniform(u_traj, u_t, traj, tracks.lengths)
    goal_traj = jnp.where(count > 0, foreign, same_map_traj).astype(traj.dtype)
    goal_t = (u_t * tracks.lengths[goal_traj]).astype(traj.dtype)
    return goal_traj, goal_t


def _with_goals(keys, tracks: ArenaTracks, traj, t, offset, data_cfg) -> samplers.SamplePlan:
    """The plan of anchors (traj, t) [B] with goal offsets [B]: offset 0 is a negative, whose
    goal is a frame from elsewhere (:func:`negative_elsewhere`; ``keys``: two keys, for the
    track and the frame)."""
    k_tr, k_t = keys
    negative = offset == 0
    neg_traj, neg_t = negative_elsewhere(
        jax.random.uniform(k_tr, traj.shape),
        jax.random.uniform(k_t, traj.shape),
        traj,
        tracks,
    )
    goal_traj = jnp.where(negative, neg_traj, traj)
    goal_t = jnp.where(negative, neg_t, t + offset * data_cfg.waypoint_spacing)
    return samplers.SamplePlan(traj, t, goal_traj, goal_t, offset, negative)


class ClassPools(NamedTuple):
    """Every real-goal (row, goal offset) pair the goal rule can draw from the tracks, grouped
    by class: pairs [P, 2] int32 (row into ``ArenaTracks.rows``, offset), sorted by class;
    start [C] and size [C] int32 of each present class's run of pairs; negative_rate []
    float32, the share of negatives the uniform rule draws (``samplers.negative_rate``; 0
    under ORION's rule)."""

    pairs: jax.Array
    start: jax.Array
    size: jax.Array
    negative_rate: jax.Array


def class_pools(tracks: ArenaTracks, edges, data_cfg, obj_cfg) -> ClassPools:
    """The :class:`ClassPools` of ``tracks`` (host work, once per source): each real-goal pair
    labelled by ``labels.sample_class``, as a batch's labels class it, in memory linear in the
    pairs (no waypoints are built). Negatives are no class of the balance (see
    :func:`draw_balanced_plan`)."""
    rows, poses = np.asarray(tracks.rows, np.int64), np.asarray(tracks.poses, np.float32)
    min_offset = goal_min_offset(data_cfg)
    row_ids, offsets = row_offset_pairs(rows[:, 2], min_offset)
    row_ids, offsets = row_ids[offsets != 0], offsets[offsets != 0]
    traj, t = rows[row_ids, 0], rows[row_ids, 1]
    ws = data_cfg.waypoint_spacing
    cls = labels.sample_class(
        pose=poses[traj, t],
        goal_pose=poses[traj, t + offsets * ws],
        negative=np.zeros(offsets.shape, bool),
        obj_cfg=obj_cfg,
        edges=np.asarray(edges),
    )
    order = np.argsort(cls, kind="stable")
    _, start, size = np.unique(cls[order], return_index=True, return_counts=True)
    pairs = np.stack([row_ids[order], offsets[order]], axis=1)
    return ClassPools(
        jnp.asarray(pairs, jnp.int32),
        jnp.asarray(start, jnp.int32),
        jnp.asarray(size, jnp.int32),
        jnp.float32(samplers.negative_rate(rows[:, 2], min_offset)),
    )


def draw_balanced_plan(
    key: jax.Array, tracks: ArenaTracks, pools: ClassPools, batch_size: int, data_cfg: Any
):
    """A plan whose classes are as even as possible (``data.balanced``, NC-ETF's class-balanced
    batches): the slots left after the negatives are shared evenly among the C present
    classes, the remainder going to distinct classes at random, so every class is in every
    batch when at least C slots are left; each slot draws a pair of its class uniformly (with
    replacement across batches).

    Negatives (offset 0; anchors uniform over rows, while the uniform rule's negatives lean
    towards rows near a track's end) take ``pools.negative_rate`` of the batch,
    rounded up or down at random to a whole count, as the disk source's
    ``samplers.balanced_plan``; with a rate of 0 the plan is what it was before negatives
    were kept out of the classes.
    """
    num = pools.start.shape[0]
    k_extra, k_order, k_pick, k_tr, k_t = jax.random.split(key, 5)
    whole = jnp.floor(pools.negative_rate * batch_size)
    # a key beside the five split above (split(key, 5) is kept as it was, so that plans
    # without negatives are the ones drawn before negatives left the classes)
    draw = jax.random.uniform(jax.random.fold_in(key, 5))
    n_neg = jnp.minimum(whole + (draw < pools.negative_rate * batch_size - whole), batch_size)
    n_real = batch_size - n_neg.astype(jnp.int32)
    # slot q < n_real: class q % C for the first (n_real // C) * C, then a class at random
    # without repeats; slot q >= n_real: a negative (-1). With n_real = batch_size this is
    # the array the draw always built.
    q = jnp.arange(batch_size)
    tiled = (n_real // num) * num
    extra_cls = jax.random.permutation(k_extra, num)[jnp.clip(q - tiled, 0, num - 1)]
    slots = jnp.where(q < tiled, q % num, jnp.where(q < n_real, extra_cls, -1))
    slots = jax.random.permutation(k_order, slots)
    cls = jnp.maximum(slots, 0)
    size = pools.size[cls]
    u = jax.random.uniform(k_pick, (batch_size,))
    within = jnp.minimum((u * size).astype(jnp.int32), size - 1)
    pair = pools.pairs[pools.start[cls] + within]
    negative = slots < 0
    num_rows = tracks.rows.shape[0]
    anchor = jnp.where(
        negative, jnp.minimum((u * num_rows).astype(jnp.int32), num_rows - 1), pair[:, 0]
    )
    offset = jnp.where(negative, 0, pair[:, 1])
    row = tracks.rows[anchor]
    return _with_goals((k_tr, k_t), tracks, row[:, 0], row[:, 1], offset, data_cfg)


def plan_labels(tracks: ArenaTracks, plan, edges, data_cfg, obj_cfg, diffusion_cfg) -> dict:
    """Labels of a plan (jnp, jittable): the same ``labels.sample_labels`` as the disk source."""
    ws, n = data_cfg.waypoint_spacing, data_cfg.len_traj_pred
    future_t = plan.t[:, None] + ws * jnp.arange(1, n + 1)
    return labels.sample_labels(
        pose=tracks.poses[plan.traj, plan.t],
        future_xy=tracks.poses[plan.traj[:, None], future_t, :2],
        goal_pose=tracks.poses[plan.goal_traj, plan.goal_t],
        offset=plan.offset,
        negative=plan.negative,
        scale=jnp.broadcast_to(tracks.scale, plan.t.shape),
        data_cfg=data_cfg,
        obj_cfg=obj_cfg,
        edges=jnp.asarray(edges),
        diffusion_cfg=diffusion_cfg,
    )


def _render_sample(key, scenes, tracks: ArenaTracks, traj, t, goal_traj, goal_t, cfg):
    """Context frames [C+1, S, S, 3] and goal image [S, S, 3] of one sample."""
    from orion_jax.arena import camera

    params = camera.random_render_params(key, cfg.data.render_strength)
    ws = cfg.data.waypoint_spacing
    frame_t = t + ws * jnp.arange(-cfg.data.context_size, 1)  # oldest first

    def draw(track, time):
        scene = jax.tree.map(lambda x: x[tracks.map_ids[track]], scenes)
        return camera.render(scene, tracks.poses[track, time], params, cfg.arena)

    obs = jax.vmap(draw, in_axes=(None, 0))(traj, frame_t)
    return obs, draw(goal_traj, goal_t)


@partial(jax.jit, static_argnames=("cfg", "batch_size"))
def arena_batch(
    key: jax.Array,
    tracks: ArenaTracks,
    scenes: Any,
    edges,
    cfg,
    batch_size: int,
    pools: ClassPools | None = None,
):
    """One :class:`Batch` of ``batch_size`` rendered on device (cfg: a RunConfig; scenes: the
    stacked ``camera.Scene`` of every map; edges [K+1] class edges in radians). With
    ``data.balanced`` the samples are drawn class-balanced from ``pools``
    (:func:`class_pools` of these tracks and edges)."""
    if cfg.arena.image_size != cfg.data.image_size:
        raise ValueError(
            f"arena.image_size {cfg.arena.image_size} != data.image_size {cfg.data.image_size}"
        )
    k_plan, k_render = jax.random.split(key)
    if cfg.data.balanced:
        if pools is None:
            raise ValueError("data.balanced: arena_batch needs the tracks' class_pools")
        plan = draw_balanced_plan(k_plan, tracks, pools, batch_size, cfg.data)
    else:
        plan = draw_plan(k_plan, tracks, batch_size, cfg.data)
    lab = plan_labels(tracks, plan, edges, cfg.data, cfg.objective, cfg.diffusion)
    render = partial(_render_sample, scenes=scenes, tracks=tracks, cfg=cfg)
    obs, goal = jax.vmap(lambda k, a, b, c, d: render(k, traj=a, t=b, goal_traj=c, goal_t=d))(
        jax.random.split(k_render, batch_size), plan.traj, plan.t, plan.goal_traj, plan.goal_t
    )
    return Batch(
        obs=obs,
        goal=goal,
        actions=lab["actions"],
        distance=lab["distance"],
        angle=lab["angle"],
        label=lab["label"],
        action_mask=lab["action_mask"],
        goal_mask=jnp.zeros((batch_size,), bool),
        negative=plan.negative,
        dataset_id=tracks.map_ids[plan.traj],
        traj_id=plan.traj.astype(jnp.int32),
    )
