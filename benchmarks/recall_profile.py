"""What a trained policy's estimator shows of the gaps around the body, ahead and behind.

    python benchmarks/recall_profile.py pretrained/deltanet     # 8 rollouts, about 15 min on a CPU
    python benchmarks/recall_profile.py RUN --types gaps --deltas 0.2 --seeds 4 --out recall.md

Rolls the checkpoint's deterministic policy out under a protocol (P1) on lanes of each terrain
type x difficulty x seed (`recording.record_loaded_policy`, the viewer's rollout), and pools
`protocols.gap_recall_profile` over them: per 0.1 m of body-frame x, the gap cells seen, their
true and predicted depth below the flat ground around them, and the share predicted as gaps, in
the forward and in the backward phase. Ahead (x > 0) the camera shows the gaps; behind (x < 0)
only the estimator's memory can, and walking back that is the ground the robot steps onto
(session 25: predicted gaps fade to nothing within about 0.8 m behind the body). Steps after a
fall are left out.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks._report import emit  # noqa: E402
from lf2wb_jax import protocols as P  # noqa: E402
from lf2wb_jax.jax_setup import device_description, enable_compilation_cache  # noqa: E402

MIN_CELLS = 30  # bins with fewer gap cells than this are left out of the table
# (name, lo, hi) of body-frame x (m): the camera's view, under the body, the ground walked over
REGIONS = (
    ("ahead, 0.3 to 1.3 m", 0.3, 1.3),
    ("under the body, -0.3 to 0.3 m", -0.3, 0.3),
    ("behind, -1.3 to -0.3 m", -1.3, -0.3),
)


def rollout_parser(description: str, types: str, deltas: str) -> argparse.ArgumentParser:
    """The options of a command that rolls a checkpoint out on lanes (type x delta x seed)."""
    p = argparse.ArgumentParser(
        description=description, formatter_class=argparse.RawTextHelpFormatter
    )
    p.add_argument("run_dir", type=Path, help="training run directory (or pretrained/deltanet)")
    p.add_argument("--protocol", default="P1")
    p.add_argument("--types", default=types, help="comma list of terrain types")
    p.add_argument("--deltas", default=deltas, help="comma list in (0, 1]")
    p.add_argument("--seeds", type=int, default=2, help="rollouts per type and delta (seeds 0..)")
    p.add_argument("--out", type=Path, default=None, help="also write the table here")
    return p


def parse_rollout_args(p: argparse.ArgumentParser, argv: list[str] | None) -> argparse.Namespace:
    """Parse `rollout_parser`'s options: types and deltas as lists, each checked (exit 2)."""
    args = p.parse_args(argv)
    from envs.terrain import TERRAIN_TYPES

    args.types = [t.strip() for t in args.types.split(",") if t.strip()]
    bad = [t for t in args.types if t not in TERRAIN_TYPES]
    if bad or not args.types:
        p.error(f"--types: unknown or empty {bad or args.types}; known {', '.join(TERRAIN_TYPES)}")
    try:
        args.deltas = P.parse_deltas(args.deltas)
        P.get_protocols([args.protocol])
    except ValueError as err:
        p.error(str(err))
    if args.seeds < 1:
        p.error(f"--seeds must be >= 1, got {args.seeds}")
    return args


def recorded_rollouts(policy: Any, args: argparse.Namespace) -> Iterator[tuple[str, Any, int]]:
    """The policy's recorded rollout on each (type, delta, seed) of `rollout_parser`'s options:
    (a "TYPE delta=D seed S: ended at step N (cause)" or "...: ran" label, the recording, the
    frame where it ended, len(phase) if it ran to the end)."""
    from lf2wb_jax.recording import record_loaded_policy

    for kind in args.types:
        for delta in args.deltas:
            for seed in range(args.seeds):
                rec = record_loaded_policy(
                    policy, args.protocol, delta, seed, kind, run_dir=args.run_dir
                )
                end = rec.done_step if rec.done_step >= 0 else len(rec.phase)
                label = f"{kind} delta={delta:g} seed {seed}: " + (
                    f"ended at step {end} ({rec.termination})" if end < len(rec.phase) else "ran"
                )
                yield label, rec, end


def _parse(argv: list[str] | None) -> argparse.Namespace:
    p = rollout_parser(__doc__, "gaps,offset_gaps", "0.11,0.22")
    p.add_argument("--early-s", type=float, default=2.0, help="the backward phase's first part (s)")
    args = parse_rollout_args(p, argv)
    if not args.early_s > 0:
        p.error(f"--early-s must be > 0 s, got {args.early_s}")
    return args


def pool(profiles: list[P.GapRecall]) -> P.GapRecall:
    """Several rollouts' profiles (same bins) as one: count-weighted means."""
    count = np.sum([r.count for r in profiles], axis=0)

    def mean(field: str) -> np.ndarray:
        total = np.sum([np.nan_to_num(getattr(r, field)) * r.count for r in profiles], axis=0)
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.where(count > 0, total / np.maximum(count, 1), np.nan)

    steps = sum(r.steps for r in profiles)
    mass = lambda field: (  # noqa: E731
        np.sum([getattr(r, field) * r.steps for r in profiles], axis=0) / max(steps, 1)
    )
    return P.GapRecall(
        profiles[0].x, count, mean("true_depth"), mean("predicted_depth"), mean("detected"),
        mass("true_mass"), mass("predicted_mass"), steps,
    )  # fmt: skip


def _seen(r: P.GapRecall, lo: float, hi: float) -> float:
    """The share of the gap cells in bins with centres in [lo, hi) m predicted as gaps."""
    sel = (r.x >= lo) & (r.x < hi) & (r.count > 0)
    n = float(np.sum(r.count[sel]))
    return float(np.sum(r.detected[sel] * r.count[sel])) / n if n else float("nan")


def table(
    forward: P.GapRecall,
    backward: P.GapRecall,
    title: str,
    extra: Mapping[str, P.GapRecall] | None = None,
) -> str:
    """Markdown: a row per x bin with enough gap cells in either phase, then a region summary
    of these two and the `extra` profiles (name -> profile, e.g. parts of the backward phase)."""
    rows = [
        title,
        "",
        "| body-frame x (m) | forward: gap cells | true depth (m) | predicted (m) | seen as gap "
        "| backward: gap cells | true depth (m) | predicted (m) | seen as gap |",
        "|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]

    def cells(r: P.GapRecall, i: int) -> str:
        if r.count[i] < MIN_CELLS:
            return f"{r.count[i]} | | |"
        return (
            f"{r.count[i]} | {r.true_depth[i]:+.2f} | {r.predicted_depth[i]:+.2f} | "
            f"{r.detected[i]:.2f}"
        )

    for i in range(len(forward.x))[::-1]:  # ahead first
        if max(forward.count[i], backward.count[i]) >= MIN_CELLS:
            rows.append(f"| {forward.x[i]:+.2f} | {cells(forward, i)} | {cells(backward, i)} |")
    groups = {"forward": forward, "backward": backward, **dict(extra or {})}
    head = "| region of body-frame x | " + " | ".join(groups) + " |"
    rule = "|---|" + "---:|" * len(groups)
    rows += [
        "",
        "By region and phase: the share of the gap cells predicted as gaps, and the share of the"
        " gaps' depth below the flat ground that the map keeps, summed over the gap cells and"
        " their rims 0.2 m either side along x (1: kept, blurred or not; 0: the map shows flat"
        " ground; `protocols.kept_mass`), as seen / kept:",
        "",
        head,
        rule,
    ]
    for name, lo, hi in REGIONS:
        cells_ = [f"{_seen(r, lo, hi):.2f} / {P.kept_mass(r, lo, hi):.2f}" for r in groups.values()]
        rows.append(f"| {name} | " + " | ".join(cells_) + " |")
    return "\n".join(rows)


def main(argv: list[str] | None = None) -> None:
    """Record the rollouts, pool their profiles, print (and with --out write) the table."""
    args = _parse(argv)
    enable_compilation_cache()
    from lf2wb_jax import train

    policy = train.load_policy(args.run_dir)
    phases: dict[int, list[P.GapRecall]] = {P.FORWARD: [], P.BACKWARD: []}
    early_name, late_name = (
        f"backward, first {args.early_s:g} s",
        f"backward, after {args.early_s:g} s",
    )
    parts: dict[str, list[P.GapRecall]] = {early_name: [], late_name: []}
    for label, rec, end in recorded_rollouts(policy, args):
        alive = np.arange(len(rec.phase)) < end
        profile = lambda sel, rec=rec: P.gap_recall_profile(  # noqa: E731
            rec.map_true, rec.map_pred, rec.map_offsets, sel
        )
        for phase, found in phases.items():
            found.append(profile(alive & (rec.phase == phase)))
        # Right after the switch the ground behind was seen seconds ago; later, longer.
        back = alive & (rec.phase == P.BACKWARD)
        since = np.cumsum(rec.phase == P.BACKWARD) * rec.dt
        parts[early_name].append(profile(back & (since <= args.early_s)))
        parts[late_name].append(profile(back & (since > args.early_s)))
        x = rec.base_pos[:, 0]
        print(f"{label}, x {x[0]:.2f} -> max {x[:end].max():.2f} m", flush=True)
    title = (
        f"### Gap recall of {args.run_dir} ({args.protocol}; {', '.join(args.types)}; delta "
        f"{', '.join(f'{d:g}' for d in args.deltas)}; {args.seeds} seeds each; "
        f"{device_description()})"
    )
    extra = {name: pool(found) for name, found in parts.items()}
    emit(table(pool(phases[P.FORWARD]), pool(phases[P.BACKWARD]), title, extra), args.out)


if __name__ == "__main__":
    main()
