"""JAX's persistent compilation cache for the ``orion`` command.

At the paper size the programs take minutes to compile on a GPU with autotuned kernels
(BENCHMARKS.md: 82 s for the stage-1 step, over 185 s for the stage-2 step, 60-90 s per
evaluation route), and every ``orion`` call would compile them again. With the cache a
program compiled once is loaded from disk by every later process with the same shapes,
config and jaxlib; checkpoints are arguments, not constants, so evaluating a second
checkpoint of the same model on the same routes compiles nothing.

Where it goes, first match wins:

1. ``JAX_COMPILATION_CACHE_DIR`` set in the environment: JAX's own setting, left alone;
2. the ``--compile-cache`` option of ``orion`` (``off`` turns the cache off);
3. ``ORION_JAX_COMPILE_CACHE`` (``off`` likewise);
4. ``$XDG_CACHE_HOME/orion-jax/xla`` (``~/.cache/orion-jax/xla``).
"""

from __future__ import annotations

import os
from pathlib import Path

OFF = ("off", "none", "0", "false")


def cache_dir(option: str | None = None) -> Path | None:
    """The cache folder the rules above give (None: off, or left to JAX's own setting)."""
    if os.environ.get("JAX_COMPILATION_CACHE_DIR"):
        return None
    choice = option if option is not None else os.environ.get("ORION_JAX_COMPILE_CACHE")
    if choice is not None and choice.strip().lower() in OFF:
        return None
    if choice:
        return Path(choice).expanduser()
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base) / "orion-jax" / "xla"


def enable(option: str | None = None) -> Path | None:
    """Turn the persistent cache on at :func:`cache_dir`; returns the folder (None if off).

    Raises ValueError naming the folder when it cannot be created or written.
    """
    import jax

    path = cache_dir(option)
    if path is None:
        return None
    try:
        path.mkdir(parents=True, exist_ok=True)
        probe = path / ".write-test"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as err:
        raise ValueError(
            f"compile cache folder {path} is not writable ({err.strerror}); pass "
            "--compile-cache DIR or --compile-cache off"
        ) from None
    jax.config.update("jax_compilation_cache_dir", str(path))
    return path
