"""The arena environment in the gymnax / brax style: a static object, pytree state.

``ArenaEnv`` holds everything fixed for one map (MuJoCo model, its MJX copy,
the expert's route, the camera scene); ``EnvState`` and ``EnvParams`` are
pytrees, and ``reset`` / ``step`` / ``observe`` are pure, so they jit, vmap
(over worlds of one map) and lax.scan. One ``step`` is one decision: the action
is held for ``substeps = round(1 / (decision_hz * physics_dt))`` MJX steps.

Distractors: the map's obstacle boxes move per episode by ``obstacle_offset`` (drawn at
reset from ``EnvParams.distractor_shift``); physics (the MJX model's ``geom_pos``), the
clearance and the camera all read the moved boxes.

Collisions: a collision event is the start of contact between the robot and a
wall or obstacle (an MJX contact with negative distance) after none; contact
only ends once the footprint clearance is back above ``RELEASE_M``, so pushing
along a wall for many steps counts once.
"""

from __future__ import annotations

import importlib
from typing import Any

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct
from mujoco import mjx

from orion_jax.arena.config import ArenaConfig
from orion_jax.arena.expert import plan_route
from orion_jax.arena.maps import GridMap
from orion_jax.arena.mjcf import build_model
from orion_jax.arena.robot import clip_action, footprint_clearance, planar_qvel

RELEASE_M = 0.02  # m of clearance that ends a contact


@struct.dataclass
class EnvParams:
    """Traced per-episode randomisation (all zeros: the nominal episode)."""

    start_pos_noise: jnp.ndarray = 0.0  # m, uniform in +-noise on x and y
    start_yaw_noise: jnp.ndarray = 0.0  # rad, uniform in +-noise
    render_strength: jnp.ndarray = 0.0  # lighting / texture randomisation (camera)
    # m, uniform in +-shift on x and y of every obstacle box, clipped to the free margin its
    # cells leave (0.2 cell on each side), so a distractor never moves into a corridor cell
    distractor_shift: jnp.ndarray = 0.0


@struct.dataclass
class EnvState:
    """Dynamic state of one world."""

    data: mjx.Data
    render: Any  # camera.RenderParams of the episode (a 0-d placeholder without camera)
    key: jnp.ndarray
    t: jnp.ndarray  # int32, decisions taken
    collisions: jnp.ndarray  # int32, contact events so far
    in_contact: jnp.ndarray  # bool
    clearance: jnp.ndarray  # m, current footprint clearance to the nearest box
    min_clearance: jnp.ndarray  # m, least clearance of the episode
    obstacle_offset: jnp.ndarray  # [n_obstacles, 2] m, this episode's distractor placement

    @property
    def pose(self) -> jnp.ndarray:
        """(x, y, yaw) [..., 3] of the robot."""
        return self.data.qpos[..., :3]


def _camera():
    """The camera module, or None while it does not exist."""
    try:
        return importlib.import_module("orion_jax.arena.camera")
    except ModuleNotFoundError as err:
        if err.name == "orion_jax.arena.camera":
            return None
        raise


class ArenaEnv:
    """One map's world: ``reset(key, params)``, ``step(state, action)``, ``observe(state)``."""

    def __init__(self, gmap: GridMap, cfg: ArenaConfig | None = None, seed: int = 0):
        self.map = gmap
        self.cfg = cfg or ArenaConfig()
        self.seed = seed
        self.mj_model = build_model(gmap, self.cfg, seed)
        self.model = mjx.put_model(self.mj_model)
        self.route = plan_route(gmap)
        self.substeps = max(1, round(1 / (self.cfg.decision_hz * self.cfg.physics_dt)))
        boxes = (self.mj_model.geom_type == mujoco.mjtGeom.mjGEOM_BOX) & (
            self.mj_model.geom_group == 0
        )
        # footprints (x, y, hx, hy) read back from the model: boxes are axis-aligned
        self.boxes = jnp.asarray(
            [
                [*self.mj_model.geom_pos[i, :2], *self.mj_model.geom_size[i, :2]]
                for i in range(self.mj_model.ngeom)
                if boxes[i]
            ],
            jnp.float32,
        )
        self.goal = jnp.asarray(gmap.goal_xy, jnp.float32)
        names = [
            mujoco.mj_id2name(self.mj_model, mujoco.mjtObj.mjOBJ_GEOM, i) or ""
            for i in range(self.mj_model.ngeom)
        ]
        self.obstacle_geoms = np.array(
            [i for i in range(self.mj_model.ngeom) if names[i].startswith("obstacle")], np.int32
        )
        box_ids = [i for i in range(self.mj_model.ngeom) if boxes[i]]
        self._obstacle_rows = np.array(
            [box_ids.index(int(g)) for g in self.obstacle_geoms], np.int32
        )
        self.max_distractor_shift = 0.2 * gmap.cell_size
        self._scene = None
        self._scene_rows = None

    @classmethod
    def from_name(cls, name: str, cfg: ArenaConfig | None = None, seed: int = 0) -> ArenaEnv:
        """An environment for a built-in map name, ``procedural-<seed>`` or a map file."""
        from orion_jax.arena.registry import get_map

        return cls(get_map(name), cfg, seed)

    @property
    def scene(self):
        """The camera's static scene of this model (built on first use)."""
        if self._scene is None:
            camera = _camera()
            if camera is None:
                raise ModuleNotFoundError("orion_jax.arena.camera is not available")
            # Built eagerly even when first touched inside a jit trace, so the cached scene
            # holds concrete arrays and never a leaked tracer.
            with jax.ensure_compile_time_eval():
                self._scene = camera.scene_from_model(self.mj_model, self.cfg.texture_size)
        return self._scene

    def _model(self, offset: jnp.ndarray) -> mjx.Model:
        """The MJX model with the obstacle boxes moved by ``offset`` [n_obstacles, 2]."""
        if self.obstacle_geoms.size == 0:
            return self.model
        pos = self.model.geom_pos.at[self.obstacle_geoms, :2].add(offset)
        return self.model.replace(geom_pos=pos)

    def _boxes(self, offset: jnp.ndarray) -> jnp.ndarray:
        """Box footprints [B, 4] with the obstacles moved by ``offset``."""
        return self.boxes.at[self._obstacle_rows, :2].add(offset)

    def episode_scene(self, offset: jnp.ndarray):
        """The camera scene with the obstacle boxes moved by ``offset``."""
        scene = self.scene
        if self._scene_rows is None:
            ids = np.asarray(scene.box_geom_id)
            self._scene_rows = np.array(
                [int(np.flatnonzero(ids == g)[0]) for g in self.obstacle_geoms], np.int32
            )
        centre = scene.box_center.at[self._scene_rows].add(offset)
        return scene._replace(box_center=centre)

    def reset(self, key: jnp.ndarray, params: EnvParams) -> EnvState:
        """A new episode at the map's start, perturbed by ``params``."""
        k_pos, k_yaw, k_render, k_state, k_obst = jax.random.split(key, 5)
        x0, y0, yaw0 = self.map.start_pose
        dxy = jax.random.uniform(k_pos, (2,), minval=-1, maxval=1) * params.start_pos_noise
        dyaw = jax.random.uniform(k_yaw, (), minval=-1, maxval=1) * params.start_yaw_noise
        qpos = jnp.array([x0, y0, yaw0], jnp.float32) + jnp.concatenate([dxy, dyaw[None]])
        data = mjx.make_data(self.model).replace(qpos=qpos)
        camera = _camera()
        render = (
            camera.random_render_params(k_render, params.render_strength)
            if camera is not None
            else jnp.zeros(())
        )
        shift = jnp.minimum(
            jnp.asarray(params.distractor_shift, jnp.float32), self.max_distractor_shift
        )
        offset = (
            jax.random.uniform(k_obst, (self.obstacle_geoms.size, 2), minval=-1, maxval=1) * shift
        )
        clear = footprint_clearance(qpos, self._boxes(offset))
        zero = jnp.zeros((), jnp.int32)
        return EnvState(data, render, k_state, zero, zero, clear < 0, clear, clear, offset)

    def _physics_step(self, carry, action, model, boxes):
        data, in_contact, collisions, min_clear = carry
        data = data.replace(qvel=planar_qvel(data.qpos[2], action))
        data = mjx.step(model, data)
        clear = footprint_clearance(data.qpos, boxes)
        touching = jnp.any(data._impl.contact.dist < 0) | (in_contact & (clear < RELEASE_M))
        collisions = collisions + (touching & ~in_contact).astype(jnp.int32)
        return (data, touching, collisions, jnp.minimum(min_clear, clear)), None

    def step(self, state: EnvState, action: jnp.ndarray) -> EnvState:
        """Hold action (v, omega) [2] for one decision (``substeps`` physics steps)."""
        action = clip_action(jnp.asarray(action, jnp.float32), self.cfg)
        carry = (state.data, state.in_contact, state.collisions, state.min_clearance)
        model, boxes = self._model(state.obstacle_offset), self._boxes(state.obstacle_offset)
        (data, touching, collisions, min_clear), _ = jax.lax.scan(
            lambda c, _: self._physics_step(c, action, model, boxes),
            carry,
            None,
            length=self.substeps,
        )
        return state.replace(
            data=data,
            t=state.t + 1,
            collisions=collisions,
            in_contact=touching,
            clearance=footprint_clearance(data.qpos, boxes),
            min_clearance=min_clear,
        )

    def observe(self, state: EnvState) -> jnp.ndarray:
        """The front camera image. -> uint8 [H, W, 3]"""
        camera = _camera()
        if camera is None:
            raise ModuleNotFoundError("orion_jax.arena.camera is not available")
        return camera.render(
            self.episode_scene(state.obstacle_offset), state.pose, state.render, self.cfg
        )

    def goal_distance(self, state: EnvState) -> jnp.ndarray:
        """Metres from the robot to the goal."""
        return jnp.linalg.norm(state.pose[..., :2] - self.goal, axis=-1)

    def at_goal(self, state: EnvState) -> jnp.ndarray:
        """True once the robot is within the map's goal tolerance."""
        return self.goal_distance(state) < self.map.goal_tolerance
