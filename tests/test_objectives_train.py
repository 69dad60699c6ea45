"""End to end: a tiny encoder trained on synthetic ordinal data learns the intended geometry."""

from orion_jax.objectives.demo import run_objectives_demo


def test_orion_training_orders_classes_and_collapses_orthogonal_spread():
    rows = run_objectives_demo(steps=150, seed=0, log_every=150)
    first, last = rows[0], rows[-1]
    assert last["violations"] == 0
    assert last["orth_var"] <= first["orth_var"] / 10.0
    assert last["total"] < first["total"] / 10.0


def test_nc_etf_training_moves_cosines_toward_simplex():
    rows = run_objectives_demo(steps=150, seed=0, log_every=150, objective="nc_etf")
    # etf_cos_gap = mean |cos(mu~_i, mu~_j) + 1 / (C - 1)| over pairs of the C seen classes
    # (here all K + 1 = 6)
    assert rows[-1]["etf_cos_gap"] < 0.75 * rows[0]["etf_cos_gap"]


def test_demo_arguments_are_checked_by_name():
    import pytest

    from orion_jax.objectives import ObjectiveError

    with pytest.raises(ObjectiveError, match="num_bins must be >= 2"):
        run_objectives_demo(steps=1, num_bins=1)
    with pytest.raises(ObjectiveError, match="steps and log_every must be >= 1"):
        run_objectives_demo(steps=0)
