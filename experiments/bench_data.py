"""Benchmark the sample sources: disk loader samples/s (CPU) and arena batches/s (any device).

    python experiments/bench_data.py --part disk --out bench_data.json
    python experiments/bench_data.py --part arena --batch 256 --out bench_data_arena.json   # on GPU

The disk part synthesises a GNM dataset (20 trajectories x 100 frames of 160x120 JPEGs) in a
temporary folder and times whole epochs at 96x96 after one warm-up epoch.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import pickle
import platform
import tempfile
import time
from pathlib import Path

import numpy as np


def synthesise(root: Path, trajectories: int = 20, frames: int = 100) -> Path:
    """A GNM-layout dataset of smooth random curves and blurred-noise JPEGs."""
    import cv2

    root.mkdir(parents=True, exist_ok=True)
    (root / "dataset.json").write_text(json.dumps({"metric_waypoint_spacing": 0.25}))
    rng = np.random.default_rng(0)
    for k in range(trajectories):
        folder = root / f"traj_{k:03d}"
        folder.mkdir(exist_ok=True)
        yaw = np.cumsum(rng.normal(0, 0.08, frames))
        pos = np.cumsum(0.25 * np.stack([np.cos(yaw), np.sin(yaw)], 1), axis=0)
        with open(folder / "traj_data.pkl", "wb") as f:
            pickle.dump({"position": pos, "yaw": yaw}, f)
        for t in range(frames):
            img = cv2.GaussianBlur(rng.integers(0, 255, (120, 160, 3), dtype=np.uint8), (7, 7), 2)
            cv2.imwrite(str(folder / f"{t}.jpg"), img)
    return root


def bench_disk(batch: int, threads: list[int], epochs: int) -> dict:
    """Samples/s of the disk loader at 96x96 for each thread count."""
    from orion_jax.config import preset
    from orion_jax.data import loader

    out = {}
    with tempfile.TemporaryDirectory() as tmp:
        root = synthesise(Path(tmp) / "ds")
        cfg = preset(
            "paper",
            {"data.paths": str(root), "data.cache_dir": f"{tmp}/cache", "data.split_ratio": "1.0"},
        )
        t0 = time.perf_counter()
        src = loader.disk_source(cfg)
        out["index_build_s"] = time.perf_counter() - t0
        out["samples_per_epoch"] = src.index.num_samples // batch * batch
        for n in threads:
            list(loader.iterate_epoch(src, batch, epoch=0, num_threads=n))  # warm-up
            t0 = time.perf_counter()
            for e in range(epochs):
                for _ in loader.iterate_epoch(src, batch, epoch=1 + e, num_threads=n):
                    pass
            dt = time.perf_counter() - t0
            out[f"threads_{n}_samples_per_s"] = out["samples_per_epoch"] * epochs / dt
            print(f"disk loader, {n} threads: {out[f'threads_{n}_samples_per_s']:.0f} samples/s")
    return out


def bench_arena(batch: int, iters: int, map_name: str) -> dict:
    """Batches/s of the on-device arena source at the paper's 96x96."""
    import jax

    from orion_jax.arena import camera
    from orion_jax.arena.env import ArenaEnv
    from orion_jax.config import preset
    from orion_jax.data import arena_source

    cfg = preset("paper", {"data.goal_rule": "nomad"})
    env = ArenaEnv.from_name(map_name, cfg.arena)
    scenes = camera.stack_scenes([env.scene])
    x0, y0, yaw0 = env.map.start_pose
    th = yaw0 + 0.02 * np.arange(200)
    poses = np.stack([x0 + np.cumsum(0.2 * np.cos(th)), y0 + np.cumsum(0.2 * np.sin(th)), th], 1)
    tracks = arena_source.make_tracks(
        poses[None] * np.ones((8, 1, 1)), np.full(8, 200), np.zeros(8), cfg.data
    )
    edges = np.linspace(-math.pi / 2, math.pi / 2, cfg.objective.num_bins + 1)
    t0 = time.perf_counter()
    jax.block_until_ready(
        arena_source.arena_batch(jax.random.key(0), tracks, scenes, edges, cfg, batch)
    )
    compile_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    for i in range(iters):
        b = arena_source.arena_batch(jax.random.key(i + 1), tracks, scenes, edges, cfg, batch)
    jax.block_until_ready(b)
    rate = iters / (time.perf_counter() - t0)
    print(f"arena source, batch {batch}: {rate:.2f} batches/s ({rate * batch:.0f} samples/s)")
    return {
        "device": str(jax.devices()[0]),
        "xla_flags": os.environ.get("XLA_FLAGS", ""),
        "batch": batch,
        "compile_s": compile_s,
        "batches_per_s": rate,
        "samples_per_s": rate * batch,
    }


def main() -> None:
    """Run the chosen parts and write one JSON."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--part", choices=("disk", "arena", "all"), default="disk")
    p.add_argument("--batch", type=int, default=256)
    p.add_argument("--threads", default="1,2,4")
    p.add_argument("--epochs", type=int, default=2)
    p.add_argument("--iters", type=int, default=20)
    p.add_argument("--map", default="indoor-basic")
    p.add_argument("--out", default="bench_data.json")
    args = p.parse_args()
    result = {"host": platform.node(), "cpu_count": __import__("os").cpu_count()}
    if args.part in ("disk", "all"):
        threads = [int(x) for x in args.threads.split(",")]
        result["disk"] = bench_disk(args.batch, threads, args.epochs)
    if args.part in ("arena", "all"):
        result["arena"] = bench_arena(args.batch, args.iters, args.map)
    Path(args.out).write_text(json.dumps(result, indent=2))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
