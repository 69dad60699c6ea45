"""Which array library a function computes with: jax.numpy for jax arrays (and tracers, under
jit), numpy for host arrays, so the host data path (the disk loader's threads, index building)
runs no device programs and the jitted arena path stays on the device."""

from __future__ import annotations

import hashlib
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np


def array_module(*arrays: Any) -> Any:
    """``jax.numpy`` when any argument is a jax array (or tracer), else ``numpy``."""
    return jnp if any(isinstance(a, jax.Array) for a in arrays) else np


def pytree_digest(tree: Any) -> str:
    """sha1 (hex) over a pytree's key paths, dtypes, shapes and bytes: equal exactly when the
    trees hold the same arrays under the same names (a checkpoint's weights, a run's data)."""
    h = hashlib.sha1()
    for path, leaf in jax.tree_util.tree_flatten_with_path(tree)[0]:
        arr = np.ascontiguousarray(np.asarray(leaf))
        h.update(f"{jax.tree_util.keystr(path)}:{arr.dtype}:{arr.shape}".encode())
        h.update(arr.tobytes())
    return h.hexdigest()
