"""Repeated ``runner.evaluate`` calls in one process, with and without a ``ProgramCache``.

    JAX_PLATFORMS=cpu python experiments/bench_eval_cache.py --out bench_eval_cache.json

A warm-up call first (the process's first compile of anything, not counted), then
``--calls`` calls without a cache, then as many with one, all on the same routes and config
(the random baseline, so no checkpoint is needed). No compilation cache is turned on: every
call without a ProgramCache traces and compiles its programs again.
"""

from __future__ import annotations

import argparse
import json
import time

import jax

from orion_jax.config import preset
from orion_jax.evaluate import runner
from orion_jax.evaluate.methods import baseline_method


def main() -> None:
    """Time the calls; print one line per call; write the JSON."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="tiny")
    ap.add_argument("--routes", default="indoor-basic,outdoor-basic")
    ap.add_argument("--episodes", type=int, default=2)
    ap.add_argument("--time-limit", type=float, default=2.0, help="evaluate.time_limit_s")
    ap.add_argument("--image-size", type=int, default=16, help="arena.image_size")
    ap.add_argument("--calls", type=int, default=3)
    ap.add_argument("--out", default="bench_eval_cache.json")
    args = ap.parse_args()
    cfg = preset(
        args.preset,
        {
            "arena.image_size": args.image_size,
            "arena.texture_size": args.image_size,
            "evaluate.episodes": args.episodes,
            "evaluate.time_limit_s": args.time_limit,
        },
    )
    routes = [r for r in args.routes.split(",") if r]
    methods = [baseline_method("random", cfg)]
    runner.evaluate(methods, [routes[0]], cfg)  # warm-up: another route list, not reused
    res = {"device": str(jax.devices()[0]), "date": time.strftime("%Y-%m-%d"), **vars(args)}
    for name, cache in (("no_cache", None), ("cache", runner.ProgramCache())):
        res[name] = []
        for i in range(args.calls):
            t = time.perf_counter()
            out = runner.evaluate(methods, routes, cfg, cache=cache)
            sec = time.perf_counter() - t
            res[name].append({"seconds": sec, "cache_hit": out["meta"]["cache_hit"]})
            print(f"{name} call {i + 1}: {sec:.2f} s (cache hit: {out['meta']['cache_hit']})")
    with open(args.out, "w") as f:
        json.dump(res, f, indent=2)


if __name__ == "__main__":
    main()
