"""The arena camera against MuJoCo's own ray caster, plus batching and appearance checks."""

import math

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from orion_jax.arena import camera
from orion_jax.arena.config import ArenaConfig

_ASSETS = """
<asset>
  <texture name="chk" type="2d" builtin="checker" rgb1=".9 .9 .9" rgb2=".2 .3 .4"
           width="32" height="32"/>
  <texture name="grd" type="2d" builtin="gradient" rgb1=".9 .2 .1" rgb2=".1 .2 .9"
           width="16" height="16"/>
  <texture name="cube" type="cube" builtin="checker" rgb1=".1 .8 .1" rgb2=".8 .8 .1"
           width="8" height="8"/>
  <material name="floor" texture="chk" texrepeat="1 1" texuniform="true"/>
  <material name="wall" texture="chk" texrepeat="2 1"/>
  <material name="grad" texture="grd"/>
  <material name="cube" texture="cube" rgba=".9 .9 1 1"/>
  <material name="plain" rgba=".6 .5 .3 1"/>
</asset>
"""

# A long wall, a short box (seen from above), a yawed box partly behind it, a box
# lying on its side (its local x axis vertical), a floating box, and the robot's own
# group-2 box around the camera, which both casters must skip.
_SCENE = f"""
<mujoco>{_ASSETS}
<worldbody>
  <geom type="plane" size="20 20 .1" material="floor"/>
  <geom name="wall" type="box" size="4 .2 1.25" pos="3 2 1.25" material="wall"/>
  <geom name="short" type="box" size=".3 .3 .15" pos="2 -.3 .15" euler="0 0 25" material="plain"/>
  <geom name="yawed" type="box" size=".5 .4 .6" pos="3.3 -.9 .6" euler="0 0 -40" material="grad"/>
  <geom name="lying" type="box" size="1 .2 1.5" pos="8 0 1" material="cube"
        xyaxes="0 0 1 .94 .342 0"/>
  <geom name="float" type="box" size=".4 .4 .25" pos="3.5 .6 .8" euler="0 0 10" material="grad"/>
  <body pos="0 0 .3">
    <joint type="slide" axis="1 0 0"/>
    <geom type="box" size=".5 .35 .3" group="2" material="plain"/>
  </body>
</worldbody>
</mujoco>
"""

_POSES = [
    (0.0, 0.0, 0.0),
    (1.03, 0.21, 0.31),
    (0.47, -1.13, 0.93),
    (6.55, -2.47, 2.21),
    (1.21, -0.29, -0.07),  # close over the short box: its top face fills the view
    (-2.0, 3.9, -0.41),
]


def _cfg(size=24, **kw):
    return ArenaConfig(image_size=size, **kw)


def _mjx_depth(m, cfg, poses):
    """mjx.ray over every pixel of every pose: depth and geom id [N, H, W]."""
    mx = mjx.put_model(m)
    # mjx.ray reads only the geom poses; taking them from MuJoCo skips compiling forward.
    d = mujoco.MjData(m)
    mujoco.mj_kinematics(m, d)
    dx = mjx.make_data(mx).replace(
        geom_xpos=jnp.asarray(d.geom_xpos), geom_xmat=jnp.asarray(d.geom_xmat.reshape(-1, 3, 3))
    )
    no_robot = (1, 1, 0, 1, 1, 1)
    cast = lambda o, v: mjx.ray(mx, dx, o, v, geomgroup=no_robot)  # noqa: E731
    per_pose = jax.vmap(lambda o, dirs: jax.vmap(jax.vmap(cast, (None, 0)), (None, 0))(o, dirs))
    origins, dirs = jax.vmap(lambda p: camera.camera_rays(cfg, p))(poses)
    d, g = jax.jit(per_pose)(origins, dirs)
    return np.asarray(d), np.asarray(g), np.asarray(origins), np.asarray(dirs)


def test_depth_and_geom_ids_match_mjx_ray():
    m = mujoco.MjModel.from_xml_string(_SCENE)
    cfg = _cfg()
    poses = jnp.asarray(_POSES, jnp.float32)
    scene = camera.scene_from_model(m)
    depth, gid = jax.jit(jax.vmap(camera.render_depth, (None, 0, None)), static_argnums=2)(
        scene, poses, cfg
    )
    depth, gid = np.asarray(depth), np.asarray(gid)
    ref_d, ref_g, origins, dirs = _mjx_depth(m, cfg, poses)

    both = (gid >= 0) & (ref_g >= 0)
    rel = np.abs(depth[both] - ref_d[both]) / ref_d[both]
    assert rel.max() < 1e-4
    # Where the ids differ the ray grazes a shared edge (a wall foot on the floor):
    # both casters report the same distance, so either id is right; such ties are rare.
    differ = gid != ref_g
    assert np.all(both[differ])
    assert np.all(rel[differ[both]] < 1e-5)
    assert differ.mean() < 0.01
    assert np.all((depth == -1.0) == (gid == -1))
    # The poses cover what the test claims: every box, the floor, sky and a box top.
    names = ["wall", "short", "yawed", "lying", "float"]
    ids = {mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, n) for n in names}
    assert ids | {0, -1} <= set(np.unique(ref_g).tolist())
    hit_z = origins[:, None, None, 2] + dirs[..., 2] * ref_d
    short = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "short")
    assert np.sum((ref_g == short) & (np.abs(hit_z - 0.3) < 1e-4)) > 20


def test_camera_rays_are_unit_and_span_the_field_of_view():
    cfg = _cfg(size=16, hfov_deg=90.0)
    origin, dirs = camera.camera_rays(cfg, jnp.array([1.0, 2.0, 0.5]))
    dirs = np.asarray(dirs, np.float64)
    np.testing.assert_allclose(np.asarray(origin), [1.0, 2.0, cfg.camera_height], atol=1e-6)
    np.testing.assert_allclose(np.linalg.norm(dirs, axis=-1), 1.0, atol=1e-6)
    # Outermost pixel centres sit (W - 1) / W of the way to the image edge.
    half_span = math.atan((15 / 16) * math.tan(math.radians(45.0)))
    row = dirs[8]
    yaw_left = math.atan2(row[0, 1], row[0, 0]) - 0.5
    yaw_right = math.atan2(row[-1, 1], row[-1, 0]) - 0.5
    assert abs(yaw_left - half_span) < 1e-5 and abs(yaw_right + half_span) < 1e-5
    assert dirs[0, 8, 2] > 0 > dirs[-1, 8, 2]  # top row looks up


def _box_scene(n_boxes, seed):
    rng = np.random.default_rng(seed)
    geoms = []
    for i in range(n_boxes):
        x, y = rng.uniform(2, 8), rng.uniform(-3, 3)
        sx, sy, sz = rng.uniform(0.2, 0.6, 3)
        yaw = rng.uniform(0, 180)
        geoms.append(
            f'<geom name="b{i}" type="box" size="{sx} {sy} {sz}" pos="{x} {y} {sz}"'
            f' euler="0 0 {yaw}" material="{"wall" if i % 2 else "grad"}"/>'
        )
    xml = f"""<mujoco>{_ASSETS}<worldbody>
      <geom type="plane" size="0 0 .1" material="floor"/>{"".join(geoms)}
    </worldbody></mujoco>"""
    return mujoco.MjModel.from_xml_string(xml)


def test_jit_vmap_over_stacked_worlds_matches_single_renders():
    cfg = _cfg(size=16)
    scenes = [camera.scene_from_model(_box_scene(n, seed=n)) for n in (2, 5, 9)]
    batch = camera.stack_scenes(scenes)
    poses = jnp.array([[0.0, 0.0, 0.0], [0.5, 0.3, 0.2], [-0.5, -0.2, -0.3]])
    params = jax.jit(jax.vmap(camera.random_render_params))(jax.random.split(jax.random.key(0), 3))
    render = jax.jit(jax.vmap(camera.render, (0, 0, 0, None)), static_argnums=3)
    images = np.asarray(render(batch, poses, params, cfg))
    assert images.shape == (3, 16, 16, 3) and images.dtype == np.uint8
    depth_batch = jax.jit(jax.vmap(camera.render_depth, (0, 0, None)), static_argnums=2)
    depth_b, gid_b = depth_batch(batch, poses, cfg)
    render_one = jax.jit(camera.render, static_argnums=3)
    depth_one = jax.jit(camera.render_depth, static_argnums=2)
    assert len(np.unique(images.reshape(-1, 3), axis=0)) > 10  # not a flat image
    # Each world of the batch is its own: stacked in another order (the same padded shapes,
    # so the same program), every world renders what it rendered in its first place.
    perm = [2, 0, 1]
    _, gid_p = depth_batch(
        camera.stack_scenes([scenes[k] for k in perm]), poses[jnp.array(perm)], cfg
    )
    np.testing.assert_array_equal(np.asarray(gid_p), np.asarray(gid_b)[perm])
    assert not np.array_equal(np.asarray(gid_b[0]), np.asarray(gid_b[2]))
    # The most padded world renders as it would on its own.
    for i, scene in enumerate(scenes[:1]):
        p_i = jax.tree.map(lambda x, i=i: x[i], params)
        depth, gid = depth_one(scene, poses[i], cfg)
        np.testing.assert_array_equal(np.asarray(gid_b[i]), np.asarray(gid))
        np.testing.assert_allclose(np.asarray(depth_b[i]), np.asarray(depth), rtol=1e-5)
        # Different fusion may round a texture coordinate across a texel edge.
        single = np.asarray(render_one(scene, poses[i], p_i, cfg))
        assert np.mean(np.any(images[i] != single, axis=-1)) < 0.02


def test_textured_wall_shows_texture_variation():
    xml = f"""<mujoco>{_ASSETS}<worldbody>
      <geom type="plane" size="0 0 .1" material="floor"/>
      <geom type="box" size=".2 6 3" pos="2 0 3" material="wall"/>
    </worldbody></mujoco>"""
    scene = camera.scene_from_model(mujoco.MjModel.from_xml_string(xml))
    cfg = _cfg(size=32)
    params = camera.default_render_params()._replace(fog=jnp.float32(0.0))
    img = np.asarray(jax.jit(camera.render, static_argnums=3)(scene, jnp.zeros(3), params, cfg))
    _, gid = jax.jit(camera.render_depth, static_argnums=2)(scene, jnp.zeros(3), cfg)
    wall = np.asarray(gid) == 1
    assert wall.mean() > 0.5
    lum = img.astype(np.float64).mean(axis=-1)[wall]
    # The checker's two greys (0.9 and ~0.3), lit by the ambient term alone: two clear levels.
    assert lum.max() - lum.min() > 50
    assert np.mean(lum > lum.mean()) > 0.2 and np.mean(lum < lum.mean()) > 0.2


def test_render_params_change_the_image_and_zero_strength_is_default():
    scene = camera.scene_from_model(mujoco.MjModel.from_xml_string(_SCENE))
    cfg = _cfg(size=16)
    pose = jnp.array([1.03, 0.21, 0.31])
    render = jax.jit(camera.render, static_argnums=3)
    base = np.asarray(render(scene, pose, camera.default_render_params(), cfg))
    randomise = jax.jit(camera.random_render_params)
    zero = randomise(jax.random.key(1), 0.0)
    np.testing.assert_array_equal(np.asarray(render(scene, pose, zero, cfg)), base)
    a = np.asarray(render(scene, pose, randomise(jax.random.key(1), 1.0), cfg))
    b = np.asarray(render(scene, pose, randomise(jax.random.key(2), 1.0), cfg))
    assert np.abs(a.astype(int) - base).mean() > 3 and np.abs(a.astype(int) - b).mean() > 3


@pytest.mark.parametrize(
    "geom, message",
    [
        ('<geom type="box" size=".2 .2 .2" pos="1 0 .2" euler="10 0 0"/>', "tilted"),
        ('<geom type="cylinder" size=".2 .2" pos="1 0 .2"/>', "CYLINDER"),
        ('<body><freejoint/><geom type="box" size=".2 .2 .2"/></body>', "moving body"),
    ],
)
def test_scene_errors_name_the_geom(geom, message):
    xml = f"<mujoco>{_ASSETS}<worldbody>{geom}</worldbody></mujoco>"
    with pytest.raises(camera.SceneError, match=message):
        camera.scene_from_model(mujoco.MjModel.from_xml_string(xml))


def test_render_poses_chunks_pads_and_shares_one_program(monkeypatch):
    """Chunked host rendering equals one vmapped render, and scenes of one shape share a program."""
    cfg = _cfg(size=16)
    scenes = camera.stack_scenes([camera.scene_from_model(_box_scene(n, seed=n)) for n in (3, 6)])
    first, second = (jax.tree.map(lambda x, i=i: x[i], scenes) for i in range(2))
    poses = np.array([[0.1 * t, 0.05 * t, 0.2 * t - 0.4] for t in range(5)], np.float32)
    params = camera.default_render_params()
    whole = np.asarray(
        jax.jit(jax.vmap(camera.render, (None, 0, None, None)), static_argnums=3)(
            first, jnp.asarray(poses), params, cfg
        )
    )
    monkeypatch.setattr(camera, "RENDER_CHUNK", 2)  # 5 poses: 3 chunks, the last padded
    camera._render_chunk.clear_cache()
    np.testing.assert_array_equal(camera.render_poses(first, poses, params, cfg), whole)
    assert camera.render_poses(second, poses[:1], params, cfg).shape == (1, 16, 16, 3)
    assert camera._render_chunk._cache_size() == 1  # the second map reused the program
    for bad in (poses[:, :2], poses[:0]):
        with pytest.raises(ValueError, match=r"poses \[n, 3\]"):
            camera.render_poses(first, bad, params, cfg)
