"""Benchmark of closed-loop evaluation: decisions/s and the wall time of a Table 1 sweep.

Per decision: render + encode the new frame + localise over the 10-node window + 8 x 10
DDPM sampling + PD control + MJX physics substeps, for 1, 64 and 1024 parallel episodes
of one route; then 100 episodes x 4 routes at the full time limit for one (randomly
initialised) checkpoint. Run on the GPU by the lead::

    python experiments/bench_eval.py --preset paper --out bench_eval.json
    JAX_PLATFORMS=cpu python experiments/bench_eval.py --preset tiny --episodes 1,4 --decisions 4 \
        --table-episodes 2 --table-decisions 4 --routes indoor-basic --out /tmp/b.json  # CPU smoke
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from orion_jax.config import override, preset
from orion_jax.evaluate import rollout, runner
from orion_jax.evaluate.methods import Method
from orion_jax.evaluate.routes import setup_route
from orion_jax.policy import init_policy


def _method(cfg, index: int = 0):
    """A randomly initialised checkpoint: "random-init", or for ``index`` > 0 another method
    of the same network ("random-init-2", ...: other params, the same shapes)."""
    from orion_jax.diffusion import action_stats_from_config

    params = init_policy(jax.random.key(index), cfg.model)
    stats = action_stats_from_config(cfg.diffusion)
    label = f"random-init-{index + 1}" if index else "random-init"
    return Method(label, "model", cfg, [params], stats, 0.2)


def _nav(cfg, decisions):
    ev = cfg.evaluate
    return rollout.NavConfig(
        decisions,
        ev.window_before,
        ev.window_after,
        ev.close_threshold,
        episode_chunk=ev.episode_chunk,
        decision_block=ev.decision_block,
    )


def _timed(fn, *args):
    start = time.perf_counter()
    out = jax.block_until_ready(fn(*args))
    return out, time.perf_counter() - start


def throughput(cfg, route: str, episode_counts: list[int], decisions: int) -> list[dict]:
    """Decisions/s of the whole loop for each number of parallel episodes (after compile)."""
    method = _method(cfg)
    setup = setup_route(route, cfg)
    run = runner.make_route_evaluator(method, setup, _nav(cfg, decisions), stacked=False)
    rows = []
    for n in episode_counts:
        keys = runner.episode_keys(0, 0, n)
        _, first = _timed(run, method.params[0], setup.route, keys)
        _, again = _timed(run, method.params[0], setup.route, keys)
        rows.append(
            {
                "episodes": n,
                "decisions": decisions,
                "compile_and_run_s": first,
                "run_s": again,
                "decisions_per_s": n * decisions / again,
            }
        )
        print(
            f"{n:5d} episodes: {n * decisions / again:10.1f} decisions/s ({again:.2f} s; "
            f"first call with compile {first:.1f} s)",
            flush=True,
        )
    return rows


def breakdown(cfg, route: str, episodes: int, repeats: int = 5, profile: bool = False) -> dict:
    """Milliseconds of each part of one decision for ``episodes`` parallel episodes.

    Each part jitted and timed on its own, on the shapes the loop uses: render the new frame,
    encode it, localise (the goal encoder on every (frame, node) pair of the window, the
    context transformer and the distance head), sample 8 x T trajectories, and the physics
    substeps of one decision. Their sum against the whole loop's time per decision says
    what bounds decisions/s. With ``profile``, localise is also traced kernel by kernel.
    """
    from orion_jax import policy

    m = cfg.model
    setup = setup_route(route, cfg)
    params = init_policy(jax.random.key(0), m)
    keys = runner.episode_keys(0, 0, episodes)
    states = jax.jit(jax.vmap(lambda k: setup.fns.reset(None, k)))(keys)
    window = cfg.evaluate.window_before + cfg.evaluate.window_after + 1
    observe = jax.vmap(lambda s: setup.fns.observe(None, s))
    frames = jax.jit(observe)(states)
    nodes = setup.route.node_images[:window]
    pairs = episodes * nodes.shape[0]
    ctx = jax.random.normal(jax.random.key(1), (pairs, m.context_size + 1, m.encoding_size))
    z = jax.random.normal(jax.random.key(2), (episodes, m.encoding_size))
    command = jnp.tile(jnp.array([[0.5, 0.1]]), (episodes, 1))

    def localise(p, f, ctx):
        obs = jnp.repeat(f, nodes.shape[0], axis=0)
        goal = jnp.tile(nodes, (episodes, 1, 1, 1))
        g = policy.encode_goal(p, m, obs, goal)
        zz = policy.aggregate_context(p, m, ctx, g, jnp.zeros((pairs,), bool))
        return policy.predict_distance(p, m, zz)

    parts = {
        "render": (jax.jit(observe), (states,)),
        "encode_frame": (jax.jit(lambda p, f: policy.encode_obs(p, m, f)), (params, frames)),
        "localise": (jax.jit(localise), (params, frames, ctx)),
        "sample": (
            jax.jit(lambda p, zz, k: policy.sample_actions(p, m, cfg.diffusion, zz, k)),
            (params, z, jax.random.key(3)),
        ),
        "physics": (jax.jit(jax.vmap(lambda s, c: setup.fns.step(None, s, c))), (states, command)),
    }
    import flop_count  # a sibling script

    out = {"episodes": episodes, "window": int(nodes.shape[0])}
    for name, (fn, args) in parts.items():
        _timed(fn, *args)  # compile
        times = [_timed(fn, *args)[1] for _ in range(repeats)]
        out[f"{name}_ms"] = 1e3 * float(np.median(times))
        # matrix FLOPs (dots, convolutions) from the jaxpr: the rate they ran at, against a
        # matmul's, says whether the part is bound by arithmetic or by everything else
        gflop = flop_count.matrix_flops(fn, *args).total / 1e9
        out[f"{name}_gflop"] = gflop
        print(
            f"{episodes} episodes, {name}: {out[f'{name}_ms']:.2f} ms, {gflop:.4g} matrix GFLOP "
            f"({gflop / out[f'{name}_ms']:.3g} TFLOP/s)",
            flush=True,
        )
    out["sum_ms"] = sum(v for k, v in out.items() if k.endswith("_ms"))
    if profile:
        import kernel_profile  # a sibling script

        fn, args = parts["localise"]
        compiled = fn.lower(*args).compile()
        out["localise_profile"] = kernel_profile.profile(
            compiled, args, calls=3, hlo_text=compiled.as_text()
        )
        print(kernel_profile.summary(out["localise_profile"]), flush=True)
    return out


def table_sweep(
    cfg,
    routes: list[str],
    episodes: int,
    decisions: int,
    methods: int = 1,
    stack: bool = False,
    cache: runner.ProgramCache | None = None,
) -> dict:
    """Wall time of ``episodes`` x routes at ``decisions`` per episode through the evaluator.

    ``runner.evaluate`` itself: route setup (topological maps), compilation (one program for
    every route with ``evaluate.share_routes``), the episodes and the metrics, as
    ``orion evaluate``. ``methods`` > 1 evaluates that many checkpoints of one network (the
    table of several methods), as one stacked program with ``stack``
    (``evaluate.stack_methods``), else one after another through one shared evaluator.
    ``cache`` (a ``runner.ProgramCache``) lets a later run of the same table reuse this one's
    route setups and jitted programs (no trace, no compile).
    """
    changes = {
        "evaluate.episodes": episodes,
        "evaluate.time_limit_s": decisions / cfg.arena.decision_hz,
        "evaluate.stack_methods": stack,
    }
    cfg = override(cfg, changes)
    table = [_method(cfg, i) for i in range(methods)]
    start = time.perf_counter()
    res = runner.evaluate(table, routes, cfg, cache=cache)
    wall = time.perf_counter() - start
    seconds = res["meta"]["seconds"]
    per_route = {}
    for name in routes:
        cell = res["routes"][name]["random-init"]
        per_route[name] = {
            "setup_s": seconds[f"{name}/setup"],
            # every program's run on the route (one per method, or one stacked)
            "run_s": sum(v for k, v in seconds.items() if k.startswith(f"{name}/random-init")),
            **{k: v["mean"] for k, v in cell.items() if isinstance(v, dict) and "mean" in v},
        }
        if not res["meta"]["batched_routes"]:  # batched, every route ran in one call
            took = per_route[name]["setup_s"] + per_route[name]["run_s"]
            print(f"{name}: {took:.1f} s", flush=True)
    # with batch_routes only: each program's one call of every route
    batched = sum(v for k, v in seconds.items() if k.startswith("all/")) or None
    if batched is not None:
        print(f"every route in one call: {batched:.1f} s (compile included)", flush=True)
    what = f"{episodes} episodes x {len(routes)} routes x {methods} method(s)"
    print(f"table: {wall:.1f} s for {what}{' stacked' if stack else ''}", flush=True)
    return {
        "episodes": episodes,
        "decisions": decisions,
        "methods": methods,
        "stacked_methods": res["meta"]["stacked_methods"],
        "compile_workers": res["meta"]["compile_workers"],  # threads used (auto resolved)
        "shared_program": res["meta"]["shared_program"],  # one program for every route
        # with a shared program every route is set up first, at once (then per-route setup_s
        # is ~0 and the compile falls in the first route's run_s)
        "setup_all_s": res["meta"]["seconds"].get("setup", 0.0),
        # with batch_routes, the one call of every route (compile included)
        "all_routes_s": batched,
        "routes": per_route,
        "wall_s": wall,
        "cache_hit": res["meta"]["cache_hit"],  # a ProgramCache found filled (--program-cache)
    }


def main() -> None:
    """Parse arguments, run both benchmarks, write the JSON."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="paper")
    ap.add_argument("--route", default="indoor-basic")
    ap.add_argument("--episodes", default="1,64,1024")
    ap.add_argument("--decisions", type=int, default=40, help="decisions per throughput run")
    ap.add_argument("--table-episodes", type=int, default=100)
    ap.add_argument("--table-decisions", type=int, default=0, help="0 = the full time limit")
    ap.add_argument("--routes", default="", help="table routes (default: evaluate.routes)")
    ap.add_argument(
        "--compile-workers", type=int, default=0, help="evaluate.compile_workers (0 = config's)"
    )
    ap.add_argument(
        "--episode-chunk", type=int, default=-1, help="evaluate.episode_chunk (-1 = config's)"
    )
    ap.add_argument(
        "--per-route", action="store_true", help="evaluate.share_routes=false: a program per route"
    )
    ap.add_argument(
        "--batch-routes",
        action="store_true",
        help="evaluate.batch_routes: every route's episodes in one call of the shared program",
    )
    ap.add_argument("--dtype", default="", help="model.compute_dtype (default: the preset's)")
    ap.add_argument(
        "--depthwise-forward",
        default="",
        help="model.depthwise_forward (default: the preset's); comma-separated, --breakdown "
        "runs once per value and the rest uses the first",
    )
    ap.add_argument(
        "--breakdown", default="", help="episode counts for the per-part breakdown, e.g. 64,1024"
    )
    ap.add_argument(
        "--table-runs",
        type=int,
        default=1,
        help="run the table this many times in one process: runs after the first load the "
        "programs from JAX's compilation cache (when one is set, as gpu_all.sh does), as a "
        "second `orion evaluate` would",
    )
    ap.add_argument(
        "--program-cache",
        action="store_true",
        help="with --table-runs: the runs after the first reuse the first's route setups and "
        "jitted programs (runner.ProgramCache: nothing traced or compiled again), where "
        "without it each traces again as a second `orion evaluate` would",
    )
    ap.add_argument(
        "--table-methods",
        type=int,
        default=1,
        help="checkpoints of one network in the table (>1: the table of several methods)",
    )
    ap.add_argument(
        "--stack-methods",
        default="false",
        choices=["false", "true", "both"],
        help="evaluate.stack_methods for the table: false, true, or both (stacked first, as "
        "table_stacked, then unstacked; --table-runs repeats the last)",
    )
    ap.add_argument("--skip-table", action="store_true")
    ap.add_argument("--skip-throughput", action="store_true")
    ap.add_argument(
        "--profile", action="store_true", help="with --breakdown: trace localise kernel by kernel"
    )
    ap.add_argument("--out", default="bench_eval.json")
    args = ap.parse_args()
    changes = {
        "evaluate.compile_workers": args.compile_workers or None,
        "model.compute_dtype": args.dtype or None,
        "model.depthwise_forward": args.depthwise_forward.split(",")[0] or None,
        "evaluate.episode_chunk": args.episode_chunk if args.episode_chunk >= 0 else None,
        "evaluate.share_routes": False if args.per_route else None,
        "evaluate.batch_routes": True if args.batch_routes else None,
    }
    cfg = preset(args.preset, {k: v for k, v in changes.items() if v is not None})
    counts = [int(n) for n in args.episodes.split(",")]
    result = {
        "device": str(jax.devices()[0]),
        "xla_flags": os.environ.get("XLA_FLAGS", ""),
        "backend": jax.default_backend(),
        "host": platform.node(),
        "preset": args.preset,
        "compute_dtype": cfg.model.compute_dtype,
        "depthwise_forward": cfg.model.depthwise_forward,
        "episode_chunk": cfg.evaluate.episode_chunk,  # 1,024 episodes run as 4 x 256 at 256
    }

    def save() -> None:  # after every part: a run cut short by its time limit keeps the rest
        Path(args.out).write_text(json.dumps(result, indent=2))

    if args.breakdown:
        result["breakdown"] = []
        for f in args.depthwise_forward.split(",") if args.depthwise_forward else [""]:
            bcfg = override(cfg, {"model.depthwise_forward": f}) if f else cfg
            for n in (int(n) for n in args.breakdown.split(",") if n):
                row = breakdown(bcfg, args.route, n, profile=args.profile)
                result["breakdown"].append(
                    {"depthwise_forward": bcfg.model.depthwise_forward, **row}
                )
                save()
    if not args.skip_throughput:
        result["throughput"] = throughput(cfg, args.route, counts, args.decisions)
        save()
    if not args.skip_table:
        decisions = args.table_decisions or runner.num_decisions(cfg)
        routes = args.routes.split(",") if args.routes else list(cfg.evaluate.routes)
        modes = {"false": [False], "true": [True], "both": [True, False]}[args.stack_methods]
        result["table_cache"] = jax.config.jax_compilation_cache_dir
        n = args.table_methods
        # --program-cache: the repeats (--table-runs) reuse the last table's programs
        cache = runner.ProgramCache() if args.program_cache else None
        for stack in modes:  # with "both": "table_stacked", then the unstacked "table"
            key = "table_stacked" if stack and len(modes) > 1 else "table"
            result[key] = table_sweep(
                cfg, routes, args.table_episodes, decisions, n, stack, cache=cache
            )
            save()
        for _ in range(args.table_runs - 1):
            again = table_sweep(
                cfg, routes, args.table_episodes, decisions, n, modes[-1], cache=cache
            )
            result.setdefault("table_again", []).append(again)
            save()
    save()
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
