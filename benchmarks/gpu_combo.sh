#!/usr/bin/env bash
# Two results from one GPU device call, for sessions that get a machine once: training continues
# (benchmarks/gpu_train.sh continue) while notebooks 01 and 02 run the memory benchmark
# (benchmarks/memory_gpu.sh) beside it on the same GPU, then the estimator's cost table runs alone
# (it times kernels, which a second process on the GPU would distort).
#
#   bash benchmarks/gpu_combo.sh OUT_DIR TRAIN_MIN [TRAIN_ARGS]   # on the device, repository root
#
# OUT_DIR/train: gpu_train.sh's files (the run's tarball parts, device.txt);
# OUT_DIR/memory: memory_gpu.sh's three files for the notebooks; OUT_DIR/estimator: the same for
# the cost table (its tarball holds docs/tables/bench_estimator_train_gpu.md). Budgets:
# COMBO_BUDGET_S (default 540) is the whole call, the install included; the notebooks get what is
# left of it less COMBO_ESTIMATOR_S (default 240; session 29's H200 reached only the second
# horizon row in 120 s) for the cost table. The two processes time-share
# the GPU, so the training run's iteration times and the notebooks' stage seconds are measured
# under contention (not figures to quote); the memory benchmark's RMSEs do not depend on it.
# PRESET=tiny MEMORY_GPU_SIZE=tiny checks this script on a CPU.
set -u
OUT=${1:?usage: bash benchmarks/gpu_combo.sh OUT_DIR TRAIN_MIN [TRAIN_ARGS]}
TRAIN_MIN=${2:?usage: bash benchmarks/gpu_combo.sh OUT_DIR TRAIN_MIN [TRAIN_ARGS]}
shift 2
[[ $TRAIN_MIN =~ ^[0-9]+(\.[0-9]+)?$ ]] || { echo "TRAIN_MIN: '$TRAIN_MIN' is not minutes" >&2; exit 2; }
BUDGET_S=${COMBO_BUDGET_S:-540}
ESTIMATOR_S=${COMBO_ESTIMATOR_S:-240}
t_start=$(date +%s)
mkdir -p "$OUT/train" "$OUT/memory" "$OUT/estimator"
OUT=$(cd "$OUT" && pwd)
source "$(dirname "$0")/wheels.sh"
ensure_wheels || exit 1  # once: both halves below see LF2WB_WHEELS_READY and skip the check
export PYTHONPATH=/tmp/site:$PWD
# Each process may take under half of the GPU's memory (JAX's default is 75% for the first).
XLA_PYTHON_CLIENT_MEM_FRACTION=0.45 OUT=$OUT/train bash benchmarks/gpu_train.sh continue \
  "$TRAIN_MIN" "$@" >"$OUT/train/combo_train.log" 2>&1 &
train_pid=$!
mem_s=$((BUDGET_S - ESTIMATOR_S - ($(date +%s) - t_start)))
# Notebook 01 may take all of its share: sharing the GPU may stretch its 284 s estimate (with
# margins, docs/memory.md) past its usual 360 s limit; notebook 02 needs about 25 s after it.
XLA_PYTHON_CLIENT_MEM_FRACTION=0.45 MEMORY_GPU_PARTS="notebook01 notebook02" \
  MEMORY_GPU_NB01_S=$((mem_s - 50)) MEMORY_GPU_BUDGET_S=$mem_s bash benchmarks/memory_gpu.sh "$OUT/memory"
wait "$train_pid"
train_rc=$?
echo "=== training exited $train_rc after $(($(date +%s) - t_start))s into the call"
left=$((BUDGET_S - ($(date +%s) - t_start)))
if ((left >= 60)); then
  MEMORY_GPU_PARTS=estimator MEMORY_GPU_BUDGET_S=$left bash benchmarks/memory_gpu.sh "$OUT/estimator"
else
  echo "=== the cost table skipped: ${left}s left of ${BUDGET_S}s" | tee "$OUT/estimator/skipped.txt"
fi
echo "=== combo total $(($(date +%s) - t_start))s"
exit "$train_rc"
