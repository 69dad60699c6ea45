#!/usr/bin/env bash
# Every GPU benchmark in one device call (the lent machine has jax/flax but not mujoco:
# carry the wheels in .whl/, see README "Benchmarks"). Writes JSON + logs under $OUT.
# Usage: bash experiments/gpu_all.sh [parts...]   parts: policy arena data eval table (default: all)
set -u
OUT=${OUT:-bench-out}
mkdir -p "$OUT"
if [ -d .whl ]; then
  python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --target /tmp/site .whl/*.whl
  export PYTHONPATH=/tmp/site:$PWD
else
  export PYTHONPATH=$PWD
fi
export PYTHONUNBUFFERED=1 XLA_PYTHON_CLIENT_PREALLOCATE=false
parts=${*:-policy arena data eval table}
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader | tee "$OUT/gpu.txt"
run() {  # name, time limit (s), command...
  local name=$1 limit=$2; shift 2
  echo "=== $name"
  timeout "$limit" "$@" > "$OUT/$name.log" 2>&1
  echo "exit $? ($name)"; grep -v "^W0\|^I0\|Warning\|warp" "$OUT/$name.log" | tail -n 14
}
for p in $parts; do
  case $p in
    policy) run policy "${T_POLICY:-240}" python3 experiments/bench_policy.py --out "$OUT/bench_policy.json" ;;
    arena)  run arena "${T_ARENA:-150}" python3 experiments/bench_arena.py --out "$OUT/bench_arena.json" ;;
    data)   run data "${T_DATA:-120}" python3 experiments/bench_data.py --part arena --batch 256 --out "$OUT/bench_data.json" ;;
    eval)   run eval "${T_EVAL:-200}" python3 experiments/bench_eval.py --skip-table --out "$OUT/bench_eval.json" ;;
    table)  run table "${T_TABLE:-200}" python3 experiments/bench_eval.py --episodes 1 --decisions 4 --out "$OUT/bench_table.json" ;;
  esac
done
