#!/usr/bin/env bash
# One GPU device call of training (see docs/training.md, "Training across sessions").
# Runs from the repository root on the device, with the carried wheels in .whl (from
# ../shared/tools/gpu_wheels.sh), and leaves in $OUT what the next session needs: for each run a
# tarball (config, metrics and history.jsonl, the newest compact checkpoint, the log, the curve),
# split into 15 MiB parts because files come back at 16 MiB at most; a run that left no
# checkpoint leaves its log (NAME.log) instead, and the script exits non-zero.
#
#   bash benchmarks/gpu_train.sh compare MIN [ARGS]  runs side by side on one GPU, each arm
#                                                    ENVS:MINIBATCHES (ARMS="4096:64 1024:16") or
#                                                    NAME=--FLAG=VALUE[,--FLAG=VALUE] (no commas in
#                                                    values; a tuple field's values as their own
#                                                    items: --FLAG,V1,V2,V3), arms separated by
#                                                    spaces or newlines
#   bash benchmarks/gpu_train.sh start MIN [ARGS]    a fresh paper-preset run (runs/deltanet)
#   bash benchmarks/gpu_train.sh continue MIN [ARGS] resume runs/deltanet (this machine, if warm) or
#                                                    pretrained/deltanet (the committed compact one);
#                                                    the run's config.json gives the defaults;
#                                                    ARGS change fields that a resume may change;
#                                                    FROM=NAME first makes a compare arm of this
#                                                    warm machine runs/deltanet (bit-exact resume)
#   bash benchmarks/gpu_train.sh eval [ARGS]         evaluate runs/deltanet (ARGS go to evaluate)
#
#   e.g. ARMS="feet=--env.control.collision=feet shanks=--env.control.collision=feet_shanks"
#
# Locally: cat OUT/NAME.tgz.* | tar xz -C DIR   (then copy DIR into pretrained/deltanet).
# Every mode also leaves OUT/jax_cache.tgz.NN, the machine's compilation cache: carried back as
# .jax_cache.tgz it saves the next fresh machine most of its compile (benchmarks/jax_cache.sh).
set -euo pipefail
mode=${1:?mode: compare, start, continue or eval}
shift
# ensure_wheels: the carried wheels into /tmp/site, once per machine (called after argument checks,
# by ensure_machine below)
source "$(dirname "$0")/wheels.sh"
# restore_cache / save_cache: JAX's compilation cache carried between calls (.jax_cache.tgz)
source "$(dirname "$0")/jax_cache.sh"
ensure_run() {  # ensure_run: runs/deltanet, from pretrained/deltanet unless this machine has one
  if [ ! -d "$RUNS/deltanet/compact" ]; then
    rm -rf "$RUNS/deltanet" && cp -r pretrained/deltanet "$RUNS/deltanet"
  fi
}
export PYTHONPATH=/tmp/site:$PWD PYTHONUNBUFFERED=1
PRESET=${PRESET:-paper}  # PRESET=tiny checks this script on a CPU
export LF2WB_JAX_CACHE=${LF2WB_JAX_CACHE:-/tmp/jax_cache}
OUT=${OUT:-/tmp/out}
RUNS=${RUNS:-/tmp/runs}
mkdir -p "$OUT" "$RUNS"
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader 2>/dev/null | tee "$OUT/device.txt" || true
ensure_machine() {  # ensure_machine: the wheels, and the carried compilation cache, once
  ensure_wheels || return 1
  [ -n "${LF2WB_CACHE_READY:-}" ] && return 0
  restore_cache
  trap save_cache EXIT  # also after a failed run: what it compiled is still worth carrying
  export LF2WB_CACHE_READY=1  # the parallel arms' subshells neither restore nor save
}

pack() {  # pack NAME: the run's config, metrics (and earlier stages'), newest compact checkpoint,
  # log and curve; without a checkpoint, only the log (and return 1)
  local name=$1 dir=$RUNS/$1
  if [ ! -d "$dir/compact" ]; then
    echo "$name left no compact checkpoint; its log is $OUT/$name.log" >&2
    cp "$dir/train.log" "$OUT/$name.log" 2>/dev/null  # train() always moves its log there
    return 1
  fi
  python3 -m lf2wb_jax.curves "$dir" --out "$dir/curves.png" || true
  local step
  step=$(ls "$dir/compact" | grep -E '^[0-9]+$' | sort -n | tail -1)
  tar czf "$RUNS/$name.tgz" -C "$dir" config.json metrics.jsonl curves.png "compact/$step" \
    $(cd "$dir" && ls ./*.log ./history.jsonl 2>/dev/null || true)
  split -b 15m -d "$RUNS/$name.tgz" "$OUT/$name.tgz."
  ls -la "$OUT"
  summary "$name"
}

summary() {  # summary NAME: what the run trained in this call (iterations since train() began,
  # compile and median iteration time): the budget counts the compile, which took 262-264 s of
  # three side-by-side arms' 318 s on a fresh H100 in session 27 and left one update each
  python3 benchmarks/run_summary.py "$RUNS/$1" --since "$(cat "$RUNS/$1/.iteration_before" \
    2>/dev/null || echo 0)" || true
}

train() {  # train NAME MIN [ARGS]: a paper-preset run in $RUNS/NAME with a wall-clock budget
  local name=$1 minutes=$2 rc=0 before
  shift 2
  ensure_machine
  before=$(python3 benchmarks/run_summary.py "$RUNS/$name" --last 2>/dev/null || echo 0)
  before=${before:-0}
  python3 train.py --preset "$PRESET" --run-dir "$RUNS/$name" --time-budget-min "$minutes" \
    --run.no-progress --run.checkpoint-every 10 "$@" 2>&1 | tee "$RUNS/$name.log" || rc=$?
  mkdir -p "$RUNS/$name" && mv "$RUNS/$name.log" "$RUNS/$name/train.log"
  echo "$before" >"$RUNS/$name/.iteration_before"  # for summary, after the run's directory exists
  return $rc
}

case $mode in
  compare)
    minutes=${1:?minutes}
    shift
    # Arms as ENVS:MINIBATCHES (same minibatch size, 64 envs x 320 steps, and the same gradient
    # steps per M env steps; run name eENVSmMINIBATCHES) or NAME=FLAG,FLAG (any config fields,
    # e.g. the collision mode); ARGS go to every arm (e.g. --init-from pretrained/deltanet).
    # The processes time-share the GPU (no fairness guarantee; the arm that compiles first runs
    # alone meanwhile): each run's iteration times in its metrics are measured under contention.
    read -r -d '' -a arms <<<"${ARMS:-4096:64 1024:16}" || true  # spaces or newlines
    ((${#arms[@]} >= 1)) || { echo "ARMS is empty" >&2; exit 2; }
    names=() flags=()
    for arm in "${arms[@]}"; do
      if [[ $arm =~ ^([0-9]+):([0-9]+)$ ]]; then
        names+=("e${BASH_REMATCH[1]}m${BASH_REMATCH[2]}")
        flags+=("--ppo.num-envs=${BASH_REMATCH[1]},--ppo.num-minibatches=${BASH_REMATCH[2]}")
      elif [[ $arm =~ ^([A-Za-z0-9_]+)=(--[^,]+(,[^,]+)*)$ ]]; then
        if [ "${BASH_REMATCH[1]}" = deltanet ]; then  # start/continue's run, not to be replaced
          echo "ARMS: 'deltanet' is reserved for start/continue; name the arm otherwise" >&2
          exit 2
        fi
        names+=("${BASH_REMATCH[1]}")
        flags+=("${BASH_REMATCH[2]}")
      else
        echo "ARMS: '$arm' is neither ENVS:MINIBATCHES nor NAME=--FLAG[,--FLAG|,VALUE]" >&2
        exit 2
      fi
    done
    if [ "$(printf '%s\n' "${names[@]}" | sort | uniq -d)" ]; then
      echo "ARMS: two arms have the same name: ${names[*]}" >&2
      exit 2
    fi
    ensure_machine  # once, before the arms start in parallel
    fraction=$(python3 -c "print(round(0.9 / ${#arms[@]}, 2))")
    export XLA_PYTHON_CLIENT_MEM_FRACTION=$fraction
    pids=() status=0
    for i in "${!names[@]}"; do
      name=${names[$i]}
      IFS=, read -r -a arm_flags <<<"${flags[$i]}"
      rm -rf "${RUNS:?}/$name"  # a fresh arm on a warm machine too
      train "$name" "$minutes" "${arm_flags[@]}" "$@" >/dev/null &
      pids+=($!)
    done
    for pid in "${pids[@]}"; do wait "$pid" || status=1; done
    for name in "${names[@]}"; do pack "$name" || status=1; done
    exit $status
    ;;
  start | continue)
    minutes=${1:?minutes}
    shift
    if [ -n "${FROM:-}" ]; then  # continue a compare arm: it becomes the run start/continue use
      if [ "$mode" != continue ] || [[ ! $FROM =~ ^[A-Za-z0-9_]+$ ]] || [ "$FROM" = deltanet ] \
        || ! ls "$RUNS/$FROM/checkpoints" 2>/dev/null | grep -qE '^[0-9]+$'; then
        echo "FROM=$FROM: only 'continue' takes it, naming a compare arm of this machine (not" \
          "'deltanet') with a saved step in $RUNS/$FROM/checkpoints/" >&2
        exit 2
      fi
      rm -rf "${RUNS:?}/deltanet" && cp -r "$RUNS/$FROM" "$RUNS/deltanet"
    fi
    resume=()
    [ "$mode" = continue ] && ensure_run && resume=(--resume)
    # A failed run still packs what it saved (its last checkpoint, or at least its log).
    status=0
    train deltanet "$minutes" "${resume[@]}" "$@" || status=$?
    pack deltanet || status=1
    exit $status
    ;;
  eval)
    ensure_machine
    ensure_run  # a fresh machine evaluates the committed checkpoint
    python3 -m lf2wb_jax.evaluate "$RUNS/deltanet" "$@" 2>&1 | tee "$OUT/eval.log"
    tar czf "$OUT/eval.tgz" -C "$RUNS/deltanet" eval
    ;;
  *)
    echo "unknown mode $mode" >&2
    exit 2
    ;;
esac
