"""The ``orion`` command's persistent compilation cache: where it goes, and that it fills."""

import os
import subprocess
import sys

import pytest

from orion_jax import jitcache


def test_cache_dir_rules(monkeypatch, tmp_path):
    monkeypatch.delenv("JAX_COMPILATION_CACHE_DIR", raising=False)
    monkeypatch.delenv("ORION_JAX_COMPILE_CACHE", raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert jitcache.cache_dir() == tmp_path / "xdg" / "orion-jax" / "xla"
    monkeypatch.setenv("ORION_JAX_COMPILE_CACHE", str(tmp_path / "env"))
    assert jitcache.cache_dir() == tmp_path / "env"
    assert jitcache.cache_dir(str(tmp_path / "opt")) == tmp_path / "opt"  # the option wins
    assert jitcache.cache_dir("off") is None and jitcache.cache_dir("OFF") is None
    monkeypatch.setenv("ORION_JAX_COMPILE_CACHE", "off")
    assert jitcache.cache_dir() is None
    monkeypatch.setenv("JAX_COMPILATION_CACHE_DIR", str(tmp_path / "jax"))
    assert jitcache.cache_dir(str(tmp_path / "opt")) is None  # JAX's own setting is left alone


def test_unwritable_cache_folder_is_a_clear_cli_error(tmp_path, capsys):
    from orion_jax.cli import main

    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    code = main(["--compile-cache", str(blocker / "xla"), "model", "summary", "--preset", "tiny"])
    err = capsys.readouterr().err
    assert code == 2 and str(blocker / "xla") in err and "--compile-cache off" in err


def test_enable_fills_the_folder_in_a_fresh_process(tmp_path):
    env = {k: v for k, v in os.environ.items() if k != "JAX_COMPILATION_CACHE_DIR"}
    env.update(JAX_PLATFORMS="cpu", JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0")
    code = (
        "import sys, jax, jax.numpy as jnp\n"
        "from orion_jax import jitcache\n"
        "print(jitcache.enable(sys.argv[1]))\n"
        "print(jax.jit(lambda x: jnp.sin(x) * 2)(jnp.ones(3)).sum())\n"
    )
    folder = tmp_path / "cache"
    out = subprocess.run(
        [sys.executable, "-c", code, str(folder)], env=env, capture_output=True, text=True
    )
    assert out.returncode == 0, out.stderr
    assert out.stdout.splitlines()[0] == str(folder)
    assert any(p.is_file() for p in folder.rglob("*")), "nothing was written to the cache"


@pytest.mark.parametrize("value", jitcache.OFF + ("Off ",))
def test_off_leaves_jax_alone(monkeypatch, value):
    """Every off word (any case, spaces around) returns None and sets no JAX option."""
    import jax

    monkeypatch.delenv("JAX_COMPILATION_CACHE_DIR", raising=False)

    def refuse(name, val):
        raise AssertionError(f"jitcache.enable({value!r}) set {name} = {val!r}")

    monkeypatch.setattr(jax.config, "update", refuse)
    assert jitcache.enable(value) is None
