"""The linear probe of the control class on frozen encoder features (supplement Sec.
``linear_probe``; analysis only, it never feeds back into training). Which probe samples it
is fit and scored on is :func:`orion_jax.train.probe.probe_split`'s to say;
:mod:`orion_jax.viz.geometry` runs both in ``geometry_report``. The geometry functions'
error class lives here, where both modules can import it."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np


class GeometryError(ValueError):
    """Bad input to a geometry function (shapes, labels, checkpoint kind)."""


def check_ridge(l2: float, name: str) -> None:
    """GeometryError naming ``name`` unless the probe's ridge term ``l2`` is finite and >= 0."""
    if not (np.isfinite(l2) and l2 >= 0):
        raise GeometryError(f"{name} must be a finite number >= 0, got {l2}")


def _probe_fit(x, onehot, lr, l2, steps: int, key):
    """Full-batch gradient descent on the softmax cross-entropy of x [N, D] plus
    ``l2`` / 2 * ||W||^2 (the bias is not decayed) -> (W, b)."""
    w = 0.01 * jax.random.normal(key, (x.shape[1], onehot.shape[1]), jnp.float32)
    b = jnp.zeros((onehot.shape[1],), jnp.float32)

    def loss(params):
        logits = x @ params[0] + params[1]
        fit = -jnp.mean(jnp.sum(onehot * jax.nn.log_softmax(logits), axis=-1))
        return fit + 0.5 * l2 * jnp.sum(params[0] ** 2)

    def _gd_step(params, _):
        grads = jax.grad(loss)(params)
        return jax.tree.map(lambda p, g: p - lr * g, params, grads), None

    params, _ = jax.lax.scan(_gd_step, (w, b), None, length=steps)
    return params


_probe_fit_jit = jax.jit(_probe_fit, static_argnums=4)


def linear_probe(
    features,
    labels,
    num_classes: int,
    *,
    steps: int = 300,
    seed: int = 0,
    test=None,
    l2: float = 0.0,
) -> tuple[dict, float, np.ndarray]:
    """Multinomial logistic-regression probe of the control class (analysis only).

    features [N, D], labels [N] in [0, C). Features are standardised, then full-batch
    gradient descent with step 1/L, L = lambda_max(X^T X / N) / 2 + l2 the smoothness bound
    of softmax cross-entropy (X with a bias column) plus the ridge term ``l2`` / 2 * ||W||^2
    on the standardised features' weights (0, the default: none). Returns weights {"kernel": [D, C],
    "bias": [C]} acting on the raw features, the accuracy and the confusion matrix [C, C]
    (rows true, columns predicted) on ``test=(features, labels)`` if given, else on the fit data.
    """
    x, y = _check_probe_data(features, labels, num_classes, "features")
    check_ridge(l2, "linear_probe: l2")
    mean, scale = x.mean(axis=0), x.std(axis=0)
    scale = np.where(scale > 0, scale, 1.0)
    xs = (x - mean) / scale
    aug = np.concatenate([xs, np.ones((xs.shape[0], 1))], axis=1)
    smooth = 0.5 * np.linalg.eigvalsh(aug.T @ aug / aug.shape[0])[-1] + l2
    onehot = np.eye(num_classes, dtype=np.float32)[y]
    w, b = _probe_fit_jit(
        jnp.asarray(xs, jnp.float32),
        jnp.asarray(onehot),
        jnp.float32(1.0 / smooth),
        jnp.float32(l2),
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
