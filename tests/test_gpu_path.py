"""The GPU benchmarks run on a lent machine without matplotlib or rerun (BENCHMARKS.md,
twentieth session): the two-stage training benchmark, whose runs would draw curves.png,
runs there without them."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


@pytest.mark.slow
def test_bench_train_runs_without_matplotlib_or_rerun(tmp_path):
    block = tmp_path / "block"
    block.mkdir()
    # imported at interpreter start-up from PYTHONPATH: `import matplotlib` then fails
    (block / "sitecustomize.py").write_text(
        'import sys\nsys.modules["matplotlib"] = None\nsys.modules["rerun"] = None\n'
    )
    env = os.environ | {
        "JAX_PLATFORMS": "cpu",
        "PYTHONPATH": os.pathsep.join([str(block), str(REPO)]),
    }
    out = tmp_path / "bench_train.json"
    argv = [sys.executable, str(REPO / "experiments" / "bench_train.py"), "--preset", "tiny"]
    argv += ["--stage1-steps", "2", "--stage2-steps", "2", "--dtype", "float32"]
    argv += ["--run-dir", str(tmp_path / "runs"), "--out", str(out)]
    done = subprocess.run(argv, env=env, capture_output=True, text=True, timeout=900)
    assert done.returncode == 0, done.stderr[-3000:]
    result = json.loads(out.read_text())
    assert {"stage1", "stage2"} <= set(result), sorted(result)
    assert not list((tmp_path / "runs").rglob("curves.png"))  # train.curves off


def test_gpu_script_refuses_an_unknown_part_before_doing_anything(tmp_path):
    """A mistyped part name stops the script with status 2, naming it, before it installs,
    probes the GPU or writes $OUT (it used to run nothing and exit 0)."""
    out = tmp_path / "out"
    env = os.environ | {"OUT": str(out)}
    argv = ["bash", str(REPO / "experiments" / "gpu_all.sh"), "policy", "evl"]
    done = subprocess.run(argv, env=env, cwd=tmp_path, capture_output=True, text=True)
    assert done.returncode == 2
    assert "unknown part 'evl'" in done.stderr
    assert not out.exists()
