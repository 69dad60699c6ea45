"""The arena environment in the gymnax / brax style: a static object, pytree state.

``ArenaEnv`` holds everything fixed for one map (MuJoCo model, its MJX copy,
the expert's route, the camera scene); ``EnvState`` and ``EnvParams`` are
pytrees, and ``reset`` / ``step`` / ``observe`` are pure, so they jit, vmap
(over worlds of one map) and lax.scan. One ``step`` is one decision of
``substeps = round(1 / (decision_hz * physics_dt))`` MJX steps of ``physics_step`` (the
decision period split evenly, so a decision lasts exactly 1 / decision_hz): ``step`` holds
one action for all of them; ``step_control`` asks a controller for the action again at the
start of each control tick (``arena.control_hz``), from the pose the robot has then.

Distractors: the map's obstacle boxes move per episode by ``obstacle_offset`` (drawn at
reset from ``EnvParams.distractor_shift``); physics (the MJX model's ``geom_pos``), the
clearance and the camera all read the moved boxes.

Worlds: everything that differs between maps (the MJX model's arrays, box footprints, the
camera scene, start, goal, distractor slots) is also a pytree, ``World``. Every function
takes an optional ``world`` (default: the env's own), so maps padded to one box count
(:func:`shared_worlds`) run through one compiled program, their worlds passed as traced
arguments.

Collisions: a collision event is the start of contact between the robot and a
wall or obstacle (an MJX contact with negative distance) after none; contact
only ends once the footprint clearance is back above ``RELEASE_M``, so pushing
along a wall for many steps counts once.
"""

from __future__ import annotations

import importlib
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct
from mujoco import mjx

from orion_jax.arena.config import (
    ArenaConfig,
    control_schedule,
    control_ticks,
    decision_substeps,
)
from orion_jax.arena.expert import plan_route
from orion_jax.arena.maps import GridMap
from orion_jax.arena.mjcf import build_model, map_boxes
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


class World(NamedTuple):
    """What one map puts into the pure functions, as arrays (a pytree, so it can be traced).

    Distractor slots: ``O`` obstacle slots, of which ``obstacle_valid`` are the map's; the
    others (padding for maps with fewer obstacles) point at row / geom 0 and never move.
    """

    model: tuple  # the MJX model's array leaves at ArenaEnv's shared leaf indices
    boxes: jax.Array  # [B, 4] (x, y, hx, hy) footprints of every box geom, padding included
    scene: Any  # camera.Scene (a 0-d placeholder without the camera)
    start_pose: jax.Array  # [3] (x, y, yaw)
    goal: jax.Array  # [2]
    goal_tolerance: jax.Array  # m
    max_shift: jax.Array  # m, the most a distractor may move (0.2 cell)
    obstacle_geoms: jax.Array  # [O] int32 MJX geom ids
    obstacle_rows: jax.Array  # [O] int32 rows of ``boxes``
    scene_rows: jax.Array  # [O] int32 box rows of ``scene``
    obstacle_valid: jax.Array  # [O] bool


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

    def __init__(
        self, gmap: GridMap, cfg: ArenaConfig | None = None, seed: int = 0, box_slots: int = 0
    ):
        self.map = gmap
        self.cfg = cfg or ArenaConfig()
        self.seed = seed
        # box_slots > 0: walls and obstacles padded with invisible far-away boxes to that
        # many (mjcf.map_to_mjcf), so that maps of one count share a program
        self.box_slots = box_slots
        self.mj_model = build_model(gmap, self.cfg, seed, box_slots)
        self.model = mjx.put_model(self.mj_model)
        leaves, self._treedef = jax.tree_util.tree_flatten(self.model)
        self._leaves = leaves
        # the leaves a World carries (all array leaves; shared_worlds narrows them to the
        # ones of equal shape across maps)
        self._shared = tuple(i for i, x in enumerate(leaves) if isinstance(x, jax.Array))
        self._world = None
        self.route = plan_route(gmap)
        self.substeps = decision_substeps(self.cfg)
        self.control_ticks = control_ticks(self.cfg)
        self._tick_starts, self._tick_elapsed = control_schedule(self.cfg)
        boxes = (self.mj_model.geom_type == mujoco.mjtGeom.mjGEOM_BOX) & (
            self.mj_model.geom_group == 0
        )
        # footprints (x, y, hx, hy) read back from the model: boxes are axis-aligned; the
        # padding boxes come last, so the map's own are the first ones
        self._all_boxes = jnp.asarray(
            [
                [*self.mj_model.geom_pos[i, :2], *self.mj_model.geom_size[i, :2]]
                for i in range(self.mj_model.ngeom)
                if boxes[i]
            ],
            jnp.float32,
        ).reshape(-1, 4)
        self.boxes = self._all_boxes[: sum(len(b) for b in map_boxes(gmap, seed))]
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

    @property
    def world(self) -> World:
        """This map's own world (built on first use)."""
        if self._world is None:
            self._world = self._make_world(self._shared, self.obstacle_geoms.size)
        return self._world

    def _make_world(self, shared: tuple[int, ...], slots: int, scene: Any = None) -> World:
        """The world with the model leaves ``shared``, ``slots`` distractor slots and
        ``scene`` (default: this map's own)."""
        pad = slots - self.obstacle_geoms.size
        if pad < 0:
            raise ValueError(f"{slots} distractor slots for {self.obstacle_geoms.size} obstacles")
        camera = _camera()
        with jax.ensure_compile_time_eval():  # concrete arrays even when built under a trace
            if scene is None:
                scene = self.scene if camera is not None else jnp.zeros(())
            if camera is not None:
                ids = np.asarray(scene.box_geom_id)
                rows = [int(np.flatnonzero(ids == g)[0]) for g in self.obstacle_geoms]
            else:
                rows = [0] * self.obstacle_geoms.size
            i32 = lambda x: jnp.asarray(np.asarray(x, np.int64), jnp.int32)  # noqa: E731
            return World(
                model=tuple(self._leaves[i] for i in shared),
                boxes=self._all_boxes,
                scene=scene,
                start_pose=jnp.asarray(self.map.start_pose, jnp.float32),
                goal=self.goal,
                goal_tolerance=jnp.float32(self.map.goal_tolerance),
                max_shift=jnp.float32(self.max_distractor_shift),
                obstacle_geoms=i32([*self.obstacle_geoms, *[0] * pad]),
                obstacle_rows=i32([*self._obstacle_rows, *[0] * pad]),
                scene_rows=i32([*rows, *[0] * pad]),
                obstacle_valid=jnp.asarray([True] * self.obstacle_geoms.size + [False] * pad),
            )

    def model_of(self, world: World | None = None) -> mjx.Model:
        """The MJX model of ``world``: this env's model with the world's leaves put in."""
        if world is None:
            return self.model
        leaves = list(self._leaves)
        for i, leaf in zip(self._shared, world.model, strict=True):
            leaves[i] = leaf
        return jax.tree_util.tree_unflatten(self._treedef, leaves)

    def _model(self, offset: jnp.ndarray, world: World | None = None) -> mjx.Model:
        """The MJX model with the obstacle boxes moved by ``offset`` [O, 2]."""
        w = world or self.world
        model = self.model_of(world)
        if w.obstacle_geoms.shape[0] == 0:
            return model
        return model.replace(geom_pos=model.geom_pos.at[w.obstacle_geoms, :2].add(offset))

    def _boxes(self, offset: jnp.ndarray, world: World | None = None) -> jnp.ndarray:
        """Box footprints [B, 4] with the obstacles moved by ``offset``."""
        w = world or self.world
        return w.boxes.at[w.obstacle_rows, :2].add(offset)

    def episode_scene(self, offset: jnp.ndarray, world: World | None = None):
        """The camera scene with the obstacle boxes moved by ``offset``."""
        w = world or self.world
        return w.scene._replace(box_center=w.scene.box_center.at[w.scene_rows].add(offset))

    def reset(self, key: jnp.ndarray, params: EnvParams, world: World | None = None) -> EnvState:
        """A new episode at the map's start, perturbed by ``params``."""
        w = world or self.world
        k_pos, k_yaw, k_render, k_state, k_obst = jax.random.split(key, 5)
        dxy = jax.random.uniform(k_pos, (2,), minval=-1, maxval=1) * params.start_pos_noise
        dyaw = jax.random.uniform(k_yaw, (), minval=-1, maxval=1) * params.start_yaw_noise
        qpos = w.start_pose + jnp.concatenate([dxy, dyaw[None]])
        data = mjx.make_data(self.model).replace(qpos=qpos)
        camera = _camera()
        render = (
            camera.random_render_params(k_render, params.render_strength)
            if camera is not None
            else jnp.zeros(())
        )
        shift = jnp.minimum(jnp.asarray(params.distractor_shift, jnp.float32), w.max_shift)
        # one draw per slot (folded in by slot index), so a map's distractors land where they
        # would without padding slots
        slots = w.obstacle_valid.shape[0]
        draws = jax.vmap(
            lambda i: jax.random.uniform(jax.random.fold_in(k_obst, i), (2,), minval=-1, maxval=1)
        )(jnp.arange(slots))
        offset = draws * shift * w.obstacle_valid[:, None]
        clear = footprint_clearance(qpos, self._boxes(offset, world))
        zero = jnp.zeros((), jnp.int32)
        return EnvState(data, render, k_state, zero, zero, clear < 0, clear, clear, offset)

    def _physics_step(self, carry, action, model, boxes):
        data, in_contact, collisions, min_clear = carry
        data = data.replace(qvel=planar_qvel(data.qpos[2], action))
        data = mjx.step(model, data)
        clear = footprint_clearance(data.qpos, boxes)
        touching = jnp.any(data._impl.contact.dist < 0) | (in_contact & (clear < RELEASE_M))
        collisions = collisions + (touching & ~in_contact).astype(jnp.int32)
        return data, touching, collisions, jnp.minimum(min_clear, clear)

    def step(self, state: EnvState, action: jnp.ndarray, world: World | None = None) -> EnvState:
        """Hold action (v, omega) [2] for one decision (``substeps`` physics steps)."""
        action = jnp.asarray(action, jnp.float32)
        return self.step_control(state, lambda pose, elapsed: action, world)

    def step_control(self, state: EnvState, control: Any, world: World | None = None) -> EnvState:
        """One decision under ``control(pose [3], elapsed s) -> (v, omega) [2]``.

        The controller runs at the start of each of the decision's ``control_ticks`` ticks
        (``elapsed``: seconds since the decision began) and its clipped command is held
        until the next tick; with one tick (control_hz 0) it runs once.
        """
        offset = state.obstacle_offset
        model, boxes = self._model(offset, world), self._boxes(offset, world)

        def body(carry, tick):
            sim, action = carry[:4], carry[4]
            start, elapsed = tick
            asked = jnp.asarray(control(sim[0].qpos[:3], elapsed), jnp.float32)
            action = jnp.where(start, clip_action(asked, self.cfg), action)
            return (*self._physics_step(sim, action, model, boxes), action), None

        carry = (state.data, state.in_contact, state.collisions, state.min_clearance)
        ticks = (jnp.asarray(self._tick_starts), jnp.asarray(self._tick_elapsed))
        (data, touching, collisions, min_clear, _), _ = jax.lax.scan(
            body, (*carry, jnp.zeros(2, jnp.float32)), ticks
        )
        return state.replace(
            data=data,
            t=state.t + 1,
            collisions=collisions,
            in_contact=touching,
            clearance=footprint_clearance(data.qpos, boxes),
            min_clearance=min_clear,
        )

    def observe(self, state: EnvState, world: World | None = None) -> jnp.ndarray:
        """The front camera image. -> uint8 [H, W, 3]"""
        camera = _camera()
        if camera is None:
            raise ModuleNotFoundError("orion_jax.arena.camera is not available")
        scene = self.episode_scene(state.obstacle_offset, world)
        return camera.render(scene, state.pose, state.render, self.cfg)

    def goal_distance(self, state: EnvState, world: World | None = None) -> jnp.ndarray:
        """Metres from the robot to the goal."""
        return jnp.linalg.norm(state.pose[..., :2] - (world or self.world).goal, axis=-1)

    def at_goal(self, state: EnvState, world: World | None = None) -> jnp.ndarray:
        """True once the robot is within the map's goal tolerance (as the success metric: <=)."""
        w = world or self.world
        return self.goal_distance(state, w) <= w.goal_tolerance
