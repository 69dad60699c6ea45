#!/usr/bin/env bash
# Every GPU benchmark in one device call (the lent machine has jax/flax but not mujoco:
# carry the wheels in .whl/, see README "Benchmarks"). Writes JSON + logs under $OUT.
#
#   bash experiments/gpu_all.sh [parts...]   parts: warm policy train eval arena data tuned
#                                            (default: all but tuned)
#
# Compiling the paper-size programs dominates a cold run (several minutes each on the GPU),
# so the `warm` part first compiles every program of the policy, train and eval benchmarks in
# parallel processes (one per program, 16 cores) into a shared persistent compilation cache,
# timings discarded; the parts after it then run one at a time, alone on the GPU, and load
# their executables from that cache. Time limits (s): T_WARM, T_POLICY, T_TRAIN, T_EVAL, T_ARENA,
# T_DATA. All parts together exceed one 10-minute device call: run `warm policy train`, then at
# once `eval arena data` (warm compiled the eval programs too; the machine keeps /tmp, and so
# the cache, while it stays warm, 30 s after a call).
#
# XLA's GPU autotuner decides both compile time and speed. COMPILE picks the flags every
# program here is compiled with (each checked against the installed jaxlib first, recorded in
# every JSON as xla_flags):
#   cudnn (default)  autotune convolutions (cuDNN) and GEMMs (cuBLAS), but no Triton GEMM
#                    fusions and no fusion autotuner, whose candidate kernels are what makes the
#                    paper-size steps compile for many minutes;
#   fast             no autotuning at all: compiles quickly, but measured 10 TFLOP/s on a bf16
#                    8192^3 matmul of an H100 (BENCHMARKS.md), so for smoke runs only;
#   xla              XLA's own defaults.
# The `tuned` part (and its warm job) times the bf16 stage-2 step with XLA's defaults, so the
# cost of the chosen flags is measured in the same call. WARM_JOBS (names, default all) limits
# what `warm` compiles; POLICY_ARGS are passed on to bench_policy (e.g. --parts stage2,sampler).
# A device call brings back at most 8 files, so at the end every log goes into $OUT/logs.txt
# and the warm jobs' JSON into $OUT/warm.json.
set -u
OUT=${OUT:-bench-out}
mkdir -p "$OUT"
if [ -d .whl ] && [ -z "${NO_WHEELS:-}" ]; then  # NO_WHEELS=1: use the installed mujoco
  python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --target /tmp/site \
    .whl/*.whl 2>/dev/null
  export PYTHONPATH=/tmp/site:$PWD
else
  export PYTHONPATH=$PWD
fi
export PYTHONUNBUFFERED=1 XLA_PYTHON_CLIENT_PREALLOCATE=false
export JAX_COMPILATION_CACHE_DIR=${JAX_COMPILATION_CACHE_DIR:-/tmp/orion-jax-bench-cache}
export JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS=0 JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES=0
case ${COMPILE:-cudnn} in
  cudnn) want="--xla_gpu_enable_triton_gemm=false --xla_gpu_experimental_enable_fusion_autotuner=false" ;;
  fast)  want="--xla_gpu_autotune_level=0 --xla_gpu_experimental_enable_fusion_autotuner=false" ;;
  xla)   want="" ;;
  *)     echo "COMPILE must be cudnn, fast or xla, not ${COMPILE}" >&2; exit 2 ;;
esac
flags=""
for f in $want; do  # a flag this jaxlib does not know aborts every program: drop it
  if XLA_FLAGS="$flags $f" python3 -c "import jax.numpy as n; n.ones(1).block_until_ready()" \
    > /dev/null 2>&1; then flags="$flags $f"; else echo "dropped unknown XLA flag $f"; fi
done
export XLA_FLAGS="${XLA_FLAGS:-}$flags"
parts=${*:-warm policy train eval arena data}
P="--preset ${PRESET:-paper}"  # PRESET=tiny smoke-tests the whole script on a CPU
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader | tee "$OUT/gpu.txt"
echo "XLA_FLAGS=${XLA_FLAGS:-}" | tee -a "$OUT/gpu.txt"
quiet() { grep -v "^W[0-9]\|^I[0-9]\|^E[0-9]\|Warning\|warp\|constant-folding\|XLA_FLAGS\|^$\|%\|^\*\*\*"; }
run() {  # name, time limit (s), command...
  local name=$1 limit=$2; shift 2
  echo "=== $name ($(date +%T))"
  timeout "$limit" "$@" > "$OUT/$name.log" 2>&1
  echo "exit $? ($name, $(date +%T))"; quiet < "$OUT/$name.log" | tail -n 16
}
warm() {  # every program of the policy, train and eval parts, one process each
  local dir=/tmp/orion-jax-warm limit=${T_WARM:-280} pids=()
  mkdir -p "$dir"
  local jobs=(
    "s2-bf16 experiments/bench_policy.py --parts stage2 --dtypes bfloat16 --repeats 1"
    "s2-bf16-tuned env XLA_FLAGS= python3 experiments/bench_policy.py --parts stage2 --dtypes bfloat16 --repeats 1"
    "s2-f32 experiments/bench_policy.py --parts stage2 --dtypes float32 --repeats 1"
    "s1-bf16 experiments/bench_policy.py --parts stage1 --dtypes bfloat16 --repeats 1"
    "s1-f32 experiments/bench_policy.py --parts stage1 --dtypes float32 --repeats 1"
    "sweep experiments/bench_policy.py --parts sweep --dtypes bfloat16 --repeats 1"
    "sampler experiments/bench_policy.py --parts sampler --repeats 1"
    "breakdown experiments/bench_policy.py --parts breakdown --dtypes bfloat16 --repeats 1"
    "depthwise experiments/bench_policy.py --parts depthwise --dtypes bfloat16 --repeats 1"
    "train experiments/bench_train.py"
    "eval-small experiments/bench_eval.py --episodes 1,64 --skip-table"
    "eval-1024 experiments/bench_eval.py --episodes 1024 --skip-table"
  )
  for r in indoor-basic indoor-intersection outdoor-basic outdoor-multi-intersection; do
    jobs+=("table-$r experiments/bench_eval.py --skip-throughput --routes $r")
  done
  jobs+=("arena experiments/bench_arena.py" "data experiments/bench_data.py --part arena --batch 256")
  if [ -n "${WARM_JOBS:-}" ]; then
    local keep=()
    for j in "${jobs[@]}"; do
      case " $WARM_JOBS " in *" ${j%% *} "*) keep+=("$j") ;; esac
    done
    jobs=("${keep[@]}")
  fi
  echo "=== warm: ${#jobs[@]} compile processes ($(date +%T))"
  for j in "${jobs[@]}"; do
    local name=${j%% *} cmd=${j#* }
    case $cmd in env\ *) ;; *) cmd="python3 $cmd" ;; esac
    # shellcheck disable=SC2086
    case $name in arena|data) ;; *) cmd="$cmd $P" ;; esac
    timeout "$limit" $cmd --out "$dir/$name.json" > "$dir/$name.log" 2>&1 &
    pids+=($!)
  done
  for p in "${pids[@]}"; do wait "$p"; done
  for j in "${jobs[@]}"; do
    local name=${j%% *}
    echo "--- $name"
    quiet < "$dir/$name.log" | tail -n 8
  done > "$OUT/warm.log"
  echo "warm done ($(date +%T))"; grep -h "compiled in\|compile\|: .* s$" "$OUT/warm.log" | tail -n 30
}
for p in $parts; do
  case $p in
    warm)   warm ;;
    policy) run policy "${T_POLICY:-170}" python3 experiments/bench_policy.py $P ${POLICY_ARGS:-} --out "$OUT/bench_policy.json" ;;
    train)  run train "${T_TRAIN:-200}" python3 experiments/bench_train.py $P --out "$OUT/bench_train.json" ;;
    eval)   run eval "${T_EVAL:-200}" python3 experiments/bench_eval.py $P --out "$OUT/bench_eval.json" ;;
    arena)  run arena "${T_ARENA:-150}" python3 experiments/bench_arena.py --out "$OUT/bench_arena.json" ;;
    tuned)  run tuned "${T_TUNED:-90}" env XLA_FLAGS= python3 experiments/bench_policy.py $P \
              --parts stage2 --dtypes bfloat16 --out "$OUT/bench_policy_tuned.json" ;;
    data)   run data "${T_DATA:-120}" python3 experiments/bench_data.py --part arena --batch 256 --out "$OUT/bench_data.json" ;;
  esac
done
python3 - "$OUT" /tmp/orion-jax-warm <<'PY'
import json, sys
from pathlib import Path
out, warm = Path(sys.argv[1]), Path(sys.argv[2])
runs = {p.stem: json.loads(p.read_text()) for p in sorted(warm.glob("*.json"))} if warm.is_dir() else {}
if runs:
    (out / "warm.json").write_text(json.dumps(runs, indent=1))
logs = sorted(out.glob("*.log")) + (sorted(warm.glob("*.log")) if warm.is_dir() else [])
with open(out / "logs.txt", "w") as f:
    for p in logs:
        f.write(f"##### {p}\n{p.read_text(errors='replace')[-6000:]}\n")
for p in out.glob("*.log"):
    p.unlink()
PY
