"""What a training process did, from its run's metrics.jsonl: one line for a GPU call's log.

    python benchmarks/run_summary.py RUN_DIR --since 273   # rows after iteration 273
    python benchmarks/run_summary.py RUN_DIR --last        # the last iteration logged (0 if none)

`benchmarks/gpu_train.sh` records `--last` before each run and prints the summary after it, so a
call says at once how many updates it made and how much of its budget the compile took (session
27: three arms compiling side by side for 262-264 s of 318 left one update each). Standard library
only: it runs before the wheels are installed, and on a torn last line (a killed run) too.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
from pathlib import Path
from typing import Any


def read_rows(path: Path) -> list[dict[str, Any]]:
    """The JSON rows of a metrics file; blank and unparsable lines (a torn write) are skipped."""
    if not path.is_file():
        return []
    rows = []
    for line in path.read_text().splitlines():
        try:
            row = json.loads(line)
        except json.JSONDecodeError:
            continue
        if isinstance(row, dict) and isinstance(row.get("iteration"), int):
            rows.append(row)
    return rows


def summary(name: str, rows: list[dict[str, Any]], since: int) -> str:
    """One line: iterations since..last, compile (s) and median iteration time (s) of the rows
    logged after iteration `since`, or that there were none."""
    new = [r for r in rows if r["iteration"] > since]
    if not new:
        return f"{name}: no iterations after {since} in this call (see its train.log)"
    # The first iteration of a process waits for nothing but itself: the median of the rest.
    times = [r["time/iteration_s"] for r in new[1:] if "time/iteration_s" in r]
    times = times or [r["time/iteration_s"] for r in new if "time/iteration_s" in r]
    median = f"{statistics.median(times):.2f} s" if times else "n/a"
    compile_s = new[-1].get("time/compile_s")
    compiled = f"{compile_s:.0f} s" if isinstance(compile_s, (int, float)) else "n/a"
    return (
        f"{name}: iterations {new[0]['iteration']} -> {new[-1]['iteration']} in this call "
        f"({len(new)}), compile {compiled}, median iteration {median}"
    )


def main(argv: list[str] | None = None) -> int:
    """Print the summary (or the last iteration) of RUN_DIR/metrics.jsonl."""
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("run_dir", type=Path)
    p.add_argument("--since", type=int, default=0, help="count the rows after this iteration")
    p.add_argument("--last", action="store_true", help="print the last iteration logged")
    args = p.parse_args(argv)
    rows = read_rows(args.run_dir / "metrics.jsonl")
    if args.last:
        print(rows[-1]["iteration"] if rows else 0)
    else:
        print(summary(args.run_dir.name, rows, args.since))
    return 0


if __name__ == "__main__":
    sys.exit(main())
