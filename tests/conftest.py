"""Shared test set-up: CPU JAX, cheap compiles, and a persistent compilation cache.

Compiling, not running, is most of the suite's time on a 2-core CI box: the tests run
tiny programs a few steps each. So XLA's CPU backend compiles them with LLVM's
optimisation off (``--xla_backend_optimization_level=0``, and no expensive LLVM passes):
measured on the 2-core box, the cold stage-1 + stage-2 training tests took 223 s
instead of 335 s. ``ORION_TEST_XLA_FLAGS`` replaces these flags (empty: XLA's defaults);
child processes (the CLI tests, the notebook kernel) inherit them.

Many tests also build the same tiny programs (policy init, train steps, rollouts) from
fresh closures; the persistent cache lets XLA reuse a compiled program whenever the
lowered HLO is identical.
"""

import os
import tempfile
from pathlib import Path

os.environ.setdefault("JAX_PLATFORMS", "cpu")
_FAST_COMPILE = "--xla_backend_optimization_level=0 --xla_llvm_disable_expensive_passes=true"
_flags = os.environ.get("ORION_TEST_XLA_FLAGS", _FAST_COMPILE)
os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} {_flags}".strip()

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
