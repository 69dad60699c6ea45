#!/usr/bin/env bash
# The GPU benchmarks on the lent machine (it has jax/flax but not mujoco: carry the wheels in
# .whl/, see README "Benchmarks"). A device call brings back at most 8 files, so $OUT gets
# gpu.txt, results.json (every part's JSON by name), logs.txt (every log's tail), warm.json,
# autotune.tgz and xla-cache.tgz (at most 16 MB), all rewritten after each part: a call cut
# short keeps what it measured.
#
#   bash experiments/gpu_all.sh [parts...]   parts: policy eval train arena data warm tuned
#                                            (default: policy eval train arena data)
#
# Exit status: 0 when every part ran to its end; 1 when one failed, hit its time limit or was
# skipped at T_TOTAL (named on the last line); 2 for an unknown part (before anything runs);
# 3 when mujoco does not import.
#
# Compiling the paper-size programs dominates a cold run (minutes each on the GPU). Time limits
# per part (s): T_POLICY, T_EVAL, T_TRAIN, T_ARENA, T_DATA, T_WARM (per warm job), T_TUNED;
# T_TOTAL (570) caps the whole script, set-up included: a part that would pass it is cut
# short or skipped.
# POLICY_ARGS go to bench_policy (e.g. "--parts sampler,stage2 --dtypes bfloat16"), whose
# parts run in the order given; EVAL_ARGS to bench_eval (e.g. "--dtype bfloat16 --episodes
# 1024 --skip-table"), TRAIN_ARGS to bench_train. The JAX compilation cache is in /tmp: it
# lasts while the machine stays warm (30 s after a call), so a call right after loads it.
#
# XLA's GPU autotuner decides both compile time and speed. COMPILE picks the flags every
# program here is compiled with (each checked against the installed jaxlib first, recorded in
# every JSON as xla_flags):
#   cudnn (default)  autotune convolutions (cuDNN) and GEMMs (cuBLAS), but no Triton GEMM
#                    fusions and no fusion autotuner;
#   fast             no autotuning, no Triton GEMM (cuBLAS / cuDNN heuristics pick the kernels);
#   xla              XLA's own defaults.
# Seen on an H100 (BENCHMARKS.md, 2026-12-13): with no autotuning but Triton GEMM on, a bf16
# 8192^3 matmul ran at 10 TFLOP/s; with autotuning the paper-size stage-2 step took over 145 s
# to compile, alone on the GPU. So autotuning results are kept between calls and sessions:
# a carried `.autotune/` folder (git-ignored) seeds XLA's per-fusion autotune cache, and the
# cache, grown by this call, comes back as $OUT/autotune.tgz; unpack it into .autotune/ here
# (`mkdir -p .autotune && tar xzf <files_at>/autotune.tgz -C .autotune`) and carry it next time.
# (Whether a compile cut short by its time limit keeps the results it had reached is unchecked.)
# Seen on an H100 (2026-12-14): COMPILE=fast runs GEMMs at 592 bf16 TFLOP/s but the stage-1
# step 12x slower than cudnn (cuDNN's untuned convolution choices), and the autotune folder
# stayed empty through a cudnn run: it holds fusion autotuning, not cuDNN's convolution
# choices, so it does not shorten these compiles. Only JAX's compilation cache (below) does,
# and it lasts only while the machine stays warm.
#
# `warm` compiles programs in parallel processes (WARM_PARALLEL at a time, default 16 with
# COMPILE=fast, else 1) into a shared JAX compilation cache the later parts load from. With
# autotuning, parallel processes ran the GPU out of memory mid-autotune and compiles failed
# (BENCHMARKS.md), hence 1. WARM_JOBS (names or shell patterns, e.g. "s2-* table"; default
# all) picks the jobs; they compile each script's default programs (POLICY_ARGS and EVAL_ARGS are
# not passed to them). The `tuned` part times the bf16 stage-2 step with XLA's defaults.
set -u
DEADLINE=${T_TOTAL:-570}  # bash's SECONDS counts from the start: T_TOTAL covers set-up too
parts=${*:-policy eval train arena data}
for p in $parts; do  # a mistyped part would otherwise run nothing and exit 0
  case $p in
    warm|policy|train|eval|arena|tuned|data) ;;
    *) echo "unknown part '$p': the parts are policy eval train arena data warm tuned" >&2; exit 2 ;;
  esac
done
failed=""  # the parts that exited non-zero (or timed out): the script's exit status is 1 then
OUT=${OUT:-bench-out}
mkdir -p "$OUT"
rm -rf /tmp/orion-jax-warm  # this call's warm logs only (the compilation cache is elsewhere)
if [ -d .whl ] && [ -z "${NO_WHEELS:-}" ]; then  # NO_WHEELS=1: use the installed mujoco
  python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --target /tmp/site \
    .whl/*.whl 2>/dev/null
  export PYTHONPATH=/tmp/site:$PWD
else
  export PYTHONPATH=$PWD
fi
if ! python3 -c "import mujoco, mujoco.mjx" 2> /dev/null; then  # every part imports it
  echo "mujoco / mujoco-mjx do not import here: carry the wheels (the device call's carry:" \
    "[\".whl\"], see the README's Benchmarks) or install them and pass NO_WHEELS=1" >&2
  exit 3
fi
export PYTHONUNBUFFERED=1 XLA_PYTHON_CLIENT_PREALLOCATE=false
export JAX_COMPILATION_CACHE_DIR=${JAX_COMPILATION_CACHE_DIR:-/tmp/orion-jax-bench-cache}
export JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS=0 JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES=0
# a carried `.xlacache/` folder (git-ignored) seeds the compilation cache: unpack a call's
# $OUT/xla-cache.tgz into it here and carry it, so a fresh machine of the same kind (the cache
# key holds the GPU model, the jaxlib and XLA_FLAGS) loads what an earlier call compiled
mkdir -p "$JAX_COMPILATION_CACHE_DIR"
[ -d .xlacache ] && cp -r .xlacache/. "$JAX_COMPILATION_CACHE_DIR"/
AUTOTUNE=/tmp/orion-jax-autotune
mkdir -p "$AUTOTUNE"
[ -d .autotune ] && cp -r .autotune/. "$AUTOTUNE"/
case ${COMPILE:-cudnn} in
  cudnn) want="--xla_gpu_enable_triton_gemm=false --xla_gpu_experimental_enable_fusion_autotuner=false" ;;
  fast)  want="--xla_gpu_autotune_level=0 --xla_gpu_enable_triton_gemm=false --xla_gpu_experimental_enable_fusion_autotuner=false" ;;
  xla)   want="" ;;
  *)     echo "COMPILE must be cudnn, fast or xla, not ${COMPILE}" >&2; exit 2 ;;
esac
[ "${COMPILE:-cudnn}" = fast ] || want="$want --xla_gpu_per_fusion_autotune_cache_dir=$AUTOTUNE"
xla_ok() { XLA_FLAGS="$1" python3 -c "import jax.numpy as n; n.ones(1).block_until_ready()" \
  > /dev/null 2>&1; }
flags=""
if [ -n "$want" ] && xla_ok "$want"; then
  flags=" $want"
else
  for f in $want; do  # a flag this jaxlib does not know aborts every program: drop it
    if xla_ok "$flags $f"; then flags="$flags $f"; else echo "dropped unknown XLA flag $f"; fi
  done
fi
export XLA_FLAGS="${XLA_FLAGS:-}$flags"
TUNED_FLAGS=""  # XLA's defaults, plus the autotune cache where this jaxlib knows the flag
case " $parts " in  # checked only where a part uses it (each check starts the GPU once)
  *" tuned "*|*" warm "*) xla_ok "--xla_gpu_per_fusion_autotune_cache_dir=$AUTOTUNE" \
    && TUNED_FLAGS="--xla_gpu_per_fusion_autotune_cache_dir=$AUTOTUNE" ;;
esac
# PRESET=tiny smoke-tests the policy, train and eval parts on a CPU (arena and data keep
# their own sizes: bench_arena's world counts, bench_data's paper-size batch)
P="--preset ${PRESET:-paper}"
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader | tee "$OUT/gpu.txt"
echo "XLA_FLAGS=${XLA_FLAGS:-}" | tee -a "$OUT/gpu.txt"
quiet() { grep -v "^W[0-9]\|^I[0-9]\|^E[0-9]\|Warning\|warp\|constant-folding\|XLA_FLAGS\|^$\|%|\|^\*\*\*"; }
LOGS=/tmp/orion-jax-logs RES=/tmp/orion-jax-results
rm -rf "$LOGS" "$RES"; mkdir -p "$LOGS" "$RES"
budget() {  # the time limit for the next command: its own, cut to what the call has left
  local left=$((DEADLINE - SECONDS - 20))
  [ "$1" -lt "$left" ] && echo "$1" || echo "$left"
}
run() {  # name, time limit (s), command...
  local name=$1 limit; limit=$(budget "$2"); shift 2
  if [ "$limit" -lt 10 ]; then
    echo "=== $name skipped: T_TOTAL reached"; failed="$failed $name(skipped)"; return
  fi
  echo "=== $name ($(date +%T), limit ${limit} s)"
  timeout "$limit" "$@" > "$LOGS/$name.log" 2>&1
  local rc=$?
  [ "$rc" -eq 0 ] || failed="$failed $name"
  echo "exit $rc ($name, $(date +%T))"; quiet < "$LOGS/$name.log" | tail -n 16
  pack
}
packed=""  # set once this call has packed $OUT (a local $OUT may hold an older call's files)
pack() {  # what comes back, rewritten after every part so a call cut short keeps it all
  packed=1
  python3 - "$OUT" "$RES" /tmp/orion-jax-warm "$LOGS" <<'PY'
import json, sys
from pathlib import Path
out, res, warm, logs = (Path(a) for a in sys.argv[1:])
for name, folder in (("results.json", res), ("warm.json", warm)):
    runs = {}
    for p in sorted(folder.glob("*.json")) if folder.is_dir() else []:
        try:
            runs[p.stem] = json.loads(p.read_text())
        except ValueError as err:  # a part cut off while writing
            runs[p.stem] = {"error": f"unreadable {p.name}: {err}"}
    if runs:
        (out / name).write_text(json.dumps(runs, indent=1))
with open(out / "logs.txt", "w") as f:
    for folder in (logs, warm):
        for p in sorted(folder.glob("*.log")) if folder.is_dir() else []:
            f.write(f"##### {p}\n{p.read_text(errors='replace')[-6000:]}\n")
PY
  if [ -n "$(ls -A "$AUTOTUNE")" ]; then tar czf "$OUT/autotune.tgz" -C "$AUTOTUNE" .; fi
  # at most 16 MB comes back: a cache over 64 MB is not packed (gzip would not get it there)
  local cache_bytes; cache_bytes=$(du -sb "$JAX_COMPILATION_CACHE_DIR" | cut -f1)
  if [ -n "$(ls -A "$JAX_COMPILATION_CACHE_DIR")" ] && [ "$cache_bytes" -le 64000000 ]; then
    tar czf "$OUT/xla-cache.tgz" -C "$JAX_COMPILATION_CACHE_DIR" .
    [ "$(stat -c %s "$OUT/xla-cache.tgz")" -le 16000000 ] || rm -f "$OUT/xla-cache.tgz"
  else
    rm -f "$OUT/xla-cache.tgz"
  fi
}
warm() {  # every program of the policy, train and eval parts, one process each
  local dir=/tmp/orion-jax-warm limit pids=()
  mkdir -p "$dir"
  local jobs=(
    "s2-bf16 experiments/bench_policy.py --parts stage2 --dtypes bfloat16 --repeats 1"
    "s2-bf16-tuned env XLA_FLAGS=$TUNED_FLAGS python3 experiments/bench_policy.py --parts stage2 --dtypes bfloat16 --repeats 1"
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
  # the table's program: bench_eval's default runs the four routes through one shared program
  # (a job per route would compile a per-route program the eval part never runs)
  jobs+=("table experiments/bench_eval.py --skip-throughput")
  jobs+=("arena experiments/bench_arena.py" "data experiments/bench_data.py --part arena --batch 256")
  if [ -n "${WARM_JOBS:-}" ]; then  # names or shell patterns, e.g. "s2-* table"
    local keep=() pats pat
    read -ra pats <<< "$WARM_JOBS"
    for pat in "${pats[@]}"; do  # a pattern that names no job (a typo, an old name) is said
      local hit=""
      for j in "${jobs[@]}"; do
        # shellcheck disable=SC2254
        case ${j%% *} in $pat) hit=1; break ;; esac
      done
      [ -n "$hit" ] || echo "warm: WARM_JOBS pattern '$pat' matches no job" >&2
    done
    for j in "${jobs[@]}"; do
      for pat in "${pats[@]}"; do
        # shellcheck disable=SC2254
        case ${j%% *} in $pat) keep+=("$j"); break ;; esac
      done
    done
    jobs=("${keep[@]}")
  fi
  echo "=== warm: ${#jobs[@]} compile processes ($(date +%T))"
  local parallel=${WARM_PARALLEL:-$([ "${COMPILE:-cudnn}" = fast ] && echo 16 || echo 1)}
  [ "$parallel" -ge 1 ] || parallel=1
  for j in "${jobs[@]}"; do
    if [ "${#pids[@]}" -ge "$parallel" ]; then
      wait "${pids[0]}" || failed="$failed warm"; pids=("${pids[@]:1}")
    fi
    limit=$(budget "${T_WARM:-280}")
    if [ "$limit" -lt 10 ]; then
      echo "warm: T_TOTAL reached before ${j%% *}"; failed="$failed warm(cut)"; break
    fi
    local name=${j%% *} cmd=${j#* }
    case $cmd in env\ *) ;; *) cmd="python3 $cmd" ;; esac
    # shellcheck disable=SC2086
    case $name in arena|data) ;; *) cmd="$cmd $P" ;; esac
    timeout "$limit" $cmd --out "$dir/$name.json" > "$dir/$name.log" 2>&1 &
    pids+=($!)
  done
  for p in "${pids[@]}"; do wait "$p" || failed="$failed warm"; done
  for j in "${jobs[@]}"; do
    local name=${j%% *}
    [ -f "$dir/$name.log" ] || continue
    echo "--- $name"
    quiet < "$dir/$name.log" | tail -n 8
  done > "$LOGS/warm.log"
  echo "warm done ($(date +%T))"; grep -h "compiled in\|compile\|: .* s$" "$LOGS/warm.log" | tail -n 30
  pack
}
for p in $parts; do
  case $p in
    warm)   warm ;;
    policy) run policy "${T_POLICY:-170}" python3 experiments/bench_policy.py $P ${POLICY_ARGS:-} --out "$RES/bench_policy.json" ;;
    train)  run train "${T_TRAIN:-200}" python3 experiments/bench_train.py $P ${TRAIN_ARGS:-} --out "$RES/bench_train.json" ;;
    eval)   run eval "${T_EVAL:-200}" python3 experiments/bench_eval.py $P ${EVAL_ARGS:-} --out "$RES/bench_eval.json" ;;
    arena)  run arena "${T_ARENA:-150}" python3 experiments/bench_arena.py --out "$RES/bench_arena.json" ;;
    tuned)  run tuned "${T_TUNED:-90}" env XLA_FLAGS="$TUNED_FLAGS" python3 experiments/bench_policy.py $P \
              --parts stage2 --dtypes bfloat16 --out "$RES/bench_policy_tuned.json" ;;
    data)   run data "${T_DATA:-120}" python3 experiments/bench_data.py --part arena --batch 256 --out "$RES/bench_data.json" ;;
  esac
done
[ -n "$packed" ] || pack  # every part packs after itself; this covers none having run
echo "done ($(date +%T)): \$OUT has gpu.txt, results.json, logs.txt$([ -f "$OUT/warm.json" ] && echo ", warm.json")$([ -f "$OUT/autotune.tgz" ] && echo ", autotune.tgz")$([ -f "$OUT/xla-cache.tgz" ] && echo ", xla-cache.tgz")"
if [ -n "$failed" ]; then echo "failed or cut short:$failed" >&2; exit 1; fi
