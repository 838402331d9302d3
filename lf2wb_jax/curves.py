"""Learning curves of a run: `python -m lf2wb_jax.curves RUN_DIR [--out PNG]`.

Reads RUN_DIR/metrics.jsonl (one row per iteration, resumed segments included) and plots reward
per step, finished-episode length, mean terrain level, the estimator's map error and the backward
progress against env steps, plus the reward against training minutes (the sum of iteration times: compiles and
machine starts excluded).
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path

import numpy as np

PANELS: tuple[tuple[str, str], ...] = (
    ("rollout/reward_per_step", "reward per step"),
    ("episode/length", "finished-episode length (steps)"),
    ("curriculum/level_mean", "mean terrain level"),
    ("loss/map_mse", "estimator map MSE (m^2 per cell)"),
    ("env/backward_progress", "backward progress (m, mean over envs and steps)"),
)


def training_minutes(rows: Sequence[dict]) -> np.ndarray:
    """Cumulative training minutes after each row [R] (sum of `time/iteration_s`)."""
    return np.cumsum([r.get("time/iteration_s", 0.0) for r in rows]) / 60.0


def plot_curves(rows: Sequence[dict], out: str | Path, title: str = "") -> Path:
    """Write the learning-curve PNG of metrics `rows` to `out`; returns the path."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if not rows:
        raise ValueError("no metrics rows to plot (is metrics.jsonl empty?)")
    steps = np.array([r["env_steps"] for r in rows], float) / 1e6
    fig, axes = plt.subplots(2, 3, figsize=(13, 6.5), constrained_layout=True)
    for ax, (key, label) in zip(axes.flat, PANELS, strict=False):
        values = np.array([r.get(key, np.nan) for r in rows], float)
        if key == "episode/length":  # rows of windows where no episode ended carry no length
            keep = np.array([r.get("episode/count", 0.0) > 0 for r in rows])
            values = np.where(keep, values, np.nan)
        ax.plot(steps, values, lw=1.2)
        ax.set_title(label, fontsize=10)
        ax.set_xlabel("env steps (millions)")
        ax.grid(alpha=0.3)
    ax = axes.flat[-1]
    ax.plot(training_minutes(rows), [r.get("rollout/reward_per_step", np.nan) for r in rows])
    ax.set_title("reward per step", fontsize=10)
    ax.set_xlabel("training minutes (iterations only)")
    ax.grid(alpha=0.3)
    if title:
        fig.suptitle(title, fontsize=11)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


def plot_reward_terms(rows: Sequence[dict], out: str | Path, title: str = "") -> Path:
    """Write a PNG of every scaled reward term (per second of episode) against env steps."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if not rows:
        raise ValueError("no metrics rows to plot (is metrics.jsonl empty?)")
    steps = np.array([r["env_steps"] for r in rows], float) / 1e6
    dt = 0.02  # s per control step: the env's metrics are per-step contributions
    terms = sorted(k for k in rows[0] if k.startswith("env/reward/"))
    fig, ax = plt.subplots(figsize=(9, 5), constrained_layout=True)
    for key in terms:
        values = np.array([r.get(key, np.nan) for r in rows], float) / dt
        ax.plot(steps, values, lw=1.2, label=key.removeprefix("env/reward/"))
    ax.axhline(0.0, color="k", lw=0.6)
    ax.set_xlabel("env steps (millions)")
    ax.set_ylabel("scaled term per second (mean over envs and steps)")
    ax.legend(fontsize=8, ncol=2)
    ax.grid(alpha=0.3)
    ax.set_title(title or "reward terms (before the clip at 0)", fontsize=10)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


def main(argv: Sequence[str] | None = None) -> None:
    """Command line: plot RUN_DIR's metrics to --out (default RUN_DIR/curves.png)."""
    from lf2wb_jax.train import read_metrics

    parser = argparse.ArgumentParser(prog="python -m lf2wb_jax.curves", description=__doc__)
    parser.add_argument("run_dir", type=Path)
    parser.add_argument("--out", type=Path, default=None, help="PNG path (RUN_DIR/curves.png)")
    parser.add_argument("--title", default=None)
    parser.add_argument("--terms", type=Path, default=None, help="also plot the reward terms here")
    args = parser.parse_args(argv)
    if not (args.run_dir / "metrics.jsonl").is_file():
        print(f"curves: error: no metrics.jsonl in {args.run_dir}", file=sys.stderr)
        raise SystemExit(2)
    rows = read_metrics(args.run_dir)
    out = plot_curves(
        rows, args.out or args.run_dir / "curves.png", args.title or str(args.run_dir)
    )
    print(f"wrote {out}")
    if args.terms is not None:
        print(f"wrote {plot_reward_terms(rows, args.terms)}")


if __name__ == "__main__":
    main()
