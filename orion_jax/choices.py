"""The one check of a text setting against the values it may take, so every place that reads
one (a config override, a policy build, a loss, a metric) refuses a bad value with the same
message: ``objective.ord_centre must be one of global, ordinal, got 'mean'``.

Stage configs list their text fields' values in a ``CHOICES`` class attribute; this module
imports nothing of the package, so the light modules (optim, objectives, metrics) can use it.
"""

from __future__ import annotations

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
