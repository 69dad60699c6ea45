"""Benchmark of the policy and the trainer (issues 3 and 6): samples/s, memory, sampler latency.

    python experiments/bench_policy.py --out bench_policy.json            # paper size
    python experiments/bench_policy.py --preset tiny --batch 16 --quick   # smoke run on a CPU

Measures, each after warm-up with ``block_until_ready``, median of repeats (each call waited
for before the next; the training steps also back to back, ``back_to_back_*``: each step's
output waited for only after the next step is launched, as the training loop does):
- stage-2 training step (both encoders, context, U-Net, distance head, backward,
  AdamW, EMA) at the given batch, float32 and bfloat16 compute;
- stage-1 ORION step (goal encoder + ORION loss);
- a sweep of 4 stage-1 variants in one program (vmapped, and lax.map-ped) against 4
  sequential single steps; ``--parts sweep2``: the same for 4 stage-2 NoMaD variants (not
  among the default parts: its two programs of 4 full policies take minutes to compile);
- the sampler: 8 samples x 10 denoising steps for batch 1 (latency) and 1024 (throughput);
- the floor: the step's matrix FLOPs (dots and convolutions, counted from its jaxpr by
  ``flop_count``) over the measured bf16 / f32 matmul rate (f32 at JAX's default matmul
  precision, which lets the GPU use TF32 as it does in the f32 steps).

Memory: ``program_bytes`` is what XLA's memory analysis gives the compiled step (arguments,
outputs and temporaries, less what the donated state aliases); ``peak_bytes`` is the
process's high-water mark so far, which earlier parts (the 4 GiB copy-bandwidth buffers, a
larger step) raise for every later row.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import statistics
import time

import jax
import jax.numpy as jnp
import numpy as np

from orion_jax import diffusion, policy
from orion_jax.config import override, preset
from orion_jax.data.batch import Batch
from orion_jax.train.methods import get_method
from orion_jax.train.state import hyper_for, init_state
from orion_jax.train.steps import make_train_step


def _time(fn, *args, repeats: int = 10) -> float:
    out = fn(*args)
    jax.block_until_ready(out)
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t)
    return statistics.median(times)


def _time_back_to_back(fn, *args, calls: int = 10) -> float:
    """Seconds per call of ``calls`` consecutive calls, each call's output waited for only
    after the next call is dispatched, as the training loop reads each step's metrics one
    step late: the host launches step i+1 while the device runs step i. ``_time`` waits for
    every call before the next, so it also counts each step's launch. A ``fn`` that feeds its
    state to the next call (``run`` below) still runs its steps one after another."""
    jax.block_until_ready(fn(*args))
    t = time.perf_counter()
    prev = None
    for _ in range(calls):
        out = fn(*args)
        if prev is not None:
            jax.block_until_ready(prev)
        prev = out
    jax.block_until_ready(prev)
    return (time.perf_counter() - t) / calls


def random_batch(key, b: int, cfg) -> Batch:
    """A batch of random pixels and labels with the real shapes and dtypes (no data source)."""
    s, t = cfg.data.image_size, cfg.data.context_size + 1
    k = jax.random.split(key, 6)
    return Batch(
        obs=jax.random.randint(k[0], (b, t, s, s, 3), 0, 256, jnp.int32).astype(jnp.uint8),
        goal=jax.random.randint(k[1], (b, s, s, 3), 0, 256, jnp.int32).astype(jnp.uint8),
        actions=jax.random.uniform(k[2], (b, cfg.data.len_traj_pred, 2), minval=-1, maxval=1),
        distance=jax.random.randint(k[3], (b,), 0, 21).astype(jnp.float32),
        angle=jax.random.uniform(k[4], (b,), minval=-np.pi, maxval=np.pi),
        label=jax.random.randint(k[5], (b,), 0, cfg.objective.num_bins + 1),
        action_mask=jnp.ones((b,), bool),
        goal_mask=jnp.zeros((b,), bool),
        negative=jnp.zeros((b,), bool),
        dataset_id=jnp.zeros((b,), jnp.int32),
        traj_id=jnp.zeros((b,), jnp.int32),
    )


def matmul_rate(dtype, n: int = 8192) -> float:
    """Measured dense matmul FLOP/s for square n x n operands of ``dtype``."""
    a = jax.random.normal(jax.random.PRNGKey(0), (n, n), dtype)
    b = jax.random.normal(jax.random.PRNGKey(1), (n, n), dtype)
    f = jax.jit(lambda x, y: x @ y)
    return 2 * n**3 / _time(f, a, b)


def copy_bandwidth(n_bytes: int = 1 << 31) -> float:
    """Measured device memory bandwidth, bytes/s: an elementwise pass over ``n_bytes`` of f32
    (each byte read once and written once)."""
    x = jnp.zeros((n_bytes // 4,), jnp.float32)
    f = jax.jit(lambda v: v + 1.0)
    return 2 * n_bytes / _time(f, x)


def _log(msg: str) -> None:
    """Timestamped progress line (a run cut short by a timeout still shows where it was)."""
    print(f"[{time.strftime('%H:%M:%S')}] {msg}", flush=True)


def step_bench(cfg, method_name: str, batch_size: int, repeats: int, profile: bool = False) -> dict:
    """Samples/s, FLOPs and peak memory of one jitted training step; with ``profile``, also
    its device time kernel by kernel (``kernel_profile.profile``)."""
    _log(f"{method_name} {cfg.model.compute_dtype} B={batch_size}: init + compile")
    method = get_method(method_name)
    state = init_state(cfg, method, jax.random.PRNGKey(0))
    batch = random_batch(jax.random.PRNGKey(1), batch_size, cfg)
    hyper = hyper_for(cfg, method)
    step = jax.jit(make_train_step(cfg, method), donate_argnums=0)
    t0 = time.perf_counter()
    lowered = step.lower(state, batch, hyper)
    compiled = lowered.compile()
    compile_s = time.perf_counter() - t0
    _log(f"compiled in {compile_s:.1f} s")
    flops = _traced_flops(step, state, batch, hyper)
    moved = _cost(compiled, "bytes accessed")
    holder = {"state": state}

    def run():
        holder["state"], m = compiled(holder["state"], batch, hyper)
        return m["loss/total"]

    sec = _time(run, repeats=repeats)
    back = _time_back_to_back(run, calls=max(repeats, 2))
    row = {
        "method": method_name,
        "compute_dtype": cfg.model.compute_dtype,
        "batch": batch_size,
        "step_ms": sec * 1e3,  # each step waited for: its launch counted
        "samples_per_s": batch_size / sec,
        "back_to_back_step_ms": back * 1e3,  # steps queued as a training loop queues them
        "back_to_back_samples_per_s": batch_size / back,
        "compile_s": compile_s,
        # matrix FLOPs (dots and convolutions) of the step as traced, from its jaxpr; XLA's own
        # counts: before its passes (all ops; none on the GPU) and after them (the GPU's leaves
        # the cuDNN convolution calls out: BENCHMARKS.md, 2026-12-13)
        "flops_per_step": flops,
        "flops_per_step_xla_traced": _cost(lowered, "flops"),
        "flops_per_step_gpu_count": _cost(compiled, "flops"),
        # XLA's count of bytes its optimised program reads and writes (per fusion)
        "bytes_accessed_per_step": moved,
        "program_bytes": _program_bytes(compiled),
        "peak_bytes": _peak_bytes(),  # the process's high-water mark so far (module docstring)
    }
    if profile:
        import kernel_profile  # a sibling script

        _log("profiling 3 steps")
        row["profile"] = kernel_profile.profile(run, (), calls=3, hlo_text=compiled.as_text())
        print(kernel_profile.summary(row["profile"]), flush=True)
    return row


def sweep_bench(
    cfg,
    batch_size: int,
    variants: int,
    repeats: int,
    single: dict | None,
    saved=None,
    method_name: str = "orion",
) -> dict:
    """``variants`` variants of ``method_name``'s training step (``orion``: stage 1, ``nomad``:
    stage 2) in one program (vmapped, and lax.map-ped: the two ``train.sweep_mode`` values)
    vs the same number of sequential single-variant steps.

    ``single`` is that method's step result of the same config measured earlier in this run
    (measured here when None), so the single-variant program is not compiled twice.
    ``saved(out)`` is called with the results so far after each mode (a run cut short keeps
    the modes it timed).
    """
    from orion_jax.train.sweep import SWEEP_MODES, variant_step

    method = get_method(method_name)
    keys = jnp.stack([jax.random.PRNGKey(i) for i in range(variants)])
    hypers = jax.tree.map(lambda *x: jnp.stack(x), *[hyper_for(cfg, method)] * variants)
    batch = random_batch(jax.random.PRNGKey(1), batch_size, cfg)
    if single is None:
        single = step_bench(cfg, method_name, batch_size, repeats)
    t_seq = variants * single["step_ms"] / 1e3
    out = {
        "method": method_name,
        "variants": variants,
        "sequential_step_ms": t_seq * 1e3,
        "sequential_samples_per_s": variants * batch_size / t_seq,
    }
    seq_back = variants * single.get("back_to_back_step_ms", np.nan) / 1e3
    out["sequential_back_to_back_samples_per_s"] = variants * batch_size / seq_back
    for mode in SWEEP_MODES:
        _log(
            f"sweep x{variants} {method_name} {mode} {cfg.model.compute_dtype} B={batch_size}: "
            "init + compile"
        )
        states = jax.vmap(lambda k: init_state(cfg, method, k))(keys)
        holder = {"s": jax.tree.map(jnp.copy, states)}
        step = jax.jit(variant_step(make_train_step(cfg, method), mode), donate_argnums=0)

        def run(step=step, holder=holder):
            holder["s"], m = step(holder["s"], batch, hypers)
            return m["loss/total"]

        t = _time(run, repeats=repeats)
        out[f"{mode}_step_ms"] = t * 1e3
        out[f"{mode}_samples_per_s"] = variants * batch_size / t
        out[f"{mode}_speedup"] = t_seq / t
        back = _time_back_to_back(run, calls=max(repeats, 2))
        out[f"{mode}_back_to_back_samples_per_s"] = variants * batch_size / back
        out[f"{mode}_back_to_back_speedup"] = seq_back / back
        if saved is not None:
            saved(out)
    return out


def sampler_bench(cfg, batch_sizes: tuple[int, ...], repeats: int, unrolls=(1,)) -> list[dict]:
    """Latency / throughput of 8 samples x T denoising steps for a batch of contexts.

    Each ``unroll`` (denoising steps per iteration of the sampler's loop) is timed on the same
    inputs: 1 is a rolled loop, T one straight-line program.
    """
    params = policy.init_policy(jax.random.PRNGKey(0), cfg.model)
    rows = []
    for unroll in unrolls:
        diff_cfg = dataclasses.replace(cfg.diffusion, sampler_unroll=unroll)
        act = jax.jit(lambda p, z, k, dc=diff_cfg: policy.sample_actions(p, cfg.model, dc, z, k))

        for b in batch_sizes:
            _log(f"sampler B={b} unroll={unroll}")
            z = jax.random.normal(jax.random.PRNGKey(b), (b, cfg.model.encoding_size))
            sec = _time(act, params, z, jax.random.PRNGKey(2), repeats=repeats)
            rows.append(
                {
                    "compute_dtype": cfg.model.compute_dtype,
                    "batch": b,
                    "unroll": unroll,
                    "latency_ms": sec * 1e3,
                    "trajectories_per_s": b * cfg.diffusion.num_samples / sec,
                }
            )
    return rows


def _cost(program, key: str) -> float:
    """XLA's cost-analysis entry ``key`` ("flops", "bytes accessed") of a lowered or compiled
    program (NaN where none is reported)."""
    try:
        cost = program.cost_analysis()
        cost = cost[0] if isinstance(cost, list | tuple) else cost
        return float(cost.get(key, float("nan")))
    except Exception:  # noqa: BLE001 - not every backend reports costs
        return float("nan")


def _traced_flops(fn, *args) -> float:
    """Matrix FLOPs of one call as traced, counted from its jaxpr (``flop_count``): the same on
    every backend, where XLA's GPU cost analysis gives no count before compiling and leaves the
    cuDNN convolutions out after it."""
    import flop_count  # a sibling script

    count = flop_count.matrix_flops(fn, *args)
    if count.unbounded:
        _log(f"FLOP count: while loops counted once: {count.unbounded}")
    return count.total


def _program_bytes(compiled) -> int | None:
    """Device bytes the compiled program needs by XLA's memory analysis: arguments, outputs and
    temporaries, less the outputs that alias donated arguments; None where it gives none."""
    try:
        mem = compiled.memory_analysis()
    except (NotImplementedError, RuntimeError):
        return None
    if mem is None:
        return None
    return int(
        mem.argument_size_in_bytes
        + mem.output_size_in_bytes
        + mem.temp_size_in_bytes
        - mem.alias_size_in_bytes
    )


def _peak_bytes() -> int | None:
    stats = jax.devices()[0].memory_stats() or {}
    return stats.get("peak_bytes_in_use")


def main() -> None:
    """Run every part and print a table; write everything to ``--out``."""
    ap = argparse.ArgumentParser()
    ap.add_argument("--preset", default="paper")
    ap.add_argument("--batch", type=int, default=256)
    ap.add_argument("--repeats", type=int, default=10)
    ap.add_argument("--quick", action="store_true", help="skip the matmul ceiling and sweep parts")
    ap.add_argument(
        "--parts",
        default="matmul,sampler,stage2,stage1,depthwise,breakdown,sweep",
        help="comma-separated, run in this order",
    )
    ap.add_argument("--dtypes", default="bfloat16,float32", help="compute dtypes of the steps")
    ap.add_argument("--depthwise-grad", default="taps", help="model.depthwise_grad of the steps")
    ap.add_argument(
        "--depthwise-forward", default="conv", help="model.depthwise_forward of the steps"
    )
    ap.add_argument(
        "--remat", action="store_true", help="model.remat: recompute trunk blocks in the backward"
    )
    ap.add_argument(
        "--trunk-norm",
        default="flax",
        help="model.trunk_norm of the steps (flax | fused); comma-separated, the stage-1 and "
        "stage-2 steps run once per value, one after the other (the rest uses the first)",
    )
    ap.add_argument(
        "--sampler-unroll", default="1,10", help="diffusion.sampler_unroll values to compare"
    )
    ap.add_argument(
        "--profile", action="store_true", help="trace the stage-2 steps kernel by kernel"
    )
    ap.add_argument("--out", default="bench_policy.json")
    args = ap.parse_args()
    parts = list(dict.fromkeys(p for p in args.parts.split(",") if p))
    norms = [n for n in args.trunk_norm.split(",") if n]
    res = {
        "device": str(jax.devices()[0]),
        "xla_flags": os.environ.get("XLA_FLAGS", ""),
        "jax": jax.__version__,
        "preset": args.preset,
        "date": time.strftime("%Y-%m-%d"),
        "depthwise_grad": args.depthwise_grad,
        "depthwise_forward": args.depthwise_forward,
        "remat": args.remat,
        "trunk_norm": norms,
    }
    cfgs = {
        dt: preset(
            args.preset,
            {
                "train.batch_size": args.batch,
                "train.steps": 10_000,
                "model.compute_dtype": dt,
                "model.depthwise_grad": args.depthwise_grad,
                "model.depthwise_forward": args.depthwise_forward,
                "model.remat": args.remat,
                "model.trunk_norm": norms[0],
            },
        )
        for dt in args.dtypes.split(",")
    }

    def save() -> None:  # after every part, so a run cut short keeps what it measured
        with open(args.out, "w") as f:
            json.dump(res, f, indent=2)

    # the single-config parts run at bf16 when it is among --dtypes
    main_cfg = cfgs.get("bfloat16", next(iter(cfgs.values())))

    def matmul() -> None:
        _log("matmul rate")
        res["matmul_tflops"] = {
            "bf16": matmul_rate(jnp.bfloat16) / 1e12,
            "f32": matmul_rate(jnp.float32) / 1e12,
        }
        res["memory_gbs"] = copy_bandwidth() / 1e9

    def steps(name: str, method: str) -> None:
        res[name] = []
        for c in cfgs.values():
            for norm in norms:
                cn = override(c, {"model.trunk_norm": norm})
                prof = args.profile and name == "stage2"
                row = step_bench(cn, method, args.batch, args.repeats, prof)
                res[name].append({"trunk_norm": norm, **row})
                save()

    def sampler() -> None:
        sizes = (1, 1024) if not args.quick else (1, 16)
        unrolls = tuple(int(u) for u in args.sampler_unroll.split(","))
        res["sampler"] = sampler_bench(main_cfg, sizes, args.repeats, unrolls)

    def sweep(name: str, stage: str, method: str) -> None:
        dt, norm = main_cfg.model.compute_dtype, main_cfg.model.trunk_norm
        single = next(
            (
                r
                for r in res.get(stage, [])
                if r["compute_dtype"] == dt and r.get("trunk_norm") == norm
            ),
            None,
        )

        def keep(partial: dict) -> None:
            res[name] = partial
            save()

        res[name] = sweep_bench(main_cfg, args.batch, 4, args.repeats, single, keep, method)

    def depthwise() -> None:
        frames = args.batch * (main_cfg.model.context_size + 2)
        res["depthwise"] = depthwise_bench(main_cfg, frames, args.repeats)

    def breakdown() -> None:
        res["breakdown"] = breakdown_bench(main_cfg, args.batch, args.repeats)

    runners = {
        "matmul": matmul,
        "stage2": lambda: steps("stage2", "nomad"),
        "sampler": sampler,
        "stage1": lambda: steps("stage1", "orion"),
        "sweep": lambda: sweep("sweep", "stage1", "orion"),
        "sweep2": lambda: sweep("sweep2", "stage2", "nomad"),
        "depthwise": depthwise,
        "breakdown": breakdown,
    }
    unknown = [p for p in parts if p not in runners]
    if unknown:
        ap.error(f"unknown --parts {', '.join(unknown)}; choose from {', '.join(runners)}")
    for part in parts:  # in the order given, so a time limit cuts the least wanted last
        if args.quick and part in ("matmul", "sweep", "sweep2"):
            continue
        runners[part]()
        save()
    _print_table(res)


def depthwise_bench(cfg, images: int, repeats: int) -> dict:
    """Time of every depthwise layer of the trunk: its forward pass per
    ``model.depthwise_forward``, its filter gradient per ``model.depthwise_grad``.

    ``images`` = the frames a stage-2 step encodes (batch x (context + goal)); each layer is
    timed alone (its forward input and output gradient random) and the totals are compared.
    """
    from orion_jax.nn import FILTER_GRADS, FORWARDS, block_specs, depthwise_conv

    m = cfg.model
    dtype = jnp.bfloat16 if m.compute_dtype == "bfloat16" else jnp.float32
    size = -(-m.image_size // 2)  # after the stride-2 stem
    layers = []
    for c_in, _, kernel, stride, expand in block_specs(m.width_mult, m.depth_mult, m.trunk_stages):
        layers.append((size, c_in * expand, kernel, stride))
        size = -(-size // stride)

    def summed(name: str, make) -> float:
        """Total median ms over the layers of ``make(stride)(x, w)``, jitted per layer."""
        total = 0.0
        for i, (h, c, k, st) in enumerate(layers):
            _log(f"depthwise {name} layer {i}: {h}x{h}x{c}, k={k}, stride {st}")
            kx, kw = jax.random.split(jax.random.PRNGKey(i))
            x = jax.random.normal(kx, (images, h, h, c), dtype)
            w = jax.random.normal(kw, (k, k, 1, c), dtype)
            total += _time(jax.jit(make(st)), x, w, repeats=repeats)
        _log(f"depthwise {name}: {total * 1e3:.2f} ms for {len(layers)} layers")
        return total * 1e3

    out = {"images": images, "compute_dtype": m.compute_dtype, "layers": len(layers)}
    for fwd in FORWARDS:
        out[f"forward_{fwd}_ms"] = summed(
            f"forward {fwd}", lambda st, fwd=fwd: lambda x, w: depthwise_conv(x, w, st, "taps", fwd)
        )
    for mode in FILTER_GRADS:

        def filter_grad(st, mode=mode):
            def loss(x, w):
                return jnp.sum(depthwise_conv(x, w, st, mode).astype(jnp.float32))

            return jax.grad(loss, argnums=1)

        out[f"{mode}_ms"] = summed(mode, filter_grad)
    return out


def breakdown_bench(cfg, batch_size: int, repeats: int) -> dict:
    """Where a stage-2 step's time goes: each part jitted and timed on its own.

    encoders forward; encoders forward + backward (both encoders and the context transformer
    on ``batch_size`` samples); the diffusion + distance heads forward + backward on given
    contexts; the AdamW + EMA update of the full parameter tree.
    """
    from orion_jax.optim import ema_update, make_optimizer

    _log(f"breakdown {cfg.model.compute_dtype} B={batch_size}")
    m = cfg.model
    params = policy.init_policy(jax.random.PRNGKey(0), m)
    batch = random_batch(jax.random.PRNGKey(1), batch_size, cfg)
    key = jax.random.PRNGKey(2)
    sched = diffusion.make_schedule(cfg.diffusion.num_train_steps)

    def enc(p):
        z, g = policy.encode_context(p, m, batch.obs, batch.goal, batch.goal_mask, key=key)
        return jnp.sum(z.astype(jnp.float32)) + jnp.sum(g.astype(jnp.float32))

    z = jax.random.normal(key, (batch_size, m.encoding_size))

    def heads(p):
        eps = lambda x, t, cond: policy.predict_noise(p, m, x, t, cond)  # noqa: E731
        loss = diffusion.diffusion_loss_terms(eps, sched, batch.actions, z, key)
        return loss + jnp.mean(policy.predict_distance(p, m, z))

    opt_init, opt_update = make_optimizer(cfg.optim, cfg.train.steps)
    opt_state = opt_init(params)

    def update(p, g, o):
        new, o, _ = opt_update(g, o, p, 1.0, cfg.optim.lr, cfg.train.steps)
        ema = ema_update(
            p, new, jnp.int32(10), power=cfg.optim.ema_power, max_decay=cfg.optim.ema_max_decay
        )
        return new, ema, o

    grads = jax.tree.map(jnp.ones_like, params)
    parts = {
        "encoders_fwd": (jax.jit(enc), (params,)),
        "encoders_fwd_bwd": (jax.jit(jax.grad(enc)), (params,)),
        "heads_fwd_bwd": (jax.jit(jax.grad(heads)), (params,)),
        "optimizer_ema": (jax.jit(update), (params, grads, opt_state)),
    }
    out = {"batch": batch_size, "compute_dtype": m.compute_dtype}
    for name, (fn, args) in parts.items():
        out[f"{name}_ms"] = _time(fn, *args, repeats=repeats) * 1e3
        _log(f"  {name}: {out[f'{name}_ms']:.2f} ms")
    return out


def _print_table(res: dict) -> None:
    rate = res.get("matmul_tflops", {})
    bandwidth = res.get("memory_gbs", np.nan)
    print(f"device {res['device']}  matmul TFLOP/s {rate}  memory {bandwidth:.0f} GB/s")
    for part in ("stage2", "stage1"):
        for r in res.get(part, []):
            floor = r["flops_per_step"] / (
                rate.get("bf16" if r["compute_dtype"] == "bfloat16" else "f32", np.nan) * 1e12
            )
            mem_floor = r.get("bytes_accessed_per_step", np.nan) / (bandwidth * 1e9)
            print(
                f"{part} {r['compute_dtype']:>9} {r.get('trunk_norm', 'flax'):>5} B={r['batch']}: "
                f"{r['samples_per_s']:9.0f} samples/s ({r['step_ms']:.2f} ms, "
                f"floor {floor * 1e3:.2f} ms, "
                f"memory floor {mem_floor * 1e3:.2f} ms, "
                f"{r['flops_per_step'] / r['batch'] / 1e9:.2f} GFLOP/sample, "
                f"program {r.get('program_bytes')} B, process peak {r['peak_bytes']} B); "
                f"back to back {r.get('back_to_back_samples_per_s', np.nan):.0f} samples/s "
                f"({r.get('back_to_back_step_ms', np.nan):.2f} ms)"
            )
    for name in ("sweep", "sweep2"):
        if name not in res:
            continue
        s = res[name]
        # per call, then back to back (rows of an earlier script have no back-to-back keys)
        for tail, how in (("", s.get("method", "orion")), ("_back_to_back", "back to back")):
            if f"map{tail}_samples_per_s" not in s:
                continue
            print(
                f"{name} x{s['variants']} {how}: "
                f"vmap {s[f'vmap{tail}_samples_per_s']:.0f} (x{s[f'vmap{tail}_speedup']:.2f}), "
                f"map {s[f'map{tail}_samples_per_s']:.0f} (x{s[f'map{tail}_speedup']:.2f}) "
                f"vs sequential {s[f'sequential{tail}_samples_per_s']:.0f} samples/s"
            )
    if "depthwise" in res:
        d = res["depthwise"]
        print(
            "depthwise filter grads "
            + ", ".join(f"{k} {v:.2f}" for k, v in d.items() if k.endswith("_ms"))
        )
    if "breakdown" in res:
        b = res["breakdown"]
        print("breakdown " + ", ".join(f"{k} {v:.2f}" for k, v in b.items() if k.endswith("_ms")))
    for r in res.get("sampler", []):
        print(
            f"sampler B={r['batch']} unroll {r.get('unroll', 1)}: {r['latency_ms']:.2f} ms, "
            f"{r['trajectories_per_s']:.0f} traj/s"
        )


if __name__ == "__main__":
    main()
