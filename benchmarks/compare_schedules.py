"""Which PPO schedule (or other config) learns fastest per GPU minute: runs trained side by side.

    bash benchmarks/gpu_train.sh compare 7.6 --init-from pretrained/deltanet   # on the GPU
    python benchmarks/compare_schedules.py RUN_A RUN_B --out docs/tables/schedules.md

For each run: its schedule (envs x K, epochs x minibatches, gradient steps per M env steps), the
device its log names, any other config field in which the runs differ (e.g. the collision mode
of `ARMS="feet=--env.control.collision=feet shanks=..."`), its throughput, and the learning
signals (reward per step, finished-episode length, terrain level, backward progress, estimator
map MSE) at three points: at the same training minutes for every
run (the shortest run's), at the same env steps (the fewest any run reached) and at its end.
Each value is the mean of the rows in the last `--smooth` training minutes before that point
(at the equal-env-steps point: the env steps the run collects in that many minutes), since one
iteration's statistics are noisy. Training minutes are the sum of this run's iteration times
(warm-start stages before it are left out), so compile time does not favour either arm. Arms
run together on one GPU (`gpu_train.sh compare`) time-share it: their throughput columns are
measured under that contention, which is the share each arm had, not its speed alone.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Mapping
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout, uninstalled

from benchmarks._report import emit  # noqa: E402
from lf2wb_jax.checkpoint import RESUMABLE_FIELDS, flatten_config  # noqa: E402
from lf2wb_jax.config import PRESETS, preset_config, to_dict  # noqa: E402
from lf2wb_jax.curves import signal, training_minutes  # noqa: E402
from lf2wb_jax.train import DEVICES_PREFIX, read_metrics  # noqa: E402

SIGNALS: tuple[tuple[str, str, str], ...] = (
    ("rollout/reward_per_step", "reward/step", "{:+.4f}"),
    ("episode/length", "episode length", "{:.0f}"),
    ("curriculum/level_mean", "level", "{:.2f}"),
    ("env/backward_progress", "bwd progress", "{:.3f}"),
    ("loss/map_mse", "map MSE", "{:.4f}"),
)


def window_mean(rows: list[dict], x: np.ndarray, at: float, width: float, key: str) -> float:
    """Mean of `key` (`curves.signal`) over the rows with x in (at - width, at], x ascending
    (the last row at or before `at` when none falls inside, the first row when every row is
    after `at`); NaN if no such row has a value."""
    inside = (x <= at + 1e-9) & (x > at - width)
    if not inside.any():
        inside = np.arange(len(x)) == max(np.searchsorted(x, at + 1e-9, side="right") - 1, 0)
    values = signal(rows, key)[inside]
    values = values[np.isfinite(values)]
    return float(values.mean()) if values.size else float("nan")


def read_config(run_dir: Path) -> dict:
    """The resolved config of a run directory's config.json (a nested dict); a field the run
    predates reads as its preset's current value (a run from before a flag was added ran with
    what the flag's default does, and would otherwise differ from a later run as 'missing')."""
    data = json.loads((run_dir / "config.json").read_text())
    preset = data.get("preset") if data.get("preset") in PRESETS else "paper"
    return with_defaults(data["config"], to_dict(preset_config(preset)))


def with_defaults(saved: Mapping, defaults: Mapping) -> dict:
    """`saved` (nested) with the keys it lacks taken from `defaults`, recursively."""
    out = dict(defaults)
    for key, value in saved.items():
        default = defaults.get(key)
        both = isinstance(value, Mapping) and isinstance(default, Mapping)
        out[key] = with_defaults(value, default) if both else value
    return out


def schedule(config: dict) -> dict[str, float]:
    """The PPO schedule of a config: envs, K, epochs, minibatches, grad steps per M env steps."""
    ppo = config["ppo"]
    envs, k = ppo["num_envs"], ppo["window_length"]
    grads = ppo["num_epochs"] * ppo["num_minibatches"]
    return {
        "envs": envs,
        "K": k,
        "epochs": ppo["num_epochs"],
        "minibatches": ppo["num_minibatches"],
        "grad_per_M": grads * 1e6 / (envs * k),
    }


# Shown in their own columns, or bookkeeping: the fields a resume may change, but the warm
# start's source and whether it took the optimiser and the curriculum lanes, which change what a
# run learns (as run.seed does; they are listed).
_SHOWN = {"ppo.num_envs", "ppo.window_length", "ppo.num_epochs", "ppo.num_minibatches"}
_BOOKKEEPING = set(RESUMABLE_FIELDS) - {
    "run.init_from",
    "run.init_optimizer",
    "run.init_curriculum",
}


def differing_fields(configs: dict[Path, dict]) -> dict[Path, str]:
    """Per run, the config fields (but bookkeeping and the schedule columns) whose values differ
    between the runs, as "field=value" ("-" where none do): what else the arms compare."""
    flat = {d: flatten_config(c) for d, c in configs.items()}
    keys = sorted({k for f in flat.values() for k in f})
    differ = [
        k
        for k in keys
        if k not in _BOOKKEEPING
        and k not in _SHOWN
        and len({json.dumps(f.get(k)) for f in flat.values()}) > 1
    ]
    cell = {d: ", ".join(f"{k}={f.get(k)}" for k in differ) or "-" for d, f in flat.items()}
    return {d: text.replace("|", "\\|") for d, text in cell.items()}  # a Markdown cell


def device(run_dir: Path) -> str:
    """The device line `train.py` logged in RUN/train.log ("not in the log" without one)."""
    log = run_dir / "train.log"
    lines = log.read_text().splitlines() if log.is_file() else []
    found = [ln.removeprefix(DEVICES_PREFIX) for ln in lines if ln.startswith(DEVICES_PREFIX)]
    return found[-1] if found else "not in the log"


def table(run_dirs: list[Path], smooth_min: float) -> str:
    """The markdown comparison of `run_dirs` (see the module docstring)."""
    runs = {d: read_metrics(d) for d in run_dirs}
    for d, rows in runs.items():
        if not rows:
            raise ValueError(f"{d}: metrics.jsonl has no rows")
    minutes = {d: training_minutes(rows) for d, rows in runs.items()}
    steps = {d: np.array([r["env_steps"] for r in rows], float) for d, rows in runs.items()}
    same_min = min(m[-1] for m in minutes.values())
    same_steps = min(s[-1] for s in steps.values())
    head = (
        "| run | envs x K | epochs x minibatches | grad steps / M | iterations | env steps (M) "
        "| training min | env steps/s (shared GPU) | s / iteration (shared GPU) | device "
        "| other config differences |"
    )
    lines = [head, "|" + "---|" * 11]
    configs = {d: read_config(d) for d in runs}
    others = differing_fields(configs)
    for d, rows in runs.items():
        s = schedule(configs[d])
        rate = np.median([r["time/env_steps_per_s"] for r in rows])
        it_s = np.median([r["time/iteration_s"] for r in rows])
        lines.append(
            f"| `{d.name}` | {s['envs']} x {s['K']} | {s['epochs']} x {s['minibatches']} "
            f"| {s['grad_per_M']:.0f} | {len(rows)} | {steps[d][-1] / 1e6:.1f} "
            f"| {minutes[d][-1]:.2f} | {rate:,.0f} | {it_s:.2f} | {device(d)} | {others[d]} |"
        )
    shared = (
        (f"at {same_min:.2f} training min", minutes, same_min),
        (f"at {same_steps / 1e6:.1f} M env steps", steps, same_steps),
    )
    out = ["\n".join(lines), ""]
    sig_head = "| run | point | " + " | ".join(name for _, name, _ in SIGNALS) + " |"
    sig = [sig_head, "|" + "---|" * (2 + len(SIGNALS))]
    for d, rows in runs.items():
        end = minutes[d][-1]
        steps_per_min = steps[d][-1] / max(end, 1e-9)
        for label, xs, at in (*shared, (f"at its end ({end:.2f} min)", minutes, end)):
            # A window of `smooth_min` minutes; on the env-step axis, the steps it collects in them.
            w = smooth_min * (1.0 if xs is minutes else steps_per_min)
            cells = [fmt.format(window_mean(rows, xs[d], at, w, k)) for k, _, fmt in SIGNALS]
            sig.append(f"| `{d.name}` | {label} | " + " | ".join(cells) + " |")
    out.append(f"Signals: means over the last {smooth_min:g} training minutes before each point.")
    out.append("")
    out.append("\n".join(sig))
    return "\n".join(out) + "\n"


def main(argv: list[str] | None = None) -> None:
    """Command line: print (and with --out write) the comparison table of the run directories."""
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("run_dirs", type=Path, nargs="+", metavar="RUN_DIR")
    p.add_argument("--smooth", type=float, default=1.0, help="training minutes averaged (1.0)")
    p.add_argument("--out", type=Path, default=None, help="also write the table here")
    args = p.parse_args(argv)
    for d in args.run_dirs:
        for name in ("metrics.jsonl", "config.json"):
            if not (d / name).is_file():
                p.error(f"{d} has no {name} (is it a run directory?)")
    text = table(args.run_dirs, args.smooth)
    emit(text, args.out)


if __name__ == "__main__":
    main()
