#!/usr/bin/env bash
# The GPU figures of docs/benchmarks.md, in three parts that fit one 10-minute call each.
#   bash benchmarks/gpu_session.sh 1   # trainer throughput (paper preset), operators, env steps/s
#   bash benchmarks/gpu_session.sh 2   # issue 17: benchmarks/memory_gpu.sh (memory benchmark, costs, notebooks)
#   bash benchmarks/gpu_session.sh 3   # depth cast vs physics; operators fp32, TF32, bf16 vs fla; other shapes
# (The full operator and depth tables: bench_deltanet.py / bench_terrain.py --size full.)
# Tables, PNGs and one combined log go to $OUT (default ./gpu_out).
set -u
OUT=${OUT:-gpu_out}
mkdir -p "$OUT"
export PYTHONUNBUFFERED=1 XLA_PYTHON_CLIENT_PREALLOCATE=false
log="$OUT/log_part${1:-1}.txt"
step() {  # step NAME SECONDS CMD...: run with a time limit, keep going on failure
  local name=$1 limit=$2
  shift 2
  echo "=== $name ($(date +%T), limit ${limit}s)" | tee -a "$log"
  timeout "$limit" "$@" >>"$log" 2>&1 || echo "=== $name exited $?" | tee -a "$log"
}
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv | tee -a "$log"
python -c "import jax, flax, mujoco; print('jax', jax.__version__, 'flax', flax.__version__, 'mujoco', mujoco.__version__, jax.devices())" 2>&1 | tail -1 | tee -a "$log"
case "${1:-1}" in
1)
  step train 330 python benchmarks/train_throughput.py --size full --minutes 3 \
    --run-dir /tmp/run_paper --out "$OUT/train_throughput.md" --plot "$OUT/training_curves.png"
  step deltanet 60 python benchmarks/bench_deltanet.py --size full --shapes "RL B/4,RL wide B/4" \
    --chunks 32 --out "$OUT/bench_deltanet_b4.md"
  step env 140 python benchmarks/bench_env.py --size full --batches 4096 --out "$OUT/bench_env.md"
  ;;
2)
  # Issue 17's runs (memory benchmark with seeds, pauses and recall; estimator cost over
  # horizons; notebooks 01 and 02) fill one call of their own: see benchmarks/memory_gpu.sh.
  bash benchmarks/memory_gpu.sh "$OUT" 2>&1 | tail -n 20 | tee -a "$log"
  ;;
3)
  step terrain 130 python benchmarks/bench_terrain.py --size full --physics --out "$OUT/bench_terrain.md"
  step deltanet 100 python benchmarks/bench_deltanet.py --size full --chunks 32 --compare-unroll \
    --shapes "RL B/4" --reps 5 --out "$OUT/bench_deltanet_b4.md"
  step tf32 60 python benchmarks/bench_deltanet.py --size full --precision default --chunks 32 \
    --shapes "RL B/4" --reps 5 --out "$OUT/bench_deltanet_b4_tf32.md"
  step fla 120 python benchmarks/bench_deltanet.py --size full --dtype bfloat16 --fla --chunks 32 \
    --shapes "RL B/4" --reps 5 --out "$OUT/bench_deltanet_b4_fla.md"
  step shapes 200 python benchmarks/bench_deltanet.py --size full --chunks 32 \
    --shapes "RL,RL wide B/4,long" --out "$OUT/bench_deltanet_shapes.md"
  ;;
esac
tail -n 60 "$log"
