"""Files written whole or not at all: a temp file beside the target, fsync, then rename.

An interrupted run (a crash, a kill, a full disk) leaves the previous file, or none, under
the target name; never a partial one that a later run would read as data.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import numpy as np


def write_npz(path: str | os.PathLike, arrays: dict[str, np.ndarray], compressed=False) -> Path:
    """``np.savez`` (or ``savez_compressed``) of ``arrays`` onto ``path``, atomically."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    save = np.savez_compressed if compressed else np.savez
    try:
        with os.fdopen(fd, "wb") as f:
            save(f, **arrays)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    _sync_folder(path.parent)
    return path


def _sync_folder(folder: Path) -> None:
    """Make a rename in ``folder`` durable; not every filesystem lets a folder be fsynced."""
    try:
        dir_fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(dir_fd)
    except OSError:
        pass
    finally:
        os.close(dir_fd)
