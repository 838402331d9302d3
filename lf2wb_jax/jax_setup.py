"""Process-wide JAX settings shared by train.py, the benchmarks and the tests."""

from __future__ import annotations

import os
from pathlib import Path

import jax

DEFAULT_CACHE_DIR = Path(
    os.environ.get("LF2WB_JAX_CACHE", Path.home() / ".cache" / "lf2wb_jax" / "jax")
)


def enable_compilation_cache(cache_dir: str | os.PathLike | None = None) -> Path:
    """Turn on JAX's persistent compilation cache in `cache_dir` (default ~/.cache/lf2wb_jax/jax)."""
    path = Path(cache_dir) if cache_dir is not None else DEFAULT_CACHE_DIR
    path.mkdir(parents=True, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", str(path))
    # MJX and scan-heavy programs take seconds to compile on CPU: cache anything above 0.5 s.
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", -1)
    return path


def device_description() -> str:
    """The local devices in one line, e.g. "1 x NVIDIA H200 (gpu)" (logs name what ran)."""
    devices = jax.local_devices()
    return f"{len(devices)} x {devices[0].device_kind} ({jax.default_backend()})"


def set_matmul_precision(precision: str = "highest") -> None:
    """Set float32 matmul precision ("highest" keeps GPU TF32 off, so CPU and GPU results compare)."""
    jax.config.update("jax_default_matmul_precision", precision)
