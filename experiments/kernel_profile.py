"""Where a compiled program's device time goes, kernel by kernel (issues 3 and 7).

``profile(compiled, args, calls)`` runs an already compiled JAX function ``calls`` times under
``jax.profiler.trace``, reads the trace back with ``jax.profiler.ProfileData`` and sums the
duration of every event that names an HLO instruction (the ``hlo_op`` stat: a kernel on the
GPU, a thunk on the CPU). Each instruction is put in a category from the optimised HLO text
of the same program (a cuDNN convolution, a cuBLAS GEMM, a fusion holding a reduction, an
elementwise fusion, a copy, ...) and attributed, through its ``op_name`` metadata, to the
Flax module path that produced it and to the forward or backward pass. Times are per call.

    python experiments/bench_policy.py --parts stage2 --dtypes bfloat16 --profile   # GPU
    JAX_PLATFORMS=cpu python experiments/kernel_profile.py                          # smoke

Kernels of different streams may overlap, so ``busy_ms`` (the sum) can exceed ``wall_ms``.
"""

from __future__ import annotations

import collections
import dataclasses
import re
import tempfile
import time
from pathlib import Path

import jax

# the lines a device plane may carry that repeat the kernels' time at another level
_DERIVED_LINES = ("XLA Modules", "XLA TraceMe", "Steps", "Framework Name Scope", "Source code")
_INSTR = re.compile(r"^\s*(?:ROOT\s+)?%?([\w.\-]+)\s*=\s*(.*)$")
_COMP = re.compile(r"^\s*(?:ENTRY\s+)?%?([\w.\-]+)\s*(?:\(.*\))?\s*(?:->\s*.*)?\{\s*$")


def _opcode(rhs: str) -> tuple[str, str]:
    """(opcode, the rest) of an HLO instruction's right-hand side ``TYPE opcode(operands)...``."""
    if rhs.startswith("("):  # a tuple type: skip to its matching parenthesis
        depth = 0
        for i, ch in enumerate(rhs):
            depth += (ch == "(") - (ch == ")")
            if depth == 0:
                rhs = rhs[i + 1 :]
                break
    else:
        rhs = rhs.split(" ", 1)[1] if " " in rhs else ""
    rhs = rhs.strip()
    op = rhs.split("(", 1)[0].strip()
    return op, rhs


@dataclasses.dataclass
class Hlo:
    """The instructions of an optimised HLO module's text, indexed three ways."""

    instrs: dict[str, dict]  # name -> {opcode, computation, calls, target, op_name}
    by_comp: dict[str, list[dict]]  # computation -> its instructions
    by_kernel: dict[str, dict]  # the name as a GPU kernel spells it -> instruction

    def get(self, name: str) -> dict | None:
        """The instruction an event names: by HLO name, or by the kernel name XLA gave it."""
        return self.instrs.get(name) or self.by_kernel.get(_plain(name))


def _plain(name: str) -> str:
    """An instruction name as a GPU kernel name spells it (``loop_add_fusion.3`` is the
    kernel ``loop_add_fusion_3``)."""
    return re.sub(r"[.\-]", "_", name)


def parse_hlo(text: str) -> Hlo:
    """Every instruction of an HLO module's text: its opcode, computation, the computations
    it calls, a custom call's target and its ``op_name`` metadata."""
    instrs: dict[str, dict] = {}
    comp = ""
    for line in text.splitlines():
        m = _INSTR.match(line)
        if m and "(" in m.group(2):
            op, rest = _opcode(m.group(2))
            calls = re.findall(r"(?:calls|to_apply|body|condition)=%?([\w.\-]+)", rest)
            target = re.search(r'custom_call_target="([^"]+)"', rest)
            op_name = re.search(r'op_name="([^"]*)"', rest)
            instrs[m.group(1)] = {
                "opcode": op,
                "computation": comp,
                "calls": calls,
                "target": target.group(1) if target else "",
                "op_name": op_name.group(1) if op_name else "",
            }
            continue
        c = _COMP.match(line)
        if c:
            comp = c.group(1)
    by_comp: dict[str, list[dict]] = collections.defaultdict(list)
    for ins in instrs.values():
        by_comp[ins["computation"]].append(ins)
    return Hlo(instrs, dict(by_comp), {_plain(k): v for k, v in instrs.items()})


def _opcodes_inside(hlo: Hlo, comp: str, seen: set[str]) -> set[str]:
    """Opcodes of computation ``comp`` and of every computation it calls."""
    if comp in seen:
        return set()
    seen.add(comp)
    ops: set[str] = set()
    for ins in hlo.by_comp.get(comp, []):
        ops.add(ins["opcode"])
        for sub in ins["calls"]:
            ops |= _opcodes_inside(hlo, sub, seen)
    return ops


def _library_kernel(name: str) -> str:
    """The category of a kernel no HLO instruction is named after (cuDNN's, cuBLAS's)."""
    low = name.lower()
    if any(k in low for k in ("conv", "fprop", "dgrad", "wgrad")):
        return "convolution (library kernel)"
    if any(k in low for k in ("gemm", "cutlass", "cublas", "matmul", "xmma")):
        return "matmul (library kernel)"
    return "other (not in the HLO text)"


def category(hlo: Hlo, name: str) -> str:
    """What kind of kernel the instruction (or kernel) ``name`` launches."""
    ins = hlo.get(name)
    if ins is None:
        return _library_kernel(name)
    op, target = ins["opcode"], ins["target"].lower()
    if op == "custom-call":
        if "conv" in target:
            return "convolution (cuDNN)"
        if "gemm" in target or "matmul" in target or "cublas" in target:
            return "matmul (cuBLAS)"
        return f"custom-call {ins['target']}"
    if op == "fusion":
        inside = set()
        for sub in ins["calls"]:
            inside |= _opcodes_inside(hlo, sub, set())
        if "convolution" in inside:
            return "convolution fusion"
        if "dot" in inside:
            return "matmul fusion"
        if "scatter" in inside:
            return "scatter fusion"
        if inside & {"reduce", "reduce-window"}:
            return "reduction fusion"
        if inside & {"transpose", "copy"} and inside <= {
            "transpose",
            "copy",
            "parameter",
            "bitcast",
        }:
            return "transpose/copy fusion"
        return "elementwise fusion"
    if op == "convolution":
        return "convolution"
    if op == "dot":
        return "matmul"
    return op


_UNWRAP = re.compile(
    r"^(?:transpose|jvp|vmap|remat|checkpoint|custom_jvp_call|custom_vjp_call|jit|pjit)\((.*)\)$"
)
_CONTROL = {
    "while",
    "body",
    "cond",
    "closed_call",
    "main",
    "checkpoint",
    "remat",
    "rematted_computation",
}


def scope(op_name: str) -> tuple[list[str], str]:
    """(module path, "bwd" or "fwd") of an instruction's ``op_name`` metadata.

    ``jit(step)/transpose(jvp(ImageEncoder))/trunk/block6/depthwise/norm/mul`` ->
    (``[ImageEncoder, trunk, block6, depthwise, norm]``, ``bwd``): the outer ``jit(...)`` and
    control-flow parts are dropped, ``jvp(...)``-style wrappers unwrapped, a ``transpose(...)``
    anywhere marks the backward pass, and the last part (the primitive) is left out.
    """
    parts = op_name.split("/")[1:-1]  # no outer jit(...), no primitive
    path = []
    for p in parts:
        while (m := _UNWRAP.match(p)) is not None:
            p = m.group(1)
        if p and p not in _CONTROL:
            path.append(p)
    return path, "bwd" if "transpose(" in op_name else "fwd"


def _join(path: list[str], depth: int, generic: bool = False) -> str:
    """The first ``depth`` parts of a module path; ``generic`` folds numbered siblings
    (block3, layer0) into one name (block*, layer*)."""
    if generic:
        path = [re.sub(r"(?<=[A-Za-z_])\d+$", "*", p) for p in path]
    return "/".join(path[:depth]) or "(top level)"


def _events(xspace_path: Path) -> tuple[list[tuple[str, str, str, float]], dict[str, int]]:
    """(plane, line, hlo_op, duration ns) of every event naming an HLO instruction, on the
    device planes if the trace has any there, else on the host's; and the number of events
    on every (plane | line), for a trace whose layout this does not expect.

    A device line of kernels that carry no ``hlo_op`` stat is summed by kernel name instead
    (then categories and scopes stay unknown, the kernel names do not).
    """
    from jax.profiler import ProfileData

    data = ProfileData.from_file(str(xspace_path))
    rows, bare, inventory = [], [], {}
    for plane in data.planes:
        for line in plane.lines:
            events = list(line.events)
            inventory[f"{plane.name} | {line.name}"] = len(events)
            if line.name in _DERIVED_LINES:
                continue
            for ev in events:
                op = dict(ev.stats).get("hlo_op")
                if op and str(op).startswith("command_buffer"):
                    # a kernel replayed from a CUDA graph names the graph, not its fusion:
                    # the kernel's own name is the fusion's (or the library kernel's)
                    op = ev.name
                row = (plane.name, line.name, str(op or ev.name), float(ev.duration_ns))
                (rows if op else bare).append(row)
    device = [r for r in rows if r[0].startswith("/device:")]
    if any(r[1] == "XLA Ops" for r in device):  # op-level events alongside the kernels'
        device = [r for r in device if r[1] == "XLA Ops"]
    if not device:
        device = [r for r in bare if r[0].startswith("/device:") and "Stream" in r[1]]
    return device or rows, inventory


def profile(fn, args: tuple, calls: int = 3, hlo_text: str = "", top: int = 30) -> dict:
    """Per-call device time of ``fn(*args)`` by kernel category, module and pass.

    ``fn`` should be compiled (or at least called once before) so the trace holds no
    compilation; ``hlo_text`` is its optimised HLO (``compiled.as_text()``) for categories
    and scopes, else every instruction is "other".
    """
    jax.block_until_ready(fn(*args))
    with tempfile.TemporaryDirectory() as tmp:
        with jax.profiler.trace(tmp):
            start = time.perf_counter()
            for _ in range(calls):
                jax.block_until_ready(fn(*args))
            wall = (time.perf_counter() - start) / calls
        found = sorted(Path(tmp).rglob("*.xplane.pb"))
        if not found:
            raise RuntimeError(f"jax.profiler.trace wrote no .xplane.pb under {tmp}")
        rows, inventory = _events(found[-1])
    hlo = parse_hlo(hlo_text)
    by_op: dict[str, list[float]] = collections.defaultdict(lambda: [0.0, 0])
    lines = collections.Counter()
    for plane, line, op, ns in rows:
        by_op[op][0] += ns / 1e6 / calls
        by_op[op][1] += 1 / calls
        lines[f"{plane} | {line}"] += 1
    busy = sum(v[0] for v in by_op.values())
    cats: dict[str, float] = collections.defaultdict(float)
    scopes: dict[str, float] = collections.defaultdict(float)
    layers: dict[str, float] = collections.defaultdict(float)
    passes: dict[str, float] = collections.defaultdict(float)
    ops = []
    for op, (ms, count) in by_op.items():
        cat = category(hlo, op)
        path, kind = scope((hlo.get(op) or {}).get("op_name", ""))
        where = _join(path, 2)
        cats[cat] += ms
        scopes[where] += ms
        layers[_join(path, 6, generic=True)] += ms
        passes[kind] += ms
        ops.append(
            {"op": op, "category": cat, "scope": where, "pass": kind, "ms": ms, "launches": count}
        )
    ops.sort(key=lambda r: -r["ms"])

    def table(d: dict[str, float]) -> list[dict]:
        return [
            {"name": k, "ms": v, "share": v / busy if busy else 0.0}
            for k, v in sorted(d.items(), key=lambda kv: -kv[1])
        ]

    return {
        "calls": calls,
        "wall_ms": wall * 1e3,  # with the profiler on
        "busy_ms": busy,
        "kernels_per_call": sum(v[1] for v in by_op.values()),
        "lines": dict(lines),  # which trace lines the events came from
        "trace_lines": inventory,  # every line of the trace, with its event count
        "by_category": table(cats),
        "by_scope": table(scopes)[:top],  # the first two levels of the module path
        "by_layer": table(layers)[:top],  # numbered blocks and layers folded together
        "by_pass": table(passes),
        "top_ops": ops[:top],
    }


def summary(prof: dict, rows: int = 8) -> str:
    """A few printable lines of a ``profile`` result."""
    out = [
        f"profile: wall {prof['wall_ms']:.2f} ms/call, kernels busy {prof['busy_ms']:.2f} ms, "
        f"{prof['kernels_per_call']:.0f} kernels"
    ]
    for key in ("by_category", "by_pass", "by_scope", "by_layer"):
        out.append(
            f"  {key}: "
            + ", ".join(
                f"{r['name']} {r['ms']:.2f} ({100 * r['share']:.0f}%)" for r in prof[key][:rows]
            )
        )
    return "\n".join(out)


def main() -> None:
    """Smoke run: profile a tiny stage-2 step on whatever backend is present."""
    import argparse
    import json

    from bench_policy import random_batch  # noqa: PLC0415 - a sibling script

    from orion_jax.config import preset
    from orion_jax.train.methods import get_method
    from orion_jax.train.state import hyper_for, init_state
    from orion_jax.train.steps import make_train_step

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="tiny")
    ap.add_argument("--batch", type=int, default=8)
    ap.add_argument("--out", default="")
    args = ap.parse_args()
    cfg = preset(args.preset, {"train.batch_size": args.batch})
    method = get_method("nomad")
    state = init_state(cfg, method, jax.random.PRNGKey(0))
    batch = random_batch(jax.random.PRNGKey(1), args.batch, cfg)
    hyper = hyper_for(cfg, method)
    compiled = jax.jit(make_train_step(cfg, method)).lower(state, batch, hyper).compile()
    prof = profile(compiled, (state, batch, hyper), hlo_text=compiled.as_text())
    print(summary(prof))
    if args.out:
        Path(args.out).write_text(json.dumps(prof, indent=1))


if __name__ == "__main__":
    main()
