"""Which array library a function computes with: jax.numpy for jax arrays (and tracers, under
jit), numpy for host arrays, so the host data path (the disk loader's threads, index building)
runs no device programs and the jitted arena path stays on the device."""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np


def array_module(*arrays: Any) -> Any:
    """``jax.numpy`` when any argument is a jax array (or tracer), else ``numpy``."""
    return jnp if any(isinstance(a, jax.Array) for a in arrays) else np
