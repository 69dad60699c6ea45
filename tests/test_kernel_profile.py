# ruff: noqa: E501  (HLO text lines are as long as XLA prints them)
"""The benchmark profiler (experiments/kernel_profile.py): HLO parsing, categories, scopes, and
a real trace of a small program on the CPU."""

import sys
from pathlib import Path

import jax
import jax.numpy as jnp

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "experiments"))

import kernel_profile as kp  # noqa: E402

HLO = """HloModule jit_step

%fused_add (param_0: f32[4,8], param_1: f32[4,8]) -> f32[4,8] {
  %param_0 = f32[4,8]{1,0} parameter(0)
  %param_1 = f32[4,8]{1,0} parameter(1)
  ROOT %add.1 = f32[4,8]{1,0} add(%param_0, %param_1)
}

%region_sum (a: f32[], b: f32[]) -> f32[] {
  %a = f32[] parameter(0)
  %b = f32[] parameter(1)
  ROOT %add.2 = f32[] add(%a, %b)
}

%fused_reduce (param_0.1: f32[4,8]) -> f32[4] {
  %param_0.1 = f32[4,8]{1,0} parameter(0)
  %c = f32[] constant(0)
  ROOT %reduce.3 = f32[4]{0} reduce(%param_0.1, %c), dimensions={1}, to_apply=%region_sum
}

ENTRY %main (x: f32[4,8], w: f32[8,8]) -> (f32[4], f32[4,8]) {
  %x = f32[4,8]{1,0} parameter(0)
  %w = f32[8,8]{1,0} parameter(1)
  %cublas-gemm.1 = (f32[4,8]{1,0}, s8[0]{0}) custom-call(%x, %w), custom_call_target="__cublas$gemm", metadata={op_name="jit(step)/jvp(Head)/dense/dot_general"}
  %gte = f32[4,8]{1,0} get-tuple-element(%cublas-gemm.1), index=0
  %conv.4 = (f32[4,8]{1,0}, u8[0]{0}) custom-call(%x, %w), custom_call_target="__cudnn$convForward", metadata={op_name="jit(step)/transpose(jvp(ImageEncoder))/trunk/block3/depthwise/conv/conv_general_dilated"}
  %loop_add_fusion = f32[4,8]{1,0} fusion(%gte, %x), kind=kLoop, calls=%fused_add, metadata={op_name="jit(step)/jvp(ImageEncoder)/trunk/block12/expand/norm/add"}
  %input_reduce_fusion = f32[4]{0} fusion(%loop_add_fusion), kind=kInput, calls=%fused_reduce
  ROOT %tuple = (f32[4]{0}, f32[4,8]{1,0}) tuple(%input_reduce_fusion, %gte)
}
"""


def test_parse_and_categorise_hlo():
    instrs = kp.parse_hlo(HLO)
    assert instrs.get("cublas-gemm.1")["target"] == "__cublas$gemm"
    assert instrs.get("loop_add_fusion")["calls"] == ["fused_add"]
    assert instrs.get("reduce.3")["computation"] == "fused_reduce"
    assert kp.category(instrs, "cublas-gemm.1") == "matmul (cuBLAS)"
    assert kp.category(instrs, "conv.4") == "convolution (cuDNN)"
    assert kp.category(instrs, "loop_add_fusion") == "elementwise fusion"
    assert kp.category(instrs, "input_reduce_fusion") == "reduction fusion"
    assert kp.category(instrs, "gte") == "get-tuple-element"
    assert kp.category(instrs, "no-such-op") == "other (not in the HLO text)"
    # GPU kernels (replayed from CUDA graphs) carry XLA's kernel names (underscores for the
    # HLO's dots and dashes), or a library's
    assert instrs.get("cublas_gemm_1")["target"] == "__cublas$gemm"
    assert kp.category(instrs, "cublas_gemm_1") == "matmul (cuBLAS)"
    assert kp.category(instrs, "conv_4") == "convolution (cuDNN)"
    assert kp.category(instrs, "reduce_3") == "reduce"  # an op inside a fusion: its opcode
    assert kp.category(instrs, "sm90_xmma_fprop_implicit_gemm_bf16") == (
        "convolution (library kernel)"
    )
    assert kp.category(instrs, "sm90_xmma_gemm_bf16bf16_bf16f32") == "matmul (library kernel)"


def test_scope_unwraps_and_marks_the_backward_pass():
    name = "jit(step)/transpose(jvp(ImageEncoder))/trunk/block3/depthwise/conv/conv_general_dilated"
    path, kind = kp.scope(name)
    assert path == ["ImageEncoder", "trunk", "block3", "depthwise", "conv"]
    assert kind == "bwd"
    assert kp._join(path, 2) == "ImageEncoder/trunk"
    assert kp._join(path, 6, generic=True) == "ImageEncoder/trunk/block*/depthwise/conv"
    path, kind = kp.scope("jit(f)/while/body/closed_call/Dropout_0/jit(_bernoulli)/lt")
    assert path == ["Dropout_0", "_bernoulli"] and kind == "fwd"
    assert kp.scope("")[0] == []


def test_profile_of_a_real_program_accounts_its_kernels():
    f = jax.jit(lambda x: jnp.tanh(x @ x).sum(axis=0))
    x = jnp.ones((256, 256))
    compiled = f.lower(x).compile()
    prof = kp.profile(compiled, (x,), calls=2, hlo_text=compiled.as_text())
    assert prof["calls"] == 2 and prof["kernels_per_call"] > 0
    assert prof["busy_ms"] > 0 and prof["wall_ms"] > 0
    assert abs(sum(r["share"] for r in prof["by_category"]) - 1) < 1e-6
    assert abs(sum(r["ms"] for r in prof["by_pass"]) - prof["busy_ms"]) < 1e-6
    # every traced op is found in the program's own HLO text
    assert not any(r["category"].startswith("other") for r in prof["top_ops"])
    assert "busy" in kp.summary(prof)
