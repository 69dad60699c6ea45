"""Files written whole or not at all: a temp file beside the target, fsync, then rename.

An interrupted run (a crash, a kill, a full disk) leaves the previous file, or none, under
the target name; never a partial one that a later run would read as data.
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np


def _read_umask() -> int:
    mask = os.umask(0o022)  # reading the umask means setting it: put it straight back
    os.umask(mask)
    return mask


_UMASK = _read_umask()  # once, at import (before any worker thread creates files)


def _write(path: str | os.PathLike, fill) -> Path:
    """``fill(f)`` writes the contents into a binary file object; it lands on ``path`` whole."""
    with written_as(path, temp_suffix=".tmp") as tmp, open(tmp, "wb") as f:
        fill(f)
    return Path(path)


def write_npz(path: str | os.PathLike, arrays: dict[str, np.ndarray], compressed=False) -> Path:
    """``np.savez`` (or ``savez_compressed``) of ``arrays`` onto ``path``, atomically."""
    save = np.savez_compressed if compressed else np.savez
    return _write(path, lambda f: save(f, **arrays))


def write_bytes(path: str | os.PathLike, data: bytes) -> Path:
    """``data`` onto ``path``, atomically."""
    return _write(path, lambda f: f.write(data))


def write_text(path: str | os.PathLike, text: str) -> Path:
    """``text`` (UTF-8) onto ``path``, atomically."""
    return write_bytes(path, text.encode("utf-8"))


@contextmanager
def written_as(path: str | os.PathLike, temp_suffix: str | None = None) -> Iterator[Path]:
    """Yields a temp path beside ``path`` (hidden; ending in ``temp_suffix``, default
    ``path``'s own suffix, which writers that take a file name, a video or a recording, read
    their format from), fsyncs it and renames it onto ``path`` when the block ends without
    error (removed when it raises), so ``path`` is the whole file or the earlier one."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    suffix = path.suffix if temp_suffix is None else temp_suffix
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=suffix, dir=path.parent)
    os.close(fd)
    try:
        os.chmod(tmp, 0o666 & ~_UMASK)  # what open() would give (mkstemp makes it 0600)
        yield Path(tmp)
        fd = os.open(tmp, os.O_RDONLY)  # on disk before the name points at it
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    _sync_folder(path.parent)


def save_figure(fig: Any, path: str | os.PathLike, **savefig_kwargs: Any) -> Path:
    """``fig.savefig`` (matplotlib; the format from the suffix) onto ``path``, atomically."""
    path = Path(path)
    kind = path.suffix.lstrip(".") or "png"
    return _write(path, lambda f: fig.savefig(f, format=kind, **savefig_kwargs))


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
