"""The class probes of evaluation traces: the nearest-class-mean rule as a linear probe, and
``orion geometry``'s fitted linear probes found by the weights they were fitted on."""

import jax
import numpy as np
import pytest

from orion_jax.evaluate import probes


def test_nearest_mean_is_the_linear_rule_and_skips_unseen_classes():
    rng = np.random.default_rng(0)
    means = rng.normal(size=(6, 5)) * 3
    valid = np.array([True, True, False, True, True, True])
    means[2] = np.nan  # an unseen class's mean may be anything, NaN too: never the label
    feats = rng.normal(size=(400, 5)) * 3
    feats[:20] = rng.normal(size=(20, 5)) * 1e-3  # near the origin, where class 2 was
    d2 = ((feats[:, None] - means[None]) ** 2).sum(-1)
    want = np.argmin(np.where(valid, d2, np.inf), axis=1)
    got = np.asarray(probes.probe_label(feats, probes.nearest_mean_probe(means, valid)))
    assert got.dtype == np.int32 and np.array_equal(got, want)
    assert not np.any(got == 2)


def test_fitted_probes_are_found_by_the_weights_they_read(tmp_path):
    params = {"a": np.arange(6.0, dtype=np.float32).reshape(2, 3), "b": {"c": np.ones(2)}}
    other = {"a": params["a"] + 1, "b": params["b"]}
    kernel, bias = np.ones((4, 3)), np.array([0.0, 1.0, 2.0])
    entry = {"digest": probes.params_digest(params), "name": "orion", "checkpoint": "s2.npz"}
    path = probes.save_linear_probes(tmp_path / "p.npz", [entry | {"kernel": kernel, "bias": bias}])
    found = probes.load_linear_probes(path)
    got = probes.probe_for(found, params, "run/ckpt.npz", (4, 3))
    assert np.array_equal(got["kernel"], kernel) and got["bias"].dtype == np.float32
    assert probes.params_digest(other) != entry["digest"]
    with pytest.raises(probes.ProbeError, match=r"run/o.npz: no linear probe in .*p.npz .*s2.npz"):
        probes.probe_for(found, other, "run/o.npz", (4, 3))
    with pytest.raises(probes.ProbeError, match=r"reads \(4, 3\) .* gives \(8, 3\)"):
        probes.probe_for(found, params, "run/ckpt.npz", (8, 3))
    path.write_bytes(path.read_bytes()[:40])  # cut short
    with pytest.raises(probes.ProbeError, match=r"p.npz is truncated"):
        probes.load_linear_probes(path)
    with pytest.raises(probes.ProbeError, match=r"gone.npz does not exist"):
        probes.load_linear_probes(tmp_path / "gone.npz")


def test_load_methods_reads_a_linear_probe_for_every_checkpoint(tmp_path):
    """``--linear-probe``: each checkpoint's traces use the probe fitted on its EMA weights,
    and the method says so; without a file it is the nearest class mean of its statistics,
    and a checkpoint the file has no probe for is refused by name."""
    from test_evaluate_protocol import _cfg, _tiny_checkpoint

    from orion_jax.evaluate.methods import load_methods
    from orion_jax.objectives import num_classes
    from orion_jax.train.checkpoint import load_checkpoint, save_checkpoint

    cfg = _cfg()
    plain = _tiny_checkpoint(tmp_path / "a.npz", cfg)
    saved = load_checkpoint(plain)
    c, d = num_classes(cfg.objective), cfg.model.encoding_size
    count = np.zeros(c, np.float32)
    count[:2] = 5.0
    stats = {"count": count, "mean": np.ones((c, d), np.float32)}
    seen = save_checkpoint(
        tmp_path / "b.npz", saved.state | {"class_stats": stats}, config=saved.config,
        meta=saved.meta,
    )  # fmt: skip
    (method,) = load_methods([str(seen)])
    assert method.probe == "nearest class mean"
    assert set(method.params[0]["nc_probe"]) == {"kernel", "bias"}
    ema = jax.tree.map(np.asarray, load_checkpoint(seen).state["ema_params"])
    kernel = np.random.default_rng(1).normal(size=(d, c))
    entry = {"digest": probes.params_digest(ema), "kernel": kernel, "bias": np.zeros(c)}
    file = probes.save_linear_probes(tmp_path / "probes.npz", [entry])
    (method,) = load_methods([str(seen)], linear_probes=[str(file)])
    assert method.probe == f"linear ({file})"
    assert np.allclose(method.params[0]["nc_probe"]["kernel"], kernel)
    twin = probes.save_linear_probes(tmp_path / "twin.npz", [entry | {"kernel": kernel + 1}])
    with pytest.raises(ValueError, match=r"probes.npz and .*twin.npz hold other linear probes"):
        load_methods([str(seen)], linear_probes=[str(file), str(twin)])
    (method,) = load_methods([str(seen)], linear_probes=[str(file), str(file)])  # same: fine
    (method,) = load_methods([str(plain)])  # no class statistics: no probe
    assert method.probe == "" and "nc_probe" not in method.params[0]
    moved = jax.tree.map(lambda a: a + 1e-3, saved.state["ema_params"])  # other weights
    other = save_checkpoint(
        tmp_path / "other.npz", saved.state | {"ema_params": moved}, config=saved.config,
        meta=saved.meta,
    )  # fmt: skip
    with pytest.raises(probes.ProbeError, match=r"other.npz: no linear probe in .*probes.npz"):
        load_methods([str(seen), str(other)], label=["x", "y"], linear_probes=[str(file)])
