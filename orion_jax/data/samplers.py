"""Which samples an epoch visits, decided up front from the seed (threads only decode).

The goal rules are written once over uniform draws ``u`` so that the disk source (numpy RNG)
and the arena source (jax RNG, under jit) apply the same rule:
  NoMaD (stage 2): offset uniform in 0..min(max_goal_dist, steps left); offset 0 is a negative,
    a random frame of another trajectory (REFERENCE sec. 2).
  ORION (stage 1): offset uniform in min_goal_dist..min(max_goal_dist, steps left), same
    trajectory, no negatives (paper Sec. 4.1: goals 3-20 steps ahead).
"""

from __future__ import annotations

from typing import Any, NamedTuple

import numpy as np

from orion_jax.data import labels
from orion_jax.data.gnm import SampleIndex, goal_pairs, pose_at


class SamplePlan(NamedTuple):
    """One epoch's samples in batch order, all [S] int64 (negative: bool)."""

    traj: np.ndarray
    t: np.ndarray
    goal_traj: np.ndarray
    goal_t: np.ndarray
    offset: np.ndarray
    negative: np.ndarray


def offset_from_uniform(u: Any, min_offset: Any, max_offset: Any) -> Any:
    """Goal offset uniform in [min_offset, max_offset] from u in [0, 1) (numpy or jnp)."""
    span = max_offset - min_offset + 1
    return min_offset + (u * span).astype(max_offset.dtype) % span


def negative_from_uniform(u_traj: Any, u_t: Any, traj: Any, traj_len: Any) -> tuple[Any, Any]:
    """A negative goal (trajectory, frame): another trajectory when there is one, any frame."""
    n = traj_len.shape[0]
    other = (traj + 1 + (u_traj * max(n - 1, 1)).astype(traj.dtype)) % n
    goal_traj = other if n > 1 else traj
    goal_t = (u_t * traj_len[goal_traj]).astype(traj.dtype)
    return goal_traj, goal_t


def negative_rate(max_offsets: Any, min_offset: int) -> float:
    """The share of negatives the goal rule draws when rows are drawn uniformly: each row r
    draws its offset uniformly from min_offset..max_offsets[r], and offset 0 is a negative."""
    if min_offset > 0:
        return 0.0
    return float(np.mean(1.0 / (np.asarray(max_offsets, np.float64) - min_offset + 1)))


def _resolve(index: SampleIndex, rows: np.ndarray, offsets: np.ndarray, rng, ws: int):
    traj, t = index.rows[rows, 0], index.rows[rows, 1]
    negative = offsets == 0
    neg_traj, neg_t = negative_from_uniform(
        rng.random(len(rows)), rng.random(len(rows)), traj, index.traj_len
    )
    goal_traj = np.where(negative, neg_traj, traj)
    goal_t = np.where(negative, neg_t, t + offsets * ws)
    return SamplePlan(traj, t, goal_traj, goal_t, offsets, negative)


def uniform_plan(index: SampleIndex, batch_size: int, seed: int, epoch: int, ws: int) -> SamplePlan:
    """Every sample once in a seeded order, goals drawn by the index's rule; whole batches only."""
    rng = np.random.default_rng([seed, epoch])
    n = (index.num_samples // batch_size) * batch_size
    if n == 0:
        raise ValueError(f"{index.num_samples} samples do not fill one batch of {batch_size}")
    rows = rng.permutation(index.num_samples)[:n]
    offsets = offset_from_uniform(rng.random(n), index.min_offset, index.rows[rows, 2])
    return _resolve(index, rows, offsets, rng, ws)


def pair_classes(index: SampleIndex, rows, offsets, cfg: Any, obj_cfg: Any, edges) -> np.ndarray:
    """Class [P] of each (row, offset) pair; negatives (offset 0) get K (REPO: -1)."""
    traj, t = index.rows[rows, 0], index.rows[rows, 1]
    goal_t = np.minimum(t + offsets * cfg.waypoint_spacing, index.traj_len[traj] - 1)
    pose, goal = pose_at(index, traj, t), pose_at(index, traj, goal_t)
    return labels.sample_class(pose, goal, offsets == 0, obj_cfg, edges)


def pair_angles(index: SampleIndex, ws: int) -> np.ndarray:
    """Goal-relative angles [P] of every real (non-negative) goal pair the rule can draw."""
    rows, offsets = goal_pairs(index)
    rows, offsets = rows[offsets > 0], offsets[offsets > 0]
    traj, t = index.rows[rows, 0], index.rows[rows, 1]
    goal = pose_at(index, traj, t + offsets * ws)
    return labels.goal_angle(pose_at(index, traj, t), goal[:, :2])


def index_edges(index: SampleIndex, cfg: Any, obj_cfg: Any) -> np.ndarray:
    """Class edges [K+1] for ``obj_cfg`` (k-means ones fitted to this index's angles)."""
    from orion_jax.objectives import class_edges

    angles = pair_angles(index, cfg.waypoint_spacing) if obj_cfg.bin_scheme == "kmeans" else None
    return np.asarray(class_edges(obj_cfg, angles), np.float64)


def balanced_plan(
    index: SampleIndex, batch_size: int, seed: int, epoch: int, cfg: Any, obj_cfg: Any, edges
) -> SamplePlan:
    """Batches whose classes are as even as possible: every present class in every batch
    when the slots left after the negatives are at least the number of classes (NC-ETF's
    class-balanced batches).

    The classes are those of real goals. Negatives (NoMaD's offset 0) are no class of the
    balance: each batch holds them at the share the uniform rule draws
    (:func:`negative_rate`, rounded up or down at random to a whole count), and the other
    slots are balanced; a negative's anchor is any sample row, cycled in a seeded order
    (the uniform rule's negatives lean towards rows near a trajectory's end, which have fewer
    offsets to draw). Without negatives (ORION's rule) the plan is what it always was.
    """
    rng = np.random.default_rng([seed, epoch, 1])
    rows, offsets = goal_pairs(index)
    cls = pair_classes(index, rows, offsets, cfg, obj_cfg, edges)
    real = offsets != 0
    present = np.unique(cls[real])
    pools = [rng.permutation(np.flatnonzero(real & (cls == c))) for c in present]
    num_batches = index.num_samples // batch_size
    if num_batches == 0:
        raise ValueError(f"{index.num_samples} samples do not fill one batch of {batch_size}")
    rate = negative_rate(index.rows[:, 2], index.min_offset)
    negatives = rng.permutation(np.flatnonzero(~real)) if rate > 0 else None
    picks, cursor, neg_cursor = [], np.zeros(len(present), np.int64), 0
    for _ in range(num_batches):
        n_neg = 0
        if negatives is not None:
            whole, part = divmod(rate * batch_size, 1.0)
            n_neg = min(int(whole) + int(rng.random() < part), batch_size)
        base, extra = divmod(batch_size - n_neg, len(present))
        counts = np.full(len(present), base)
        counts[rng.choice(len(present), extra, replace=False)] += 1
        batch = []
        for c, k in enumerate(counts):
            take = (cursor[c] + np.arange(k)) % len(pools[c])  # cycle through the class pool
            batch.append(pools[c][take])
            cursor[c] += k
        if n_neg:
            batch.append(negatives[(neg_cursor + np.arange(n_neg)) % len(negatives)])
            neg_cursor += n_neg
        picks.append(rng.permutation(np.concatenate(batch)))
    chosen = np.concatenate(picks)
    return _resolve(index, rows[chosen], offsets[chosen], rng, cfg.waypoint_spacing)
