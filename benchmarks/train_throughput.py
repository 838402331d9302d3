"""Training throughput and learning curves of the windowed-PPO trainer.

    python benchmarks/train_throughput.py --size tiny --out /tmp/train_tiny.md          # CPU check
    python benchmarks/train_throughput.py --size full --minutes 6 \\
        --out docs/train_throughput.md --plot docs/training_curves.png                 # one GPU

`full` is the paper preset (1024 envs, K = 320, DeltaNet; `--num-envs` for others). Reported: compile time, median time
per iteration (rollout window + optimisation), env steps per second including learning, peak
device memory, and the curves of reward, episode length, estimator loss and terrain level.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout, uninstalled

import jax  # noqa: E402

from benchmarks._report import emit  # noqa: E402
from lf2wb_jax.config import make_config  # noqa: E402
from lf2wb_jax.jax_setup import enable_compilation_cache  # noqa: E402
from lf2wb_jax.train import build_trainer, read_metrics, train  # noqa: E402

CURVES = (
    ("rollout/reward_per_step", "reward per step"),
    ("episode/length", "episode length (steps, finished episodes)"),
    ("loss/estimator", "estimator loss (map + velocity MSE)"),
    ("curriculum/level_mean", "mean terrain level"),
)


def _peak_memory_gib() -> str:
    stats = jax.devices()[0].memory_stats() or {}
    peak = stats.get("peak_bytes_in_use")
    return f"{peak / 2**30:.1f}" if peak else "n/a"


def _plot(rows: list[dict], path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(CURVES), figsize=(4 * len(CURVES), 3.2))
    steps = [r["env_steps"] / 1e6 for r in rows]
    for ax, (key, label) in zip(axes, CURVES, strict=True):
        pts = [
            (s, r[key])
            for s, r in zip(steps, rows, strict=True)
            if key in r and (key != "episode/length" or r.get("episode/count", 0) > 0)
        ]
        if pts:
            ax.plot(*zip(*pts, strict=True), lw=1.5)
        ax.set_title(label, fontsize=9)
        ax.set_xlabel("env steps (M)")
        ax.grid(alpha=0.3)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--size", choices=("tiny", "full"), default="tiny")
    parser.add_argument("--backbone", default="deltanet")
    parser.add_argument(
        "--minutes", type=float, default=None, help="training time (compile excluded)"
    )
    parser.add_argument("--num-envs", type=int, default=None)
    parser.add_argument(
        "--num-devices", type=int, default=None, help="local GPUs to use (default: all)"
    )
    parser.add_argument("--out", type=Path, default=None, help="write the Markdown table here")
    parser.add_argument("--plot", type=Path, default=None, help="write the curves PNG here")
    parser.add_argument("--run-dir", type=Path, default=None)
    args = parser.parse_args()

    enable_compilation_cache()
    preset = "tiny" if args.size == "tiny" else "paper"
    minutes = args.minutes if args.minutes is not None else (0.3 if args.size == "tiny" else 6.0)
    run_dir = args.run_dir or Path(tempfile.mkdtemp(prefix=f"lf2wb-bench-{args.size}-"))
    overrides = {"run.iterations": 100_000, "run.checkpoint_every": 100_000, "run.progress": True}
    if args.num_envs is not None:
        overrides["ppo.num_envs"] = args.num_envs
    if args.num_devices is not None:
        overrides["run.num_devices"] = args.num_devices
    cfg = make_config(preset, backbone=args.backbone, run_dir=str(run_dir), overrides=overrides)

    t0 = time.perf_counter()
    trainer = build_trainer(cfg)
    train(cfg, trainer=trainer, preset=preset, time_budget_s=60.0 * minutes)
    total_s = time.perf_counter() - t0
    rows = read_metrics(run_dir)
    timed = rows[1:] if len(rows) > 1 else rows  # the first call also pays for allocation
    it_s = statistics.median(r["time/iteration_s"] for r in timed)
    finished = [r for r in rows if r.get("episode/count", 0) > 0]
    device = jax.devices()[0]
    table = [
        f"Training throughput ({args.size}: preset {preset}, {cfg.backbone}), "
        f"device: {device.device_kind} x {trainer.mesh.size} of {len(jax.devices())} ({jax.default_backend()})",
        "",
        "| quantity | value |",
        "|---|---:|",
        f"| num_envs x K | {cfg.ppo.num_envs} x {cfg.ppo.window_length} |",
        f"| iterations | {len(rows)} |",
        f"| compile (s) | {rows[0]['time/compile_s']:.1f} |",
        f"| time per iteration, median (s) | {it_s:.3f} |",
        f"| env steps / s incl. learning, median | {cfg.env_steps_per_iteration / it_s:,.0f} |",
        f"| env steps / s incl. learning, whole run | {rows[-1]['env_steps'] / rows[-1]['time/wall_s']:,.0f} |",
        f"| peak device memory (GiB) | {_peak_memory_gib()} |",
        f"| reward per step, first -> last | {rows[0]['rollout/reward_per_step']:.4f} -> {rows[-1]['rollout/reward_per_step']:.4f} |",
        f"| episode length, first -> last finished | "
        f"{finished[0]['episode/length']:.0f} -> {finished[-1]['episode/length']:.0f} |"
        if finished
        else "| episode length | no episode finished |",
        f"| estimator loss, first -> last | {rows[0]['loss/estimator']:.4f} -> {rows[-1]['loss/estimator']:.4f} |",
        f"| terrain level, first -> last | {rows[0].get('curriculum/level_mean', float('nan')):.2f} -> "
        f"{rows[-1].get('curriculum/level_mean', float('nan')):.2f} |",
        f"| wall time incl. build + compile (s) | {total_s:.0f} |",
        f"| run directory | `{run_dir}` |",
    ]
    text = "\n".join(table) + "\n"
    emit(text, args.out)
    if args.plot is not None:
        _plot(rows, args.plot, f"{preset} preset, {cfg.backbone}, {device.device_kind}")


if __name__ == "__main__":
    main()
