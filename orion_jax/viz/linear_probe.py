"""The linear probe of the control class on frozen encoder features (supplement Sec.
``linear_probe``; analysis only, it never feeds back into training), and which probe samples
it is fit and scored on. :mod:`orion_jax.viz.geometry` runs it in ``geometry_report``; the
geometry functions' error class lives here, where both modules can import it."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np


class GeometryError(ValueError):
    """Bad input to a geometry function (shapes, labels, checkpoint kind)."""


def _probe_fit(x, onehot, lr, steps: int, key):
    """Full-batch gradient descent on the softmax cross-entropy of x [N, D] -> (W, b)."""
    w = 0.01 * jax.random.normal(key, (x.shape[1], onehot.shape[1]), jnp.float32)
    b = jnp.zeros((onehot.shape[1],), jnp.float32)

    def loss(params):
        logits = x @ params[0] + params[1]
        return -jnp.mean(jnp.sum(onehot * jax.nn.log_softmax(logits), axis=-1))

    def _gd_step(params, _):
        grads = jax.grad(loss)(params)
        return jax.tree.map(lambda p, g: p - lr * g, params, grads), None

    params, _ = jax.lax.scan(_gd_step, (w, b), None, length=steps)
    return params


_probe_fit_jit = jax.jit(_probe_fit, static_argnums=3)


def linear_probe(
    features, labels, num_classes: int, *, steps: int = 300, seed: int = 0, test=None
) -> tuple[dict, float, np.ndarray]:
    """Multinomial logistic-regression probe of the control class (analysis only).

    features [N, D], labels [N] in [0, C). Features are standardised, then full-batch
    gradient descent with step 1/L, L = lambda_max(X^T X / N) / 2 the smoothness bound of
    softmax cross-entropy (X with a bias column). Returns weights {"kernel": [D, C],
    "bias": [C]} acting on the raw features, the accuracy and the confusion matrix [C, C]
    (rows true, columns predicted) on ``test=(features, labels)`` if given, else on the fit data.
    """
    x, y = _check_probe_data(features, labels, num_classes, "features")
    mean, scale = x.mean(axis=0), x.std(axis=0)
    scale = np.where(scale > 0, scale, 1.0)
    xs = (x - mean) / scale
    aug = np.concatenate([xs, np.ones((xs.shape[0], 1))], axis=1)
    smooth = 0.5 * np.linalg.eigvalsh(aug.T @ aug / aug.shape[0])[-1]
    onehot = np.eye(num_classes, dtype=np.float32)[y]
    w, b = _probe_fit_jit(
        jnp.asarray(xs, jnp.float32),
        jnp.asarray(onehot),
        jnp.float32(1.0 / smooth),
        int(steps),
        jax.random.PRNGKey(seed),
    )
    w, b = np.asarray(w, np.float64), np.asarray(b, np.float64)
    weights = {"kernel": w / scale[:, None], "bias": b - (mean / scale) @ w}
    ex, ey = (x, y) if test is None else _check_probe_data(*test, num_classes, "test")
    pred = np.argmax(ex @ weights["kernel"] + weights["bias"], axis=1)
    confusion = np.zeros((num_classes, num_classes), np.int64)
    np.add.at(confusion, (ey, pred), 1)
    return weights, float(np.mean(pred == ey)), confusion


def _check_probe_data(features, labels, num_classes, what):
    x = np.asarray(features, np.float64)
    y = np.asarray(labels).astype(np.int64)
    if x.ndim != 2 or y.shape != (x.shape[0],) or x.shape[0] == 0:
        raise GeometryError(f"linear_probe: {what} {x.shape} and labels {y.shape} do not match")
    if y.min() < 0 or y.max() >= num_classes:
        raise GeometryError(
            f"linear_probe: {what} labels span [{y.min()}, {y.max()}], outside [0, {num_classes})"
        )
    return x, y


def probe_split(
    groups: np.ndarray, num_batches: int, trajectories: np.ndarray | None = None
) -> tuple[np.ndarray, str]:
    """Which probe samples the linear probe is fit on (mask [N]) and, in words, how it is
    scored. Samples of two or more maps or dataset folders (``groups`` [N], the batches'
    ``dataset_id``): fit on the first of them by id, scored on the rest, so no frame is in
    both. One map or folder whose samples come from two or more trajectories
    (``trajectories`` [N], the batches' ``traj_id``): the same cut by trajectory, so no
    observation frame is in both. Else the first half of the batches, then the rest, which
    draw from the same frames. One batch of one trajectory: fit and scored on the same
    samples.

    The cut by id is where the fit side's share of the samples comes closest to half (maps
    and trajectories hold unequal numbers of frames), each side keeping at least one id; of
    two cuts equally close, the one with the smaller fit side."""
    groups = np.asarray(groups)
    ids = np.unique(groups)
    if ids.size >= 2:
        fit, k = _cut_by_id(groups, ids)
        return fit, (
            f"fit on dataset_id {', '.join(map(str, ids[:k]))} "
            f"({int(fit.sum())} samples), scored on {', '.join(map(str, ids[k:]))} "
            f"({int((~fit).sum())} samples)"
        )
    n = groups.shape[0]
    if trajectories is not None:
        trajectories = np.asarray(trajectories)
        if trajectories.shape != groups.shape:
            raise GeometryError(
                f"probe_split: trajectories {trajectories.shape} and groups {groups.shape} "
                "do not match"
            )
        tids = np.unique(trajectories)
        if tids.size >= 2:
            fit, k = _cut_by_id(trajectories, tids)
            return fit, (
                f"fit on {k} of the {tids.size} trajectories drawn, by traj_id "
                f"({int(fit.sum())} samples), scored on the other {tids.size - k} "
                f"({int((~fit).sum())} samples; one map or folder: its other trajectories)"
            )
    n_fit = n * (num_batches // 2) // max(num_batches, 1)
    if n_fit == 0 or n_fit == n:
        return np.ones(n, bool), f"fit and scored on the same {n} samples (one batch, one map)"
    fit = np.arange(n) < n_fit
    return fit, (
        f"fit on the first {num_batches // 2} of {num_batches} batches ({n_fit} samples), "
        f"scored on the rest ({n - n_fit}; one map: both draw from its frames)"
    )


def _cut_by_id(values: np.ndarray, ids: np.ndarray) -> tuple[np.ndarray, int]:
    """The mask of the samples whose id is among ``ids[:k]`` (``ids``: the sorted distinct
    ``values``, two or more), for the k that brings their share nearest half, and that k."""
    sizes = np.unique(values, return_counts=True)[1]
    before = np.cumsum(sizes)[:-1]  # samples of ids[:k + 1], k = 0 .. len(ids) - 2
    k = int(np.argmin(np.abs(before - values.shape[0] / 2))) + 1
    return np.isin(values, ids[:k]), k
