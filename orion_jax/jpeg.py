"""JPEG end markers, checked without decoding: what the dataset writer (arena.collect) and
reader (data.gnm) both need, so neither imports the other's stage."""

from __future__ import annotations

from pathlib import Path

TAIL = 4096  # bytes at a JPEG's end that may hold its EOI marker and padding after it


def ends_with_eoi(tail: bytes) -> bool:
    """Whether a file's last bytes hold a JPEG end-of-image marker (after any padding)."""
    return tail.rstrip(b"\x00\r\n ").endswith(b"\xff\xd9")


def jpeg_problem(path: Path) -> str | None:
    """What is wrong with the file as a JPEG (no SOI at its start or EOI at its end, or not
    readable), in words; None when both markers are there."""
    try:
        with open(path, "rb") as f:
            head = f.read(2)
            f.seek(max(0, path.stat().st_size - TAIL))
            tail = f.read()
    except OSError as err:
        return f"unreadable JPEG ({err})"
    if head != b"\xff\xd8" or not ends_with_eoi(tail):
        return "unreadable or truncated JPEG"
    return None
