#!/usr/bin/env bash
# Issue 17 at full size on the GPU (estimated at 5.5 minutes of one H100, docs/memory.md; session
# 25 measured that notebook 01 alone takes more than 10): the terrain-memory benchmark with 3
# seeds per backbone, the pauses and the recall curve (notebook 01 runs it), the estimator's
# training-side cost over horizons 80-640 (bench_estimator --part train) and notebook 02 (which
# reuses notebook 01's estimators). docs/memory.md explains every output.
#
#   bash benchmarks/memory_gpu.sh OUT_DIR        # on the GPU machine, from the repository root
#
# Into OUT_DIR (3 files, 4 with the probe): memory_gpu.tgz (extract at the repository root:
# docs/img/nb0*_*.png, docs/tables/nb0*_*.md|csv, docs/tables/bench_estimator_train_gpu.md, and
# the raw outputs under runs/memory_gpu/), memory_gpu_log.txt (everything printed, with
# timings) and memory_gpu_summary.md (the tables, for a first look). Each part runs under a time limit cut to
# what is left of MEMORY_GPU_BUDGET_S (default 530 s after the install), so a part that runs
# long costs the parts after it, never the bundle. MEMORY_GPU_SIZE=tiny runs the same steps at
# the CPU sizes (a smoke test of this script; nothing is written to docs/ then).
# MEMORY_GPU_PARTS names the parts to run (default "notebook01 notebook02 estimator"; "probe",
# only when named, times the benchmark's training step into OUT_DIR/bench_memory_train.md, and
# MEMORY_GPU_SEED_BATCHING=vmap vmaps the notebooks' seeds, 13x slower there); a call
# without notebook01 keeps its raw outputs, which notebook 02 reuses (benchmarks/gpu_combo.sh runs
# the notebooks beside training and the timing part alone afterwards). MEMORY_GPU_NB01_S raises
# notebook 01's own limit (360 s) where it shares the GPU.
set -u
OUT=${1:?usage: bash benchmarks/memory_gpu.sh OUT_DIR}
BUDGET_S=${MEMORY_GPU_BUDGET_S:-530}
SIZE=${MEMORY_GPU_SIZE:-full}
PARTS=" ${MEMORY_GPU_PARTS:-notebook01 notebook02 estimator} "
RESERVE_S=15 # kept for bundling
for part in $PARTS; do
  case $part in probe | notebook01 | estimator | notebook02) ;; *)
    echo "MEMORY_GPU_PARTS: unknown part '$part' (probe, notebook01, estimator, notebook02)" >&2
    exit 2
    ;;
  esac
done
SEED_BATCHING=${MEMORY_GPU_SEED_BATCHING:-${LF2WB_SEED_BATCHING:-map}}
case $SEED_BATCHING in vmap | map) ;; *)
  echo "MEMORY_GPU_SEED_BATCHING: unknown layout '$SEED_BATCHING' (vmap, map)" >&2
  exit 2
  ;;
esac
# The carried wheels (MuJoCo, MJX, brax) into /tmp/site, as gpu_train.sh installs them: the probe
# and the notebooks render with the env's sensor code, and session 29's probe, run on a machine
# whose /tmp/site had not been put on the path, failed at `import mujoco`. A no-op where they
# import already (a CPU checkout with the project installed).
# A failed install is also written to the log in OUT_DIR, the file a device call brings back.
source "$(dirname "$0")/wheels.sh"
mkdir -p "$OUT"
if ! ensure_wheels 2>"$OUT/memory_gpu_log.txt"; then
  cat "$OUT/memory_gpu_log.txt" >&2
  exit 1
fi
export PYTHONPATH=/tmp/site:$PWD${PYTHONPATH:+:$PYTHONPATH}
OUT=$(cd "$OUT" && pwd)
RAW=runs/memory_gpu # raw outputs, inside the repository so the tar carries repo-relative paths
[[ $PARTS == *" notebook01 "* ]] && rm -rf "$RAW" # a fresh benchmark: no stale estimators
mkdir -p "$RAW" docs/img docs/tables
export PYTHONUNBUFFERED=1 XLA_PYTHON_CLIENT_PREALLOCATE=false
export LF2WB_NOTEBOOK_SIZE=$SIZE LF2WB_NOTEBOOK_OUT=$PWD/$RAW LF2WB_JAX_CACHE=/tmp/memory_gpu_jax
export LF2WB_SEED_BATCHING=$SEED_BATCHING # the notebooks' seed layout (notebooks/_common.py)
EST_TABLE=docs/tables/bench_estimator_train_gpu.md
[ "$SIZE" = full ] || EST_TABLE=$RAW/bench_estimator_train_$SIZE.md
log=$OUT/memory_gpu_log.txt
: >"$log"
t_start=$(date +%s)

step() { # step NAME LIMIT_S CMD...: run with min(LIMIT_S, what is left) seconds; keep going on failure
  local name=$1 limit=$2 left
  shift 2
  [[ $PARTS == *" $name "* ]] || return 0
  left=$((BUDGET_S - RESERVE_S - ($(date +%s) - t_start)))
  ((left < limit)) && limit=$left
  if ((limit < 20)); then
    echo "=== $name skipped: ${left}s left of the budget" | tee -a "$log"
    return
  fi
  echo "=== $name ($(date +%T), limit ${limit}s, $(($(date +%s) - t_start))s into the run)" | tee -a "$log"
  local t0
  t0=$(date +%s)
  timeout "$limit" "$@" >>"$log" 2>&1
  local rc=$?
  echo "=== $name exited $rc after $(($(date +%s) - t0))s" | tee -a "$log"
}

{
  nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv
  python -c "import jax, flax; print('jax', jax.__version__, 'flax', flax.__version__, jax.devices())" 2>&1 | tail -1
  git log -1 --format='commit %H %s' 2>/dev/null
  git status --short 2>/dev/null | head -40
} | tee -a "$log"

# 0. (named only) DeltaNet's training step per window, seeds vmapped / mapped, at the notebooks'
#    true fp32 and at TF32: which of the two makes notebook 01 slow, and how long it then takes.
step probe 240 python benchmarks/bench_memory_train.py --size "$SIZE" --windows 5 \
  --backbones deltanet --precision highest,default --out "$OUT/bench_memory_train.md"
# 1. The memory benchmark (seeds, pauses, recall) through notebook 01. It did not finish DeltaNet's
#    training (the first of five backbones) in 360 s on session 25's H100 with vmapped seeds;
#    mapped (the default since session 29's probe) that training takes about 30 s after the
#    compile.
step notebook01 "${MEMORY_GPU_NB01_S:-360}" python notebooks/01_backbones_terrain_memory.py
# 2. Forgetting and overload (10-60 s forward), reusing notebook 01's estimators: ~0.5 min (0.6).
#    Before the cost table, whose limit would otherwise take what notebook 02 needs.
step notebook02 120 python notebooks/02_forgetting_and_overload.py
# 3. fwd+bwd time and memory per backbone, Transformer-XL over horizons 80-640: 120 s reached the
#    second horizon row on session 29's H200 (five rows, then W = 80 and 160), so 240.
step estimator 240 python benchmarks/bench_estimator.py --size "$SIZE" --part train --out "$EST_TABLE"

# Bundle: docs-ready files at their repository paths, raw outputs without the estimators.
{
  for f in "$RAW"/01_backbones_terrain_memory/memory_bench.md "$EST_TABLE" \
    "$RAW"/02_forgetting_and_overload/summary.md "$RAW"/*/discussion.md; do
    [ -f "$f" ] && printf '\n<!-- %s -->\n' "$f" && cat "$f"
  done
} >"$OUT/memory_gpu_summary.md" 2>/dev/null
tar -czf "$OUT/memory_gpu.tgz" --exclude='*.msgpack' --exclude='*.ipynb' \
  $([ "$SIZE" = full ] && ls docs/img/nb0[12]_*.png docs/tables/nb0[12]_* "$EST_TABLE" 2>/dev/null) \
  "$RAW" 2>>"$log"
echo "=== total $(($(date +%s) - t_start))s; $(ls -l "$OUT" | tail -n +2 | wc -l) files in $OUT" | tee -a "$log"
ls -l "$OUT" | tee -a "$log"
