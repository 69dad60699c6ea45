"""Environment physics, collisions, jit/vmap, the expert, and collected datasets (tiny maps)."""

import dataclasses
import json
import os
import pickle

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from orion_jax.arena.camera import render_depth
from orion_jax.arena.collect import collect_episodes, episode_steps, write_gnm_dataset
from orion_jax.arena.config import ArenaConfig
from orion_jax.arena.env import ArenaEnv, EnvParams
from orion_jax.arena.expert import ExpertParams, expert_action, expert_init, perturbed_params
from orion_jax.arena.maps import parse_map
from orion_jax.arena.mjcf import HUSKY_LENGTH
from orion_jax.arena.registry import MAPS
from orion_jax.arena.robot import twist_to_wheel_speeds, wheel_speeds_to_twist
from orion_jax.arena.tracks import Tracks, load_tracks, save_tracks

CFG = ArenaConfig(image_size=16, texture_size=16)
TINY = """name: tiny
cell_size: 1.0
theme: office
##########
#>......G#
#........#
##########
"""


@pytest.fixture(scope="module")
def env():
    return ArenaEnv(parse_map(TINY, "tiny.map"), CFG)


def test_wheel_speed_round_trip():
    # 1 m/s and 1 rad/s: wheels at (1 -+ 0.275) / 0.165 rad/s
    w = twist_to_wheel_speeds(jnp.float32(1.0), jnp.float32(1.0))
    np.testing.assert_allclose(w, [0.725 / 0.165, 1.275 / 0.165], rtol=1e-6)
    np.testing.assert_allclose(wheel_speeds_to_twist(w[0], w[1]), [1.0, 1.0], rtol=1e-6)


# The physics tests below drive their maps through one compiled program, as the evaluator's
# shared routes do: the maps are padded to one box count, their worlds are arguments, and
# every drive is 2 episodes of STEPS decisions (each such program took ~35 s to compile cold
# on the 2-core box).
STEPS = 64


@pytest.fixture(scope="module")
def arena(tmp_path_factory):
    """(envs, worlds, drive) for the maps tiny, obstacle and city, padded to one box count.

    ``drive(world, keys [2], params, offsets [2, slots, 2], use_offsets, actions [STEPS, 2])``
    resets two episodes (obstacle offsets replaced where ``use_offsets``), holds each action
    for a decision, and returns (the reset offsets, the final states, and per decision the
    pose, the camera frame and the collision count)."""
    from orion_jax.arena.worlds import padded_envs, shared_worlds

    folder = tmp_path_factory.mktemp("arena-maps")
    texts = {"tiny": TINY, "obstacle": OBSTACLE, "city": CITY}
    for name, text in texts.items():
        (folder / f"{name}.map").write_text(text)
    envs = dict(zip(texts, padded_envs([str(folder / f"{n}.map") for n in texts], CFG)))
    driver, worlds = shared_worlds(list(envs.values()))
    return envs, dict(zip(texts, worlds)), jax.jit(_drive_fn(driver))


def _drive_fn(env):
    def episode(world, key, params, offset, use_offset, actions):
        state = env.reset(key, params, world)
        reset_offset = state.obstacle_offset
        state = state.replace(obstacle_offset=jnp.where(use_offset, offset, reset_offset))

        def body(s, a):
            s = env.step(s, a, world)
            return s, (s.pose, env.observe(s, world), s.collisions)

        final, per_step = jax.lax.scan(body, state, actions)
        return reset_offset, final, per_step

    return jax.vmap(episode, in_axes=(None, 0, None, 0, None, None))


def _no_offsets(world):
    return jnp.zeros((2,) + world.obstacle_valid.shape + (2,))


def test_driving_into_a_wall_counts_one_collision_per_contact(arena):
    """Forward into the east wall for 4 s of pushing, back off, forward again: 1 then 2 events."""
    envs, worlds, drive = arena
    actions = jnp.array([[1.0, 0.0]] * 44 + [[-0.5, 0.0]] * 8 + [[1.0, 0.0]] * 12)
    assert actions.shape == (STEPS, 2)
    world, keys = worlds["tiny"], jax.random.split(jax.random.key(0), 2)
    params = EnvParams(start_pos_noise=0.1)
    _, final, (_, _, counts) = drive(world, keys, params, _no_offsets(world), False, actions)
    counts = np.asarray(counts)
    assert (counts[:, :20] == 0).all()  # 5 s at 1 m/s: still short of the wall
    assert (counts[:, 43] == 1).all() and (counts[:, -1] == 2).all()
    # held against the wall (x = 9 m) at the Husky's half length, barely penetrating
    np.testing.assert_allclose(final.pose[:, 0], 9.0 - HUSKY_LENGTH / 2, atol=0.02)
    assert (np.asarray(final.min_clearance) < 0.005).all()
    assert np.asarray(final.t).tolist() == [len(actions)] * 2
    assert envs["tiny"].substeps == 12  # round(1 / (4 Hz * 0.02 s))


def test_jit_vmap_observe(env):
    keys = jax.random.split(jax.random.key(1), 3)
    states = jax.jit(jax.vmap(lambda k: env.reset(k, EnvParams(0.1, 0.1, 1.0))))(keys)
    frames = jax.jit(jax.vmap(env.observe))(states)
    assert frames.shape == (3, 16, 16, 3) and frames.dtype == jnp.uint8
    assert float(jnp.std(frames.astype(jnp.float32))) > 1.0  # not a blank image
    # each batched frame is its own state's (the start poses differ, so do the frames)
    one = jax.jit(env.observe)(jax.tree.map(lambda x: x[1], states))
    np.testing.assert_array_equal(np.asarray(frames[1]), np.asarray(one))
    assert not np.array_equal(np.asarray(frames[0]), np.asarray(frames[2]))


OBSTACLE = """name: obstacle
cell_size: 1.0
theme: office
##########
#>...o..G#
#........#
##########
"""
CITY = OBSTACLE.replace("theme: office", "theme: city").replace("obstacle", "city")


def test_distractor_placement_moves_physics_clearance_and_camera(arena):
    """The obstacle box ahead moves per episode; the robot stops against the moved box."""
    envs, worlds, drive = arena
    env, world = envs["obstacle"], worlds["obstacle"]
    assert env.obstacle_geoms.size == 1 and world.obstacle_valid.tolist()[0]
    keys = jax.random.split(jax.random.key(3), 2)
    forward = jnp.tile(jnp.array([[1.0, 0.0]]), (STEPS, 1))
    shifted = drive(
        world, keys, EnvParams(distractor_shift=1.0), _no_offsets(world), False, forward
    )
    offsets = np.asarray(shifted[0])  # [2, 1, 2], clipped to 0.2 cell
    assert offsets.shape == (2, 1, 2) and np.abs(offsets).max() <= 0.2 + 1e-6
    assert np.ptp(offsets[:, 0, 0]) > 0.01  # seeded, different per episode

    dx = jnp.array([-0.15, 0.15])
    moved = _no_offsets(world).at[:, 0, 0].set(dx)
    same = jnp.stack([jax.random.key(0)] * 2)
    still, final, _ = drive(world, same, EnvParams(), moved, True, forward)
    assert np.abs(np.asarray(still)).max() == 0.0  # no shift asked: the box stays put
    # the box (centre x 5.5, half length 0.3) stops the Husky at its moved west face
    expect = 5.5 + np.asarray(dx) - 0.3 - HUSKY_LENGTH / 2
    np.testing.assert_allclose(np.asarray(final.pose[:, 0]), expect, atol=0.03)
    assert (np.asarray(final.collisions) == 1).all()
    assert (np.asarray(final.min_clearance) < 0.005).all()
    # the camera sees the box where physics has it (depth from the same start pose)
    start = world.start_pose  # reset's pose with no start noise
    depth_at = jax.jit(jax.vmap(lambda off: render_depth(env.episode_scene(off), start, CFG)))
    depth, ids = (np.asarray(a) for a in depth_at(moved))
    hit = [depth[i][ids[i] == env.obstacle_geoms[0]].min() for i in range(2)]
    np.testing.assert_allclose(hit[1] - hit[0], 0.3, atol=0.03)


def test_padded_maps_share_one_program_and_match_their_own_envs(arena, env):
    """Maps of different box, obstacle and texture counts, padded to one box count, run
    through one compiled program (worlds as arguments), driven by the first map's env: a
    padded map gives its own unpadded env's poses, frames and collisions."""
    from orion_jax.arena.worlds import shared_worlds

    envs, worlds, drive = arena
    assert len({e.mj_model.ngeom for e in envs.values()}) == 1
    assert len(envs["tiny"].boxes) < len(envs["tiny"]._all_boxes)  # the padding is no map box
    assert [worlds[n].obstacle_valid.tolist()[:1] for n in ("city", "tiny")] == [[True], [False]]
    params = EnvParams(0.1, 0.1, 1.0, 0.5)
    # 1.5 s forward and turning, then standing still
    actions = jnp.array([[1.0, 0.3]] * 6 + [[0.0, 0.0]] * (STEPS - 6))
    keys = jax.random.split(jax.random.key(5), 2)
    runs = {}
    for name in ("city", "tiny"):
        w = worlds[name]
        runs[name] = jax.device_get(drive(w, keys, params, _no_offsets(w), False, actions)[2])
    assert drive._cache_size() == 1
    assert not np.array_equal(runs["city"][1], runs["tiny"][1])  # two maps, two views
    # the padded map through the shared driver, against its own unpadded env (``env``)
    assert env.box_slots == 0 and env.map.name == "tiny"
    offsets = _no_offsets(env.world)
    want = jax.device_get(jax.jit(_drive_fn(env))(None, keys, params, offsets, False, actions)[2])
    for a, b in zip(runs["tiny"], want, strict=True):
        np.testing.assert_allclose(a, b, atol=1e-5)
    unpadded = [ArenaEnv(parse_map(t, f"{n}.map"), CFG) for n, t in (("a", TINY), ("b", OBSTACLE))]
    with pytest.raises(ValueError, match="padded_envs"):
        shared_worlds(unpadded)


SHORT = """name: short
cell_size: 1.0
theme: city
########
#>....G#
#......#
#..#...#
########
"""


def test_collected_dataset_round_trips(env, tmp_path, capsys, monkeypatch):
    """Perturbed expert episodes reach the goal; tracks and the GNM layout read back equal."""
    tracks = collect_episodes(
        [env], 2, jax.random.key(2), EnvParams(0.1, 0.1), perturbed_params(), steps=60
    )
    assert (tracks.lengths < 60).all()  # reached the goal
    assert (tracks.collisions == 0).all()
    end = tracks.poses[np.arange(2), tracks.lengths - 1, :2]
    assert (np.linalg.norm(end - np.array(env.map.goal_xy), axis=1) < 0.5).all()
    back = load_tracks(save_tracks(tmp_path / "poses.npz", tracks))
    np.testing.assert_array_equal(back.poses, tracks.poses)
    assert back.map_names == ("tiny",) and (back.lengths == tracks.lengths).all()
    out = write_gnm_dataset(tmp_path / "gnm", tracks, [env])
    meta = json.loads((out / "dataset.json").read_text())
    assert 0.1 < meta["metric_waypoint_spacing"] < 0.25  # <= 0.8 m/s at 4 Hz
    for j, name in enumerate(meta["trajectories"]):
        with open(out / name / "traj_data.pkl", "rb") as f:
            traj = pickle.load(f)
        n = int(tracks.lengths[j])
        assert traj["position"].shape == (n, 2) and traj["yaw"].shape == (n,)
        np.testing.assert_allclose(traj["position"], tracks.poses[j, :n, :2], atol=1e-6)
        np.testing.assert_allclose(traj["yaw"], tracks.poses[j, :n, 2], atol=1e-6)
        assert len(list((out / name).glob("*.jpg"))) == n
    # an export killed inside the second trajectory (no poses file yet) resumes: the first
    # folder is kept as written, the second rendered again, to the same bytes
    first, second = (out / name for name in meta["trajectories"])
    frames = {p.name: p.read_bytes() for p in second.glob("*.jpg")}
    (second / "traj_data.pkl").unlink()
    stamps = {p: p.stat().st_mtime_ns for p in first.iterdir()}
    write_gnm_dataset(out, tracks, [env], resume=True)
    assert {p: p.stat().st_mtime_ns for p in first.iterdir()} == stamps
    assert {p.name: p.read_bytes() for p in second.glob("*.jpg")} == frames
    assert (second / "traj_data.pkl").exists()
    assert "kept 1 finished trajectories, rendered 1" in capsys.readouterr().out
    # other render settings: every folder again
    write_gnm_dataset(out, tracks, [env], render_strength=0.3, resume=True)
    assert "no export of these settings to resume" in capsys.readouterr().out
    assert any(p.stat().st_mtime_ns != t for p, t in stamps.items() if p.suffix == ".jpg")
    # an export under new settings killed while it renders leaves no folder finished: the
    # resume renders both again (the old frames' poses files would have passed as finished)
    from orion_jax.arena import camera

    def killed(*args, **kwargs):
        raise KeyboardInterrupt

    with monkeypatch.context() as m:
        m.setattr(camera, "render_poses", killed)
        with pytest.raises(KeyboardInterrupt):
            write_gnm_dataset(out, tracks, [env], render_strength=0.6)
    assert not (out / "dataset.json").exists()  # not the earlier export's over a half one
    write_gnm_dataset(out, tracks, [env], render_strength=0.6, resume=True)
    assert "kept 0 finished trajectories, rendered 2" in capsys.readouterr().out
    # a frame cut short under a finished folder's poses file: that folder is rendered again
    whole = (first / "3.jpg").read_bytes()
    (first / "3.jpg").write_bytes(whole[: len(whole) // 2])
    write_gnm_dataset(out, tracks, [env], render_strength=0.6, resume=True)
    assert "kept 1 finished trajectories, rendered 1" in capsys.readouterr().out
    assert (first / "3.jpg").read_bytes() == whole
    # a resume of the same settings killed while it renders leaves no dataset.json either
    # (the tracks may be other ones, which render.json does not record)
    (second / "traj_data.pkl").unlink()
    with monkeypatch.context() as m:
        m.setattr(camera, "render_poses", killed)
        with pytest.raises(KeyboardInterrupt):
            write_gnm_dataset(out, tracks, [env], render_strength=0.6, resume=True)
    assert not (out / "dataset.json").exists()
    # a settings mark that does not parse is named, and nothing is taken as finished
    (out / "render.json").write_text("{")
    write_gnm_dataset(out, tracks, [env], render_strength=0.6, resume=True)
    said = capsys.readouterr().out
    assert f"{out / 'render.json'}: does not parse" in said and "rendered 2" in said
    import cv2  # a frame opencv fails to write (a full disk) stops the export, named

    with monkeypatch.context() as m:
        m.setattr(cv2, "imwrite", lambda *a: False)
        with pytest.raises(OSError, match=r"0\.jpg: opencv could not write the frame"):
            write_gnm_dataset(out, tracks, [env], render_strength=0.6)
    # a shorter track over a longer one leaves none of the old frames
    short = dataclasses.replace(tracks, lengths=tracks.lengths - 5)
    write_gnm_dataset(out, short, [env])
    assert len(list(first.glob("*.jpg"))) == int(short.lengths[0])
    # a folder this export does not write is refused by name, before anything is written
    (out / "tiny_0099").mkdir()
    marker = (out / "render.json").read_bytes()
    with pytest.raises(ValueError, match="tiny_0099"):
        write_gnm_dataset(out, tracks, [env], render_strength=0.9)
    assert (out / "render.json").read_bytes() == marker


def test_episode_steps_follow_the_expert_speed(env):
    """A slower expert gets the decisions its route needs; the arena's max_speed caps a faster
    one; a speed that is not > 0 is refused by name."""
    slow, usual = episode_steps(env, 0.4), episode_steps(env, 0.8)
    assert slow - 40 == pytest.approx(2 * (usual - 40), abs=1)
    assert episode_steps(env, 100.0) == episode_steps(env, env.cfg.max_speed)
    with pytest.raises(ValueError, match="expert's speed must be > 0"):
        episode_steps(env, 0.0)


def test_gnm_export_renders_every_map_through_one_program(tmp_path):
    """write_gnm_dataset on two maps of different box counts (poses given, no physics):
    one render program serves both, and the padded map's frames are its own scene's."""
    import cv2

    from orion_jax.arena import camera

    envs = [ArenaEnv(parse_map(TINY, "tiny.map"), CFG), ArenaEnv(parse_map(SHORT, "s.map"), CFG)]
    assert len(envs[0].boxes) < len(envs[1].boxes)
    line = np.stack([np.linspace(1.5, 5.0, 70), np.full(70, 1.5), np.full(70, 0.1)], axis=1)
    poses = np.stack([line, line + [0.0, 0.4, -0.2], line[::-1] + [0.5, 0.0, 3.0]])
    tracks = Tracks(
        poses=poses.astype(np.float32),
        lengths=np.array([70, 5, 66], np.int32),
        map_ids=np.array([0, 1, 1], np.int32),
        collisions=np.zeros(3, np.int32),
        map_names=("tiny", "short"),
        map_seeds=(0, 0),
        decision_hz=4.0,
    )
    before = camera._render_chunk._cache_size()
    out = write_gnm_dataset(tmp_path / "gnm", tracks, envs)
    assert camera._render_chunk._cache_size() == before + 1  # both maps, every length
    meta = json.loads((out / "dataset.json").read_text())
    assert meta["trajectories"] == ["tiny_0000", "short_0001", "short_0002"]
    for j, name in enumerate(meta["trajectories"]):
        assert len(list((out / name).glob("*.jpg"))) == int(tracks.lengths[j])
    # the padded map's (tiny's) frames are its own unpadded scene's
    own = jax.jit(jax.vmap(camera.render, (None, 0, None, None)), static_argnums=3)
    want = np.asarray(
        own(envs[0].scene, jnp.asarray(poses[0, ::23]), camera.default_render_params(), CFG)
    )
    for i, t in enumerate(range(0, 70, 23)):
        got = cv2.cvtColor(cv2.imread(str(out / "tiny_0000" / f"{t}.jpg")), cv2.COLOR_BGR2RGB)
        assert np.abs(got.astype(int) - want[i]).mean() < 8, t  # JPEG at 16x16


@pytest.mark.slow  # ~75 s on the 2-core box; the default tier has the navigator's expert test
def test_expert_reaches_every_builtin_goal_without_collisions():
    """The four built-in routes padded to one box count: one compiled program collects an
    episode on each, and each reaches its goal without touching anything. (That a padded
    map's physics is its own env's is the padded-maps test; that a padded path steers as the
    route's own is the next test.)"""
    from orion_jax.arena.worlds import padded_envs

    envs = padded_envs(list(MAPS), CFG)
    tracks = collect_episodes(envs, 1, jax.random.key(0), EnvParams(), ExpertParams())
    assert tracks.map_names == tuple(MAPS) and tracks.map_ids.tolist() == [0, 1, 2, 3]
    for i, env in enumerate(envs):
        n = int(tracks.lengths[i])
        assert n < tracks.poses.shape[1], f"{env.map.name}: expert did not reach the goal"
        assert int(tracks.collisions[i]) == 0, f"{env.map.name}: expert collided"
        end = np.linalg.norm(tracks.poses[i, n - 1, :2] - env.map.goal_xy)
        assert end < env.map.goal_tolerance, env.map.name


def test_a_padded_path_steers_the_expert_as_the_routes_own(env):
    """The follower on a route's path padded past its end (as maps sharing a program pass it)
    gives the commands and states of the unpadded path, bit for bit, up to the goal."""
    own, padded = env.route.arrays(), env.route.arrays(len(env.route.waypoints) + 37)
    assert padded.waypoints.shape[0] == own.waypoints.shape[0] + 37
    assert int(padded.length) == int(own.length) == len(env.route.waypoints)
    with pytest.raises(ValueError, match="cannot pad a route of"):
        env.route.arrays(3)
    # poses along the route and a little off it, the last ones at the goal
    way = np.asarray(env.route.waypoints)
    idx = np.linspace(0, len(way) - 1, 12).astype(int)
    poses = np.concatenate([way[idx] + 0.1, np.zeros((12, 1))], axis=1).astype(np.float32)

    def drive(path):
        def body(es, pose):
            action, es = expert_action(path, pose, jnp.float32(1.0), es, perturbed_params(), CFG)
            return es, (action, es.index, es.offset)

        return jax.lax.scan(body, expert_init(jax.random.key(3)), poses)[1]

    got, want = jax.jit(drive)(padded), jax.jit(drive)(own)
    for a, b in zip(got, want, strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_padded_envs_take_a_seed_per_map():
    from orion_jax.arena.worlds import padded_envs

    envs = padded_envs(["procedural-3", "procedural-4"], CFG, [3, 4])
    assert [e.seed for e in envs] == [3, 4] and envs[0].box_slots == envs[1].box_slots > 0
    assert [e.seed for e in padded_envs(["procedural-3"], CFG, 7)] == [7]
    with pytest.raises(ValueError, match="padded_envs: 1 seeds for 2 maps"):
        padded_envs(["procedural-3", "procedural-4"], CFG, [3])


def test_track_files_are_written_whole_and_a_broken_one_is_named(tmp_path, monkeypatch):
    tracks = Tracks(
        np.zeros((2, 5, 3), np.float32),
        np.array([5, 3]),
        np.zeros(2, np.int32),
        np.zeros(2, np.int32),
        ("tiny",),
        (0,),
        4.0,
    )
    path = save_tracks(tmp_path / "poses.npz", tracks)
    before = path.read_bytes()

    def crash(*args, **kwargs):
        raise KeyboardInterrupt("killed between write and rename")

    monkeypatch.setattr(os, "replace", crash)
    with pytest.raises(KeyboardInterrupt):
        save_tracks(path, Tracks(**{**vars(tracks), "lengths": np.array([1, 1])}))
    monkeypatch.undo()
    assert path.read_bytes() == before and os.listdir(tmp_path) == [path.name]
    assert load_tracks(path).lengths.tolist() == [5, 3]
    path.write_bytes(before[: len(before) // 2])  # a copy cut short
    with pytest.raises(ValueError, match=r"poses\.npz are truncated or corrupt"):
        load_tracks(path)
    # a file from before the simulator carried a version (its decisions simulated 0.24 s)
    # loads with a warning naming it
    with np.load(save_tracks(tmp_path / "old.npz", tracks)) as z:
        arrays = {k: z[k] for k in z.files if k != "collection_version"}
    np.savez(tmp_path / "old.npz", **arrays)
    with pytest.warns(UserWarning, match=r"old\.npz were recorded by an older simulator"):
        assert load_tracks(tmp_path / "old.npz").collection_version == 1
    # arrays that do not fit together are named, file first, before any training reads them
    poses = np.asarray(tracks.poses)
    nan = poses.copy()
    nan[1, 2, 0] = np.nan  # inside track 1's 3 frames
    padded = poses.copy()
    padded[1, 4] = np.nan  # past its length: padding, not data
    for change, said in (
        ({"lengths": np.array([5, 9])}, r"track 1 has length 9, outside 1..5 recorded"),
        ({"map_ids": np.array([0, 3])}, r"track 1 names map 3 of 1 map_names"),
        ({"poses": poses[..., :2]}, r"poses are \(2, 5, 2\), not \[tracks, frames, 3\]"),
        ({"poses": nan}, r"track 1 frame 2 has a pose that is not finite"),
        ({"map_seeds": (0, 1)}, r"2 map_seeds for 1 map_names"),
        ({"decision_hz": 0.0}, r"decision_hz is 0.0, not a positive number"),
        ({"lengths": np.array([5.0, 3.0])}, r"lengths \(float64\) and map_ids .* integers"),
    ):
        bad = save_tracks(tmp_path / "bad.npz", Tracks(**{**vars(tracks), **change}))
        with pytest.raises(ValueError, match=r"pose tracks .*bad\.npz: " + said):
            load_tracks(bad)
    back = load_tracks(
        save_tracks(tmp_path / "pad.npz", Tracks(**{**vars(tracks), "poses": padded}))
    )
    assert back.lengths.tolist() == tracks.lengths.tolist()
    np.testing.assert_array_equal(back.poses[1, :3], padded[1, :3])
    assert np.isnan(back.poses[1, 4]).all()  # the padding is read back as it was written
    with np.load(save_tracks(tmp_path / "whole.npz", tracks)) as z:
        np.savez(tmp_path / "short.npz", **{k: z[k] for k in z.files if k != "map_seeds"})
    said = r"^\S*short\.npz: pose tracks \(missing \['map_seeds'\]\)$"  # once, not wrapped
    with pytest.raises(ValueError, match=said):
        load_tracks(tmp_path / "short.npz")


def test_collect_cli_writes_tracks_and_frames_and_names_bad_counts(tiny_tracks, tmp_path, capsys):
    """``orion collect`` at the tiny preset: pose tracks and the GNM layout, one JPEG per
    decision. It runs the program the training tracks (``tiny_tracks``, the same map and
    counts) compiled: the randomisation and expert settings are traced arguments."""
    import cv2

    from orion_jax.cli import main

    out = tmp_path / "demo"
    argv = ["collect", "--preset", "tiny", "--maps", "1", "--episodes", "3", "--out", str(out)]
    assert main(argv) == 0
    assert "3 episodes on 1 maps" in capsys.readouterr().out
    tracks = load_tracks(out / "poses.npz")
    assert tracks.map_names == tiny_tracks.map_names and len(tracks.lengths) == 3
    assert tracks.poses.shape[1] == tiny_tracks.poses.shape[1]
    meta = json.loads((out / "dataset.json").read_text())
    assert meta["maps"] == list(tracks.map_names) and len(meta["trajectories"]) == 3
    for j, name in enumerate(meta["trajectories"]):
        n = int(tracks.lengths[j])
        assert len(list((out / name).glob("*.jpg"))) == n
        with open(out / name / "traj_data.pkl", "rb") as f:
            np.testing.assert_allclose(pickle.load(f)["position"], tracks.poses[j, :n, :2])
    assert cv2.imread(str(out / meta["trajectories"][0] / "0.jpg")).shape == (16, 16, 3)
    assert main(["collect", "--maps", "0", "--out", str(out)]) != 0
    assert "--maps and --episodes must be >= 1" in capsys.readouterr().err
    # fewer episodes into the same folder would leave the third trajectory in the data: refused
    # by name before any episode is collected or any file rewritten
    saved = (out / "poses.npz").read_bytes()
    assert main(argv[:-3] + ["2", "--out", str(out)]) != 0
    assert f"holds folders this export does not write ({meta['trajectories'][2]})" in (
        capsys.readouterr().err
    )
    assert (out / "poses.npz").read_bytes() == saved
