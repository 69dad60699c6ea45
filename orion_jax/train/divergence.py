"""Stopping a run whose loss or gradient norm stops being finite: the error, and the check
that names the step, the term and (for a sweep group's stacked metrics) the variant; shared by
:mod:`orion_jax.train.loop` and :mod:`orion_jax.train.sweep`."""

from __future__ import annotations

from typing import Any

import jax
import numpy as np


class TrainingDiverged(RuntimeError):
    """A loss term or the gradient norm became NaN or inf; the message names the step and
    the term (and a sweep's variant). The ``orion`` command prints it as one line, after
    ``cli_says``, and exits with ``cli_exit``."""

    cli_says = "training diverged"
    cli_exit = 3


def _watched(metrics: dict[str, Any]) -> dict[str, Any]:
    """The metrics a step must keep finite: every loss term, and the gradient norm (a finite
    loss can still have a non-finite gradient, which would write NaN into the params)."""
    return {k: v for k, v in metrics.items() if k.startswith("loss/") or k == "grad_norm"}


def _first_bad_term(metrics: dict[str, Any]) -> str | None:
    """'loss term NAME' of the first non-finite loss term, else 'grad_norm' if it is not
    finite, else None (a loss that is not finite makes the gradient so too: it is named)."""
    watched = _watched(metrics)
    for name in sorted(watched, key=lambda k: k == "grad_norm"):  # the loss terms first
        if not np.all(np.isfinite(watched[name])):
            return f"loss term {name[len('loss/') :]!r}" if name != "grad_norm" else name
    return None


def check_finite(
    step: int,
    metrics: dict[str, Any],
    variants: list[str] | None = None,
    kept: Any = None,
) -> None:
    """TrainingDiverged naming the step (1-based), the term and, for a sweep group's stacked
    metrics ([V] leaves, ``variants`` their names), the first variant it diverged in; and
    the last good checkpoint, ``kept()`` (called only then), or that none was written."""
    host = jax.device_get(_watched(metrics))
    bad = _first_bad_term(host)
    if bad is None:
        return
    where = ""
    if variants is not None:  # the first variant that diverged, and its own first bad term
        for i, name in enumerate(variants):
            if own := _first_bad_term({k: np.asarray(v)[i] for k, v in host.items()}):
                bad, where = own, f" in sweep variant {name!r}"
                break
    latest = kept() if kept is not None else None
    left = (
        f"the last good checkpoint is {latest}"
        if latest is not None
        else "no checkpoint was written before it"
    )
    raise TrainingDiverged(f"{bad} is not finite at step {step + 1}{where}; {left}")
