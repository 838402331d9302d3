# Sourced by gpu_train.sh: JAX's persistent compilation cache across device calls. A fresh GPU
# machine spends 146 s compiling the paper preset's update (session 24), a warm one 17-29 s from
# its cache; the cache dies with the machine. save_cache packs it into $OUT (15 MiB parts, as files
# come back at 16 MiB at most), restore_cache unpacks a carried archive before anything compiles:
#   cat OUT/jax_cache.tgz.* > .jax_cache.tgz      # here, after the call
#   run(..., carry=[".whl", ".jax_cache.tgz"])    # the next call (64 MiB in all with .whl)
# Entries are keyed by the program and the device, so a changed trainer or another GPU misses the
# cache and compiles as before.
JAX_CACHE_ARCHIVE=${JAX_CACHE_ARCHIVE:-.jax_cache.tgz}
# An archive larger than this is not saved: it cannot travel beside the wheels and the working tree
# (64 MiB a call; 58 MiB without it since session 27), and its parts would take two of the 8 files
# a call brings back (session 27's three arms lost a checkpoint part to that count). Sessions 26-27
# wrote 14-33 MiB archives.
JAX_CACHE_MAX_MIB=${JAX_CACHE_MAX_MIB:-15}

restore_cache() {  # restore_cache: the carried archive into $LF2WB_JAX_CACHE, if it is empty
  [ -f "$JAX_CACHE_ARCHIVE" ] || return 0
  if [ -n "$(ls -A "$LF2WB_JAX_CACHE" 2>/dev/null)" ]; then
    return 0  # a warm machine's own cache is at least as new
  fi
  mkdir -p "$LF2WB_JAX_CACHE"
  tar xzf "$JAX_CACHE_ARCHIVE" -C "$LF2WB_JAX_CACHE" &&
    echo "restored the JAX compilation cache from $JAX_CACHE_ARCHIVE" \
      "($(du -sh "$LF2WB_JAX_CACHE" | cut -f1))"
}

save_cache() {  # save_cache: $LF2WB_JAX_CACHE into $OUT/jax_cache.tgz.NN, if it holds anything
  [ -n "$(ls -A "$LF2WB_JAX_CACHE" 2>/dev/null)" ] || return 0
  local archive=${TMPDIR:-/tmp}/jax_cache.tgz
  tar czf "$archive" -C "$LF2WB_JAX_CACHE" . || return 0
  local mib=$(($(stat -c %s "$archive") / 1048576))
  rm -f "$OUT"/jax_cache.tgz.*  # an earlier call's parts, saved or not now
  if ((mib > JAX_CACHE_MAX_MIB)); then
    echo "the JAX compilation cache is ${mib} MiB, over JAX_CACHE_MAX_MIB=$JAX_CACHE_MAX_MIB:" \
      "not saved to $OUT (it would not fit a carry beside the wheels)"
    rm -f "$archive"
    return 0
  fi
  split -b 15m -d "$archive" "$OUT/jax_cache.tgz."
  echo "saved the JAX compilation cache: $(du -h "$archive" | cut -f1) in $OUT/jax_cache.tgz.*" \
    "(carry it next time as .jax_cache.tgz, with .whl under 64 MiB in all)"
  rm -f "$archive"
}
