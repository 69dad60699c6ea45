"""Benchmark the arena: rendered frames/s and physics steps/s for 1, 256 and 4096 worlds.

    python experiments/bench_arena.py --out bench_arena.json            # GPU defaults
    python experiments/bench_arena.py --worlds 1 64 --sizes 96 32       # a CPU check

Every world has its own camera pose and randomised render parameters; one scene is
shared by all worlds (the synthetic ``--boxes`` scene, and the ``--map`` scene when the
environment is importable). Times exclude compilation and a warm-up call; every call is
synchronised with ``block_until_ready``. Physics is timed with the environment's own
``step`` (one decision = ``substeps`` MJX steps) on the same map that is rendered.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from orion_jax.arena import camera
from orion_jax.arena.config import ArenaConfig

_ASSETS = """<asset>
  <texture name="brick" type="2d" builtin="checker" rgb1=".7 .35 .25" rgb2=".5 .25 .2"
           width="64" height="64" mark="edge" markrgb=".8 .8 .8"/>
  <texture name="paint" type="2d" builtin="gradient" rgb1=".85 .85 .8" rgb2=".6 .6 .55"
           width="32" height="32"/>
  <texture name="tiles" type="2d" builtin="checker" rgb1=".4 .4 .45" rgb2=".3 .3 .35"
           width="32" height="32"/>
  <material name="brick" texture="brick" texrepeat="1 1" texuniform="true"/>
  <material name="paint" texture="paint" texrepeat="1 1"/>
  <material name="tiles" texture="tiles" texrepeat="1 1" texuniform="true"/>
</asset>"""


def synthetic_scene_xml(n_boxes: int, seed: int = 0) -> str:
    """A corridor of wall segments with yawed distractor boxes inside: n_boxes boxes in all."""
    rng = np.random.default_rng(seed)
    geoms = ['<geom type="plane" size="0 0 .1" material="tiles"/>']
    n_walls = n_boxes // 2
    for i in range(n_walls):  # two rows of 4 m wall segments, 2.5 m high, 2 m apart
        x, y = 4.0 * (i // 2) + 2.0, (1.0 if i % 2 else -1.0) + 0.1 * rng.standard_normal()
        geoms.append(f'<geom type="box" size="2 .1 1.25" pos="{x} {y} 1.25" material="brick"/>')
    for _ in range(n_boxes - n_walls):
        x, y = rng.uniform(1.0, 2.0 * n_walls), rng.uniform(-0.8, 0.8)
        sx, sy, sz = rng.uniform(0.1, 0.3, 3)
        geoms.append(
            f'<geom type="box" size="{sx} {sy} {sz}" pos="{x} {y} {sz}"'
            f' euler="0 0 {rng.uniform(0, 180)}" material="paint"/>'
        )
    return f"<mujoco>{_ASSETS}<worldbody>{''.join(geoms)}</worldbody></mujoco>"


def _time(fn, args, iters: int) -> float:
    """Seconds per call of a compiled fn, after one warm-up call."""
    jax.block_until_ready(fn(*args))
    start = time.perf_counter()
    for _ in range(iters):
        out = fn(*args)
    jax.block_until_ready(out)
    return (time.perf_counter() - start) / iters


def bench_render(scene: camera.Scene, cfg: ArenaConfig, worlds: int, iters: int) -> dict:
    """Frames/s of vmapped render (and render_depth) over `worlds` random poses."""
    k_pose, k_params = jax.random.split(jax.random.key(worlds))
    # Poses spread over the boxes' extent (some inside walls: the cost is the same).
    lo, hi = scene.box_center.min(axis=0), scene.box_center.max(axis=0)
    u = jax.random.uniform(k_pose, (worlds, 3))
    poses = jnp.concatenate([lo + u[:, :2] * (hi - lo), 2 * jnp.pi * u[:, 2:]], axis=1)
    params = jax.jit(jax.vmap(camera.random_render_params))(jax.random.split(k_params, worlds))
    rgb = jax.jit(jax.vmap(lambda p, r: camera.render(scene, p, r, cfg)))
    depth = jax.jit(jax.vmap(lambda p: camera.render_depth(scene, p, cfg)))
    t_rgb = _time(rgb, (poses, params), iters)
    t_depth = _time(depth, (poses,), iters)
    return {"rgb_fps": worlds / t_rgb, "depth_fps": worlds / t_depth, "rgb_ms": 1e3 * t_rgb}


def bench_physics(env, worlds: int, iters: int) -> dict:
    """Physics steps/s of the environment's vmapped step (each decision = substeps steps)."""
    from orion_jax.arena.env import EnvParams

    keys = jax.random.split(jax.random.key(0), worlds)
    state = jax.jit(jax.vmap(env.reset, (0, None)))(keys, EnvParams())
    action = jnp.tile(jnp.array([[0.5, 0.2]], jnp.float32), (worlds, 1))
    step = jax.jit(jax.vmap(env.step))
    t = _time(step, (state, action), iters)
    return {"physics_steps_per_s": worlds * env.substeps / t, "decisions_per_s": worlds / t}


def _load_env(name: str, cfg: ArenaConfig):
    """The arena environment for a map, or None when it cannot be imported."""
    try:
        from orion_jax.arena.env import ArenaEnv
    except ImportError as err:
        print(f"physics skipped: {err}")
        return None
    return ArenaEnv.from_name(name, cfg)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--worlds", type=int, nargs="+", default=[1, 256, 4096])
    parser.add_argument("--sizes", type=int, nargs="+", default=[96])
    parser.add_argument("--boxes", type=int, default=50)
    parser.add_argument("--candidates", type=int, default=ArenaConfig.camera_candidates)
    parser.add_argument("--map", default="outdoor-multi-intersection")
    parser.add_argument("--iters", type=int, default=20)
    parser.add_argument("--no-physics", action="store_true")
    default_out = os.path.join(os.environ.get("OUT", "."), "bench_arena.json")
    parser.add_argument("--out", default=default_out)
    args = parser.parse_args()

    rows = []
    synthetic = mujoco.MjModel.from_xml_string(synthetic_scene_xml(args.boxes))
    for size in args.sizes:
        cfg = ArenaConfig(image_size=size, camera_candidates=args.candidates)
        env = _load_env(args.map, cfg)
        scenes = {f"synthetic-{args.boxes}": camera.scene_from_model(synthetic, cfg.texture_size)}
        if env is not None:
            scenes[args.map] = env.scene
        for worlds in args.worlds:
            for name, scene in scenes.items():
                row = {"scene": name, "boxes": int(scene.box_valid.sum()), "size": size}
                row |= {"worlds": worlds, **bench_render(scene, cfg, worlds, args.iters)}
                if env is not None and name == args.map and not args.no_physics:
                    row |= bench_physics(env, worlds, max(2, args.iters // 4))
                rows.append(row)
                print(
                    " ".join(
                        f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}"
                        for k, v in row.items()
                    ),
                    flush=True,
                )
    result = {
        "device": str(jax.devices()[0]),
        "xla_flags": os.environ.get("XLA_FLAGS", ""),
        "device_kind": jax.devices()[0].device_kind,
        "jax": jax.__version__,
        "host": platform.node(),
        "candidates": args.candidates,
        "rows": rows,
    }
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    with open(args.out, "w") as f:
        json.dump(result, f, indent=2)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
