"""Where a trained policy slows down walking back: its backward speed by the ground behind it.

    python benchmarks/backward_speed.py pretrained/deltanet     # 4 rollouts, about 8 min on a 2-core CPU
    python benchmarks/backward_speed.py RUN --types mixed --deltas 0.2 --seeds 4 --out speed.md

Session 27 found that most trials that survive P1's walk back at delta = 0.2 walk back less
than 90% of the commanded distance (median 0.81), while on flat lanes the same policy walks back
as fast as commanded. This rolls the checkpoint's deterministic policy out under a protocol on
lanes of each terrain type x difficulty x seed (`recording.record_loaded_policy`, the viewer's
rollout; by default the evaluation's lane types) and, over the backward-phase steps before any
fall and after the turn-around (`--settle-s`, 1 s), tables the backward speed by what the hind
feet step onto next (`protocols.terrain_behind`: flat, a step up, a step down or a gap, from the
true map 0.2-0.7 m behind the body) with the share of steps on which it stalls
(`protocols.backward_speed_by_terrain`: speed over a 0.2 s window, a stall below 0.1 m/s), in
m/s and over each episode's commanded backward speed (read from the env's reset on the
recording's key). A class's speed over the flat row's is what that ground costs.
"""

from __future__ import annotations

import sys
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks._report import emit  # noqa: E402
from benchmarks.recall_profile import (  # noqa: E402
    parse_rollout_args,
    recorded_rollouts,
    rollout_parser,
)
from lf2wb_jax import protocols as P  # noqa: E402
from lf2wb_jax.jax_setup import device_description, enable_compilation_cache  # noqa: E402


def table(speeds: P.BackwardSpeed, relative: P.BackwardSpeed, title: str) -> str:
    """Markdown: a row per terrain class, its share of the steps, mean speed (m/s), speed over
    the commanded one (`relative`: the same steps, each walk's x divided by its command) and
    over the flat row's, and the stall share."""
    total = max(int(speeds.steps.sum()), 1)
    flat = speeds.speed[P.TERRAIN_CLASSES.index("flat")]
    rows = [
        title,
        "",
        "| ground behind the body | steps | share of the walk back | backward speed (m/s) "
        "| over the command | over flat | stalled (< 0.1 m/s) |",
        "|---|---:|---:|---:|---:|---:|---:|",
    ]
    for i, name in enumerate(speeds.classes):
        n = int(speeds.steps[i])
        if n == 0:
            rows.append(f"| {name} | 0 | 0.00 | | | | |")
            continue
        rows.append(
            f"| {name} | {n} | {n / total:.2f} | {speeds.speed[i]:.3f} | "
            f"{relative.speed[i]:.2f} | {speeds.speed[i] / flat:.2f} | {speeds.stalled[i]:.2f} |"
        )
    return "\n".join(rows)


def commanded_backward_speed(policy: Any, protocol: str, rec: Any) -> float:
    """The backward speed (m/s) a recorded episode was commanded: its metadata's
    `commanded_speeds_mps`, or for a recording from before they were kept, the env's reset on
    the same key as `recording.record_loaded_policy` (lane 0 of the protocol env, clock 0)."""
    if "commanded_speeds_mps" in rec.metadata:
        return float(rec.metadata["commanded_speeds_mps"][1])
    import jax
    import jax.numpy as jnp

    from lf2wb_jax.recording import protocol_env

    proto = P.get_protocols([protocol])[0]
    meta = rec.metadata
    seed = meta["seed"]
    env = protocol_env(policy.config.env, proto, meta["delta"], meta["terrain_type"], seed)
    zero = jnp.int32(0)
    state = env.reset_on_lane(jax.random.key(seed), zero, zero, zero, render=False)
    return float(state.info["speeds"][1])


def main(argv: list[str] | None = None) -> None:
    """Record the rollouts, pool their backward speeds by terrain, print (and write) the table."""
    p = rollout_parser(__doc__, "mixed,offset_gaps", "0.2")
    p.add_argument(
        "--settle-s", type=float, default=1.0,
        help="seconds after the switch left out (the turn-around), as evaluate --tracking does",
    )  # fmt: skip
    p.add_argument(
        "--collision", default=None,
        help="roll out with this env.control.collision instead of the run's (feet, feet_shanks, "
        "legs, all): does the walk back slow where the shanks touch (issue 16)?",
    )  # fmt: skip
    args = parse_rollout_args(p, argv)
    if not args.settle_s >= 0:
        p.error(f"--settle-s must be >= 0 s, got {args.settle_s}")
    from envs.lite3 import COLLISION_MODES

    if args.collision is not None and args.collision not in COLLISION_MODES:
        p.error(f"--collision: unknown {args.collision!r}; known {', '.join(COLLISION_MODES)}")
    enable_compilation_cache()
    from lf2wb_jax import train

    policy = train.load_policy(args.run_dir)
    if args.collision is not None:  # the same policy in another contact model
        env = policy.config.env
        env = replace(env, control=replace(env.control, collision=args.collision))
        policy = replace(policy, config=replace(policy.config, env=env))
    collision = policy.config.env.control.collision
    parts: list[P.BackwardSpeed] = []
    relative: list[P.BackwardSpeed] = []
    for label, rec, end in recorded_rollouts(policy, args):
        back = (np.arange(len(rec.phase)) < end) & (rec.phase == P.BACKWARD)
        settled = np.cumsum(rec.phase == P.BACKWARD) * rec.dt > args.settle_s
        terrain = P.terrain_behind(rec.map_true, rec.map_offsets)
        x, use = rec.base_pos[:, 0], back & settled
        part = P.backward_speed_by_terrain(x, use, terrain, rec.dt)
        parts.append(part)
        cmd = commanded_backward_speed(policy, args.protocol, rec)
        # x over the command: speeds in units of it
        relative.append(P.backward_speed_by_terrain(x / cmd, use, terrain, rec.dt))
        line = f"{label}, commanded {cmd:.2f} m/s back"
        if back.any():
            switch = int(np.argmax(back))
            line += f", walked back {x[switch - 1] - x[end - 1]:.2f} m; by the ground: "
            line += ", ".join(
                f"{n} {v:.2f} m/s ({k} steps)"
                for n, v, k in zip(part.classes, part.speed, part.steps, strict=True)
                if k
            )
        else:
            line += ", before the switch: no walk back"
        print(line, flush=True)
    title = (
        f"### Backward speed by the ground behind, {args.run_dir} ({args.protocol}; "
        f"{', '.join(args.types)}; delta {', '.join(f'{d:g}' for d in args.deltas)}; "
        f"{args.seeds} seeds each; collision {collision}; the first {args.settle_s:g} s after the "
        "switch left out; "
        f"{device_description()})"
    )
    pooled = P.pool_backward_speeds(parts), P.pool_backward_speeds(relative)
    emit(table(*pooled, title), args.out)


if __name__ == "__main__":
    main()
