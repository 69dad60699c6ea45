"""Matrix FLOPs of a JAX function, counted from its jaxpr (issue 3's floor).

XLA's cost analysis gives no count before compiling on the GPU, and its count after compiling
leaves the cuDNN convolution calls out (BENCHMARKS.md, 2026-12-13); lowering the same trace for
the CPU instead failed on an H200 (2026-12-15). The jaxpr is the same on every backend, so this
counts there: 2 x multiply-adds of every ``dot_general`` and ``conv_general_dilated``, inside
``jit``, ``remat``, custom derivatives, ``cond`` (the costliest branch) and ``scan`` (times its
length). Elementwise work is left out on purpose: the floor divides by a measured matmul rate,
so it counts only what a matrix unit does. A ``while`` loop's body is counted once (its trip
count is not in the jaxpr) and named in ``unbounded``.

    JAX_PLATFORMS=cpu python experiments/flop_count.py   # paper-size training steps, bf16
    JAX_PLATFORMS=cpu python experiments/flop_count.py --convnet   # the count next to XLA's
"""

from __future__ import annotations

import dataclasses
import math

import jax
from jax.extend import core as jex_core


@dataclasses.dataclass
class FlopCount:
    """Matrix FLOPs of one call, by primitive, and the loops whose trip count was unknown."""

    total: float = 0.0
    by_primitive: dict = dataclasses.field(default_factory=dict)
    unbounded: list = dataclasses.field(default_factory=list)

    def add(self, name: str, flops: float) -> None:
        self.total += flops
        self.by_primitive[name] = self.by_primitive.get(name, 0.0) + flops


def _dot_flops(eqn) -> float:
    (lhs_contract, _), _ = eqn.params["dimension_numbers"]
    lhs = eqn.invars[0].aval.shape
    out = eqn.outvars[0].aval.shape
    return 2.0 * math.prod(out) * math.prod(lhs[d] for d in lhs_contract)


def _conv_flops(eqn) -> float:
    """Each output element is a dot over the kernel window and the kernel's input features
    (already divided by the feature groups; batch groups split the output features).

    An input dilation (``lhs_dilation`` s: the input gradient of a stride-s convolution, a
    transposed convolution) inserts s - 1 zeros between input elements, so only 1 / s of a
    window's taps per dilated dimension meet real input: on average exactly so when the
    kernel is a multiple of s, and those are the multiply-adds counted."""
    rhs_spec = eqn.params["dimension_numbers"].rhs_spec  # (out feature, in feature, spatial...)
    rhs = eqn.invars[1].aval.shape
    out = eqn.outvars[0].aval.shape
    window = math.prod(rhs[d] for d in rhs_spec[2:])
    zeros = math.prod(eqn.params.get("lhs_dilation") or (1,))
    return 2.0 * math.prod(out) * window * rhs[rhs_spec[1]] / zeros


_COUNTERS = {"dot_general": _dot_flops, "conv_general_dilated": _conv_flops}


def _sub_jaxprs(eqn):
    """Every jaxpr nested in ``eqn``'s parameters (``jit``, ``remat``, custom derivatives)."""
    for value in eqn.params.values():
        for item in value if isinstance(value, tuple | list) else (value,):
            if isinstance(item, jex_core.ClosedJaxpr):
                yield item.jaxpr
            elif isinstance(item, jex_core.Jaxpr):
                yield item


def _count(jaxpr, scale: float, out: FlopCount) -> None:
    for eqn in jaxpr.eqns:
        name = eqn.primitive.name
        if name in _COUNTERS:
            out.add(name, scale * _COUNTERS[name](eqn))
        elif name == "cond":
            branches = []
            for branch in eqn.params["branches"]:
                sub = FlopCount()
                _count(branch.jaxpr, scale, sub)
                branches.append(sub)
            worst = max(branches, key=lambda c: c.total)
            for key, value in worst.by_primitive.items():
                out.add(key, value)
            out.unbounded += worst.unbounded
        elif name == "scan":
            _count(eqn.params["jaxpr"].jaxpr, scale * eqn.params["length"], out)
        else:
            if name == "while":
                out.unbounded.append(str(eqn.source_info.name_stack) or "while")
            for sub in _sub_jaxprs(eqn):
                _count(sub, scale, out)


def matrix_flops(fn, *args, **kwargs) -> FlopCount:
    """Matrix FLOPs of one call ``fn(*args, **kwargs)`` (arrays or ShapeDtypeStructs): traced
    only, never run or compiled."""
    out = FlopCount()
    _count(jax.make_jaxpr(fn)(*args, **kwargs).jaxpr, 1.0, out)
    return out


def training_step_flops(cfg, method_name: str, batch_size: int) -> FlopCount:
    """Matrix FLOPs of one training step of ``method_name`` at ``cfg`` (shapes only)."""
    from bench_policy import random_batch  # a sibling script

    from orion_jax.train.methods import get_method
    from orion_jax.train.state import hyper_for, init_state
    from orion_jax.train.steps import make_train_step

    method = get_method(method_name)
    state = jax.eval_shape(lambda k: init_state(cfg, method, k), jax.random.PRNGKey(0))
    batch = jax.eval_shape(lambda k: random_batch(k, batch_size, cfg), jax.random.PRNGKey(1))
    return matrix_flops(make_train_step(cfg, method), state, batch, hyper_for(cfg, method))


def _convnet() -> None:
    """A small convnet's forward + backward: this count next to XLA's CPU count."""
    import flax.linen as nn
    import jax.numpy as jnp

    class Net(nn.Module):
        @nn.compact
        def __call__(self, x):
            x = nn.Conv(32, (3, 3), strides=2)(x)
            x = nn.Conv(32, (3, 3), feature_group_count=32)(x)
            return nn.Dense(10)(x.reshape(x.shape[0], -1))

    net = Net()
    x = jnp.ones((8, 32, 32, 3))
    params = net.init(jax.random.PRNGKey(0), x)

    def loss(p, v):
        return jnp.sum(net.apply(p, v) ** 2)

    grad = jax.grad(loss)
    count = matrix_flops(grad, params, x)
    xla = jax.jit(grad).lower(params, x).cost_analysis()
    xla = xla[0] if isinstance(xla, list | tuple) else xla
    print(f"jaxpr matrix FLOPs {count.total:.4g} {count.by_primitive}")
    print(f"XLA (all ops)      {float(xla.get('flops', float('nan'))):.4g}")


def main() -> None:
    """Per-sample matrix GFLOP of the training steps of a preset (traced, never run)."""
    import argparse

    from orion_jax.config import override, preset

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--preset", default="paper")
    ap.add_argument("--batch", type=int, default=256)
    ap.add_argument("--dtype", default="bfloat16", choices=("bfloat16", "float32"))
    ap.add_argument("--methods", default="nomad,orion", help="comma-separated training methods")
    ap.add_argument("--convnet", action="store_true", help="only the small convnet vs XLA")
    args = ap.parse_args()
    if args.convnet:
        _convnet()
        return
    cfg = override(preset(args.preset), {"model.compute_dtype": args.dtype})
    for name in args.methods.split(","):
        count = training_step_flops(cfg, name, args.batch)
        parts = ", ".join(f"{k} {v / args.batch / 1e9:.3f}" for k, v in count.by_primitive.items())
        print(
            f"{name} step, {args.preset} preset, {args.dtype}, batch {args.batch}: "
            f"{count.total / args.batch / 1e9:.4f} GFLOP/sample ({parts})"
        )


if __name__ == "__main__":
    main()
