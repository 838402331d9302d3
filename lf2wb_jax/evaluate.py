"""Policy evaluation in the paper's protocols (Table I) and the estimator's backward RMSE (Fig. 3).

    python -m lf2wb_jax.evaluate RUN_DIR [RUN_DIR ...] [--protocols P1,P3] [--deltas 0.2,0.8]
        [--trials N] [--p5-backward-s 20] [--durations P1=2,2] [--out-dir D]

For every protocol (forward s -> backward s) and difficulty delta, N trials (default: enough that
every cell's 95% Wilson interval is within +-5 points) run the trained policy in the env built
from the run's own config, except that the command schedule is the protocol's and the lanes are
generated at exactly each delta (`generate_terrain` with `level_deltas`; types mixed/offset gaps
as in the paper, several seeds per delta). Trials use fixed seeds that do not depend on the run,
so several runs meet the same lanes, speeds and randomised physics.

A trial succeeds when it runs the whole protocol without termination and its backward travel
reaches 90% of the commanded backward distance (`protocols.success`). Reported per cell: success
rate with its 95% interval, backward-phase body/leg collisions with the terrain, termination
causes, and the estimator's backward-phase map RMSE (pooled over steps before any fall).

Per run, in RUN_DIR/eval/: evaluation.md, evaluation.csv, evaluation_traces.npz and
evaluation_rmse.png. With several runs, also comparison.md/.csv/_traces.npz/_rmse.png in --out-dir
(default: beside the first run).
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import json
import math
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from envs import registry
from envs import terrain as terrain_lib
from envs.lite3 import CAUSES
from lf2wb_jax import protocols as P

EVAL_TERRAIN_TYPES = ("mixed", "offset_gaps")  # the paper's random mixtures of steps and gaps
EVAL_SEED = 20_240_917  # lanes and trials do not depend on the run being evaluated


@dataclasses.dataclass(frozen=True)
class EvalConfig:
    """What to evaluate: protocols, deltas, trials per cell, lanes per delta, seeds."""

    protocols: tuple[str, ...] = ("P1", "P2", "P3", "P4", "P5")
    deltas: tuple[float, ...] = P.DELTAS
    trials: int = P.trials_for_half_width(0.05)  # 381: every Wilson 95% interval within +-5 pts
    p5_backward_s: float = 30.0  # Table I's header (its text's list says 20 s)
    durations: tuple[tuple[str, float, float], ...] = ()  # (name, forward_s, backward_s) overrides
    terrain_types: tuple[str, ...] = EVAL_TERRAIN_TYPES
    lanes_per_delta: int = 8  # distinct lanes per delta (types cycled, seeds differ)
    batch: int = 512  # trials simulated at once
    seed: int = EVAL_SEED

    def __post_init__(self) -> None:
        for name in ("trials", "lanes_per_delta", "batch"):
            value = getattr(self, name)
            if not isinstance(value, int) or value < 1:
                raise ValueError(f"EvalConfig.{name} must be a positive int, got {value!r}")
        self.protocol_list()  # raises ValueError on an unknown protocol or bad durations
        P.parse_deltas(self.deltas)
        for t in self.terrain_types:
            if t not in terrain_lib.TERRAIN_TYPES:
                raise ValueError(f"EvalConfig.terrain_types: unknown type {t!r}")

    def protocol_list(self) -> list[P.Protocol]:
        """The selected protocols with their (possibly overridden) durations."""
        durations = {name: (fwd, bwd) for name, fwd, bwd in self.durations}
        return P.get_protocols(self.protocols, durations, self.p5_backward_s)


# ----------------------------------------------------------------------------------------------
# The env of one protocol


def eval_env_config(env_cfg: Any, protocol: P.Protocol, cfg: EvalConfig) -> Any:
    """The run's env config with the protocol's schedule and one level per delta of eval lanes."""
    terrain = env_cfg.terrain
    types = tuple(cfg.terrain_types[i % len(cfg.terrain_types)] for i in range(cfg.lanes_per_delta))
    speed = env_cfg.command.forward_speed[1]
    need = terrain.start_x + protocol.forward_s * speed + terrain.end_margin
    # Longer protocols than training need longer lanes; the walked part is generated the same way.
    length = max(terrain.lane_length, math.ceil(need / terrain.resolution) * terrain.resolution)
    terrain = dataclasses.replace(
        terrain,
        lane_length=round(length, 6),
        num_levels=len(cfg.deltas),
        level_deltas=tuple(float(d) for d in cfg.deltas),
        terrain_types=types,
        protocol_forward_s=max(terrain.protocol_forward_s, protocol.forward_s),
        seed=cfg.seed,
    )
    command = dataclasses.replace(
        env_cfg.command, t_forward=protocol.forward_s, t_backward=protocol.backward_s
    )
    return dataclasses.replace(env_cfg, terrain=terrain, command=command)


def make_rollout(env: Any, policy: Any, num_steps: int) -> Callable[..., dict[str, jax.Array]]:
    """Jitted (params, normaliser, keys [N], levels [N], types [N]) -> per-step records [N, T].

    No auto-reset: after a termination the trial is over (later steps are masked by `alive`).
    """

    def run(params: Any, normaliser: Any, keys: jax.Array, levels: jax.Array, types: jax.Array):
        pol = dataclasses.replace(policy, params=params, normaliser=normaliser)
        reset = jax.vmap(lambda k, lv, ty: env.reset_on_lane(k, lv, ty, jnp.int32(0), render=True))
        state = reset(keys, levels, types)
        n = keys.shape[0]

        def body(carry: tuple, t: jax.Array) -> tuple:
            state, est_state, alive = carry
            obs = state.obs
            est_state, action, out = pol.act(est_state, obs, jnp.full((n,), t == 0))
            err = out.map - obs["privileged"]["map"]
            rmse = jnp.sqrt(jnp.mean(jnp.square(err), axis=(-2, -1)))
            cmd_vx = state.info["command"][:, 0]
            phase = state.info["phase"]
            state = jax.vmap(env.step)(state, action)
            terminated = (state.done > 0) & (state.info["truncation"] == 0)
            rec = {
                "x": state.pipeline_state.qpos[:, 0],
                "terminated": terminated & alive,
                "alive": alive,  # alive when the step began (its obs and estimate are valid)
                "cmd_vx": cmd_vx,
                "phase": phase,
                "rmse": rmse,
                "collision": (state.metrics["body_collisions"] > 0) & alive,
                "cause": jnp.where(terminated & alive, state.info["termination_cause"], 0),
            }
            return (state, est_state, alive & ~terminated), rec

        init = (state, pol.estimator.initial_state(n), jnp.ones((n,), bool))
        _, recs = jax.lax.scan(body, init, jnp.arange(num_steps))
        return jax.tree.map(lambda x: jnp.swapaxes(x, 0, 1), recs)

    return jax.jit(run)


@dataclasses.dataclass
class Cell:
    """One (protocol, delta) cell of one run: per-trial outcomes and per-step RMSE traces."""

    protocol: P.Protocol
    delta: float
    forward_steps: int
    success: np.ndarray  # bool [N]
    backward_collision: np.ndarray  # bool [N]: any body/leg-terrain contact in the backward phase
    collision_steps: np.ndarray  # int [N] backward steps with contact
    causes: np.ndarray  # int [N] termination cause (0: none)
    rmse: np.ndarray  # [N, T] estimator map RMSE, NaN after a termination

    @property
    def n(self) -> int:
        """Trials in the cell."""
        return int(self.success.size)

    def rate(self) -> tuple[float, float, float]:
        """Success rate and its Wilson 95% interval, in percent."""
        k = int(self.success.sum())
        lo, hi = P.wilson_interval(k, self.n)
        return 100.0 * k / self.n, 100.0 * float(lo), 100.0 * float(hi)

    def collision_rate(self) -> float:
        """Percent of trials with a body/leg-terrain contact in the backward phase."""
        return 100.0 * float(self.backward_collision.mean())

    def backward_rmse(self) -> float:
        """Estimator map RMSE pooled over backward steps before any termination (m)."""
        return P.pooled_rmse(self.rmse[:, self.forward_steps :])


def cell_from_records(
    protocol: P.Protocol, delta: float, sched: P.Schedule, rec: dict, dt: float
) -> Cell:
    """Outcomes of one cell from the rollout records (host arrays [N, T])."""
    n_f = sched.forward_steps
    success = P.success(rec["terminated"], rec["x"], rec["cmd_vx"], n_f, dt)
    backward = np.arange(rec["x"].shape[1]) >= n_f
    coll = rec["collision"] & backward[None, :]
    rmse = np.where(rec["alive"], rec["rmse"], np.nan)
    return Cell(
        protocol,
        delta,
        n_f,
        success,
        coll.any(axis=1),
        coll.sum(axis=1),
        rec["cause"].max(axis=1),
        rmse,
    )


def evaluate_run(
    run: str | Path,
    cfg: EvalConfig,
    log: Callable[[str], None] = print,
    make_env: Callable[[str, Any], Any] | None = None,
) -> tuple[Any, list[Cell]]:
    """Evaluate one run directory (or checkpoint path) in every protocol x delta cell.

    `make_env(env_name, env_config)` builds the env (default `envs.registry.make`; tests pass a
    stand-in with the same reset_on_lane/step interface).
    """
    make_env = make_env or (lambda name, env_cfg: registry.make(name, config=env_cfg))
    from lf2wb_jax.train import load_policy

    path = Path(run)
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such run directory or checkpoint")
    try:
        policy = load_policy(path)
    except FileNotFoundError as err:
        raise FileNotFoundError(f"{path}: no complete checkpoint found ({err})") from None
    log(f"{path}: {policy.config.backbone} policy, checkpoint step {policy.step}")
    cells: list[Cell] = []
    deltas = P.parse_deltas(cfg.deltas)
    for pi, protocol in enumerate(cfg.protocol_list()):
        env_cfg = eval_env_config(policy.config.env, protocol, cfg)
        env = make_env(policy.config.run.env_name, env_cfg)
        sched = protocol.schedule(env.dt)
        rollout = make_rollout(env, policy, sched.total_steps)
        for di, delta in enumerate(deltas):
            t0 = time.perf_counter()
            key = jax.random.fold_in(jax.random.fold_in(jax.random.PRNGKey(cfg.seed), pi), di)
            keys = jax.random.split(key, cfg.trials)
            lanes = np.arange(cfg.trials) % cfg.lanes_per_delta
            recs = []
            batch = min(cfg.batch, cfg.trials)
            for s in range(0, cfg.trials, batch):
                # The last batch is padded (repeating trials) so that one compilation serves all.
                idx = np.minimum(np.arange(s, s + batch), cfg.trials - 1)
                m = min(batch, cfg.trials - s)
                out = rollout(
                    policy.params,
                    policy.normaliser,
                    keys[idx],
                    jnp.full((batch,), di, jnp.int32),
                    jnp.asarray(lanes[idx], jnp.int32),
                )
                recs.append(jax.tree.map(lambda x, m=m: np.asarray(x)[:m], out))
            rec = {k: np.concatenate([r[k] for r in recs]) for k in recs[0]}
            cell = cell_from_records(protocol, delta, sched, rec, env.dt)
            cells.append(cell)
            rate, lo, hi = cell.rate()
            log(
                f"  {protocol.label} delta={delta:g}: success {rate:.1f}% [{lo:.1f}, {hi:.1f}], "
                f"backward collisions {cell.collision_rate():.1f}%, backward RMSE "
                f"{cell.backward_rmse():.3f} m ({time.perf_counter() - t0:.1f} s)"
            )
    return policy, cells


# ----------------------------------------------------------------------------------------------
# Outputs


def _fmt_rate(cell: Cell) -> str:
    rate, lo, hi = cell.rate()
    return f"{rate:.1f} [{lo:.1f}, {hi:.1f}]"


def paper_table(rows: Sequence[tuple[str, list[Cell]]], value: Callable[[Cell], str]) -> str:
    """Markdown in Table I's layout: a row per run, columns protocol x delta."""
    first = rows[0][1]
    head = ["Estimator backbone"] + [f"{c.protocol.name} δ={c.delta:g}" for c in first]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for label, cells in rows:
        lines.append("| " + " | ".join([label, *(value(c) for c in cells)]) + " |")
    return "\n".join(lines)


def write_tables(
    out_dir: Path, stem: str, rows: Sequence[tuple[str, list[Cell]]], cfg: EvalConfig, note: str
) -> dict[str, Path]:
    """Markdown + CSV + traces + PNG for `rows` (label, cells) into out_dir/stem.*."""
    out_dir.mkdir(parents=True, exist_ok=True)
    device = jax.devices()[0].device_kind
    protocols = cfg.protocol_list()
    deltas = P.parse_deltas(cfg.deltas)
    paths = {
        "markdown": out_dir / f"{stem}.md",
        "csv": out_dir / f"{stem}.csv",
        "traces": out_dir / f"{stem}_traces.npz",
        "figure": out_dir / f"{stem}_rmse.png",
    }
    labels = ", ".join(p.label for p in protocols)
    md = [
        f"# Policy evaluation ({stem})\n",
        f"{note}Device: {device}. Protocols: {labels}. {rows[0][1][0].n} trials per cell, seed {cfg.seed}; "
        "success = no termination and backward travel >= 90% of the commanded distance. "
        "Cells: success % [95% Wilson interval].\n",
        paper_table(rows, _fmt_rate),
        "\nBackward-phase body/leg collisions with the terrain (% of trials):\n",
        paper_table(rows, lambda c: f"{c.collision_rate():.1f}"),
        "\nEstimator backward-phase map RMSE (m, before any fall):\n",
        paper_table(rows, lambda c: f"{c.backward_rmse():.3f}"),
    ]
    paths["markdown"].write_text("\n".join(md) + "\n")
    with paths["csv"].open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["run", "protocol", "forward_s", "backward_s", "delta", "trials", "successes",
                    "success_pct", "ci_low_pct", "ci_high_pct", "backward_collision_pct",
                    "mean_backward_collision_steps", "backward_rmse_m",
                    *[f"terminated_{c}" for c in CAUSES[1:]], "device"])  # fmt: skip
        for label, cells in rows:
            for c in cells:
                rate, lo, hi = c.rate()
                causes = [int((c.causes == i).sum()) for i in range(1, len(CAUSES))]
                w.writerow([label, c.protocol.name, c.protocol.forward_s, c.protocol.backward_s,
                            c.delta, c.n, int(c.success.sum()), f"{rate:.2f}", f"{lo:.2f}",
                            f"{hi:.2f}", f"{c.collision_rate():.2f}",
                            f"{c.collision_steps.mean():.2f}", f"{c.backward_rmse():.5f}",
                            *causes, device])  # fmt: skip
    traces = {
        f"{label}/{c.protocol.name}/{c.delta:g}": P.mean_trace(c.rmse[:, c.forward_steps :])
        for label, cells in rows
        for c in cells
    }
    np.savez_compressed(paths["traces"], **traces)
    P.plot_backward_traces(
        paths["figure"],
        {
            (label, c.protocol.name, c.delta): c.rmse[:, c.forward_steps :]
            for label, cells in rows
            for c in cells
        },
        protocols,
        deltas,
        [label for label, _ in rows],
        dt=0.02,
        title="Estimator map RMSE along the backward path",
    )
    return paths


def run_label(policy: Any, run: str | Path) -> str:
    """A row label: the backbone and the run directory's name."""
    return f"{policy.config.backbone} ({Path(run).resolve().name})"


def main(argv: Sequence[str] | None = None) -> dict[str, Path]:
    """Command line: evaluate one or more runs; returns the written paths (last run / comparison)."""
    ap = argparse.ArgumentParser(
        prog="python -m lf2wb_jax.evaluate", description=__doc__.split("\n")[0]
    )
    ap.add_argument("runs", nargs="+", help="run directories (or checkpoint directories)")
    ap.add_argument("--protocols", default=",".join(EvalConfig.protocols))
    ap.add_argument("--deltas", default=None, help="comma list in (0, 1] (default 0.2,0.4,0.6,0.8)")
    ap.add_argument(
        "--trials", type=int, default=None, help="trials per cell (default 381: +-5 points)"
    )
    ap.add_argument("--p5-backward-s", type=float, default=30.0)
    ap.add_argument(
        "--durations", action="append", default=[], metavar="NAME=F,B", help="e.g. P1=2,2"
    )
    ap.add_argument("--lanes-per-delta", type=int, default=None)
    ap.add_argument("--batch", type=int, default=None, help="trials simulated at once")
    ap.add_argument("--seed", type=int, default=None)
    ap.add_argument("--out-dir", type=Path, default=None, help="comparison output (several runs)")
    args = ap.parse_args(argv)
    try:
        cfg = _config_from_args(args)
        results = []
        for run in args.runs:
            policy, cells = evaluate_run(run, cfg, log=lambda s: print(s, flush=True))
            label = run_label(policy, run)
            note = f"Run: {Path(run).resolve()} (checkpoint step {policy.step}). "
            paths = write_tables(Path(run) / "eval", "evaluation", [(label, cells)], cfg, note)
            (Path(run) / "eval" / "eval_config.json").write_text(
                json.dumps(dataclasses.asdict(cfg), indent=1)
            )
            print(paths["markdown"].read_text(), flush=True)
            results.append((label, cells))
        if len(results) > 1:
            out = args.out_dir or Path(args.runs[0]).parent / "comparison"
            paths = write_tables(out, "comparison", results, cfg, "Runs side by side. ")
            print(paths["markdown"].read_text(), flush=True)
    except (ValueError, FileNotFoundError) as err:
        print(f"evaluate: error: {err}", file=sys.stderr)
        raise SystemExit(2) from None
    return paths


def _config_from_args(args: argparse.Namespace) -> EvalConfig:
    durations = []
    for item in args.durations:
        name, _, spec = item.partition("=")
        try:
            fwd, bwd = (float(v) for v in spec.split(","))
        except ValueError:
            raise ValueError(f"--durations {item!r}: expected NAME=FORWARD_S,BACKWARD_S") from None
        durations.append((name.strip(), fwd, bwd))
    kw: dict[str, Any] = {
        "protocols": tuple(n.strip() for n in args.protocols.split(",") if n.strip()),
        "p5_backward_s": args.p5_backward_s,
        "durations": tuple(durations),
    }
    if args.deltas is not None:
        kw["deltas"] = P.parse_deltas(args.deltas)
    for name in ("trials", "lanes_per_delta", "batch", "seed"):
        if getattr(args, name) is not None:
            kw[name] = getattr(args, name)
    return EvalConfig(**kw)


if __name__ == "__main__":
    main()
