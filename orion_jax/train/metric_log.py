"""A run's metric log (``metrics.jsonl``, one JSON row per logged step, trimmed to the
checkpoint on resume), its samples/s timer and the atomic JSON writes of run files; shared
by :mod:`orion_jax.train.loop` and :mod:`orion_jax.train.sweep`."""

from __future__ import annotations

import json
import os
import time
from pathlib import Path
from typing import Any

import jax
import numpy as np

from orion_jax.atomic import write_text


def write_json(path: Path, obj: Any) -> None:
    """``obj`` as indented JSON at ``path``, written atomically."""
    write_text(path, json.dumps(obj, indent=2))


def log_rows(path: Path) -> list[tuple[str, dict[str, Any]]]:
    """(line, row) of every row of a metric log. A last line that does not parse is the
    write a kill cut short (the log is appended to line by line): it is dropped, saying so;
    any other line that does not parse is an error naming the file and line."""
    lines = [ln for ln in path.read_text().splitlines() if ln.strip()]
    rows = []
    for i, line in enumerate(lines):
        try:
            rows.append((line, json.loads(line)))
        except json.JSONDecodeError as err:
            if i < len(lines) - 1:
                raise ValueError(f"{path}:{i + 1}: not a metric row ({err.msg})") from None
            print(f"{path}: dropping its cut-short last line {i + 1}", flush=True)
    return rows


class MetricLog:
    """Appends one JSON line per logged step; on resume, drops lines past the checkpoint."""

    def __init__(self, path: Path, resume_step: int):
        self.path = path
        if resume_step and path.exists():
            keep = [row for row in log_rows(path) if row[1]["step"] <= resume_step]
            write_text(path, "".join(line + "\n" for line, _ in keep))
        elif path.exists():
            path.unlink()

    def last_row(self) -> dict[str, Any]:
        """The last row written (on resume, of the lines kept); {} when there is none."""
        if not self.path.exists():
            return {}
        rows = log_rows(self.path)
        return rows[-1][1] if rows else {}

    def write(self, row: dict[str, Any]) -> None:
        with self.path.open("a") as f:
            f.write(json.dumps(row) + "\n")

    def sync(self) -> None:
        """Flush the rows written so far to the disk (before a checkpoint of their steps: a
        crash must not keep the checkpoint and lose rows it would resume after)."""
        if self.path.exists():
            with self.path.open("rb+") as f:
                os.fsync(f.fileno())


class SampleRate:
    """Training samples per second between log rows (``lap``), counted by ``stepped``. The
    first interval is timed from the end of the first step, which compiles the program,
    unless that step is itself a log step."""

    def __init__(self, batch_size: int):
        self.batch_size = batch_size
        self.since, self.steps = time.perf_counter(), 0

    def stepped(self, first: bool, logs: bool, metrics: Any) -> None:
        """One more step; ``first``: the run's first, ``logs``: a log row follows it."""
        self.steps += 1
        if first and not logs:
            jax.block_until_ready(metrics)
            self.since, self.steps = time.perf_counter(), 0

    def lap(self) -> float:
        """Samples per second since the last lap (or the first step), and a new interval."""
        now = time.perf_counter()
        rate = self.steps * self.batch_size / (now - self.since)
        self.since, self.steps = now, 0
        return rate


def scalar_metrics(metrics: dict[str, Any]) -> dict[str, float]:
    """The 0-d entries of a step's metrics as floats (a metric-log row's values)."""
    return {k: float(np.asarray(v)) for k, v in metrics.items() if np.ndim(v) == 0}
