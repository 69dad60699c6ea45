"""The installed versions of the packages a result depends on, recorded next to it.

pyproject.toml gives lower bounds, and an install outside ``./dev`` (or one where the pins
of ``constraints.txt`` do not install) can resolve other versions (before the pins,
session 19's fresh install moved one digit of the main job's geometry table, with no
record of the earlier install's versions to compare).
Checkpoints, evaluation results, geometry reports and the main job's summary carry
:func:`package_versions`, with the repository's commit when the package runs from a git
checkout, so a number that moved can be traced to the install as well as to the code. A
resumed run's checkpoints carry the resuming process's.
"""

from __future__ import annotations

import functools
import hashlib
import platform
import subprocess
from importlib import metadata
from pathlib import Path

# distributions whose versions decide what a run computes or renders; the CUDA plugins and
# either opencv build are listed when present
PACKAGES = (
    "orion-jax",
    "jax",
    "jaxlib",
    "flax",
    "numpy",
    "mujoco",
    "mujoco-mjx",
    "opencv-python-headless",
)
OPTIONAL = ("jax-cuda12-plugin", "jax-cuda12-pjrt", "jax-cuda13-plugin", "opencv-python")


def package_versions() -> dict[str, str]:
    """``{distribution: version}`` for :data:`PACKAGES` ("not installed" where one is
    missing) and the :data:`OPTIONAL` ones installed, the Python version, and ``commit``
    (``git rev-parse``, "+dirty" with uncommitted changes to tracked files) when the
    package runs from a git checkout. A fresh dict each call."""
    return dict(_versions())


@functools.cache
def _versions() -> tuple[tuple[str, str], ...]:
    out = {}
    for name in PACKAGES + OPTIONAL:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            if name in PACKAGES:
                out[name] = "not installed"
    out["python"] = platform.python_version()
    if commit := _git_commit(Path(__file__).resolve().parents[1]):
        out["commit"] = commit
    return tuple(out.items())


def _git_commit(root: Path) -> str | None:
    """The checkout's commit at ``root`` ("+dirty" if tracked files changed); None when it
    is not a git checkout or git is not there."""
    if not (root / ".git").exists():
        return None
    try:
        rev = subprocess.run(
            ["git", "-C", str(root), "rev-parse", "--short=12", "HEAD"],
            capture_output=True, text=True, timeout=10, check=True,
        ).stdout.strip()  # fmt: skip
        dirty = subprocess.run(
            ["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"],
            capture_output=True, text=True, timeout=10, check=True,
        ).stdout.strip()  # fmt: skip
    except (OSError, subprocess.SubprocessError):
        return None
    return rev + ("+dirty" if dirty else "") if rev else None


def source_digest() -> str:
    """sha1 over the package's own Python files (:func:`tree_digest` of its folder), read
    when ``orion_jax`` is imported, so it is the code this process runs (a file edited later
    in a long-lived kernel does not count until the next one). It tells two installs of the
    code apart where the commit cannot (an install outside a git checkout, or uncommitted
    edits, which the commit only marks "+dirty")."""
    from orion_jax import SOURCE_DIGEST

    return SOURCE_DIGEST


def tree_digest(root: Path) -> str:
    """sha1 over the relative path, length and bytes of every regular ``*.py`` file under
    ``root``, in path order; names starting with a dot (editor lock files, which may be
    dangling links) and anything in a dot-folder are left out."""
    h = hashlib.sha1()
    for path in sorted(root.rglob("*.py")):
        rel = path.relative_to(root)
        if any(part.startswith(".") for part in rel.parts) or not _regular(path):
            continue
        data = path.read_bytes()
        h.update(f"{rel.as_posix()}\0{len(data)}\0".encode())
        h.update(data)
    return h.hexdigest()


def _regular(path: Path) -> bool:
    return path.is_file() and not path.is_symlink()
