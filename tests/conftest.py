"""Shared test set-up: CPU JAX, and a persistent compilation cache.

Many tests build the same tiny programs (policy init, train steps, rollouts)
from fresh closures; the persistent cache lets XLA reuse a compiled program
whenever the lowered HLO is identical, which is most of the suite's time on
a 2-core CI box. Compiles and runs of these tiny programs use about one core, so the
default run spreads the test files over one worker per core (pytest-xdist, ``-n auto
--dist loadfile``: a file's tests stay in one process and share its fixtures and cache).

(Compiling with LLVM's optimisation off, ``--xla_backend_optimization_level=0``, was
tried on the 2-core box, 2026-12-16: the two stage-1/2 training tests compiled faster,
223 s against 335 s cold, but the closed-loop tests ran slower, the whole cold suite
took 32 min, and two bit-equality tests of the model failed. So XLA's defaults stay.)
"""

import os
import tempfile
from pathlib import Path

os.environ.setdefault("JAX_PLATFORMS", "cpu")

import jax  # noqa: E402

_CACHE = Path(
    os.environ.get("ORION_TEST_JAX_CACHE", Path(tempfile.gettempdir()) / "orion-jax-test-cache")
)
# pytest-xdist workers (``-n``) each keep their own folder: JAX writes cache entries without
# a lock, so two processes must not share one
_CACHE = _CACHE / os.environ.get("PYTEST_XDIST_WORKER", "main")
_CACHE.mkdir(parents=True, exist_ok=True)
# `orion` commands run by the tests (in this process or a child) use the same cache
os.environ.setdefault("ORION_JAX_COMPILE_CACHE", str(_CACHE))
jax.config.update("jax_compilation_cache_dir", str(_CACHE))
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
