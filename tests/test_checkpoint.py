"""Checkpoints: bit-exact round trip in a fresh process, atomic writes, clear errors."""

import json
import os
import subprocess
import sys
import tempfile
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from orion_jax.diffusion import ActionStats
from orion_jax.optim import AdamWState, adamw_init
from orion_jax.train import (
    CheckpointError,
    checkpoint_path,
    latest_checkpoint,
    load_checkpoint,
    prune_checkpoints,
    save_checkpoint,
)
from orion_jax.train.checkpoint import remove_stale_temps

CONFIG = {"model": {"width_mult": 0.25, "down_dims": [16, 32]}, "optim": {"lr": 1e-3}}

# Builds the same state in this process and in the subprocess (so the latter has a template).
_STATE_SRC = """
import hashlib
import jax, jax.numpy as jnp, numpy as np
from orion_jax.optim import adamw_init

def _digest(leaf):
    # (dtype, shape, sha256 of the raw bytes) of a leaf; typed keys via their key data
    if isinstance(leaf, jax.Array) and jnp.issubdtype(leaf.dtype, jax.dtypes.prng_key):
        leaf = jax.random.key_data(leaf)
        tag = "key"
    else:
        tag = ""
    arr = np.ascontiguousarray(np.asarray(leaf))
    return [tag + str(arr.dtype), list(arr.shape), hashlib.sha256(arr.tobytes()).hexdigest()]


def _digests(tree):
    flat, _ = jax.tree_util.tree_flatten_with_path(tree)
    return {jax.tree_util.keystr(k): _digest(v) for k, v in flat}


def build_state():
    rng = np.random.default_rng(0)
    params = {
        "dense": {"kernel": jnp.asarray(rng.normal(size=(4, 8)), jnp.float32),
                  "bias": jnp.asarray(rng.normal(size=(8,)), jnp.float32)},
        "head": [jnp.asarray(rng.normal(size=(3,)), jnp.bfloat16), jnp.arange(5, dtype=jnp.int32)],
    }
    opt = adamw_init(params)
    opt = opt._replace(step=jnp.int32(7), mu=jax.tree_util.tree_map(lambda x: x + 0.5, opt.mu))
    return {"params": params, "ema_params": params, "opt_state": opt, "step": 7,
            "key": jax.random.fold_in(jax.random.key(3), 11), "raw_key": jax.random.PRNGKey(5)}
"""
_ns: dict = {}
exec(_STATE_SRC, _ns)  # one definition shared with the fresh-process check
build_state, _digests = _ns["build_state"], _ns["_digests"]


def test_round_trip_in_fresh_process_is_bit_exact(tmp_path):
    state = build_state()
    path = save_checkpoint(
        checkpoint_path(tmp_path, 7),
        state,
        config=CONFIG,
        action_stats=ActionStats.default(),
        meta={"method": "orion"},
    )
    assert path.name == "ckpt_00000007.npz"
    script = _STATE_SRC + textwrap.dedent(
        f"""
        import json
        import jax
        from orion_jax.optim import AdamWState
        from orion_jax.train import load_checkpoint
        # a template of shapes only: every value below comes from the file
        shapes = jax.eval_shape(build_state)
        shapes["step"] = 0  # a Python int, as saved; its value comes from the file too
        ck = load_checkpoint({str(path)!r}, template=shapes, expected_config={CONFIG!r})
        assert isinstance(ck.state["opt_state"], AdamWState)
        assert isinstance(ck.state["step"], int) and ck.state["step"] == 7
        plain = load_checkpoint({str(path)!r})
        out = {{"template": _digests(ck.state), "plain_keys": sorted(plain.state),
                "plain_head": type(plain.state["params"]["head"]).__name__,
                "stats": [ck.action_stats.min.tolist(), ck.action_stats.max.tolist()],
                "meta": ck.meta, "config": ck.config}}
        print(json.dumps(out))
        """
    )
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    proc = subprocess.run(
        [sys.executable, "-c", script], capture_output=True, text=True, env=env, timeout=120
    )
    assert proc.returncode == 0, proc.stderr
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    assert out["template"] == _digests(state)
    assert out["plain_keys"] == sorted(state)
    assert out["plain_head"] == "list"
    assert out["stats"] == [[-2.5, -4.0], [5.0, 4.0]]
    assert out["meta"] == {"method": "orion"} and out["config"] == CONFIG


def test_template_restores_structure_keys_and_bf16(tmp_path):
    state = build_state()
    path = save_checkpoint(tmp_path / "a.npz", state, config=CONFIG)
    ck = load_checkpoint(path, template=state)
    assert jax.tree_util.tree_structure(ck.state) == jax.tree_util.tree_structure(state)
    assert ck.state["params"]["head"][0].dtype == jnp.bfloat16
    assert jax.random.key_impl(ck.state["key"]) == jax.random.key_impl(state["key"])
    # the restored key draws the same numbers
    np.testing.assert_array_equal(
        np.asarray(jax.random.normal(ck.state["key"], (4,))),
        np.asarray(jax.random.normal(state["key"], (4,))),
    )
    assert ck.action_stats is None
    shapes = jax.eval_shape(build_state)  # a ShapeDtypeStruct template works too
    shapes["step"] = 7  # eval_shape turns the Python int into an int32 array
    ck2 = load_checkpoint(path, template=shapes)
    assert _digests(ck2.state) == _digests(state)


def test_crash_before_rename_keeps_previous_checkpoint(tmp_path, monkeypatch):
    path = tmp_path / "ckpt_00000001.npz"
    old = {"params": {"w": jnp.ones((3,))}}
    save_checkpoint(path, old, config=CONFIG)
    before = path.read_bytes()

    def crash(*args, **kwargs):
        raise KeyboardInterrupt("simulated crash between write and rename")

    monkeypatch.setattr(os, "replace", crash)
    with pytest.raises(KeyboardInterrupt):
        save_checkpoint(path, {"params": {"w": jnp.zeros((3,))}}, config=CONFIG)
    monkeypatch.undo()
    assert path.read_bytes() == before
    assert os.listdir(tmp_path) == [path.name]  # the temporary file was cleaned up
    np.testing.assert_array_equal(np.asarray(load_checkpoint(path).state["params"]["w"]), 1.0)


def test_text_and_bytes_are_written_whole_or_not_at_all(tmp_path, monkeypatch):
    """The JSON reports, tables and pose pickles go through the same write-then-rename."""
    from orion_jax.atomic import write_bytes, write_text

    report = write_text(tmp_path / "out" / "results.json", '{"a": 1}')
    assert report.read_text() == '{"a": 1}'
    assert write_bytes(tmp_path / "p.pkl", b"\x00\x01").read_bytes() == b"\x00\x01"
    plain = tmp_path / "plain.txt"
    plain.write_text("x")  # the permissions open() gives under this umask, not mkstemp's 0600
    assert report.stat().st_mode & 0o777 == plain.stat().st_mode & 0o777
    plain.unlink()

    def crash(*args, **kwargs):
        raise KeyboardInterrupt("simulated crash between write and rename")

    monkeypatch.setattr(os, "replace", crash)
    with pytest.raises(KeyboardInterrupt):
        write_text(report, '{"a": 2, "cut": ')
    monkeypatch.undo()
    assert report.read_text() == '{"a": 1}'
    assert os.listdir(report.parent) == ["results.json"]


def test_hard_kill_before_rename_leaves_no_partial_final_file(tmp_path):
    path = tmp_path / "ckpt_00000002.npz"
    save_checkpoint(tmp_path / "ckpt_00000001.npz", {"w": jnp.ones(2)}, config=CONFIG)
    # the process dies right before the rename: nothing cleans up after it
    script = textwrap.dedent(
        f"""
        import os
        import jax.numpy as jnp
        from orion_jax.train import save_checkpoint
        os.replace = lambda *a, **k: os._exit(3)
        save_checkpoint({str(path)!r}, {{"w": jnp.zeros(2)}}, config={{}})
        """
    )
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    proc = subprocess.run([sys.executable, "-c", script], env=env, timeout=120)
    assert proc.returncode == 3
    assert not path.exists()
    leftovers = [p for p in os.listdir(tmp_path) if p.endswith(".tmp")]
    assert len(leftovers) == 1 and leftovers[0].startswith(".")
    assert latest_checkpoint(tmp_path).name == "ckpt_00000001.npz"
    # the next run in the folder deletes that leftover and the run files' own temps (a kill
    # inside writing config.json, the trimmed log, the curves or a variant's result), and
    # only them
    small = [f".{n}.k3x_9q.tmp" for n in ("config.json", "metrics.jsonl", "curves.png")]
    small.append(".result.json.a1.tmp")
    others = [".notes.tmp", ".ckpt_1.npz.x.tmp", "ckpt_00000003.npz.tmp", ".config.json.tmp"]
    others += [".results.json.ab.tmp", "config.json.ab.tmp"]
    for name in [*others, *small]:
        (tmp_path / name).write_bytes(b"")
    fd, named = tempfile.mkstemp(prefix=".config.json.", suffix=".tmp", dir=tmp_path)
    os.close(fd)  # as atomic.written_as names its temps
    small.append(os.path.basename(named))
    deleted = sorted(p.name for p in remove_stale_temps(tmp_path))
    assert deleted == sorted([*leftovers, *small])
    assert sorted(os.listdir(tmp_path)) == sorted(["ckpt_00000001.npz", *others])


def test_mismatch_errors_name_file_and_leaf(tmp_path):
    path = save_checkpoint(
        tmp_path / "ckpt_00000003.npz",
        {"params": {"dense": {"kernel": jnp.zeros((4, 8))}}},
        config=CONFIG,
    )
    wrong_shape = {"params": {"dense": {"kernel": jnp.zeros((4, 16))}}}
    with pytest.raises(CheckpointError) as err:
        load_checkpoint(path, template=wrong_shape)
    msg = str(err.value)
    assert (
        str(path) in msg and "params/dense/kernel" in msg and "(4, 8)" in msg and "(4, 16)" in msg
    )
    extra = {"params": {"dense": {"kernel": jnp.zeros((4, 8)), "bias": jnp.zeros(8)}}}
    with pytest.raises(CheckpointError, match="params/dense/bias"):
        load_checkpoint(path, template=extra)
    with pytest.raises(CheckpointError, match="params/dense/kernel"):
        load_checkpoint(path, template={"params": {"other": jnp.zeros((4, 8))}})
    with pytest.raises(CheckpointError, match="dtype"):
        load_checkpoint(
            path, template={"params": {"dense": {"kernel": jnp.zeros((4, 8), jnp.bfloat16)}}}
        )
    with pytest.raises(CheckpointError, match=r"model\.width_mult"):
        load_checkpoint(path, expected_config={"model": {"width_mult": 0.5}})
    load_checkpoint(path, expected_config={"optim": {"lr": 1e-3}})  # a matching subset passes


def test_truncated_or_corrupt_file_raises(tmp_path):
    path = save_checkpoint(tmp_path / "ckpt_00000004.npz", build_state(), config=CONFIG)
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(CheckpointError, match="ckpt_00000004.npz"):
        load_checkpoint(path)
    path.write_bytes(b"not a zip file at all")
    with pytest.raises(CheckpointError, match="ckpt_00000004.npz"):
        load_checkpoint(path)
    np.savez(tmp_path / "foreign.npz", x=np.zeros(3))
    with pytest.raises(CheckpointError, match="header"):
        load_checkpoint(tmp_path / "foreign.npz")
    with pytest.raises(FileNotFoundError, match="missing.npz"):
        load_checkpoint(tmp_path / "missing.npz")


def test_latest_and_prune(tmp_path):
    assert latest_checkpoint(tmp_path / "no_such_run") is None
    for step in (5, 100, 10, 20):
        save_checkpoint(checkpoint_path(tmp_path, step), {"s": np.int32(step)}, config={})
    (tmp_path / ".ckpt_00000200.npz.abc.tmp").write_bytes(b"partial")
    (tmp_path / "ckpt_final.npz").write_bytes(b"other")
    assert latest_checkpoint(tmp_path).name == "ckpt_00000100.npz"
    removed = prune_checkpoints(tmp_path, keep=2)
    assert sorted(p.name for p in removed) == ["ckpt_00000005.npz", "ckpt_00000010.npz"]
    left = sorted(p for p in os.listdir(tmp_path) if p.startswith("ckpt_0"))
    assert left == ["ckpt_00000020.npz", "ckpt_00000100.npz"]
    assert int(load_checkpoint(tmp_path / left[-1]).state["s"]) == 100
    with pytest.raises(ValueError, match="keep"):
        prune_checkpoints(tmp_path, keep=0)
    # past 99,999,999 steps the name takes a ninth digit: still found, ordered and pruned
    for step in (99_999_999, 100_000_000):
        save_checkpoint(checkpoint_path(tmp_path, step), {"s": np.int32(0)}, config={})
    (tmp_path / ".ckpt_100000001.npz.abc.tmp").write_bytes(b"partial")
    assert latest_checkpoint(tmp_path).name == "ckpt_100000000.npz"
    assert [p.name for p in prune_checkpoints(tmp_path, keep=1)] == [
        "ckpt_00000020.npz",
        "ckpt_00000100.npz",
        "ckpt_99999999.npz",
    ]
    assert ".ckpt_100000001.npz.abc.tmp" in [p.name for p in remove_stale_temps(tmp_path)]


def test_named_tuple_state_round_trip(tmp_path):
    # AdamWState leaves are named by field: the file lists opt_state/mu/..., not tuple indices
    opt = adamw_init({"w": jnp.ones(2)})
    path = save_checkpoint(tmp_path / "o.npz", {"opt_state": opt}, config={})
    plain = load_checkpoint(path).state
    assert set(plain["opt_state"]) == {"step", "mu", "nu"}
    restored = load_checkpoint(path, template={"opt_state": opt}).state["opt_state"]
    assert isinstance(restored, AdamWState)
