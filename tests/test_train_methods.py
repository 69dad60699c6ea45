"""Per-method training steps: what each method logs and which losses its gradient sees.

Synthetic batches (random images, labels cycling over every class) instead of arena data:
these tests check bookkeeping, not learning, so they skip the arena's track collection.
"""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from orion_jax import objectives
from orion_jax.config import preset
from orion_jax.data.batch import Batch, batch_spec
from orion_jax.train import steps
from orion_jax.train.methods import configure_for_method, get_method
from orion_jax.train.state import hyper_for, init_state
from orion_jax.train.steps import make_train_step, nc_site_features

KEY = jax.random.PRNGKey(3)


class SyntheticSource:
    """``batch(step)``: random frames and actions, labels 0..K (OOV included) in turn."""

    def __init__(self, cfg):
        self.cfg = cfg
        self.spec = batch_spec(cfg)

    def batch(self, step: int) -> Batch:
        rng = np.random.default_rng(step)
        b = self.cfg.train.batch_size
        num = objectives.num_classes(self.cfg.objective)

        def fill(name, s):
            if name == "label":
                return ((np.arange(b) + step) % num).astype(np.int32)
            if name == "action_mask":
                return np.ones(s.shape, bool)
            if name in ("goal_mask", "negative"):
                return np.zeros(s.shape, bool)
            if s.dtype == np.uint8:
                return rng.integers(0, 256, s.shape, dtype=np.uint8)
            if s.dtype == np.int32:
                return np.zeros(s.shape, np.int32)
            return rng.uniform(-1.0, 1.0, s.shape).astype(np.float32)

        return Batch(**{n: fill(n, getattr(self.spec, n)) for n in Batch.__dataclass_fields__})


def method_cfg(method: str, **changes):
    cfg = preset("tiny", {"train.method": method, "train.steps": 4, **changes})
    return configure_for_method(cfg)


def run_steps(cfg, steps: int):
    """``steps`` jitted train steps from a fresh state -> (state, metrics of each step)."""
    method = get_method(cfg.train.method)
    state = init_state(cfg, method, jax.random.PRNGKey(0))
    hyper = hyper_for(cfg, method)
    step_fn = jax.jit(make_train_step(cfg, method))
    source = SyntheticSource(cfg)
    history = []
    for i in range(steps):
        state, metrics = step_fn(state, source.batch(i), hyper)
        history.append(jax.device_get(metrics))
    return state, history


def expected_violations(stats: objectives.ClassStats, k: int) -> int:
    """Adjacent ordinal classes out of order on the stored axis (numpy, from the stats)."""
    count, mean, axis = (np.asarray(x, np.float64) for x in (stats.count, stats.mean, stats.axis))
    mu_bar = count @ mean / count.sum()
    proj = (mean[:k] - mu_bar) @ axis
    seen = count[:k] > 0
    return int(np.sum((proj[1:] <= proj[:-1]) & seen[1:] & seen[:-1]))


def _rel_err(got, want) -> float:
    """Relative norm difference (float reassociation between two programs stays ~1e-6)."""
    got, want = np.asarray(got, np.float64), np.asarray(want, np.float64)
    return float(np.linalg.norm(got - want) / max(np.linalg.norm(want), 1e-12))


def _baseline_loss(params, cfg, method, batch, hyper, key):
    """The baseline's loss from its definition, with no statistics at all."""
    feats, _, _ = nc_site_features(params, cfg, batch, key)
    if method.family == "nc-etf":
        c = objectives.num_classes(cfg.objective)
        terms = objectives.nc_etf_loss(feats, batch.label, hyper.etf_weights, num_classes=c)
        return terms["total"]
    # Cross-entropy over the K direction bins, written out; OOV samples (label K) left out.
    k = cfg.objective.num_bins
    head = params["ce_head"]
    logits = feats @ head["kernel"][:, :k] + head["bias"][:k]
    in_view = batch.label < k
    logp = jax.nn.log_softmax(logits, axis=-1)
    nll = -jnp.take_along_axis(logp, jnp.minimum(batch.label, k - 1)[:, None], axis=-1)[:, 0]
    return jnp.sum(jnp.where(in_view, nll, 0.0)) / jnp.sum(in_view)


@pytest.mark.parametrize("method", ["nc-etf", pytest.param("ce", marks=pytest.mark.slow)])
def test_stage1_baselines_track_the_ema_axis_as_a_statistic_only(method):
    cfg = method_cfg(method)
    k = cfg.objective.num_bins
    state, history = run_steps(cfg, 2)
    axis = np.asarray(state.class_stats.axis)
    # Before the fix only ORION's loss moved the axis: it stayed zero and every
    # projection tied, so `violations` counted all K - 1 pairs whatever the encoder.
    assert np.linalg.norm(axis) == pytest.approx(1.0, abs=1e-5)
    assert int(history[-1]["violations"]) == expected_violations(state.class_stats, k)
    if method == "ce":  # one output per direction bin; OOV is masked, not a class
        assert state.params["ce_head"]["kernel"].shape[1] == k
    # The statistics do not reach the gradient: it equals the objective's own.
    m = get_method(method)
    batch = jax.tree.map(jnp.asarray, SyntheticSource(cfg).batch(5))
    hyper, key = hyper_for(cfg, m), jax.random.PRNGKey(7)

    def both(params):
        train_loss = lambda p: steps._stage1_loss(p, state, batch, hyper, key, cfg, m)  # noqa: E731
        got, _ = jax.grad(train_loss, has_aux=True)(params)
        return got, jax.grad(_baseline_loss)(params, cfg, m, batch, hyper, key)

    got, want = jax.jit(both)(state.params)
    # One norm over all leaves: a shift-invariant loss leaves float noise on the last bias.
    flat = [np.concatenate([np.ravel(x) for x in jax.tree.leaves(t)]) for t in (got, want)]
    assert _rel_err(*flat) < 1e-4


def test_track_class_stats_is_orion_losss_bookkeeping():
    rng = np.random.default_rng(0)
    k = 4
    feats = jnp.asarray(rng.normal(size=(40, 3)), jnp.float32)
    labels = jnp.asarray(np.arange(40) % (k + 1), jnp.int32)
    stats = objectives.init_class_stats(k + 1, 3)
    _, via_loss = objectives.orion_loss(feats, labels, stats, jnp.ones(3), num_bins=k)
    direct = objectives.track_class_stats(stats, feats, labels, num_bins=k)
    for a, b in zip(via_loss, direct):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    # REPO's 8 classes with K = 9 bins: the axis uses the classes there are (no shape error).
    repo = objectives.track_class_stats(
        objectives.init_class_stats(8, 3), feats, labels % 8, num_bins=9
    )
    assert np.isfinite(np.asarray(repo.axis)).all()


# ---------------------------------------------------------------- stage 2


@functools.cache
def _stage2_grad(cfg, method_name):
    """Jitted grad of the stage-2 loss with its aux, one compile per (config, method)."""
    method = get_method(method_name)

    def fn(params, state, batch, hyper, key):
        return steps._stage2_loss(params, state, batch, hyper, key, cfg, method)

    return jax.jit(jax.grad(fn, has_aux=True))


def _stage2_inputs(method_name, **hyper_changes):
    cfg = method_cfg(method_name, **{"train.batch_size": 8})
    method = get_method(method_name)
    state = init_state(cfg, method, jax.random.PRNGKey(0))
    hyper = hyper_for(cfg, method, **hyper_changes)
    batch = jax.tree.map(jnp.asarray, SyntheticSource(cfg).batch(0))
    return cfg, state, batch, hyper


@pytest.mark.slow  # cold-compile heavy on the 2-core CI box; ./dev test -m slow runs it
def test_vint_trains_without_goal_masking():
    # With every goal hidden (p = 1), NoMaD's distance head has no sample to learn from; ViNT
    # has no goal mask, so its distance loss still sees the whole batch.
    cfg, state, batch, hyper = _stage2_inputs("vint", goal_mask_prob=1.0)
    _, (terms, _, _) = _stage2_grad(cfg, "vint")(state.params, state, batch, hyper, KEY)
    assert float(terms["distance"]) > 0.0


@pytest.mark.parametrize("method", [pytest.param("nomad", marks=pytest.mark.slow), "vint"])
def test_stage2_methods_log_nc_diagnostics_as_statistics_only(method):
    cfg, state, batch, hyper = _stage2_inputs(method)
    grad_fn = _stage2_grad(cfg, method)
    grads, (_, stats, diag) = grad_fn(state.params, state, batch, hyper, KEY)
    for name in ("violations", "cdnv_running", "feature_norm", "etf_cos_gap"):
        assert name in diag and np.isfinite(float(diag[name])), name
    # The running statistics took the batch in and the EMA axis moved ...
    assert float(stats.count.sum()) == batch.label.shape[0]
    assert float(jnp.linalg.norm(stats.axis)) == pytest.approx(1.0, abs=1e-5)
    assert int(diag["violations"]) == expected_violations(stats, cfg.objective.num_bins)
    # ... and nothing of them reaches the loss: other statistics, the very same gradient.
    moved = state._replace(class_stats=stats)
    again, _ = grad_fn(state.params, moved, batch, hyper, KEY)
    for a, b in zip(jax.tree.leaves(grads), jax.tree.leaves(again)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    # Negatives (a goal of another trajectory, labelled K) are not out-of-view samples: they
    # stay out of the statistics, while the action and distance losses still see them.
    negative = jnp.arange(batch.label.shape[0]) < 3
    _, (_, stats, _) = grad_fn(state.params, state, batch.replace(negative=negative), hyper, KEY)
    assert float(stats.count.sum()) == batch.label.shape[0] - 3


@pytest.mark.slow  # cold-compile heavy on the 2-core CI box; ./dev test -m slow runs it
def test_goal_masked_samples_stay_out_of_context_site_statistics():
    # At the context site a hidden goal leaves no goal in the feature: with every goal hidden
    # nothing reaches the statistics; at the goal-encoder site (which always sees the goal)
    # the whole batch does. The loss alone, jitted (no gradient: a smaller compile).
    for site, expected in (("context", 0.0), ("goal_encoder", 8.0)):
        cfg = method_cfg("nomad", **{"train.batch_size": 8, "model.nc_site": site})
        method = get_method("nomad")
        state = init_state(cfg, method, jax.random.PRNGKey(0))
        hyper = hyper_for(cfg, method, goal_mask_prob=1.0)
        batch = jax.tree.map(jnp.asarray, SyntheticSource(cfg).batch(0))

        def loss(params, state, batch, hyper, cfg=cfg, method=method):
            return steps._stage2_loss(params, state, batch, hyper, KEY, cfg, method)

        _, (_, stats, _) = jax.jit(loss)(state.params, state, batch, hyper)
        assert float(stats.count.sum()) == expected, site
        # three negatives (goals of other trajectories) stay out at either site too
        negative = jnp.arange(8) < 3
        _, (_, stats, _) = jax.jit(loss)(
            state.params,
            state,
            batch.replace(negative=negative),
            hyper._replace(goal_mask_prob=jnp.float32(0.0)),
        )
        assert float(stats.count.sum()) == 5.0, site


def test_ordinal_methods_refuse_repo_classes_before_any_data(tmp_path, capsys):
    """ORION's terms order the bins: REPO's orthant classes (8, which num_bins=7 would let
    pass the K+1 class check) are refused naming both fields; nc-etf and ce take them."""
    repo = {"objective.class_scheme": "repo", "objective.num_bins": "7"}
    for name in ("orion", "cdnv", "nc-joint"):
        with pytest.raises(ValueError, match=rf"train.method='{name}' .*class_scheme='ordinal'"):
            configure_for_method(preset("tiny", {**repo, "train.method": name}))
    for name in ("nc-etf", "ce", "nomad"):
        configure_for_method(preset("tiny", {**repo, "train.method": name}))
    from orion_jax.cli import main

    out = tmp_path / "run"
    argv = [
        "pretrain",
        "--preset",
        "tiny",
        "--out",
        str(out),
        "--set",
        "objective.class_scheme=repo",
    ]
    assert main(argv) == 2
    assert "needs objective.class_scheme='ordinal', got 'repo'" in capsys.readouterr().err
    assert not out.exists()
