"""Shared test set-up: CPU JAX, and a persistent compilation cache.

Many tests build the same tiny programs (policy init, train steps, rollouts)
from fresh closures; the persistent cache lets XLA reuse a compiled program
whenever the lowered HLO is identical, which is most of the suite's time on
a 2-core CI box.
"""

import os
import tempfile
from pathlib import Path

os.environ.setdefault("JAX_PLATFORMS", "cpu")

import jax  # noqa: E402

_CACHE = Path(
    os.environ.get("ORION_TEST_JAX_CACHE", Path(tempfile.gettempdir()) / "orion-jax-test-cache")
)
_CACHE.mkdir(parents=True, exist_ok=True)
# `orion` commands run by the tests (in this process or a child) use the same cache
os.environ.setdefault("ORION_JAX_COMPILE_CACHE", str(_CACHE))
jax.config.update("jax_compilation_cache_dir", str(_CACHE))
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
