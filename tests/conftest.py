"""Shared test set-up: CPU JAX, and a persistent compilation cache.

Many tests build the same tiny programs (policy init, train steps, rollouts)
from fresh closures; the persistent cache lets XLA reuse a compiled program
whenever the lowered HLO is identical, which is most of the suite's time on
a 2-core CI box. Compiles and runs of these tiny programs use about one core, so the
default run spreads the tests over one worker per core (pytest-xdist, ``-n auto --dist
worksteal``), sharing one compilation cache. (One process, ``-n 0``, was tried on the 2-core
box, 2026-12-22, cold, back to back in both orders: 485 s and 494 s against 357 s and 351 s
for the workers. A first comparison an hour apart had said the opposite, 571 s against
891 s: the box's speed varies more than that between hours.)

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
import pytest  # noqa: E402

_CACHE = Path(
    os.environ.get("ORION_TEST_JAX_CACHE", Path(tempfile.gettempdir()) / "orion-jax-test-cache")
)
_CACHE.mkdir(parents=True, exist_ok=True)
# The pytest-xdist workers (and the `orion` processes the tests start) share the folder.
# JAX locks it (filelock) only when a size limit is set, so one is, far above the suite's
# 24 MB after a cold default run (2026-12-16); the environment variable reaches child
# processes too. (With one folder per worker instead, the cold suite took 27 min on the
# 2-core box, against 23 min on CI for session 8's suite in one process.)
os.environ.setdefault("JAX_COMPILATION_CACHE_MAX_SIZE", str(8 << 30))
# With a size limit JAX keeps an access-time file beside each entry and fails every later
# write ("Error writing persistent compilation cache entry ... -atime") if one is missing,
# as it is for entries a process without the limit wrote into this folder: give those one.
for _entry in _CACHE.glob("*-cache"):
    _atime = _entry.with_name(_entry.name.removesuffix("-cache") + "-atime")
    if not _atime.exists():
        _atime.write_bytes(int(_entry.stat().st_mtime_ns).to_bytes(8, "little"))
# `orion` commands run by the tests (in this process or a child) use the same cache
os.environ.setdefault("ORION_JAX_COMPILE_CACHE", str(_CACHE))
jax.config.update("jax_compilation_cache_dir", str(_CACHE))
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
jax.config.update(
    "jax_compilation_cache_max_size", int(os.environ["JAX_COMPILATION_CACHE_MAX_SIZE"])
)


def _shared_root(tmp_path_factory, name: str):
    """A folder every xdist worker of this run sees (one process: a fresh one)."""
    if not os.environ.get("PYTEST_XDIST_WORKER"):
        return tmp_path_factory.mktemp(name)
    root = tmp_path_factory.getbasetemp().parent / name
    root.mkdir(exist_ok=True)
    return root


@pytest.fixture(scope="session")
def tiny_tracks(tmp_path_factory):
    """Expert tracks on one procedural map of the tiny preset (3 episodes), collected once per
    test run: the xdist workers share one folder, and the first to get the lock collects."""
    from filelock import FileLock

    from orion_jax.config import preset
    from orion_jax.train.sources import default_tracks

    root = _shared_root(tmp_path_factory, "tracks")
    with FileLock(str(root / "collect.lock")):
        return default_tracks(preset("tiny"), root, maps=1, episodes=3)


def _finished_run(run_dir):
    """A finished training run read back from its folder, as ``train`` returns it (no state)."""
    import json

    from orion_jax.train import checkpoint as ckpt
    from orion_jax.train.loop import TrainResult

    rows = (run_dir / "metrics.jsonl").read_text().splitlines()
    last = json.loads(rows[-1]) if rows else {}
    return TrainResult(None, run_dir, ckpt.latest_checkpoint(run_dir), last)


@pytest.fixture(scope="session")
def tiny_stage2_run(tiny_tracks, tmp_path_factory):
    """A tiny NoMaD policy: 2 stage-1 ORION steps, then 60 stage-2 steps from that encoder.

    (stage-1 result, stage-2 result), read back from the run folders (``state`` is None).
    The stage-2 loss test checks its training and the closed-loop test drives its
    checkpoint. Trained once per test run: the xdist workers share the folder, the first to
    get the lock trains, and the others wait for it and read the runs back (before, each
    worker that needed it trained its own: 92 s and 31 s in one cold suite, 2026-12-17).
    """
    from filelock import FileLock

    from orion_jax.config import override, preset
    from orion_jax.train.loop import train
    from orion_jax.train.sources import ArenaSource, stage_config

    root = _shared_root(tmp_path_factory, "stage2-run")
    done = root / "done"
    with FileLock(str(root / "train.lock")):
        if not done.exists():
            cfg1 = stage_config(
                override(
                    preset("tiny"),
                    {"train.out_dir": str(root / "s1"), "train.steps": 2, "train.batch_size": 64},
                ),
                1,
            )
            r1 = train(cfg1, ArenaSource(cfg1, tiny_tracks), progress=False)
            over = {
                "train.out_dir": str(root / "s2"),
                "train.method": "nomad",
                "train.steps": 60,
                "train.log_every": 10,
                "train.ckpt_every": 4,
                "train.init_encoder": str(r1.checkpoint),
                "optim.lr": 2e-3,
            }
            cfg2 = stage_config(override(preset("tiny"), over), 2)
            train(cfg2, ArenaSource(cfg2, tiny_tracks), progress=False)
            done.touch()
    return _finished_run(root / "s1"), _finished_run(root / "s2")
