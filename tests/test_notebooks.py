"""Representation-geometry helpers (orion_jax.viz.geometry) and the analysis notebook.

The notebook reads its parameters from ORION_NB_* environment variables (see its first
code cell); the test sets them so it runs on tiny settings into a temporary OUT_DIR, and
points the kernel's JAX at the suite's persistent compilation cache.
"""

import json
import os
from pathlib import Path

import numpy as np
import pytest

from orion_jax.config import preset, to_dict
from orion_jax.train import probe
from orion_jax.train.checkpoint import save_checkpoint
from orion_jax.viz import geometry, geometry_io

REPO = Path(__file__).resolve().parents[1]
NOTEBOOK = REPO / "notebooks" / "representation_geometry.ipynb"
FIGURES = ("cosine_matrices.png", "projections.png", "linear_probe.png")


def _clusters(rng, centres, n_per, noise):
    feats = np.concatenate([c + noise * rng.standard_normal((n_per, len(c))) for c in centres])
    labels = np.repeat(np.arange(len(centres)), n_per)
    return feats, labels


def test_probe_split_keeps_maps_then_trajectories_apart_else_takes_batch_halves():
    def split(groups, num_batches, trajectories=None):  # one trajectory unless given
        groups = np.asarray(groups)
        trajs = np.zeros_like(groups) if trajectories is None else trajectories
        return probe.probe_split(groups, num_batches, trajs)

    groups = np.array([3, 0, 1, 3, 2, 0, 1, 2])  # four maps: fit on 0, 1; score on 2, 3
    fit, text = split(groups, num_batches=2)
    assert fit.tolist() == [False, True, True, False, False, True, True, False]
    assert text == "fit on dataset_id 0, 1 (4 samples), scored on 2, 3 (4 samples)"
    fit, text = split(np.array([5, 5, 7]), num_batches=1)  # odd: 1 fit, 1 scored
    assert fit.tolist() == [True, True, False] and text.endswith("scored on 7 (1 samples)")
    # unequal maps: the cut by id nearest half the samples (the main job's maps held 61 and
    # 195 frames between ids 0-1 and 2-3); each side keeps at least one map
    groups = np.repeat([0, 1, 2, 3], [20, 41, 90, 105])
    fit, text = split(groups, num_batches=2)
    assert text == "fit on dataset_id 0, 1, 2 (151 samples), scored on 3 (105 samples)"
    fit, text = split(np.repeat([0, 1], [50, 2]), num_batches=1)
    assert text == "fit on dataset_id 0 (50 samples), scored on 1 (2 samples)"
    fit, text = split(np.zeros(6, int), num_batches=3)  # one trajectory, three batches
    assert fit.tolist() == [True, True, False, False, False, False]
    assert "first 1 of 3 batches" in text and "one trajectory: both draw" in text
    fit, text = split(np.zeros(4, int), num_batches=1)
    assert fit.all() and "the same 4 samples (one batch of one trajectory)" in text
    # one map or folder of several trajectories: the same cut by traj_id, whatever the
    # batches (one batch too); the maps' cut comes first
    trajs = np.array([4, 0, 9, 0, 4, 9, 9, 1])  # sizes 2, 1, 2, 3 by id 0, 1, 4, 9
    fit, text = split(np.zeros(8, int), num_batches=1, trajectories=trajs)
    assert fit.tolist() == [False, True, False, True, False, False, False, True]
    assert text == (
        "fit on 2 of the 4 trajectories drawn, by traj_id (3 samples), scored on the other 2 "
        "(5 samples; one map or folder: its other trajectories)"
    )
    fit, _ = split(np.repeat([0, 1], 4), num_batches=2, trajectories=trajs)
    assert fit.tolist() == [True] * 4 + [False] * 4
    for groups in (np.zeros(6, int), np.arange(6)):  # checked before either cut
        with pytest.raises(ValueError, match=r"trajectories \(3,\) and groups \(6,\)"):
            probe.probe_split(groups, 3, np.ones(3))


def test_geometry_report_scores_the_probe_on_the_maps_it_was_not_fit_on(monkeypatch):
    """Two maps whose classes sit on opposite sides: fit on map 0 alone, the probe meets map
    1's shifted features and errs; the batch halves (the old split) would have scored it on
    samples of the map it was fit on as well."""
    rng = np.random.default_rng(3)
    labels = np.tile(np.repeat(np.arange(2), 20), 2)
    maps = np.repeat(np.arange(2), 40)
    sign = np.where(maps == 0, 1.0, -1.0)[:, None]  # map 1 reverses what the classes look like
    feats = (sign * (labels[:, None] * 2.0 - 1.0) * np.ones((1, 3))).astype(np.float32)
    feats = feats + 0.05 * rng.standard_normal(feats.shape).astype(np.float32)
    monkeypatch.setattr(geometry, "probe_features", lambda *a, **k: (feats, labels, maps, maps))
    rep = geometry.geometry_report(None, preset("tiny"), None, range(2))
    assert rep["probe_split"] == "fit on dataset_id 0 (40 samples), scored on 1 (40 samples)"
    assert rep["probe_accuracy"] == 0.0  # every scored sample is on the other side
    # the same two halves as two trajectories of one map: cut by traj_id, the same result,
    # and nc_probe's cross-fit (the demo's stage-1 line) takes the same split
    one_map = (feats, labels, np.zeros_like(maps), maps)
    monkeypatch.setattr(geometry, "probe_features", lambda *a, **k: one_map)
    rep = geometry.geometry_report(None, preset("tiny"), None, range(2))
    assert rep["probe_split"].startswith("fit on 1 of the 2 trajectories drawn, by traj_id (40")
    assert rep["probe_accuracy"] == 0.0
    monkeypatch.setattr(probe, "probe_features", lambda *a, **k: one_map)
    crossed = probe.nc_probe(None, preset("tiny"), None, range(2), cross_fit=True)
    assert crossed["probe_split"] == rep["probe_split"]
    np.testing.assert_allclose(crossed["axis"], rep["axis"])


def test_linear_probe_separates_linearly_separable_classes():
    rng = np.random.default_rng(0)
    centres = 3.0 * np.eye(4, 8)  # four classes on orthogonal directions of R^8
    x, y = _clusters(rng, centres, 50, 0.5)
    xt, yt = _clusters(rng, centres, 50, 0.5)
    weights, acc, conf = geometry.linear_probe(x, y, 4, steps=200, test=(xt, yt))
    assert acc > 0.97
    assert conf.sum() == 200 and np.all(conf.sum(axis=1) == 50)
    assert np.trace(conf) == round(acc * 200)
    assert weights["kernel"].shape == (8, 4) and weights["bias"].shape == (4,)


def test_linear_probe_boundary_of_symmetric_1d_classes_is_at_the_midpoint():
    # Two mirror-image classes on a line: by symmetry the logistic boundary is x = 2,
    # the midpoint of the class centres 1 and 3, for any amount of training.
    base = np.linspace(-0.8, 0.8, 41)
    x = np.concatenate([1.0 + base, 3.0 + base])[:, None]
    y = np.repeat([0, 1], 41)
    weights, acc, _ = geometry.linear_probe(x, y, 2, steps=300)
    dw = weights["kernel"][0, 1] - weights["kernel"][0, 0]
    db = weights["bias"][1] - weights["bias"][0]
    assert dw > 0
    assert abs(-db / dw - 2.0) < 1e-3
    assert acc == 1.0


def test_linear_probe_ridge_term_reaches_its_stationary_point():
    """With l2 > 0 the objective is strongly convex in W: after enough steps its gradient on
    the standardised features' weights, X^T (p - Y) / N + l2 W, is ~0, and so is the
    bias's, mean(p - Y) with no decay term; the weights shrink as l2 grows. Bad l2 values
    are refused."""
    rng = np.random.default_rng(3)
    x, y = _clusters(rng, 2.0 * np.eye(3, 5), 40, 1.0)
    mean, scale = x.mean(axis=0), x.std(axis=0)
    xs = (x - mean) / scale
    norms = []
    for l2 in (0.0, 0.05, 0.5):
        weights, _, _ = geometry.linear_probe(x, y, 3, steps=3000, l2=l2)
        w = weights["kernel"] * scale[:, None]  # back onto the standardised features
        logits = x @ weights["kernel"] + weights["bias"]
        p = np.exp(logits - logits.max(axis=1, keepdims=True))
        p /= p.sum(axis=1, keepdims=True)
        grad = xs.T @ (p - np.eye(3)[y]) / len(y) + l2 * w
        if l2 > 0:
            assert np.abs(grad).max() < 1e-4, (l2, np.abs(grad).max())
            bias_grad = (p - np.eye(3)[y]).mean(axis=0)  # a decayed bias would leave this off 0
            assert np.abs(bias_grad).max() < 1e-4, (l2, bias_grad)
        norms.append(np.linalg.norm(w))
    assert norms[0] > norms[1] > norms[2], norms
    for bad in (-0.1, float("nan")):
        with pytest.raises(ValueError, match="l2 must be a finite number >= 0"):
            geometry.linear_probe(x, y, 3, l2=bad)


def test_geometry_report_passes_the_probe_ridge_term(monkeypatch, tmp_path):
    from orion_jax.evaluate.probes import load_linear_probes

    rng = np.random.default_rng(4)
    labels = rng.choice(6, size=200)
    feats = (np.eye(6, 8)[labels] + 0.3 * rng.standard_normal((200, 8))).astype(np.float32)
    groups = np.repeat([0, 1], 100)
    monkeypatch.setattr(geometry, "probe_features", lambda *a, **k: (feats, labels, groups, groups))
    plain = geometry.geometry_report(None, preset("tiny"), None, range(2))
    ridge = geometry.geometry_report(None, preset("tiny"), None, range(2), probe_l2=1.0)
    assert plain["probe_l2"] == 0.0 and ridge["probe_l2"] == 1.0
    kernel = lambda rep: np.linalg.norm(rep["probe_weights"]["kernel"])  # noqa: E731
    assert kernel(ridge) < kernel(plain)
    # geometry.md names a non-zero ridge term; geometry.json and the probe file keep it
    for l2, rep in ((0.0, plain), (1.0, ridge)):
        out = tmp_path / f"l2-{l2}"
        written = geometry_io.write_geometry(
            {
                "orion": rep
                | {"params_digest": "d", "stage": 1, "weights": "params", "checkpoint": "c"}
            },
            out,
            5,
        )
        md = written["table"].read_text()
        assert ("linear probe ridge term (l2): 1" in md) == (l2 > 0), md
        assert json.loads(written["json"].read_text())["probe_l2"] == l2
        (entry,) = load_linear_probes(written["probes"]).values()
        assert entry["l2"] == l2


def test_classes_under_min_class_samples_are_left_out_of_the_nc_diagnostics(monkeypatch, tmp_path):
    """A class of one sample has no spread (it lowers the CDNV of its pairs): with
    ``min_class_samples`` above its count it is left out of every diagnostic, exactly as if
    its samples were not there, while its count is kept and the linear probe still sees it;
    the axis measures leave out each side's own small classes."""
    rng = np.random.default_rng(5)
    labels = np.concatenate([rng.choice([0, 1, 2, 3, 5], size=199), [4]])  # FL: one sample
    feats = (2.0 * np.eye(6, 8)[labels] + 0.3 * rng.standard_normal((200, 8))).astype(np.float32)
    cfg = preset("tiny")
    whole = probe.features_probe(feats, labels, cfg)
    fewer = probe.features_probe(feats, labels, cfg, min_class_samples=2)
    absent = probe.features_probe(feats[:199], labels[:199], cfg)
    assert whole["left_out"].tolist() == [] and fewer["left_out"].tolist() == [4]
    assert fewer["counts"].tolist() == whole["counts"].tolist() and fewer["counts"][4] == 1
    for key in ("cdnv_running", "violations", "orth_var", "etf_cos_gap", "feature_norm"):
        assert fewer[key] == pytest.approx(absent[key], rel=1e-6), key
    assert fewer["cdnv_running"] != pytest.approx(whole["cdnv_running"], rel=1e-3)
    assert np.isnan(fewer["cosines"][4]).all() and np.isnan(fewer["cosines"][:, 4]).all()
    np.testing.assert_allclose(
        np.delete(np.delete(fewer["cosines"], 4, 0), 4, 1),
        np.delete(np.delete(absent["cosines"], 4, 0), 4, 1),
        rtol=1e-5,
    )
    groups = np.repeat([0, 1], 100)  # the one FL sample is on the scored side
    monkeypatch.setattr(geometry, "probe_features", lambda *a, **k: (feats, labels, groups, groups))
    rep = geometry.geometry_report(None, cfg, None, range(2), min_class_samples=2)
    assert rep["min_class_samples"] == 2 and rep["left_out"].tolist() == [4]
    assert rep["axis_left_out"] == {"fit": [], "scored": [4]}
    assert np.isnan(fewer["projections"][4]) and np.isfinite(fewer["projections"][:4]).all()
    assert rep["probe_confusion"].sum() == 100  # the probe scores every sample
    kept = np.arange(200) != 199
    fit = groups[kept] == 0
    same = probe.on_fitted_axis(feats[kept], labels[kept], cfg, fit)
    assert rep["violations"] == same["violations"]
    assert rep["orth_var"] == pytest.approx(same["orth_var"], rel=1e-6)
    # geometry.md names the classes left out, and a side's own where they differ
    md = geometry_io.write_geometry(
        {"orion": rep | {"stage": 1, "weights": "params", "checkpoint": "c"}}, tmp_path / "geo", 5
    )["table"].read_text()
    assert "NC diagnostics of classes of >= 2 samples; left out: FL; on the axis, of the " in md
    assert "of the fit side: none" in md and "scored side: FL" not in md
    for bad in (0, 1.5, True, "2"):
        with pytest.raises(ValueError, match="min_class_samples must be a whole number >= 1"):
            probe.features_probe(feats, labels, cfg, min_class_samples=bad)
    with pytest.raises(ValueError, match=r"every class of the 200 probe samples has fewer"):
        probe.features_probe(feats, labels, cfg, min_class_samples=500)
    with pytest.raises(ValueError, match=r"probe labels must lie in \[0, 6\), got -1\.\.5"):
        probe.on_fitted_axis(feats, labels - (labels == 0), cfg, groups == 0)


def test_linear_probe_rejects_out_of_range_labels():
    with pytest.raises(ValueError, match=r"labels span \[0, 3\], outside \[0, 3\)"):
        geometry.linear_probe(np.zeros((4, 2)), np.array([0, 1, 2, 3]), 3)


def test_kde_integrates_to_one_and_matches_the_gaussian_peak():
    rng = np.random.default_rng(1)
    samples = rng.standard_normal(200)
    grid = np.linspace(-8.0, 8.0, 4001)
    dens = geometry.gaussian_kde(samples, grid, 0.15)
    assert abs(np.sum(dens) * (grid[1] - grid[0]) - 1.0) < 1e-3
    # One sample at 0: the density at 0 is the kernel peak 1 / (h sqrt(2 pi)).
    peak = geometry.gaussian_kde([0.0], [0.0], 0.15)[0]
    assert abs(peak - 1.0 / (0.15 * np.sqrt(2 * np.pi))) < 1e-12


def test_projections_are_normalised_and_class_modes_found():
    rng = np.random.default_rng(2)
    axis = np.array([0.6, 0.8, 0.0])
    # Class k sits at 2k along the axis plus small noise across it.
    feats = np.concatenate(
        [2.0 * k * axis + 0.05 * rng.standard_normal((300, 3)) for k in range(3)]
    )
    labels = np.repeat(np.arange(3), 300)
    z = geometry.sample_projections(feats, axis)
    assert abs(z.mean()) < 1e-9 and abs(z.std() - 1.0) < 1e-9
    # Positions 0, 2, 4 (mean 2, std sqrt(8/3)) normalise to -1.2247, 0, 1.2247.
    modes = geometry.class_modes(z, labels, 3)
    np.testing.assert_allclose(modes, [-1.2247, 0.0, 1.2247], atol=0.05)
    with pytest.raises(ValueError, match="zero variance"):
        geometry.sample_projections(np.ones((5, 3)), axis)
    # the scale comes from the reference rows only: out-of-view samples far along the axis
    # (label 3 here) leave the ordinal classes' normalised positions where they were
    far = np.concatenate([feats, 30.0 * axis + 0.05 * rng.standard_normal((300, 3))])
    with_oov = np.concatenate([labels, np.full(300, 3)])
    z_ref = geometry.sample_projections(far, axis, with_oov < 3)
    np.testing.assert_allclose(z_ref[:900], z, atol=1e-12)
    assert abs(geometry.sample_projections(far, axis)[:900].std() - 1.0) > 0.5  # all rows


def test_class_names_and_paper_order():
    assert geometry.ordinal_class_names(6) == ["FR", "NR", "S", "NL", "FL", "OOV"]
    assert geometry.ordinal_class_names(4) == ["R1", "S", "L1", "OOV"]
    assert geometry.ordinal_class_names(5) == ["R2", "R1", "L1", "L2", "OOV"]
    assert geometry.ordinal_class_names(8, num_bins=5)[:2] == ["c0", "c1"]
    # REPO's 8 orthants would pass for K = 7 bins and OOV: they are named as classes, not bins
    assert geometry.ordinal_class_names(8, 7) == ["R3", "R2", "R1", "S", "L1", "L2", "L3", "OOV"]
    assert geometry.ordinal_class_names(8, 7, "repo") == [f"c{i}" for i in range(8)]
    assert geometry.paper_order(6) == [4, 3, 2, 1, 0, 5]


def test_cosine_matrix_plot_returns_axes_in_paper_order():
    import matplotlib.axes

    cos = np.eye(6)
    cos[0, 4] = cos[4, 0] = -0.5  # far right vs far left
    counts = np.array([3, 3, 3, 3, 3, 0])  # OOV unseen
    masked = geometry.present_cosines(cos, counts)
    assert np.isnan(masked[5]).all() and np.isnan(masked[:, 5]).all()
    ax = geometry.plot_cosine_matrix(masked)
    assert isinstance(ax, matplotlib.axes.Axes)
    assert [t.get_text() for t in ax.get_xticklabels()] == ["FL", "NL", "S", "NR", "FR", "OOV"]
    texts = [t.get_text() for t in ax.texts]
    assert len(texts) == 36
    assert texts[4] == "-0.50"  # row FL, column FR
    assert texts[5] == "-"  # row FL, column OOV
    with pytest.raises(ValueError, match=r"\[C, C\]"):
        geometry.plot_cosine_matrix(np.zeros((2, 3)))


def test_projection_plot_draws_one_curve_per_present_class():
    rng = np.random.default_rng(3)
    feats = rng.standard_normal((60, 4))
    labels = np.repeat([0, 1, 3], 20)
    axis = np.array([1.0, 0.0, 0.0, 0.0])
    ax = geometry.plot_projections(feats, labels, axis, 5)
    assert len(ax.lines) == 3
    assert [t.get_text() for t in ax.get_legend().get_texts()] == ["NL", "NR", "FR"]
    ax = geometry.plot_projections(feats, labels, axis, 5, method="hist")
    assert len(ax.patches) == 3


def test_load_stage1_encoder_rejects_a_stage2_checkpoint(tmp_path):
    path = save_checkpoint(
        tmp_path / "ckpt.npz",
        {"params": {"w": np.zeros(2, np.float32)}},
        config=to_dict(preset("tiny")),
        meta={"method": "nomad", "stage": 2},
    )
    with pytest.raises(ValueError, match="not a stage-1 checkpoint"):
        geometry_io.load_stage1_encoder(path)


def _run_notebook(monkeypatch, **env):
    """Execute the notebook with ``ORION_NB_*`` settings ``env`` (names without the prefix)
    on the CPU and the tests' compilation cache; the executed notebook."""
    import jax
    import nbformat
    from nbclient import NotebookClient

    settings = {f"ORION_NB_{k}": str(v) for k, v in env.items()} | {"JAX_PLATFORMS": "cpu"}
    cache = os.environ.get("ORION_TEST_JAX_CACHE")
    settings["JAX_COMPILATION_CACHE_DIR"] = cache or jax.config.jax_compilation_cache_dir
    settings["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] = "0.5"
    settings["JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES"] = "0"
    for name, value in settings.items():
        monkeypatch.setenv(name, value)
    nb = nbformat.read(NOTEBOOK, as_version=4)
    assert all(not c.get("outputs") for c in nb.cells if c.cell_type == "code"), "clear outputs"
    client = NotebookClient(
        nb, timeout=600, kernel_name="python3", resources={"metadata": {"path": str(REPO)}}
    )
    client.execute()
    return nb


def _printed(nb) -> str:
    return "".join(o.get("text", "") for c in nb.cells if c.cell_type == "code" for o in c.outputs)


@pytest.mark.slow  # ~80 s on the 2-core CI box; run with ./dev test -m slow
def test_representation_notebook_runs_end_to_end(tmp_path, monkeypatch):
    out_dir = tmp_path / "out"
    nb = _run_notebook(
        monkeypatch,
        OUT_DIR=out_dir,
        TRAIN_STEPS=3,
        PROBE_STEPS=2,
        TRACKS_CACHE=tmp_path / "cache",
        CHECKPOINTS="",
        MIN_CLASS_SAMPLES=8,  # the probe's counts were [7, 25, 55, 33, 8, 0]: class 0 out
    )
    for name in FIGURES:
        assert (out_dir / name).stat().st_size > 0, name
    table = (out_dir / "probe_table.md").read_text()
    for col in ("violations", "cdnv_running", "orth_var", "along_var", "etf_cos_gap"):
        assert col in table
    rows = json.loads((out_dir / "probe_table.json").read_text())
    assert set(rows) == {"orion", "nc-etf", "untrained"}
    assert all(0.0 <= r["probe_accuracy"] <= 1.0 for r in rows.values())
    printed = _printed(nb)
    assert "| orion |" in printed
    # classes of under 8 probe samples are left out of the diagnostics, and said
    counts = json.loads(printed.split("class counts in the probe batches: ")[1].split("\n")[0])
    small = [c for c, n in enumerate(counts) if 0 < n < 8]
    assert small, counts  # else the line below would check nothing
    said = f"left out of the NC diagnostics (under 8 samples): classes {small}"
    assert (said in printed) == bool(small), (counts, printed)


@pytest.mark.slow  # runs orion geometry and the notebook on two checkpoints
def test_notebook_reads_checkpoints_as_orion_geometry_does(
    tiny_stage2_run, tiny_tracks, tmp_path, monkeypatch
):
    """Given checkpoints, the notebook probes what ``orion geometry`` probes (their own data
    config: here a tracks file, read whole; their class edges; the same batches) and gets
    its numbers and class counts, encoder by encoder."""
    from orion_jax.arena import save_tracks
    from orion_jax.cli import main
    from orion_jax.train.checkpoint import load_checkpoint

    tracks = save_tracks(tmp_path / "tracks.npz", tiny_tracks)
    ckpts = []
    for folder, run in zip(("s1", "s2"), tiny_stage2_run):
        saved = load_checkpoint(run.checkpoint)
        config = saved.config | {"data": saved.config["data"] | {"paths": [str(tracks)]}}
        (tmp_path / folder).mkdir()
        ckpts.append(
            save_checkpoint(tmp_path / folder / "ckpt.npz", saved.state, config=config,
                            meta=saved.meta)
        )  # fmt: skip
    out = tmp_path / "geo"
    assert main(["geometry", *map(str, ckpts), "--probe-steps", "2", "--out", str(out)]) == 0
    expected = json.loads((out / "geometry.json").read_text())
    nb_out = tmp_path / "nb"
    nb = _run_notebook(
        monkeypatch,
        OUT_DIR=nb_out,
        PROBE_STEPS=2,
        TRACKS_CACHE=tmp_path / "cache",
        CHECKPOINTS=os.pathsep.join(map(str, ckpts)),
    )
    printed = _printed(nb)
    assert f"probe batches: pose tracks {tracks} (the whole file)" in printed
    assert f"class counts in the probe batches: {expected['class_counts']}" in printed
    rows = json.loads((nb_out / "probe_table.json").read_text())
    assert set(rows) == {*expected["encoders"], "untrained"} == {"orion", "nomad", "untrained"}
    for name, enc in expected["encoders"].items():
        for key in (*geometry.REPORT_KEYS, "probe_accuracy"):
            assert rows[name][key] == pytest.approx(enc[key], rel=1e-5, abs=1e-7), (name, key)
    assert not (tmp_path / "cache").exists()  # nothing collected: the tracks file was read


def test_geometry_command_on_both_stages(tiny_stage2_run, tiny_tracks, tmp_path, capsys):
    """``orion geometry`` on a stage-1 and a stage-2 checkpoint: tables and figures written,
    the stage-2 encoder read from its EMA weights (its numbers are the library's on those),
    and checkpoints that would read the batches apart, or a broken file, named."""
    import cv2

    from orion_jax.arena import save_tracks
    from orion_jax.cli import main
    from orion_jax.config import override
    from orion_jax.train.checkpoint import load_checkpoint
    from orion_jax.train.sources import ArenaSource, stage_config

    r1, r2 = tiny_stage2_run
    tracks = save_tracks(tmp_path / "tracks.npz", tiny_tracks)
    out = tmp_path / "geo"
    common = ["--data", str(tracks), "--probe-steps", "2", "--first-step", "500"]
    # a stage 1 trained on class-balanced batches (as the demo's): the probes stay uniform,
    # the numbers below are those of uniform batches
    saved = load_checkpoint(r1.checkpoint)
    balanced = saved.config | {"data": saved.config["data"] | {"balanced": True}}
    (tmp_path / "s1").mkdir()
    first_ckpt = save_checkpoint(
        tmp_path / "s1" / "ckpt.npz", saved.state, config=balanced, meta=saved.meta
    )
    argv = ["geometry", str(first_ckpt), str(r2.checkpoint), *common, "--out", str(out)]
    assert main(argv) == 0
    printed = capsys.readouterr().out
    assert "| orion |" in printed and "| nomad |" in printed and "KDE modes" in printed
    doc = json.loads((out / "geometry.json").read_text())
    s1, s2 = doc["encoders"]["orion"], doc["encoders"]["nomad"]
    assert (s1["stage"], s1["weights"]) == (1, "params")
    assert (s2["stage"], s2["weights"]) == (2, "ema_params")
    k = preset("tiny").objective.num_bins
    assert len(s2["modes"]) == k and len(doc["class_names"]) == len(doc["class_counts"]) == k + 1
    assert doc["probe_data"] == f"pose tracks {tracks} (the whole file)"  # given by --data
    # one map of 3 tracks: fit on some tracks, scored on the others (the batches' traj_id)
    assert np.unique(np.asarray(tiny_tracks.map_ids)).size == 1
    assert doc["probe_split"].startswith("fit on 1 of the 3 trajectories drawn, by traj_id")
    md = (out / "geometry.md").read_text()
    assert f"linear probe and ordinal axis: {doc['probe_split']}" in md
    for name in FIGURES:
        image = cv2.imread(str(out / name))
        assert image is not None and image.shape[0] > 100, name

    # the batches follow the first checkpoint's data config (its batch size), the features
    # the stage-2 network's own
    first = override(geometry_io.load_encoder(r1.checkpoint).cfg, {"data.paths": str(tracks)})
    source = ArenaSource(stage_config(first, 1), tiny_tracks)
    ema = load_checkpoint(r2.checkpoint).state["ema_params"]
    own = geometry_io.load_encoder(r2.checkpoint).cfg
    rep = geometry.geometry_report(ema, own, source, range(500, 502))
    for key in ("violations", "cdnv_running", "feature_norm", "orth_var", "probe_accuracy"):
        assert s2[key] == pytest.approx(rep[key], rel=1e-5, abs=1e-7), key
    # supplement Table 6's Feat. Norm: the mean L2 norm of the NC-site features probed (all
    # of them; rep["features"] are the scored side's, which the projections are drawn of)
    probed = geometry.probe_features(ema, own, source, range(500, 502))[0]
    assert len(rep["features"]) < len(probed)
    norms = np.linalg.norm(np.asarray(probed, np.float64), axis=1)
    assert s2["feature_norm"] == pytest.approx(norms.mean(), rel=1e-5)
    assert "| cdnv_running | feature_norm |" in printed
    # the fitted linear probes, which orion evaluate --linear-probe reads, found by the weights
    # they were fitted on (the stage-2 checkpoint's EMA weights, the ones evaluation drives)
    from orion_jax.evaluate.methods import load_methods

    (method,) = load_methods([str(r2.checkpoint)], linear_probes=[str(out / "linear_probes.npz")])
    got = method.params[0]["nc_probe"]
    np.testing.assert_allclose(got["kernel"], rep["probe_weights"]["kernel"], rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(got["bias"], rep["probe_weights"]["bias"], rtol=1e-5, atol=1e-6)
    assert doc["class_counts"] == np.asarray(rep["counts"]).astype(int).tolist()
    modes = [None if np.isnan(m) else m for m in rep["modes"]]
    assert s2["modes"] == pytest.approx(modes)
    for key, value in zip(geometry.SEPARATION_KEYS, geometry.far_near_separation(rep["modes"])):
        assert s2[key] == (None if np.isnan(value) else pytest.approx(value)), key

    other = save_checkpoint(
        tmp_path / "three-bins.npz",
        {"params": {"w": np.zeros(2, np.float32)}},
        config=to_dict(preset("tiny", {"objective.num_bins": 3})),
        meta={"method": "orion", "stage": 1},
    )
    assert main(["geometry", str(r1.checkpoint), str(other), *common]) == 2
    err = capsys.readouterr().err
    assert "three-bins.npz: objective.num_bins = 3" in err and str(r1.checkpoint) in err
    assert main(["geometry", str(r1.checkpoint), *common, "--set", "model.width_mult=2"]) == 2
    assert "--set model.width_mult: only the probe batches'" in capsys.readouterr().err
    both = ["--set", f"data.paths={tracks}"]
    assert main(["geometry", str(r1.checkpoint), *common, *both]) == 2
    assert "give --data or --set data.paths, not both" in capsys.readouterr().err
    assert main(["geometry", str(r1.checkpoint), *common, "--split", "test"]) == 2
    assert f"tracks file {tracks}, which has no test split" in capsys.readouterr().err
    assert main(["geometry", str(r1.checkpoint), *common, "--probe-l2", "-1"]) == 2
    assert "--probe-l2 must be a finite number >= 0, got -1.0" in capsys.readouterr().err
    # --min-class-samples: the classes under it are left out of the NC diagnostics, named
    counts = np.asarray(doc["class_counts"])
    least = int(counts[counts > 0].min()) + 1
    small = [n for n, c in zip(doc["class_names"], counts) if 0 < c < least]
    few = ["geometry", str(r1.checkpoint), *common, "--out", str(tmp_path / "few")]
    assert main([*few, "--min-class-samples", str(least)]) == 0
    assert f"classes of >= {least} samples; left out: {', '.join(small)}" in (
        capsys.readouterr().out
    )
    doc_few = json.loads((tmp_path / "few" / "geometry.json").read_text())
    assert (doc_few["min_class_samples"], doc_few["left_out"]) == (least, small)
    assert doc_few["class_counts"] == doc["class_counts"]  # the samples are still counted
    gone = tmp_path / "none.npz"  # no such checkpoint: the value is refused before it loads
    assert main(["geometry", str(gone), *common, "--min-class-samples", "0"]) == 2
    assert "--min-class-samples must be a whole number >= 1, got 0" in capsys.readouterr().err
    broken = tmp_path / "broken.npz"
    broken.write_bytes(b"not a checkpoint")
    assert main(["geometry", str(broken), *common]) == 2
    assert "broken.npz" in capsys.readouterr().err


def test_probe_description_says_when_it_is_the_checkpoints_training_tracks():
    """A tracks file from the checkpoint's own config is its training data, and the report
    says so; the same file given by --data, GNM folders and the default arena data say what
    they are."""
    from orion_jax.viz.commands import probe_description

    own = preset("tiny", {"data.paths": "runs/t/poses.npz"})
    trained_on = "pose tracks runs/t/poses.npz (the whole file): the first checkpoint's "
    assert probe_description(own, "train", data_given=False).startswith(trained_on)
    assert probe_description(own, "train", data_given=True).endswith("(the whole file)")
    disk = preset("tiny", {"data.source": "disk", "data.paths": "ds"})
    assert probe_description(disk, "test", data_given=False) == "GNM folders ds, test split"
    held = probe_description(preset("tiny"), "test", data_given=False)
    assert held == "expert tracks on the held-out procedural maps 10000-10003"


def test_repo_classes_get_no_kde_modes_where_ordinal_bins_do(monkeypatch):
    """The same well-separated features: under the ordinal scheme each bin gets its KDE mode
    and the Far-Near separations are numbers; REPO's 8 orthant classes are not bins in order,
    so every mode and separation is NaN (the report does not invent an order)."""
    rng = np.random.default_rng(1)
    labels = rng.permutation(np.repeat(np.arange(6), 60))  # every class on both probe sides
    centres = np.linspace(-2.0, 2.0, 6)[:, None] * np.ones((1, 4))
    feats = (centres[labels] + 0.1 * rng.standard_normal((len(labels), 4))).astype(np.float32)
    groups = np.zeros_like(labels)  # one map
    monkeypatch.setattr(geometry, "probe_features", lambda *a, **k: (feats, labels, groups, groups))
    ordinal = geometry.geometry_report(None, preset("tiny"), None, range(2))
    assert np.isfinite(ordinal["modes"]).all() and np.isfinite(ordinal["far_near_right"])
    repo = geometry.geometry_report(
        None, preset("tiny", {"objective.class_scheme": "repo"}), None, range(2)
    )
    assert len(repo["modes"]) == 5 and np.isnan(repo["modes"]).all()
    assert np.isnan(repo["far_near_right"]) and np.isnan(repo["far_near_left"])
    assert repo["counts"].shape == (8,)
    assert ordinal["violations"] == 0 and not ordinal["axis_note"]
    for key in geometry.AXIS_KEYS:  # orthants: no order, no axis to measure along or across
        assert np.isnan(repo[key]).all(), key
    assert "not ordered bins" in repo["axis_note"]


def test_a_side_without_two_ordinal_classes_measures_nothing_on_the_axis(monkeypatch):
    """The axis needs two ordinal classes on the side it is fitted on (S alone has target 0:
    a zero axis, which once read as every pair out of order) and the order needs two on the
    side it is measured on (one class is never out of order, which read as perfect): NaN,
    with the reason, instead; the scored side's counts are reported."""

    rng = np.random.default_rng(2)
    feats = rng.standard_normal((400, 8)).astype(np.float32)
    first = rng.choice([2, 5], size=200)  # the fit side: straight ahead and out of view
    second = rng.choice(6, size=200)
    groups = np.zeros(400, np.int64)
    for labels, why in (
        (np.concatenate([first, second]), "the fit side holds fewer than two ordinal"),
        (np.concatenate([second, first]), "the scored side holds fewer than two ordinal"),
    ):
        fake = lambda *a, y=labels, **k: (feats, y, groups, groups)  # noqa: E731
        monkeypatch.setattr(geometry, "probe_features", fake)
        rep = geometry.geometry_report(None, preset("tiny"), None, range(2))
        assert rep["axis_note"].startswith(why)
        for key in geometry.AXIS_KEYS:
            assert np.isnan(rep[key]).all(), key
        assert np.isnan(rep["modes"]).all() and np.isnan(rep["far_near_left"])
        np.testing.assert_array_equal(rep["scored_counts"], np.bincount(labels[200:], minlength=6))
        assert np.isfinite(rep["cdnv_running"]) and np.isfinite(rep["probe_accuracy"])
        # nc_probe's cross_fit (the demo's stage-1 line) says the same, over batch halves
        monkeypatch.setattr(probe, "probe_features", fake)
        crossed = probe.nc_probe(None, preset("tiny"), None, range(2), cross_fit=True)
        assert crossed["axis_note"].startswith(why) and np.isnan(crossed["violations"])
    # one batch: cut by map when it holds two, else fit and scored on itself, and said so
    two_maps = np.repeat([0, 1], 200)
    monkeypatch.setattr(
        probe, "probe_features", lambda *a, **k: (feats, second.repeat(2), two_maps, groups)
    )
    one = probe.nc_probe(None, preset("tiny"), None, range(1), cross_fit=True)
    assert one["probe_split"].startswith("fit on dataset_id 0 (200 samples)"), one["probe_split"]
    monkeypatch.setattr(
        probe, "probe_features", lambda *a, **k: (feats, second.repeat(2), groups, groups)
    )
    one = probe.nc_probe(None, preset("tiny"), None, range(1), cross_fit=True)
    assert (
        one["probe_split"] == "fit and scored on the same 400 samples (one batch of one trajectory)"
    )
    inside = probe.features_probe(feats, second.repeat(2), preset("tiny"))  # in-sample axis
    assert one["axis_note"] == "" and one["violations"] == inside["violations"]
    np.testing.assert_allclose(one["orth_var"], inside["orth_var"], rtol=1e-5)
    with pytest.raises(ValueError, match="no probe batches"):
        probe.nc_probe(None, preset("tiny"), None, range(0), cross_fit=True)


def test_features_without_class_structure_show_no_order(monkeypatch):
    """Noise features with labels drawn apart from them: fitted and measured on the same
    samples, the axis of Eq. 2 puts the classes in order anyway (each class mean leans
    towards its own target on an axis it helped to fit; the report did so before session
    30). geometry_report fits the axis on one half and measures on the other: the order is
    chance's (about 2 of the 4 adjacent pairs wrong) and the separations are not
    systematically positive (in-sample, noise gave ones near 0.5 on this data)."""
    from orion_jax.train.probe import features_probe

    cross, inside, separations = [], [], []
    for seed in range(6):
        rng = np.random.default_rng(seed)
        labels = rng.choice(6, size=600, p=[0.1, 0.2, 0.3, 0.2, 0.1, 0.1])
        feats = rng.standard_normal((600, 64)).astype(np.float32)
        groups = np.zeros_like(labels)  # one map: fit on the first batch, scored on the second
        monkeypatch.setattr(
            geometry, "probe_features", lambda *a, f=feats, y=labels, g=groups, **k: (f, y, g, g)
        )
        rep = geometry.geometry_report(None, preset("tiny"), None, range(2))
        cross.append(rep["violations"])
        # nc_probe's cross_fit (the demo's stage-1 line) measures the same way
        monkeypatch.setattr(
            probe, "probe_features", lambda *a, f=feats, y=labels, g=groups, **k: (f, y, g, g)
        )
        crossed = probe.nc_probe(None, preset("tiny"), None, range(2), cross_fit=True)
        assert crossed["violations"] == rep["violations"]
        np.testing.assert_allclose(crossed["axis"], rep["axis"])
        separations += [rep["far_near_right"], rep["far_near_left"]]
        inside.append(features_probe(feats, labels, preset("tiny"))["violations"])
    assert np.mean(inside) <= 0.5, inside  # the bias: noise in order
    assert np.mean(cross) >= 1.0, cross
    assert np.mean(separations) < 0.3, separations


def test_far_near_separation_hand_worked():
    assert geometry.far_near_separation([-1.0, -0.6, 0.0, 0.5, 1.2]) == pytest.approx((0.4, 0.7))
    right, left = geometry.far_near_separation([np.nan, -0.6, 0.0, 0.5, 1.2])
    assert np.isnan(right) and left == pytest.approx(0.7)
    assert all(np.isnan(geometry.far_near_separation([-1.0, 0.0, 1.0])))
    # far and near in the wrong order on both sides: negative, not the same as ordered
    assert geometry.far_near_separation([-0.6, -1.0, 0.0, 1.2, 0.5]) == pytest.approx((-0.4, -0.7))


def test_class_modes_of_known_clusters_and_names_that_stay_apart():
    """KDE modes land on the clusters' centres (NaN for an absent class); encoders of one
    method get distinct names (run folder, then file, then a count)."""
    rng = np.random.default_rng(0)
    centres = np.array([-1.5, -0.5, 0.0, 0.6, 1.4])
    labels = np.repeat(np.arange(5), 400)
    z = centres[labels] + 0.05 * rng.standard_normal(labels.size)
    modes = geometry.class_modes(z, np.where(labels == 2, 5, labels), 5)  # class 2 absent
    assert np.isnan(modes[2])
    np.testing.assert_allclose(np.delete(modes, 2), np.delete(centres, 2), atol=0.03)
    # a class of fewer than MIN_MODE_SAMPLES samples has no mode either
    few = np.concatenate([np.flatnonzero(labels != 4), np.flatnonzero(labels == 4)[:4]])
    assert geometry.MIN_MODE_SAMPLES == 5
    sparse = geometry.class_modes(z[few], labels[few], 5)
    assert np.isnan(sparse[4])
    np.testing.assert_allclose(sparse[:4], centres[:4], atol=0.03)
    assert not np.isnan(geometry.class_modes(z[few], labels[few], 5, min_samples=4)[4])

    enc = [geometry_io.Encoder(n, {}, preset("tiny"), 1, "params") for n in "aaaab"]
    paths = ["r1/c1.npz", "r2/c1.npz", "r3/c1.npz", "r3/c1.npz", "r1/c2.npz"]
    names = geometry_io.encoder_names(enc, paths)
    assert names == ["a (r1)", "a (r2)", "a (r3) (c1)", "a (r3) (c1) #2", "b"]
    assert geometry_io.encoder_names(enc[:2], ["r/x.npz", "r/y.npz"]) == ["a (r) (x)", "a (r) (y)"]
    # sweep stage-2 checkpoints share folder and file names: their variants tell them apart
    swept = [enc[0]._replace(variant=f"method={m}_seed=0/stage2-nomad") for m in ("orion", "ce")]
    same = ["out/v/stage2-nomad/ckpt_2.npz"] * 2
    assert geometry_io.encoder_names(swept, same) == [
        "a (method=orion_seed=0/stage2-nomad)",
        "a (method=ce_seed=0/stage2-nomad)",
    ]
