"""Does a policy walk its own training lanes better than fresh lanes of the same difficulty?

    python benchmarks/training_lanes.py pretrained/deltanet      # about 20 min on a 2-core CPU
    python benchmarks/training_lanes.py RUN --level 2 --types mixed,offset_gaps --trials 64

Training's terrain is one lane per (level, type), generated once from the run's terrain seed, and
every episode starts at the same place on it: 1024 envs walk the same few obstacle layouts
thousands of times. The evaluation walks lanes of another seed. A policy that learnt the layouts
rather than to read them would walk its training lanes better than fresh ones at the same delta.
This runs P1 trials under the evaluation's rule (a thigh or torso on the ground ends a trial;
success is 90% of the commanded backward distance over seen ground) on the run's own lanes of
`--level` and `--types` (its terrain config and seed, so the very grid it trained on), on the
same grid built from other terrain seeds (`--grid-seeds`: lanes made exactly as its own were,
never walked), and on the evaluation's fresh lanes of that level's delta and the same types
(`--heldout-lanes` of them, seed `evaluate.EVAL_SEED`), and tables the three.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import jax
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks._report import emit  # noqa: E402
from envs import registry  # noqa: E402
from envs.lite3 import CAUSES  # noqa: E402
from lf2wb_jax import evaluate as E  # noqa: E402
from lf2wb_jax import protocols as P  # noqa: E402
from lf2wb_jax.jax_setup import device_description, enable_compilation_cache  # noqa: E402

THIGH = CAUSES.index("thigh_contact")


def training_lanes_cell(
    policy: Any,
    cfg: E.EvalConfig,
    level: int,
    types: Sequence[str],
    make_env: Any = None,
    terrain_seed: int | None = None,
) -> E.Cell:
    """`cfg.trials` trials of `cfg`'s first protocol on the run's own training lanes of `level`
    and `types` (its terrain grid, seed and all), under the evaluation's rule; `make_env(name,
    env_config)` as in `evaluate.evaluate_policy`. With `terrain_seed`, the same grid built
    from another seed: lanes made as the run's were, which it never walked."""
    terrain = policy.config.env.terrain
    seed = terrain.seed if terrain_seed is None else terrain_seed
    unknown = [t for t in types if t not in terrain.terrain_types]
    if unknown:
        raise ValueError(f"--types: {unknown} not among the run's {terrain.terrain_types}")
    if not 0 <= level < terrain.num_levels:
        raise ValueError(f"--level {level}: the run has levels 0-{terrain.num_levels - 1}")
    protocol = cfg.protocol_list()[0]
    env_cfg = P.protocol_env_config(
        policy.config.env, protocol, terrain.deltas, terrain.terrain_types, seed
    )
    env_cfg = E._thigh_rule(env_cfg, cfg)
    make_env = make_env or (lambda name, config: registry.make(name, config=config))
    env = make_env(policy.config.run.env_name, env_cfg)
    sched = protocol.schedule(env.dt)
    runner = E._Runner(policy, cfg, print, None)
    rollout = runner.compile(env, env_cfg, sched.total_steps, f"{protocol.label}, grid seed {seed}")
    type_ids = np.array([terrain.terrain_types.index(t) for t in types])
    lanes = type_ids[np.arange(cfg.trials) % len(type_ids)]
    key = jax.random.fold_in(jax.random.PRNGKey(cfg.seed), 1_000 + level)
    (rec,) = runner.trials(rollout, key, level, lanes)
    return E.cell_from_records(protocol, terrain.deltas[level], sched, rec, env.dt, lanes)


def pooled(cells: Sequence[E.Cell]) -> E.Cell:
    """The trials of several cells of one protocol and delta as one cell, lanes kept apart."""
    lanes = [np.asarray(c.lane) + 1_000 * i for i, c in enumerate(cells)]
    arrays = {
        f.name: np.concatenate([getattr(c, f.name) for c in cells])
        for f in dataclasses.fields(E.Cell)
        if isinstance(getattr(cells[0], f.name), np.ndarray) and f.name != "lane"
    }
    return dataclasses.replace(cells[0], lane=np.concatenate(lanes), zeroed=None, **arrays)


def row(label: str, cell: E.Cell) -> str:
    """One Markdown row: lanes, trials, success, falls, thigh ends, survivors' travel."""
    rate, lo, hi = cell.rate()
    fwd, bwd = cell.fall_rates()
    thigh = int(np.sum(cell.fell_backward & (cell.causes == THIGH)))
    survived = ~cell.fell_forward & ~cell.fell_backward
    travel = cell.backward_fraction[survived]
    median = f"{np.nanmedian(travel):.3f}" if np.isfinite(travel).any() else "n/a"
    lanes = "n/a" if cell.lane is None else str(np.unique(cell.lane).size)
    return (
        f"| {label} | {lanes} | {cell.n} | {int(cell.success.sum())} ({rate:.1f}% [{lo:.1f}, "
        f"{hi:.1f}]) | {fwd:.1f} / {bwd:.1f} | {thigh} of {int(cell.fell_backward.sum())} | "
        f"{int(survived.sum())}, {median} |"
    )


def main(argv: Sequence[str] | None = None) -> None:
    """CLI: the training lanes against fresh lanes of the same delta, one table."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run", type=Path, help="run directory or checkpoint")
    ap.add_argument("--level", type=int, default=2, help="training level (default 2)")
    ap.add_argument("--types", default="mixed,offset_gaps", help="terrain types (comma list)")
    ap.add_argument("--protocol", default="P1")
    ap.add_argument("--trials", type=int, default=64, help="trials on each side (default 64)")
    ap.add_argument("--heldout-lanes", type=int, default=32, help="fresh lanes (default 32)")
    ap.add_argument(
        "--grid-seeds", default="1,2,3,4",
        help="also the training grid built from these terrain seeds, --trials split over them "
        "(the same lane generator and start as training; '' for none)",
    )  # fmt: skip
    ap.add_argument("--out", default=None, help="also write the Markdown table here")
    args = ap.parse_args(argv)
    enable_compilation_cache()
    from lf2wb_jax.train import load_policy

    policy = load_policy(args.run)
    types = tuple(t.strip() for t in args.types.split(",") if t.strip())
    levels = policy.config.env.terrain.num_levels
    if not 1 <= args.level < levels:  # level 0 is flat ground, which the evaluation never walks
        ap.error(f"--level {args.level}: the run's curriculum has levels 1-{levels - 1} above flat")
    delta = policy.config.env.terrain.deltas[args.level]
    base = E.EvalConfig(
        protocols=(args.protocol,),
        deltas=(delta,),
        trials=args.trials,
        terrain_types=types,
        lanes_per_delta=args.heldout_lanes,
    )
    own = training_lanes_cell(policy, base, args.level, types)
    seeds = [int(x) for x in args.grid_seeds.split(",") if x.strip()]
    terrain = policy.config.env.terrain
    if terrain.seed in seeds:
        ap.error(f"--grid-seeds: {terrain.seed} is the run's own terrain seed")
    per_seed = dataclasses.replace(base, trials=max(1, -(-args.trials // max(len(seeds), 1))))
    others = [training_lanes_cell(policy, per_seed, args.level, types, None, s) for s in seeds]
    (fresh,) = E.evaluate_policy(policy, base)
    text = "\n".join(
        [
            f"# {args.run} (step {policy.step}): training lanes against fresh ones\n",
            f"Device: {device_description()}. {args.protocol}, level {args.level} (delta "
            f"{delta:.4f}), types {', '.join(types)}; the evaluation's rule (thigh or torso "
            "contact ends a trial, success at 90% of the commanded backward distance). "
            f"Training lanes: the run's own grid (terrain seed {terrain.seed}), one lane per "
            f"type; fresh: {args.heldout_lanes} lanes of seed {base.seed}. Intervals allow for "
            "the lanes (`protocols.clustered_wilson_interval`).\n",
            "| lanes | distinct lanes | trials | successes | fell going forward / walking "
            "back (%) | walks back ended on a thigh | survivors, median travel / commanded |",
            "|---|---:|---:|---:|---:|---:|---:|",
            row(f"training (seed {terrain.seed})", own),
            *(
                [row(f"the training grid of seeds {args.grid_seeds}", pooled(others))]
                if others
                else []
            ),
            row(f"fresh (seed {base.seed})", fresh),
        ]
    )
    emit(text, args.out)


if __name__ == "__main__":
    main()
