"""Training: methods, the TrainState pytree, stage-1/2 steps, the loop, sweeps, checkpoints.

Checkpoint functions are imported eagerly (evaluation loads checkpoints without
the trainer); everything else resolves on first use, so ``orion_jax.train.checkpoint``
stays a light import.
"""

import importlib

from orion_jax.train.checkpoint import (
    Checkpoint,
    CheckpointError,
    checkpoint_path,
    latest_checkpoint,
    load_checkpoint,
    prune_checkpoints,
    save_checkpoint,
)

_LAZY = {
    "METHODS": "methods",
    "Method": "methods",
    "get_method": "methods",
    "Hyper": "state",
    "TrainState": "state",
    "hyper_for": "state",
    "init_state": "state",
    "make_train_step": "steps",
    "nc_site_features": "steps",
    "train": "loop",
    "TrainResult": "loop",
    "TrainingDiverged": "divergence",
    "run_sweep": "sweep",
    "load_sweep": "sweep",
    "make_source": "sources",
    "stage_config": "sources",
    "ArenaSource": "sources",
    "DiskBatchSource": "sources",
    "default_tracks": "sources",
    "data_mesh": "sharding",
    "ShardedSource": "sharding",
    "maybe_initialize_distributed": "sharding",
    "nc_probe": "probe",
    "probe_features": "probe",
}


def __getattr__(name):
    if name in _LAZY:
        return getattr(importlib.import_module(f"orion_jax.train.{_LAZY[name]}"), name)
    raise AttributeError(f"module 'orion_jax.train' has no attribute {name!r}")


__all__ = [
    "Checkpoint",
    "CheckpointError",
    "checkpoint_path",
    "latest_checkpoint",
    "load_checkpoint",
    "prune_checkpoints",
    "save_checkpoint",
    *_LAZY,
]
