"""What the memory changed in stored evaluations, with the lanes allowed for: paired tests re-scored.

    python benchmarks/paired_by_lane.py pretrained/deltanet/eval_*        # every stored evaluation
    python benchmarks/paired_by_lane.py EVAL_DIR [EVAL_DIR ...] --out paired.md

An evaluation with `--zero-memory-at-switch` walks each trial forward once and then back twice,
with the memory and with it zeroed; the discordant trials are what the memory changed. Its
report tests them with the exact sign test over trials, which takes the trials as independent;
the trials of a lane share its terrain (8 lanes a delta before session 31, 32 since), so a lane
where the memory happens to matter counts as many times as it holds trials. This reads each
folder's `evaluation_trials.csv` (and `eval_config.json` for the lanes of evaluations written
before the CSV had a lane column: trial i ran on lane i mod lanes_per_delta) and tables, per
cell, the successes and the survivals of the walk back (the 90% travel bar left out) that one
arm had and the other did not, with the sign test's p over trials and the sign-flip test's over
lanes (`protocols.clustered_sign_test`). Host-side only: no JAX, seconds for every stored folder.
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
from collections import defaultdict
from collections.abc import Sequence
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks._report import emit  # noqa: E402
from lf2wb_jax import protocols as P  # noqa: E402

# Lanes a delta before an evaluation's config recorded them (EvalConfig's default until session 31).
OLD_LANES_PER_DELTA = 8


def read_pairs(eval_dir: Path) -> dict[tuple[str, str, float], dict[str, np.ndarray]]:
    """Per (run, protocol, delta) of a folder's evaluation_trials.csv with a zeroed arm: bool [N]
    success, reached (the switch), survived (the walk back, memory / zeroed) and int [N] lane."""
    path = eval_dir / "evaluation_trials.csv"
    if not path.is_file():
        raise FileNotFoundError(
            f"{eval_dir}: no evaluation_trials.csv (is it an evaluate --out-dir?)"
        )
    config_path = eval_dir / "eval_config.json"
    config = json.loads(config_path.read_text()) if config_path.is_file() else {}
    per_delta = int(config.get("lanes_per_delta", OLD_LANES_PER_DELTA))
    durations = {name: (fwd, bwd) for name, fwd, bwd in config.get("durations", [])}
    p5_backward_s = float(config.get("p5_backward_s", 30.0))
    rows: dict[tuple, dict[str, list]] = defaultdict(lambda: defaultdict(list))
    with path.open(newline="") as f:
        for r in csv.DictReader(f):
            (protocol,) = P.get_protocols(r["protocol"], durations, p5_backward_s)
            forward = protocol.schedule().forward_steps
            terminated = r["cause"] != "none"
            trial = int(r["trial"])
            lane = r.get("lane") or ""
            arm = rows[(r["run"], r["protocol"], float(r["delta"]))]
            arm[f"{r['arm']}/trial"].append(trial)
            arm[f"{r['arm']}/success"].append(r["success"] == "1")
            arm[f"{r['arm']}/fell_forward"].append(terminated and int(r["end_step"]) < forward)
            arm[f"{r['arm']}/fell_backward"].append(terminated and int(r["end_step"]) >= forward)
            arm[f"{r['arm']}/lane"].append(int(lane) if lane else trial % per_delta)
    out = {}
    for key, arm in rows.items():
        if "zeroed/trial" not in arm:
            continue  # no ablation in this cell: nothing paired
        if arm["memory/trial"] != arm["zeroed/trial"]:
            raise ValueError(f"{path}: {key}'s two arms hold different trials")
        m = {k: np.asarray(v) for k, v in arm.items()}
        reached = ~m["memory/fell_forward"]  # one forward walk for both arms
        out[key] = {
            "success": m["memory/success"],
            "zeroed_success": m["zeroed/success"],
            "reached": reached,
            "survived": reached & ~m["memory/fell_backward"],
            "zeroed_survived": reached & ~m["zeroed/fell_backward"],
            "lane": m["memory/lane"],
        }
    return out


def paired_row(pairs: dict[str, np.ndarray]) -> dict[str, float | int]:
    """The paired counts of one cell: discordant successes and survivals, p by trial and lane."""
    lane = pairs["lane"]
    a, b, p = P.sign_test(pairs["success"], pairs["zeroed_success"])
    sa, sb, sp = P.sign_test(pairs["survived"], pairs["zeroed_survived"])
    return {
        "trials": int(lane.size),
        "lanes": int(np.unique(lane).size),
        "successes": int(pairs["success"].sum()),
        "zeroed_successes": int(pairs["zeroed_success"].sum()),
        "memory_only": a,
        "zeroed_only": b,
        "p_trials": p,
        "p_lanes": P.clustered_sign_test(pairs["success"], pairs["zeroed_success"], lane),
        "reached": int(pairs["reached"].sum()),
        "survived_memory_only": sa,
        "survived_zeroed_only": sb,
        "survived_p_trials": sp,
        "survived_p_lanes": P.clustered_sign_test(
            pairs["survived"], pairs["zeroed_survived"], lane
        ),
    }


def table(eval_dirs: Sequence[Path]) -> str:
    """Markdown: one row per paired cell of the given evaluation folders."""
    lines = [
        "| evaluation | run | cell | trials / lanes | successes, memory / zeroed | "
        "success only with memory / zeroed | p (trials; lanes) | survival only with memory / "
        "zeroed, of reached | p (trials; lanes) |",
        "|---|---|---|---:|---:|---:|---:|---:|---:|",
    ]
    for d in eval_dirs:
        for (run, protocol, delta), pairs in read_pairs(d).items():
            r = paired_row(pairs)
            lines.append(
                f"| {d.name} | {run} | {protocol} δ={delta:g} | {r['trials']} / {r['lanes']} | "
                f"{r['successes']} / {r['zeroed_successes']} | "
                f"{r['memory_only']} / {r['zeroed_only']} | "
                f"{r['p_trials']:.2g}; {r['p_lanes']:.2g} | "
                f"{r['survived_memory_only']} / {r['survived_zeroed_only']} of {r['reached']} | "
                f"{r['survived_p_trials']:.2g}; {r['survived_p_lanes']:.2g} |"
            )
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> None:
    """CLI: print (and with --out write) the paired table of the given evaluation folders."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("eval_dirs", nargs="+", type=Path, help="evaluate --out-dir folders")
    ap.add_argument("--out", default=None, help="also write the Markdown table here")
    args = ap.parse_args(argv)
    dirs = [d for d in args.eval_dirs if (d / "evaluation_trials.csv").is_file()]
    skipped = sorted(set(args.eval_dirs) - set(dirs))
    if not dirs:
        ap.error(f"no evaluation_trials.csv in any of {[str(d) for d in args.eval_dirs]}")
    note = (
        f"\n\nSkipped (no evaluation_trials.csv): {', '.join(map(str, skipped))}" if skipped else ""
    )
    emit(table(dirs) + note, args.out)


if __name__ == "__main__":
    main()
