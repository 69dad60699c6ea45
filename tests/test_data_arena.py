"""Arena source: on-device labels agree with the same episode exported to disk and read back."""

from __future__ import annotations

import json
import math
import pickle

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from orion_jax.config import preset
from orion_jax.data import arena_source, loader, samplers

T = 30


def _tracks():
    """Two hand-made tracks on map 0: a left arc (30 frames) and a right turn (24 frames).
    The arc turns 6.2 degrees a frame: a goal d frames ahead lies 3.1 d degrees to the left,
    never exactly on an equal-angle bin edge (at 6.0, d = 6 gave 18.0 degrees, an edge the
    device and host computations then put on either side, depending on the CPU)."""
    th = math.radians(6.2) * np.arange(T)
    arc = np.stack([1 + 4 * np.sin(th), 1 + 4 * (1 - np.cos(th)), th], 1)
    i = np.arange(T)
    turn = np.stack(
        [np.where(i <= 8, 0.4 * i, 3.2), np.where(i <= 8, 0, -0.4 * (i - 8)), -0.1 * i], 1
    )
    poses = np.stack([arc, turn]).astype(np.float32)
    return poses, np.array([T, 24], np.int32), np.array([0, 0], np.int32)


def _export(root, poses, lengths, spacing):
    """The GNM layout as ``arena.collect.write_gnm_dataset`` writes it (blank frames)."""
    root.mkdir()
    (root / "dataset.json").write_text(json.dumps({"metric_waypoint_spacing": spacing}))
    for j, n in enumerate(lengths):
        folder = root / f"map_{j:04d}"
        folder.mkdir()
        with open(folder / "traj_data.pkl", "wb") as f:
            pickle.dump(
                {
                    "position": poses[j, :n, :2].astype(np.float64),
                    "yaw": poses[j, :n, 2].astype(np.float64),
                },
                f,
            )
        for t in range(n):
            cv2.imwrite(str(folder / f"{t}.jpg"), np.zeros((12, 16, 3), np.uint8))


@pytest.mark.parametrize("rule", ["nomad", "orion"])
def test_device_labels_match_disk_readback(tmp_path, rule):
    cfg = preset(
        "tiny",
        {"data.goal_rule": rule, "data.cache_dir": str(tmp_path / "c"), "data.split_ratio": "1.0"},
    )
    poses, lengths, maps = _tracks()
    tracks = arena_source.make_tracks(poses, lengths, maps, cfg.data)
    _export(tmp_path / "ds", poses, lengths, float(tracks.scale))
    cfg = preset(
        "tiny",
        {
            "data.paths": str(tmp_path / "ds"),
            "data.goal_rule": rule,
            "data.cache_dir": str(tmp_path / "c"),
            "data.split_ratio": "1.0",
        },
    )
    src = loader.disk_source(cfg)
    # Same sample rows on both sides, then the same (track, t, goal) draws.
    assert np.array_equal(np.asarray(tracks.rows), src.index.rows)
    plan = jax.jit(arena_source.draw_plan, static_argnums=(2, 3))(
        jax.random.key(3), tracks, 64, cfg.data
    )
    plan = samplers.SamplePlan(
        *(np.asarray(a).astype(np.int64) for a in plan[:5]), np.asarray(plan.negative)
    )
    if rule == "orion":
        assert plan.offset.min() >= 3 and not plan.negative.any()
    else:
        assert (
            plan.negative.any()
            and (plan.goal_traj[plan.negative] != plan.traj[plan.negative]).all()
        )
    device = jax.jit(arena_source.plan_labels, static_argnums=(3, 4, 5))(
        tracks,
        samplers.SamplePlan(*(jnp.asarray(a) for a in plan)),
        jnp.asarray(src.edges),
        cfg.data,
        cfg.objective,
        cfg.diffusion,
    )
    with jax.transfer_guard("disallow"):  # the host path is numpy: no device program
        disk = loader.plan_labels(src, plan)
    assert np.allclose(np.asarray(device["actions"]), disk["actions"], atol=1e-4)
    assert np.allclose(np.asarray(device["angle"]), disk["angle"], atol=1e-5)
    for name in ("distance", "label", "action_mask"):
        assert np.array_equal(np.asarray(device[name]), disk[name]), name
    assert len(set(disk["label"].tolist())) >= 3  # the draws cover several classes


@pytest.mark.parametrize("rule", ["orion", "nomad"])
def test_balanced_arena_batches_hold_every_class_evenly(rule):
    """``data.balanced`` on the arena source: ``class_pools`` groups every (anchor, goal)
    pair the rule can draw by the label a batch gives it, and each balanced plan holds every
    present class batch_size // C or one more times (by the batches' own labels); a uniform
    plan of the same size does not."""
    from orion_jax.objectives import class_edges

    cfg = preset("tiny", {"data.goal_rule": rule, "data.balanced": "true"})
    poses, lengths, maps = _tracks()
    tracks = arena_source.make_tracks(poses, lengths, maps, cfg.data)
    edges = jnp.asarray(class_edges(cfg.objective, None))
    pools = arena_source.class_pools(tracks, edges, cfg.data, cfg.objective)
    num = int(pools.start.shape[0])
    rows = np.asarray(tracks.rows)
    lo = 0 if rule == "nomad" else cfg.data.min_goal_dist
    # every real-goal pair, once (under NoMaD's rule one offset-0 negative per row is not one)
    negatives = len(rows) if rule == "nomad" else 0
    assert pools.pairs.shape[0] == int((rows[:, 2] - lo + 1).sum()) - negatives
    assert (np.asarray(pools.pairs)[:, 1] > 0).all()
    rate = float(pools.negative_rate)  # the uniform rule's share: 1 / (offsets a row can draw)
    assert rate == pytest.approx(np.mean(1 / (rows[:, 2] + 1)) if rule == "nomad" else 0.0)
    assert num >= 3
    labels_of = jax.jit(arena_source.plan_labels, static_argnums=(3, 4, 5))

    def label(plan):
        out = labels_of(tracks, plan, edges, cfg.data, cfg.objective, cfg.diffusion)
        return np.asarray(out["label"])

    batch = 2 * num + 1
    draw = jax.jit(arena_source.draw_balanced_plan, static_argnums=(3, 4))
    uniform = jax.jit(arena_source.draw_plan, static_argnums=(2, 3))
    uneven = 0
    seen_negatives = 0
    for i in range(6):
        plan = draw(jax.random.key(i), tracks, pools, batch, cfg.data)
        # negatives take the rule's share, rounded to a whole count; the other slots balance
        negative = np.asarray(plan.negative)
        n_neg = int(negative.sum())
        assert n_neg in (math.floor(rate * batch), math.ceil(rate * batch)), n_neg
        assert (np.asarray(plan.offset)[negative] == 0).all()
        assert (np.asarray(plan.goal_traj) != np.asarray(plan.traj))[negative].all()
        _, counts = np.unique(label(plan)[~negative], return_counts=True)
        base = (batch - n_neg) // num
        assert len(counts) == num and set(counts.tolist()) <= {base, base + 1}, counts
        assert counts.sum() == batch - n_neg
        seen_negatives += n_neg
        plan = uniform(jax.random.key(i), tracks, batch, cfg.data)
        _, counts = np.unique(label(plan), return_counts=True)
        uneven += len(counts) < num or not set(counts.tolist()) <= {2, 3}
    assert uneven >= 5  # the uniform draws are not balanced by chance
    assert (seen_negatives > 0) == (rule == "nomad")


def _draw_without_negatives(key, tracks, pools, batch_size):
    """The balanced draw as it was written before negatives left the classes (session 25):
    what draw_balanced_plan must still give where the rule draws none."""
    num = pools.start.shape[0]
    k_extra, k_order, k_pick, _, _ = jax.random.split(key, 5)
    base, extra = divmod(batch_size, num)
    slots = jnp.concatenate(
        [jnp.tile(jnp.arange(num), base), jax.random.permutation(k_extra, num)[:extra]]
    )
    slots = jax.random.permutation(k_order, slots)
    size = pools.size[slots]
    u = jax.random.uniform(k_pick, (batch_size,))
    within = jnp.minimum((u * size).astype(jnp.int32), size - 1)
    pair = pools.pairs[pools.start[slots] + within]
    row = tracks.rows[pair[:, 0]]
    return row[:, 0], row[:, 1], pair[:, 1]


def test_balanced_plans_without_negatives_are_unchanged():
    from orion_jax.objectives import class_edges

    cfg = preset("tiny", {"data.goal_rule": "orion", "data.balanced": "true"})
    tracks = arena_source.make_tracks(*_tracks(), cfg.data)
    edges = jnp.asarray(class_edges(cfg.objective, None))
    pools = arena_source.class_pools(tracks, edges, cfg.data, cfg.objective)
    assert float(pools.negative_rate) == 0.0
    num = int(pools.start.shape[0])
    for batch in (1, num - 1, num + 1, 3 * num + 2):
        key = jax.random.key(batch)
        plan = arena_source.draw_balanced_plan(key, tracks, pools, batch, cfg.data)
        for got, want in zip(
            (plan.traj, plan.t, plan.offset), _draw_without_negatives(key, tracks, pools, batch)
        ):
            assert np.array_equal(np.asarray(got), np.asarray(want)), batch


def test_negatives_come_from_another_map():
    """A negative's goal is a frame of a track on another map (one map's tracks share its
    route); with one map only, of another track. Every other-map track is drawn."""
    cfg = preset("tiny", {"data.goal_rule": "nomad"})
    poses, lengths, _ = _tracks()
    poses = np.concatenate([poses, poses, poses])  # six tracks: maps 0, 0, 1, 1, 2, 2
    tracks = arena_source.make_tracks(
        poses, np.tile(lengths, 3), np.repeat(np.arange(3), 2), cfg.data
    )
    draw = jax.jit(arena_source.negative_elsewhere)
    u_traj, u_t = jax.random.uniform(jax.random.key(0), (2, 600))
    traj = jnp.tile(jnp.arange(6, dtype=jnp.int32), 100)
    goal_traj, goal_t = (np.asarray(x) for x in draw(u_traj, u_t, traj, tracks))
    maps = np.repeat(np.arange(3), 2)
    assert (maps[goal_traj] != maps[np.asarray(traj)]).all()
    for i in range(6):  # each anchor draws every track of the two other maps
        assert set(goal_traj[np.asarray(traj) == i].tolist()) == set(
            np.flatnonzero(maps != maps[i])
        )
    assert (goal_t >= 0).all() and (goal_t < np.tile(lengths, 3)[goal_traj]).all()
    # one map: another track of it
    one = arena_source.make_tracks(poses[:2], lengths, np.zeros(2, np.int32), cfg.data)
    goal_traj, _ = draw(u_traj[:8], u_t[:8], traj[:8] % 2, one)
    assert (np.asarray(goal_traj) != np.asarray(traj[:8] % 2)).all()


def test_short_track_is_an_error():
    cfg = preset("tiny")
    poses, lengths, maps = _tracks()
    with pytest.raises(ValueError, match=r"tracks \[1\] are shorter than 12 frames"):
        arena_source.make_tracks(poses, np.array([T, 5]), maps, cfg.data)


@pytest.mark.slow
def test_rendered_batch_matches_exported_frames(tmp_path):
    """collect.write_gnm_dataset's JPEGs read back equal the on-device renders (strength 0)."""
    from orion_jax.arena import camera, collect
    from orion_jax.arena.env import ArenaEnv

    cfg = preset(
        "tiny",
        {
            "data.render_strength": "0",
            "data.aspect": "1.0",
            "data.cache_dir": str(tmp_path / "c"),
            "data.split_ratio": "1.0",
        },
    )
    env = ArenaEnv.from_name("indoor-basic", cfg.arena)
    scenes = camera.stack_scenes([env.scene])  # built outside jit: env.scene is lazy
    poses, lengths, maps = _tracks()
    poses[..., :2] += np.asarray(env.map.start_pose[:2], np.float32) - poses[0, 0, :2]
    from orion_jax.arena.tracks import Tracks

    tr = Tracks(poses, lengths, maps, np.zeros(2, np.int32), ("indoor-basic",), (0,), 4.0)
    collect.write_gnm_dataset(tmp_path / "ds", tr, [env], render_strength=0.0)
    cfg = preset(
        "tiny",
        {
            "data.paths": str(tmp_path / "ds"),
            "data.render_strength": "0",
            "data.aspect": "1.0",
            "data.cache_dir": str(tmp_path / "c"),
            "data.split_ratio": "1.0",
        },
    )
    src = loader.disk_source(cfg)
    tracks = arena_source.make_tracks(poses, lengths, maps, cfg.data, tr.metric_waypoint_spacing)
    batch = arena_source.arena_batch(jax.random.key(0), tracks, scenes, src.edges, cfg, 4)
    plan = jax.jit(arena_source.draw_plan, static_argnums=(2, 3))(
        jax.random.split(jax.random.key(0))[0], tracks, 4, cfg.data
    )
    plan = samplers.SamplePlan(
        *(np.asarray(a).astype(np.int64) for a in plan[:5]), np.asarray(plan.negative)
    )
    disk = loader.assemble_batch(src, plan)
    assert batch.obs.shape == disk.obs.shape and batch.obs.dtype == np.uint8
    assert np.abs(np.asarray(batch.obs, float) - disk.obs).mean() < 6  # JPEG loss only
    assert np.allclose(np.asarray(batch.actions), disk.actions, atol=1e-4)
    assert np.array_equal(np.asarray(batch.label), disk.label)


def test_arena_source_draws_balanced_batches(tiny_tracks):
    """``ArenaSource`` with ``data.balanced`` renders batches whose labels hold every class
    its tracks' pools have, evenly; without it, it builds no pools."""
    from orion_jax.train.sources import ArenaSource, stage_config

    over = {"data.balanced": "true", "train.batch_size": 13}
    source = ArenaSource(stage_config(preset("tiny", over), 1), tiny_tracks)
    num = int(source.pools.start.shape[0])
    for step in (0, 1):
        _, counts = np.unique(np.asarray(source.batch(step).label), return_counts=True)
        assert len(counts) == num and counts.max() - counts.min() <= 1, counts
    assert ArenaSource(stage_config(preset("tiny"), 1), tiny_tracks).pools is None


def test_arena_batches_name_the_track_of_their_observations(tiny_tracks):
    """``traj_id`` is each sample's anchor track (the plan's ``traj``), not its goal's: under
    NoMaD's rule a negative takes its goal from another track; ``dataset_id`` is that
    track's map."""
    from orion_jax.train.sources import ArenaSource, stage_config

    cfg = stage_config(preset("tiny", {"train.batch_size": 24}), 2)  # NoMaD's goal rule
    source = ArenaSource(cfg, tiny_tracks)
    batch = source.batch(5)
    k_plan, _ = jax.random.split(jax.random.fold_in(source.key, 5))  # as arena_batch splits it
    plan = arena_source.draw_plan(k_plan, source.tracks, 24, cfg.data)
    negative = np.asarray(plan.negative)
    assert negative.any() and (np.asarray(plan.goal_traj) != np.asarray(plan.traj))[negative].all()
    np.testing.assert_array_equal(batch.negative, negative)
    np.testing.assert_array_equal(batch.traj_id, np.asarray(plan.traj))
    assert batch.traj_id.dtype == np.int32
    np.testing.assert_array_equal(
        batch.dataset_id, np.asarray(source.tracks.map_ids)[np.asarray(batch.traj_id)]
    )
