"""The one batch structure that every sample source produces."""

from __future__ import annotations

from typing import Any

import flax.struct
import jax
import numpy as np


@flax.struct.dataclass
class Batch:
    """A training batch (a pytree; leaves are numpy arrays on the host or jax arrays on device).

    Fields (B = batch size, C = context_size, S = image_size, N = len_traj_pred):
      obs          [B, C+1, S, S, 3] uint8   observation context t-C..t, oldest first
      goal         [B, S, S, 3] uint8        goal image
      actions      [B, N, 2] float32         future waypoints t+1..t+N in the robot frame at t,
                                             divided by metric spacing x waypoint spacing, turned
                                             into per-step deltas and normalised to [-1, 1]
      distance     [B] float32               temporal distance to the goal in steps (frames /
                                             waypoint_spacing); negatives carry max_goal_dist
      angle        [B] float32               goal-relative angle alpha in [-pi, pi), + = left
      label        [B] int32                 goal-relative class (0 far right .. K-1 far left,
                                             K out of view), or the REPO orthant in [0, 8)
      action_mask  [B] bool                  the action label is valid (3 < d < 20, real goal)
      goal_mask    [B] bool                  True hides the goal (drawn by the trainer, p=0.5)
      negative     [B] bool                  the goal is from another trajectory (NoMaD's
                                             offset 0): no action label, no direction class
      dataset_id   [B] int32                 which dataset folder (disk) or map (arena)
      traj_id      [B] int32                 which trajectory the observation context is from
                                             (disk: its index in the split; arena: the track)
    """

    obs: Any
    goal: Any
    actions: Any
    distance: Any
    angle: Any
    label: Any
    action_mask: Any
    goal_mask: Any
    negative: Any
    dataset_id: Any
    traj_id: Any


def batch_spec(cfg: Any, batch_size: int | None = None) -> Batch:
    """Shapes and dtypes of a batch as ``jax.ShapeDtypeStruct`` leaves (for jit without data).

    ``cfg`` is a RunConfig (batch size defaults to ``cfg.train.batch_size``) or a DataConfig
    (then ``batch_size`` is required).
    """
    data = getattr(cfg, "data", cfg)
    if batch_size is None:
        if not hasattr(cfg, "train"):
            raise ValueError("batch_spec: pass batch_size when cfg is a DataConfig")
        batch_size = cfg.train.batch_size
    b, s = int(batch_size), data.image_size

    def spec(shape, dtype):
        return jax.ShapeDtypeStruct(shape, np.dtype(dtype))

    return Batch(
        obs=spec((b, data.context_size + 1, s, s, 3), np.uint8),
        goal=spec((b, s, s, 3), np.uint8),
        actions=spec((b, data.len_traj_pred, 2), np.float32),
        distance=spec((b,), np.float32),
        angle=spec((b,), np.float32),
        label=spec((b,), np.int32),
        action_mask=spec((b,), np.bool_),
        goal_mask=spec((b,), np.bool_),
        negative=spec((b,), np.bool_),
        dataset_id=spec((b,), np.int32),
        traj_id=spec((b,), np.int32),
    )


def check_batch(batch: Batch, spec: Batch) -> None:
    """Raise ValueError naming the first field whose shape or dtype differs from ``spec``."""
    for name in Batch.__dataclass_fields__:
        got, want = getattr(batch, name), getattr(spec, name)
        if tuple(got.shape) != tuple(want.shape) or np.dtype(got.dtype) != want.dtype:
            raise ValueError(
                f"batch field {name!r}: got {tuple(got.shape)} {got.dtype}, "
                f"expected {tuple(want.shape)} {want.dtype}"
            )
