"""Learning curves of runs: `python -m lf2wb_jax.curves RUN_DIR [RUN_DIR ...] [--out PNG]`.

Reads RUN_DIR/metrics.jsonl (one row per iteration, resumed segments included) and, for a run
warm-started with `--init-from`, the stages before it (RUN_DIR/history.jsonl, written by the
trainer), and plots reward per step, finished-episode length, the terrain level (the mean and,
for one run, each terrain type's where the rows have it), the estimator's map error and the
backward progress against env steps, plus the reward against training minutes (the sum of
iteration times: compiles and machine starts excluded), all summed over the stages. Several run
directories are overlaid (a schedule comparison).
`--learner PNG` adds the learner's health (learning rate, the KLs that drive it, the estimator's
drift between rollouts, saturated actor means); `--no-history` plots each run's own rows only.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

PANELS: tuple[tuple[str, str], ...] = (
    ("rollout/reward_per_step", "reward per step"),
    ("episode/length", "finished-episode length (steps)"),
    ("curriculum/level_mean", "mean terrain level"),
    ("loss/map_mse", "estimator map MSE (m^2 per cell)"),
    ("env/backward_progress", "backward progress (m, mean over envs and steps)"),
)
# The learner's health, per update: (metric, title, log scale). Rows from before a metric existed
# plot as gaps.
LEARNER_PANELS: tuple[tuple[str, str, bool], ...] = (
    ("ppo/learning_rate", "learning rate (adaptive)", True),
    ("ppo/kl_actor", "actor KL per update", True),
    ("ppo/kl_bounded", "actor KL, means clipped to the bound", True),
    ("ppo/kl_replay_bounded", "estimator drift between rollouts (bounded KL)", True),
    ("ppo/action_mean_absmax", "largest |actor mean| (action units)", True),
    ("ppo/mean_beyond_bound", "share of samples with a mean past the bound", False),
)
LEVEL_BY_TYPE = "curriculum/level/"  # + a terrain type: that type's mean level (session 25)
STAGE_KEY = "history/stage"  # index of the run (0 = the first warm-start source) a row is from


def training_minutes(rows: Sequence[dict]) -> np.ndarray:
    """Cumulative training minutes after each row [R] (sum of `time/iteration_s`)."""
    return np.cumsum([r.get("time/iteration_s", 0.0) for r in rows]) / 60.0


def cumulative_env_steps(rows: Sequence[dict]) -> np.ndarray:
    """Env steps after each row [R], summed over stages: each stage's count restarts at 0, so a
    stage's rows are offset by the previous stage's last count."""
    out, offset, last, stage = [], 0.0, 0.0, None
    for r in rows:
        if r.get(STAGE_KEY) != stage:
            offset, stage = offset + last, r.get(STAGE_KEY)
        last = float(r["env_steps"])
        out.append(offset + last)
    return np.array(out, float)


def stage_starts(rows: Sequence[dict]) -> list[int]:
    """Row indices where a new stage begins (after the first row)."""
    return [i for i in range(1, len(rows)) if rows[i].get(STAGE_KEY) != rows[i - 1].get(STAGE_KEY)]


def signal(rows: Sequence[dict], key: str) -> np.ndarray:
    """Metric `key` per row [R], NaN where a row lacks it; the finished-episode length also NaN
    in rows of windows where no episode ended (they carry no length)."""
    values = np.array([r.get(key, np.nan) for r in rows], float)
    if key == "episode/length":
        keep = np.array([r.get("episode/count", 0.0) > 0 for r in rows])
        values = np.where(keep, values, np.nan)
    return values


def _panels(rows: Sequence[dict] | Mapping[str, Sequence[dict]]) -> tuple[dict, Any, Any]:
    """({label: rows}, figure, 2 x 3 axes) for one run's rows or several runs', overlaid."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    runs = dict(rows) if isinstance(rows, Mapping) else {"": rows}
    empty = [label or "the run" for label, run in runs.items() if not run]
    if empty:
        raise ValueError(f"no metrics rows to plot for {empty[0]} (is metrics.jsonl empty?)")
    fig, axes = plt.subplots(2, 3, figsize=(13, 6.5), constrained_layout=True)
    return runs, fig, axes


def _finish(fig: Any, axes: Any, runs: dict, title: str, out: str | Path) -> Path:
    """Grid, legend (several runs), title; then save the figure to `out`."""
    for ax in axes.flat:
        ax.grid(alpha=0.3)
    if len(runs) > 1:
        axes.flat[0].legend(fontsize=8)
    if title:
        fig.suptitle(title, fontsize=11)
    return _save(fig, out)


def plot_curves(
    rows: Sequence[dict] | Mapping[str, Sequence[dict]], out: str | Path, title: str = ""
) -> Path:
    """Write the learning-curve PNG of metrics `rows` (or {label: rows}, overlaid) to `out`."""
    runs, fig, axes = _panels(rows)
    for i, (label, run) in enumerate(runs.items()):
        color = f"C{i}"
        steps = cumulative_env_steps(run) / 1e6
        for ax, (key, name) in zip(axes.flat, PANELS, strict=False):
            ax.plot(steps, signal(run, key), lw=1.2, color=color, label=label or None)
            if key == "curriculum/level_mean" and len(runs) == 1:
                _plot_level_by_type(ax, steps, run)
            for j in stage_starts(run):  # where a warm-started stage begins
                ax.axvline(steps[j - 1], color=color, ls=":", lw=0.8)
            if not ax.get_title():  # the level panel may have titled itself
                ax.set_title(name, fontsize=10)
            ax.set_xlabel("env steps (millions)")
        reward = [r.get("rollout/reward_per_step", np.nan) for r in run]
        axes.flat[-1].plot(training_minutes(run), reward, color=color, label=label or None)
    axes.flat[-1].set_title("reward per step", fontsize=10)
    axes.flat[-1].set_xlabel("training minutes (iterations only)")
    return _finish(fig, axes, runs, title, out)


def level_type_keys(rows: Sequence[dict]) -> list[str]:
    """The `curriculum/level/<type>` keys in `rows`, in the order they first appear.

    Rows from before session 25, when the metric was added, have none."""
    keys: dict[str, None] = {}
    for r in rows:
        keys.update((k, None) for k in r if k.startswith(LEVEL_BY_TYPE))
    return list(keys)


def _plot_level_by_type(ax: Any, steps: np.ndarray, rows: Sequence[dict]) -> None:
    """Each terrain type's mean level as a thin line beside the mean (one run's panel)."""
    keys = level_type_keys(rows)
    if not keys:
        return
    ax.lines[0].set_label("all lanes")  # the mean, drawn first
    ax.lines[0].set_zorder(3)
    for j, key in enumerate(keys):
        ax.plot(
            steps, signal(rows, key), lw=0.8, color=f"C{j + 1}", label=key[len(LEVEL_BY_TYPE) :]
        )
    ax.set_title("terrain level: all lanes and by type", fontsize=10)
    ax.legend(fontsize=7, ncol=2, loc="upper left")


def plot_learner(
    rows: Sequence[dict] | Mapping[str, Sequence[dict]], out: str | Path, title: str = ""
) -> Path:
    """Write the learner-health PNG (`LEARNER_PANELS` against env steps) of `rows` to `out`."""
    runs, fig, axes = _panels(rows)
    for i, (label, run) in enumerate(runs.items()):
        steps = cumulative_env_steps(run) / 1e6
        for ax, (key, name, log) in zip(axes.flat, LEARNER_PANELS, strict=True):
            values = signal(run, key)
            ax.plot(steps, values, lw=1.2, marker=".", ms=3, color=f"C{i}", label=label or None)
            if log and (values > 0).any():
                ax.set_yscale("log")
            ax.set_title(name, fontsize=10)
            ax.set_xlabel("env steps (millions)")
    return _finish(fig, axes, runs, title, out)


def _save(fig, out: str | Path) -> Path:  # noqa: ANN001 (a matplotlib Figure)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    import matplotlib.pyplot as plt

    plt.close(fig)
    return out


def plot_reward_terms(rows: Sequence[dict], out: str | Path, title: str = "") -> Path:
    """Write a PNG of every scaled reward term (per second of episode) against env steps."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if not rows:
        raise ValueError("no metrics rows to plot (is metrics.jsonl empty?)")
    steps = cumulative_env_steps(rows) / 1e6
    dt = 0.02  # s per control step: the env's metrics are per-step contributions
    terms = sorted({k for r in rows for k in r if k.startswith("env/reward/")})  # all stages'
    fig, ax = plt.subplots(figsize=(9, 5), constrained_layout=True)
    colours = plt.get_cmap("tab20").colors  # 14 terms: the default cycle's 10 would repeat
    for i, key in enumerate(terms):
        values = np.array([r.get(key, np.nan) for r in rows], float) / dt
        ax.plot(
            steps,
            values,
            lw=1.2,
            color=colours[i % len(colours)],
            label=key.removeprefix("env/reward/"),
        )
    ax.axhline(0.0, color="k", lw=0.6)
    ax.set_xlabel("env steps (millions)")
    ax.set_ylabel("scaled term per second (mean over envs and steps)")
    ax.legend(fontsize=8, ncol=2, loc="upper left")
    clipped = signal(rows, "env/reward_clipped")
    if np.isfinite(clipped).any():  # runs from before the metric existed lack it
        share = ax.twinx()
        share.plot(steps, clipped, "k--", lw=1.0, label="steps clipped to 0 (share)")
        share.set_ylim(0.0, 1.0)
        share.set_ylabel("share of steps whose penalties outweighed the task (clipped to 0)")
        share.legend(fontsize=8, loc="upper right")
    ax.grid(alpha=0.3)
    ax.set_title(title or "reward terms (before the clip at 0)", fontsize=10)
    return _save(fig, out)


def main(argv: Sequence[str] | None = None) -> None:
    """Command line: plot the runs' metrics (with their earlier stages) to --out."""
    from lf2wb_jax.train import read_history, read_metrics

    parser = argparse.ArgumentParser(prog="python -m lf2wb_jax.curves", description=__doc__)
    parser.add_argument("run_dirs", type=Path, nargs="+", metavar="RUN_DIR")
    parser.add_argument("--out", type=Path, default=None, help="PNG path (RUN_DIR/curves.png)")
    parser.add_argument("--title", default=None)
    parser.add_argument(
        "--terms", type=Path, default=None, help="also plot the reward terms, into this PNG path"
    )
    parser.add_argument(
        "--learner", type=Path, default=None, help="also plot the learner's health, to this PNG"
    )
    parser.add_argument(
        "--no-history",
        action="store_true",
        help="each run's own metrics.jsonl only, not the runs it was warm-started from",
    )
    args = parser.parse_args(argv)
    for run_dir in args.run_dirs:
        if not (run_dir / "metrics.jsonl").is_file():
            print(f"curves: error: no metrics.jsonl in {run_dir}", file=sys.stderr)
            raise SystemExit(2)
    if len(args.run_dirs) > 1 and (args.out is None or args.terms is not None):
        parser.error("several RUN_DIRs: pass --out for the overlay (and no --terms)")
    read = read_metrics if args.no_history else read_history
    runs = {str(d): read(d) for d in args.run_dirs}
    first = args.run_dirs[0]
    rows = runs if len(runs) > 1 else runs[str(first)]
    out = plot_curves(rows, args.out or first / "curves.png", args.title or " vs ".join(runs))
    print(f"wrote {out}")
    if args.terms is not None:
        print(f"wrote {plot_reward_terms(runs[str(first)], args.terms)}")
    if args.learner is not None:
        print(f"wrote {plot_learner(rows, args.learner, args.title or ' vs '.join(runs))}")


if __name__ == "__main__":
    main()
