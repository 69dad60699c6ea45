"""Running statistics, ORION / NC-ETF / CE losses and diagnostics against float64 numpy."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from orion_jax import objectives
from orion_jax.objectives import (
    ClassStats,
    ObjectiveError,
    ce_loss,
    class_mean_cosines,
    class_projections,
    init_ce_head,
    init_class_stats,
    nc1_trace_ratio,
    nc_diagnostics,
    nc_etf_loss,
    ordinal_violations,
    orion_loss,
    update_class_stats,
    within_class_variance_split,
)

# jit whole losses: one compile each is far cheaper than op-by-op dispatch on a shared CPU.
orion_loss = jax.jit(orion_loss, static_argnames=("num_bins", "ord_centre"))
nc_diagnostics = jax.jit(nc_diagnostics, static_argnames=("num_bins",))
nc_etf_loss = jax.jit(nc_etf_loss, static_argnames=("num_classes",))
update_class_stats = jax.jit(update_class_stats)
within_class_variance_split = jax.jit(within_class_variance_split)
nc1_trace_ratio = jax.jit(nc1_trace_ratio, static_argnames=("num_classes",))
ce_loss = jax.jit(ce_loss)

K = 4  # ordinal bins in the random-data tests; class K is out of view
C = K + 1


def _random_batch(rng, n, dim=3, classes=C, missing=()):
    labels = rng.integers(0, classes, n)
    for m in missing:
        labels[labels == m] = (m + 1) % classes
    feats = rng.normal(size=(n, dim)) + labels[:, None] * np.resize([1.0, -0.5, 0.25], dim)
    return feats.astype(np.float32), labels.astype(np.int32)


# ---------------------------------------------------------------- running statistics


def test_running_stats_equal_full_data_in_any_batch_order():
    rng = np.random.default_rng(0)
    batches = [_random_batch(rng, 24, missing=(i % C,) if i % 3 == 0 else ()) for i in range(9)]
    batches.append((np.zeros((5, 3), np.float32), np.full(5, 2, np.int32)))  # one class only
    mask_last = np.array([True, False, True, False, True])
    feats = np.concatenate([b[0] for b in batches])
    labels = np.concatenate([b[1] for b in batches])
    keep = np.concatenate([np.ones(len(labels) - 5, bool), mask_last])
    update = update_class_stats
    for order in (range(len(batches)), rng.permutation(len(batches))):
        stats = init_class_stats(C, 3)
        for i in order:
            mask = mask_last if i == len(batches) - 1 else None
            stats = update(stats, *batches[i], mask)
        for k in range(C):
            x = feats[keep & (labels == k)].astype(np.float64)
            assert float(stats.count[k]) == len(x)
            np.testing.assert_allclose(stats.mean[k], x.mean(0), atol=1e-5)
            np.testing.assert_allclose(stats.m2[k] / len(x), x.var(0), atol=1e-5)


def test_update_leaves_absent_classes_untouched_and_nan_free():
    stats = init_class_stats(C, 2)
    feats = jnp.array([[1.0, 2.0], [3.0, 4.0]])
    stats = update_class_stats(stats, feats, jnp.array([1, 1]))
    assert all(bool(jnp.all(jnp.isfinite(leaf))) for leaf in stats)
    np.testing.assert_array_equal(stats.count, [0, 2, 0, 0, 0])
    np.testing.assert_allclose(stats.mean[1], [2.0, 3.0])
    np.testing.assert_allclose(stats.m2[1], [2.0, 2.0])
    np.testing.assert_array_equal(np.asarray(stats.mean)[[0, 2, 3, 4]], 0.0)


def test_update_refuses_bad_labels_and_shapes():
    stats = init_class_stats(C, 2)
    eager = objectives.update_class_stats  # concrete labels are range-checked outside jit
    with pytest.raises(ObjectiveError, match="labels must lie"):
        eager(stats, jnp.zeros((2, 2)), jnp.array([0, C]))
    with pytest.raises(ObjectiveError, match="features must be"):
        eager(stats, jnp.zeros((2, 3)), jnp.array([0, 1]))


# ---------------------------------------------------------------- NC-ETF metrics


def _np_etf_terms(feats, labels, classes):
    """Independent float64 reference of the NC-ETF metrics over present classes."""
    h = feats.astype(np.float64)
    present = [k for k in range(classes) if np.any(labels == k)]
    mu_g = h.mean(0)
    means = {k: h[labels == k].mean(0) for k in present}
    var = {k: ((h[labels == k] - means[k]) ** 2).sum() / (np.sum(labels == k) - 1) for k in present}
    pairs = [(i, j) for a, i in enumerate(present) for j in present[a + 1 :]]
    cd = np.mean([(var[i] + var[j]) / (2 * np.sum((means[i] - means[j]) ** 2)) for i, j in pairs])
    norms = np.array([np.linalg.norm(means[k] - mu_g) for k in present])
    unit = {k: (means[k] - mu_g) / np.linalg.norm(means[k] - mu_g) for k in present}
    cos = np.array([unit[i] @ unit[j] for i, j in pairs])
    return {"cdnv": cd, "std_norm": norms.std(ddof=1) / norms.mean(), "std_angle": cos.std(ddof=1)}


def test_nc_etf_terms_match_numpy():
    rng = np.random.default_rng(1)
    feats, labels = _random_batch(rng, 60, dim=4, missing=(2,))
    terms = nc_etf_loss(feats, labels, jnp.array([0.1, 10.0, 10.0]), num_classes=C)
    ref = _np_etf_terms(feats, labels, C)
    for name, value in ref.items():
        assert float(terms[name]) == pytest.approx(value, rel=1e-4), name
    total = 0.1 * ref["cdnv"] + 10 * ref["std_norm"] + 10 * ref["std_angle"]
    assert float(terms["total"]) == pytest.approx(total, rel=1e-4)


def test_nc_etf_mask_equals_dropping_rows():
    rng = np.random.default_rng(2)
    feats, labels = _random_batch(rng, 40, dim=3)
    mask = rng.random(40) > 0.3
    w = jnp.ones(3)
    masked = nc_etf_loss(feats, labels, w, num_classes=C, mask=mask)
    dropped = nc_etf_loss(feats[mask], labels[mask], w, num_classes=C)
    for name in masked:
        assert float(masked[name]) == pytest.approx(float(dropped[name]), rel=1e-5)


# ---------------------------------------------------------------- ORION loss


def _np_orion(hist, batch, prev_axis, beta, num_bins):
    """Float64 reference of the dual-track ORION terms from the raw data (no Chan merge)."""
    (hx, hy), (bx, by) = hist, batch
    x = np.concatenate([hx, bx]).astype(np.float64)
    y = np.concatenate([hy, by])
    bx = bx.astype(np.float64)
    classes = num_bins + 1
    seen = [k for k in range(classes) if np.any(y == k)]
    mu = {k: x[y == k].mean(0) for k in seen}
    mu_bar = x.mean(0)
    t = np.arange(num_bins) - (num_bins - 1) / 2
    raw = sum(t[k] * (mu[k] - mu_bar) for k in seen if k < num_bins)
    w_raw = raw / np.linalg.norm(raw)
    w = beta * prev_axis + (1 - beta) * w_raw
    w = w / np.linalg.norm(w)
    cm, var = {}, {}
    for k in seen:
        rows = bx[by == k]
        if len(rows):
            cm[k] = rows.mean(0) - mu_bar
            var[k] = np.mean(np.sum((rows - mu[k]) ** 2, axis=1))
        else:
            cm[k] = mu[k] - mu_bar
            var[k] = np.sum(x[y == k].var(0))
    pairs = [(i, j) for a, i in enumerate(seen) for j in seen[a + 1 :]]
    cd = np.mean([(var[i] + var[j]) / (2 * np.sum((cm[i] - cm[j]) ** 2) + 1e-8) for i, j in pairs])
    ord_ = np.mean([(cm[k] @ w - t[k]) ** 2 for k in seen if k < num_bins])
    resid = np.array([bx[n] - mu[by[n]] for n in range(len(by)) if by[n] < num_bins])
    off = resid - (resid @ w)[:, None] * w[None, :]
    return {"cdnv": cd, "ord": ord_, "orth": np.mean(np.sum(off**2, axis=1))}, w


def test_orion_terms_match_numpy_dual_track():
    rng = np.random.default_rng(3)
    hist = _random_batch(rng, 50, dim=3)
    batch = _random_batch(rng, 30, dim=3, missing=(1,))
    prev_axis = np.array([0.6, 0.0, 0.8])
    stats = update_class_stats(init_class_stats(C, 3), *hist)._replace(axis=jnp.asarray(prev_axis))
    weights = jnp.array([0.5, 2.0, 3.0])
    terms, new_stats = orion_loss(*batch, stats, weights, num_bins=K, axis_ema=0.9)
    ref, w = _np_orion(hist, batch, prev_axis, 0.9, K)
    np.testing.assert_allclose(new_stats.axis, w, atol=1e-5)
    for name, value in ref.items():
        assert float(terms[name]) == pytest.approx(value, rel=1e-4), name
    total = 0.5 * ref["cdnv"] + 2.0 * ref["ord"] + 3.0 * ref["orth"]
    assert float(terms["total"]) == pytest.approx(total, rel=1e-4)


def test_first_axis_is_raw_axis():
    rng = np.random.default_rng(4)
    batch = _random_batch(rng, 40, dim=3)
    _, new_stats = orion_loss(*batch, init_class_stats(C, 3), jnp.ones(3), num_bins=K)
    _, w = _np_orion((batch[0][:0], batch[1][:0]), batch, np.zeros(3), 0.95, K)
    np.testing.assert_allclose(new_stats.axis, w, atol=1e-5)


def _line_geometry(num_bins=5, per_class=3, swap=None):
    """Ordinal classes exactly at t_k e1 (zero spread), OOV at e2 (orthogonal to the line)."""
    t = np.arange(num_bins) - (num_bins - 1) / 2
    centres = [np.array([tk, 0.0, 0.0]) for tk in t] + [np.array([0.0, 2.0, 0.0])]
    if swap is not None:
        i, j = swap
        centres[i], centres[j] = centres[j], centres[i]
    labels = np.repeat(np.arange(num_bins + 1), per_class)
    feats = np.stack([centres[k] for k in labels]).astype(np.float32)
    return jnp.asarray(feats), jnp.asarray(labels, jnp.int32)


def test_line_geometry_has_zero_ordinal_and_orthogonal_loss():
    feats, labels = _line_geometry()
    terms, stats = orion_loss(feats, labels, init_class_stats(6, 3), jnp.ones(3), num_bins=5)
    np.testing.assert_allclose(stats.axis, [1.0, 0.0, 0.0], atol=1e-6)
    assert float(terms["ord"]) == pytest.approx(0.0, abs=1e-10)
    assert float(terms["orth"]) == pytest.approx(0.0, abs=1e-10)
    assert float(terms["cdnv"]) == pytest.approx(0.0, abs=1e-10)
    diag = nc_diagnostics(feats, labels, stats, num_bins=5)
    assert int(diag["violations"]) == 0 and diag["violations"].dtype == jnp.int32


def test_ordinal_centre_removes_the_floor_of_unequal_class_counts():
    """Classes exactly at t_k on a line, counts 1, 2, 8, 6, 3 and no OOV sample: about the
    count-weighted mean ("global") the projections are t_k - sum(n t) / N, so L_ord keeps
    (sum(n t) / N)^2 = 0.16; about the ordinal classes' own mean it is 0. Unknown names fail."""
    t = np.arange(5) - 2.0
    counts = np.array([1, 2, 8, 6, 3])
    labels = np.repeat(np.arange(5), counts)
    feats = np.stack([[t[k], 0.0, 0.0] for k in labels]).astype(np.float32)
    batch = (jnp.asarray(feats), jnp.asarray(labels, jnp.int32))
    floor = (counts @ t / counts.sum()) ** 2
    assert floor == pytest.approx(0.16)
    loss = {
        c: orion_loss(*batch, init_class_stats(6, 3), jnp.ones(3), num_bins=5, ord_centre=c)[0]
        for c in ("global", "ordinal")
    }
    assert float(loss["global"]["ord"]) == pytest.approx(floor, rel=1e-5)
    assert float(loss["ordinal"]["ord"]) == pytest.approx(0.0, abs=1e-10)
    for name in ("cdnv", "orth"):  # only L_ord's centre differs
        assert float(loss["global"][name]) == float(loss["ordinal"][name])
    # before the far-left class is first seen (its targets' mean is not 0) also no floor
    some = labels < 4
    part = (jnp.asarray(feats[some]), jnp.asarray(labels[some], jnp.int32))
    terms, _ = orion_loss(
        *part, init_class_stats(6, 3), jnp.ones(3), num_bins=5, ord_centre="ordinal"
    )
    assert float(terms["ord"]) == pytest.approx(0.0, abs=1e-10)
    with pytest.raises(ObjectiveError, match="objective.ord_centre must be one of global"):
        orion_loss(*batch, init_class_stats(6, 3), jnp.ones(3), num_bins=5, ord_centre="mean")


def test_swapped_class_means_give_violations():
    feats, labels = _line_geometry(swap=(1, 3))
    _, stats = orion_loss(feats, labels, init_class_stats(6, 3), jnp.ones(3), num_bins=5)
    assert int(nc_diagnostics(feats, labels, stats, num_bins=5)["violations"]) > 0
    proj = class_projections(stats.mean[:5], jnp.zeros(3), jnp.array([1.0, 0.0, 0.0]))
    np.testing.assert_allclose(proj, [-2, 1, 0, -1, 2], atol=1e-6)
    assert int(ordinal_violations(proj)) == 2  # pairs (1, 2) and (2, 3) go down
    # an absent class is skipped, not a gap that hides the order of its neighbours
    gap = jnp.array([-2.0, 3.0, 0.0, 2.0, 4.0])
    present = jnp.array([True, True, False, True, True])
    assert int(ordinal_violations(gap, present)) == 1  # NR (3) above NL (2), S absent
    assert int(jax.jit(ordinal_violations)(gap, present)) == 1
    assert int(ordinal_violations(gap, jnp.array([False, True, False, True, True]))) == 1
    assert int(ordinal_violations(gap, jnp.array([True, False, False, True, True]))) == 0


def test_orion_gradient_not_through_stats_and_finite():
    rng = np.random.default_rng(5)
    hist = _random_batch(rng, 40, dim=3)
    feats, labels = _random_batch(rng, 20, dim=3, missing=(0, 4))
    stats = update_class_stats(init_class_stats(C, 3), *hist)

    def total(s, f):
        return orion_loss(f, labels, s, jnp.ones(3), num_bins=K)[0]["total"]

    grad = jax.jit(jax.grad(total, argnums=(0, 1)))
    g_stats, g_feats = grad(stats, jnp.asarray(feats))
    assert isinstance(g_stats, ClassStats)
    for leaf in g_stats:
        np.testing.assert_array_equal(leaf, 0.0)
    assert bool(jnp.all(jnp.isfinite(g_feats))) and float(jnp.abs(g_feats).sum()) > 0
    # From empty statistics (first batch, OOV missing) the gradient is still finite.
    _, g0 = grad(init_class_stats(C, 3), jnp.asarray(feats))
    assert bool(jnp.all(jnp.isfinite(g0)))


def test_orion_jit_and_vmap_over_weights():
    rng = np.random.default_rng(6)
    feats, labels = _random_batch(rng, 30, dim=3)
    stats = update_class_stats(init_class_stats(C, 3), *_random_batch(rng, 30, dim=3))
    variants = jnp.array([[1, 0, 0], [1, 1, 0], [0, 1, 1], [1, 0, 1], [1, 1, 1]], jnp.float32)

    def run(w):
        return orion_loss(feats, labels, stats, w, num_bins=K)

    terms_v, stats_v = jax.jit(jax.vmap(run))(variants)
    for i, w in enumerate(variants):
        terms, new = jax.jit(run)(w)
        for name in terms:
            assert float(terms_v[name][i]) == pytest.approx(float(terms[name]), rel=1e-5)
        np.testing.assert_allclose(stats_v.axis[i], new.axis, rtol=1e-6)
    with pytest.raises(ObjectiveError, match="num_bins"):
        orion_loss(feats, labels, stats, jnp.ones(3), num_bins=K + 1)


# ---------------------------------------------------------------- CE and diagnostics


def test_ce_loss_is_over_the_k_bins_with_oov_masked():
    rng = np.random.default_rng(7)
    feats, labels = _random_batch(rng, 16, dim=3)  # labels 0..K, K = out of view
    assert (labels == K).any() and (labels < K).any()
    assert objectives.ce_num_classes(objectives.ObjectiveConfig(num_bins=K)) == K
    repo = objectives.ObjectiveConfig(class_scheme="repo")
    assert objectives.ce_num_classes(repo) == 8  # every orthant is a class
    head = init_ce_head(jax.random.key(0), 3, K)
    mask = np.arange(16) % 4 != 0
    terms = ce_loss(head, feats, labels, mask)
    logits = feats.astype(np.float64) @ np.asarray(head["kernel"], np.float64)
    logp = logits - np.log(np.exp(logits).sum(1, keepdims=True))
    keep = mask & (labels < K)  # OOV samples have no direction bin: no loss, no accuracy
    nll = -logp[np.flatnonzero(keep), labels[keep]]
    assert float(terms["ce"]) == pytest.approx(nll.mean(), rel=1e-5)
    acc = (logits.argmax(1) == labels)[keep].mean()
    assert float(terms["accuracy"]) == pytest.approx(acc)
    # No gradient reaches an OOV sample's feature.
    grad = jax.grad(lambda f: ce_loss(head, f, labels)["total"])(jnp.asarray(feats))
    assert np.all(np.asarray(grad)[labels == K] == 0.0)
    assert np.any(np.asarray(grad)[labels < K] != 0.0)
    with pytest.raises(ObjectiveError, match="labels"):
        objectives.ce_loss(head, feats, np.full(16, K + 1, np.int32))
    # under jit (labels traced, so not refused) REPO's -1 (a negative) carries no weight
    # either, rather than counting as class 0
    neg = np.where(np.arange(16) < 4, -1, labels).astype(np.int32)
    only = ce_loss(head, feats[4:], labels[4:])
    assert float(ce_loss(head, feats, neg)["ce"]) == pytest.approx(float(only["ce"]), rel=1e-6)


def test_simplex_etf_cosines():
    means = jnp.eye(C) - 1.0 / C  # a simplex ETF centred at the origin
    cos = np.asarray(class_mean_cosines(means, jnp.zeros(C)))
    off = cos[~np.eye(C, dtype=bool)]
    np.testing.assert_allclose(off, -1.0 / (C - 1), atol=1e-6)
    np.testing.assert_allclose(np.diag(cos), 1.0, atol=1e-6)


def test_variance_split_and_nc1_match_numpy():
    rng = np.random.default_rng(8)
    feats, labels = _random_batch(rng, 50, dim=3)
    h = feats.astype(np.float64)
    means = np.stack([h[labels == k].mean(0) for k in range(C)])
    axis = np.array([0.0, 0.6, 0.8])
    along, across = within_class_variance_split(
        jnp.asarray(feats), labels, jnp.asarray(means, jnp.float32), jnp.asarray(axis, jnp.float32)
    )
    r = h - means[labels]
    assert float(along) == pytest.approx(np.mean((r @ axis) ** 2), rel=1e-4)
    assert float(across) == pytest.approx(np.mean(np.sum(r**2, 1) - (r @ axis) ** 2), rel=1e-4)
    sigma_w = r.T @ r / len(h)
    cm = means - h.mean(0)
    sigma_b = cm.T @ cm / C
    nc1 = np.trace(sigma_w @ np.linalg.pinv(sigma_b)) / C
    assert float(nc1_trace_ratio(jnp.asarray(feats), labels, num_classes=C)) == pytest.approx(
        nc1, rel=1e-3
    )


def test_orion_mask_with_padding_labels_equals_dropping_rows():
    rng = np.random.default_rng(9)
    feats, labels = _random_batch(rng, 24, dim=3)
    stats = update_class_stats(init_class_stats(C, 3), *_random_batch(rng, 30, dim=3))
    mask = np.arange(24) % 3 != 0
    padded = np.where(mask, labels, -1).astype(np.int32)  # padding rows carry an invalid label
    w = jnp.array([1.0, 2.0, 3.0])
    objectives.update_class_stats(stats, feats, padded, mask)  # eager check skips masked rows
    masked, s_masked = orion_loss(feats, padded, stats, w, num_bins=K, mask=mask)
    dropped, s_dropped = orion_loss(feats[mask], labels[mask], stats, w, num_bins=K)
    for name in masked:
        assert float(masked[name]) == pytest.approx(float(dropped[name]), rel=1e-5), name
    np.testing.assert_allclose(s_masked.mean, s_dropped.mean, atol=1e-6)
    np.testing.assert_array_equal(s_masked.count, s_dropped.count)


def test_nc_diagnostics_takes_class_count_from_stats():
    # REPO labels (8 classes) with the ordinal num_bins of the config: no class is dropped.
    rng = np.random.default_rng(10)
    feats, labels = _random_batch(rng, 64, dim=3, classes=8)
    stats = update_class_stats(init_class_stats(8, 3), feats, labels)
    diag = nc_diagnostics(feats, labels, stats, num_bins=5)
    h = feats.astype(np.float64)
    means = np.stack([h[labels == k].mean(0) for k in range(8)])
    assert float(diag["feature_norm"]) == pytest.approx(np.linalg.norm(h, axis=1).mean(), rel=1e-5)
    cos = means - means.mean(0)  # about the class means' own centre, not the sample mean
    cos = cos / np.linalg.norm(cos, axis=1, keepdims=True)
    off = (cos @ cos.T)[np.triu_indices(8, 1)]
    assert float(diag["etf_cos_gap"]) == pytest.approx(np.mean(np.abs(off + 1 / 7)), rel=1e-4)


def test_etf_cos_gap_targets_the_simplex_of_the_classes_seen():
    # three of six classes seen, their means a simplex ETF about the global mean (equal
    # counts): pairwise cosines -1/2, so the gap is 0 (against -1/5 for all six it was 0.3)
    angles = 2 * np.pi * np.arange(3) / 3
    means = np.stack([np.cos(angles), np.sin(angles), np.zeros(3)], axis=1)
    labels = np.repeat(np.array([0, 2, 5], np.int32), 4)
    feats = np.repeat(means, 4, axis=0).astype(np.float32)
    stats = update_class_stats(init_class_stats(6, 3), feats, labels)
    diag = nc_diagnostics(feats, labels, stats, num_bins=5)
    assert float(diag["etf_cos_gap"]) == pytest.approx(0.0, abs=1e-6)


def test_an_etf_of_class_means_reads_as_one_whatever_the_class_counts():
    """Six class means an exact simplex ETF, drawn 45/150/200/94/22/1 times (a held-out
    probe's skewed class mix): the gap, STD Norm and STD Angle are 0 about the class means'
    own centre; about the count-weighted sample mean (before session 30) the gap was 0.21."""
    etf = np.eye(6) - 1.0 / 6  # centred one-hot vectors: pairwise cosines -1/5
    counts = np.array([45, 150, 200, 94, 22, 1])
    labels = np.repeat(np.arange(6), counts).astype(np.int32)
    feats = (etf[labels] + 3.0).astype(np.float32)  # anywhere in feature space
    stats = update_class_stats(init_class_stats(6, 6), feats, labels)
    diag = nc_diagnostics(feats, labels, stats, num_bins=5)
    for key in ("etf_cos_gap", "std_norm", "std_angle"):
        assert float(diag[key]) == pytest.approx(0.0, abs=1e-4), key
    off = objectives.class_mean_cosines(stats.mean, objectives.global_mean(stats))
    weighted_gap = np.mean(np.abs(np.asarray(off)[np.triu_indices(6, 1)] + 0.2))
    assert weighted_gap > 0.1  # what centring on the sample mean gave
