"""The memory benchmark's training step (`memory_bench.make_train_step`), timed per window, for
each backbone x matmul precision x seed layout (`seed_batching`: vmapped or one after another).

    python benchmarks/bench_memory_train.py --size tiny                      # CPU check, < 1 min
    python benchmarks/bench_memory_train.py --size full --backbones deltanet \\
        --precision highest,default --out train_step.md                      # on the GPU, ~2 min

Why: on one H100 (session 25) notebook 01 did not finish DeltaNet's 600 full-size windows of 3
vmapped seeds in 360 s, which `memory_gpu_estimate.py` put at 21-55 ms a window. Two suspects:
the vmapped seeds (each weight gets a seed axis, so the CNN's convolutions become grouped ones)
and the notebooks' true-fp32 matmuls and convolutions ("highest"; the trainer runs at JAX's
default, TF32 on an H100). The table says which matters and how long a run's training takes:
seconds per window after the compile, times the windows of a run (600 per backbone at full
size). It is rewritten after each row, so a run cut off by a time limit keeps the rows it
finished. Training data: `--train-lanes` walks (default 64 at full size; the step's cost depends
on the streams and the window, not on how many walks the streams draw from).
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path

import jax
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks._report import emit, write_report  # noqa: E402
from lf2wb_jax import memory_bench as mb  # noqa: E402
from lf2wb_jax import scripted  # noqa: E402
from lf2wb_jax.jax_setup import (  # noqa: E402
    device_description,
    enable_compilation_cache,
    set_matmul_precision,
)
from networks import backbones as bb  # noqa: E402
from networks import estimator as est_lib  # noqa: E402

PRECISIONS = ("highest", "default")


def _positive(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {value}")
    return value


def _parse(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--size", choices=("tiny", "full"), default="tiny")
    p.add_argument("--backbones", default=",".join(bb.BACKBONES), help="comma list")
    p.add_argument("--batching", default="vmap,map", help="comma list of seed_batching modes")
    p.add_argument(
        "--precision",
        default="highest",
        help="comma list of matmul precisions: highest (true fp32, as the notebooks) or default "
        "(TF32 on an H100, as the trainer)",
    )
    p.add_argument("--windows", type=_positive, default=None, help="timed windows (tiny 3, full 5)")
    p.add_argument("--train-lanes", type=_positive, default=None, help="walks (full: 64)")
    p.add_argument("--out", type=Path, default=None, help="also write the table here")
    args = p.parse_args(argv)
    for name, known in (("backbones", bb.BACKBONES), ("batching", mb.SEED_BATCHING),
                        ("precision", PRECISIONS)):  # fmt: skip
        values = [v.strip() for v in getattr(args, name).split(",") if v.strip()]
        bad = [v for v in values if v not in known]
        if bad or not values:
            p.error(f"--{name}: unknown or empty {bad or values}; known {', '.join(known)}")
        setattr(args, name, values)
    return args


def time_step(
    kind: str, cfg: mb.BenchConfig, data: scripted.Episode, windows: int
) -> tuple[float, float, float]:
    """(compile + first window s, median s per later window, map RMSE m after the last) of the
    training step of backbone `kind` under `cfg`, on the rendered walks `data`."""
    est = est_lib.Estimator(mb.estimator_config(cfg.estimator, kind))
    norm = mb.proprio_normaliser(data)
    params, opt_state, state, ids, offsets = mb.init_training(est, cfg, data, norm)
    update = mb.make_train_step(est, cfg, data.proprio.shape[1])
    times, mse = [], None
    for u in range(windows + 1):
        t0 = time.perf_counter()
        params, opt_state, state, mse = update(
            params, opt_state, state, ids, offsets, data, norm, jax.numpy.int32(u)
        )
        jax.block_until_ready(mse)
        times.append(time.perf_counter() - t0)
    return times[0], float(np.median(times[1:])), float(np.sqrt(np.mean(np.asarray(mse))))


def main(argv: list[str] | None = None) -> None:
    """Print (and with --out write, after every row) the per-window table, naming the device."""
    args = _parse(argv)
    enable_compilation_cache()
    windows = args.windows or (5 if args.size == "full" else 3)
    cfg = mb.full_config() if args.size == "full" else mb.tiny_config()
    lanes = args.train_lanes or (64 if args.size == "full" else None)
    if lanes is not None:
        cfg = dataclasses.replace(cfg, train_lanes=lanes)
    t0 = time.perf_counter()
    data = mb.render_training_data(cfg)
    jax.block_until_ready(data)
    print(f"rendered {cfg.train_lanes} walks in {time.perf_counter() - t0:.1f} s", flush=True)
    rows = [
        f"### Memory-benchmark training step ({args.size}: {cfg.seeds} seeds x {cfg.rows} streams"
        f" x K = {cfg.window}; {device_description()})",
        "",
        "| backbone | matmul precision | seed batching | compile + first window s | s / window "
        f"| {cfg.updates} windows, min | map RMSE after {windows + 1} windows (m) |",
        "|---|---|---|---:|---:|---:|---:|",
    ]
    done = 0
    for kind in args.backbones:
        for precision in args.precision:
            set_matmul_precision(precision)  # read when a step is traced: one per row
            for mode in args.batching:
                run = dataclasses.replace(cfg, seed_batching=mode)
                try:
                    first, per, rmse = time_step(kind, run, data, windows)
                    cells = f"{first:.1f} | {per:.3f} | {per * cfg.updates / 60:.1f} | {rmse:.4f}"
                    done += 1
                except Exception as err:  # an OOM row says so; the other rows still run
                    text = (str(err).splitlines() or [""])[0][:80].replace("|", "/")
                    cells = f"{type(err).__name__}: {text} | | |"
                rows.append(f"| {kind} | {precision} | {mode} | {cells} |")
                print(rows[-1], flush=True)
                if args.out is not None:
                    write_report("\n".join(rows), args.out)
    emit("\n".join(rows), None)
    if done == 0:
        sys.exit("bench_memory_train: no row ran (see the errors above)")


if __name__ == "__main__":
    main()
