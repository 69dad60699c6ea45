"""The one check of a text setting against the values it may take, so every place that reads
one (a config override, a policy build, a loss, a metric) refuses a bad value with the same
message: ``objective.ord_centre must be one of global, ordinal, got 'mean'``.

Stage configs list their text fields' values in a ``CHOICES`` class attribute, and the
intervals of their number fields in ``RANGES`` (:func:`range_problem`); this module imports
nothing of the package, so the light modules (optim, objectives, metrics) can use it.
"""

from __future__ import annotations

import math
from typing import Any


def choice_problem(dotted: str, value: Any, choices: tuple[str, ...]) -> str | None:
    """The message for ``value`` outside ``choices`` (None when it is one of them)."""
    if value in choices:
        return None
    shown = ", ".join(repr(c) if c == "" else c for c in choices)
    return f"{dotted} must be one of {shown}, got {value!r}"


def check_choice(
    dotted: str, value: Any, choices: tuple[str, ...], error: type[Exception] = ValueError
) -> None:
    """Raise ``error`` naming the setting ``dotted`` when ``value`` is not in ``choices``."""
    problem = choice_problem(dotted, value, choices)
    if problem is not None:
        raise error(problem)


def choice_problems(cfg: Any, stage: str) -> list[str]:
    """One message per text field of the stage config ``cfg`` (named ``stage`` in dotted
    paths) whose value is outside its ``CHOICES``, in field order."""
    problems = []
    for name, choices in getattr(type(cfg), "CHOICES", {}).items():
        problem = choice_problem(f"{stage}.{name}", getattr(cfg, name), choices)
        if problem is not None:
            problems.append(problem)
    return problems


def _bounds(interval: str) -> tuple[float, float, bool, bool]:
    """``"[0, 1)"`` -> (0.0, 1.0, low closed, high closed); ``inf`` for an open end."""
    low, high = (part.strip() for part in interval.strip()[1:-1].split(","))
    return float(low), float(high), interval.strip()[0] == "[", interval.strip()[-1] == "]"


def range_problem(dotted: str, value: Any, interval: str | None) -> str | None:
    """The message for a number (or each number of a tuple) that is not finite or lies
    outside ``interval`` (e.g. ``"(0, inf)"``, ``"[0, 1]"``; None: finiteness only); None
    when it is fine. Bools and text are not numbers here."""
    items = value if isinstance(value, tuple) else (value,)
    for item in items:
        if isinstance(item, bool) or not isinstance(item, int | float):
            continue
        if not math.isfinite(item):
            return f"{dotted} must be a finite number, got {value!r}"
        if interval is None:
            continue
        low, high, low_closed, high_closed = _bounds(interval)
        above = item >= low if low_closed else item > low
        below = item <= high if high_closed else item < high
        if not (above and below):
            return f"{dotted} must be in {interval}, got {value!r}"
    return None
