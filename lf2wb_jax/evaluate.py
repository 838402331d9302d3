"""Policy evaluation in the paper's protocols (Table I) and the estimator's backward RMSE (Fig. 3).

    python -m lf2wb_jax.evaluate RUN_DIR [RUN_DIR ...] [--protocols P1,P3] [--deltas 0.2,0.8]
        [--trials N] [--p5-backward-s 20] [--durations P1=2,2] [--out-dir D]
        [--zero-memory-at-switch] [--tracking [--tracking-settle-s 1]] [--thigh-contact-continues]

For every protocol (forward s -> backward s) and difficulty delta, N trials (default: enough that
every cell's 95% Wilson interval is within +-5 points) run the trained policy in the env built
from the run's own config, except that the command schedule is the protocol's and the lanes are
generated at exactly each delta (`generate_terrain` with `level_deltas`; types mixed/offset gaps
as in the paper, several seeds per delta). Trials use fixed seeds that do not depend on the run,
so several runs meet the same lanes, speeds and randomised physics.

A trial succeeds when it runs the whole protocol without termination and its backward travel
over the ground of its forward walk reaches 90% of the commanded backward distance
(`protocols.success`; backing onto the unseen ground behind the start does not count). Reported
per cell: success rate with its 95% interval, backward-phase body/leg collisions with the
terrain, termination causes, the estimator's backward-phase map RMSE (pooled over steps before
any fall), and where failures happen: falls going forward and walking back, and the backward
travel over the commanded distance (a policy that falls going forward has not yet been tested on
its memory). `--zero-memory-at-switch` also runs every cell's trials with the estimator state
reset to its initial state at the first backward step (any backbone), branched from the same
forward walk at the switch, and reports that beside the normal run; `--tracking` also runs each protocol on flat lanes and reports mean |v_x - v_cmd|
per phase and how much slower than commanded the robot walks (the speed shortfall).

Per run, in RUN_DIR/eval/ (one run: --out-dir if given): evaluation.md, evaluation.csv,
evaluation_trials.csv (one row per trial: outcome, end step, positions), evaluation_traces.npz
(the mean map RMSE and, under lag/, the mean backward lag against time since the switch),
evaluation_rmse.png and evaluation_lag.png (commanded minus walked backward distance: where
the walk back loses the distance the success rule asks for), and evaluation_tracking.csv with
--tracking (an older one is removed without it). With several runs, also
comparison.md/.csv/_trials.csv/_traces.npz/_rmse.png/_lag.png in
--out-dir (default: beside the first run). The command says where it writes before it starts,
shows a progress bar over the rollout batches, announces each compile, and lists the files it
wrote at the end.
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
from tqdm.auto import tqdm

from envs import registry
from envs import terrain as terrain_lib
from envs.lite3 import CAUSES
from lf2wb_jax import cli
from lf2wb_jax import protocols as P
from lf2wb_jax.jax_setup import enable_compilation_cache

EVAL_TERRAIN_TYPES = ("mixed", "offset_gaps")  # the paper's random mixtures of steps and gaps
EVAL_SEED = 20_240_917  # lanes and trials do not depend on the run being evaluated
# Seconds after the switch at which the report gives the backward lag (and at the phase's end):
# the turn-around is over by the first, the second shows whether the lag keeps growing.
LAG_AT_S: tuple[float, ...] = (1.0, 3.0)


@dataclasses.dataclass(frozen=True)
class EvalConfig:
    """What to evaluate: protocols, deltas, trials per cell, lanes per delta, seeds."""

    protocols: tuple[str, ...] = ("P1", "P2", "P3", "P4", "P5")
    deltas: tuple[float, ...] = P.DELTAS
    trials: int = P.trials_for_half_width(0.05)  # 381: every Wilson 95% interval within +-5 pts
    p5_backward_s: float = 30.0  # Table I's header (its text's list says 20 s)
    durations: tuple[tuple[str, float, float], ...] = ()  # (name, forward_s, backward_s) overrides
    terrain_types: tuple[str, ...] = EVAL_TERRAIN_TYPES
    # Distinct lanes per delta (types cycled, seeds differ). Trials of a lane share its terrain
    # (the interval allows for it, `Cell.rate`); 32 rather than session 30's 8 cost the same
    # on the CPU (the ray casts and MJX's heightfield collider read only cells near the robot).
    lanes_per_delta: int = 32
    batch: int = 512  # trials simulated at once
    seed: int = EVAL_SEED
    # Also run every cell with the estimator state zeroed at the forward->backward switch (the
    # memory ablation): the same trials, branched at the switch from the same forward walk
    # (`make_rollout`'s `paired_at`), reported beside the normal run.
    zero_memory_at_switch: bool = False
    # Also run `trials` trials of each protocol on flat lanes and report velocity tracking.
    tracking: bool = False
    tracking_settle_s: float = 1.0  # s at the start of each phase left out of the tracking error
    # False (`--thigh-contact-continues`) is a diagnostic: a thigh touching the ground no longer
    # ends a trial, so success then allows thigh contacts (the reports say so). It tells how many
    # trials a thigh alone ends, which training (no thigh terminations) does not see.
    thigh_contact_ends: bool = True

    def __post_init__(self) -> None:
        for name in ("trials", "lanes_per_delta", "batch"):
            value = getattr(self, name)
            if not isinstance(value, int) or value < 1:
                raise ValueError(f"EvalConfig.{name} must be a positive int, got {value!r}")
        if not (self.tracking_settle_s >= 0 and math.isfinite(self.tracking_settle_s)):
            raise ValueError(
                f"EvalConfig.tracking_settle_s must be >= 0 s, got {self.tracking_settle_s!r}"
            )
        shortest = min(min(p.forward_s, p.backward_s) for p in self.protocol_list())
        if self.tracking and self.tracking_settle_s >= shortest:
            raise ValueError(
                f"EvalConfig.tracking_settle_s={self.tracking_settle_s} s leaves nothing to "
                f"measure of a {shortest:g} s phase"
            )
        self.protocol_list()  # raises ValueError on an unknown protocol or bad durations
        P.parse_deltas(self.deltas)
        for t in self.terrain_types:
            if t not in terrain_lib.TERRAIN_TYPES:
                raise ValueError(f"EvalConfig.terrain_types: unknown type {t!r}")

    def protocol_list(self) -> list[P.Protocol]:
        """The selected protocols with their (possibly overridden) durations."""
        durations = {name: (fwd, bwd) for name, fwd, bwd in self.durations}
        return P.get_protocols(self.protocols, durations, self.p5_backward_s)

    @property
    def batches_per_cell(self) -> int:
        """Rollout calls per (protocol, delta) cell: ceil(trials / batch)."""
        return -(-self.trials // min(self.batch, self.trials))

    @property
    def runs_per_protocol(self) -> int:
        """Rollout sets of `trials` trials per protocol: one per delta (the memory-zeroed arm, if
        on, rides in the same rollout from the switch on), plus one on flat lanes with tracking."""
        return len(P.parse_deltas(self.deltas)) + int(self.tracking)

    def planned_batches(self) -> int:
        """Rollout calls of one run with these settings (the progress bar's total)."""
        return len(self.protocol_list()) * self.runs_per_protocol * self.batches_per_cell

    def planned_env_steps(self) -> int:
        """Env steps of one run with these settings (every trial runs its whole protocol; the
        memory-zeroed arm adds each trial's backward phase once more)."""
        total = 0
        for p in self.protocol_list():
            steps = round((p.forward_s + p.backward_s) / P.CONTROL_DT) * self.runs_per_protocol
            if self.zero_memory_at_switch:
                steps += round(p.backward_s / P.CONTROL_DT) * len(P.parse_deltas(self.deltas))
            total += steps
        return total * self.trials


# ----------------------------------------------------------------------------------------------
# The env of one protocol


def eval_env_config(env_cfg: Any, protocol: P.Protocol, cfg: EvalConfig) -> Any:
    """The run's env config with the protocol's schedule and one level per delta of eval lanes."""
    types = tuple(cfg.terrain_types[i % len(cfg.terrain_types)] for i in range(cfg.lanes_per_delta))
    return _thigh_rule(P.protocol_env_config(env_cfg, protocol, cfg.deltas, types, cfg.seed), cfg)


def _thigh_rule(env_cfg: Any, cfg: EvalConfig) -> Any:
    """A protocol's env config with thigh contacts not ending a trial where `cfg` says so."""
    if cfg.thigh_contact_ends:
        return env_cfg
    episode = dataclasses.replace(env_cfg.episode, thigh_contact_terminates=False)
    return dataclasses.replace(env_cfg, episode=episode)


def _trial_step(env: Any, pol: Any, fresh: Any, zero_at: jax.Array) -> Callable:
    """One step of a batch of trials as a scan body: carry (state, est_state, alive) [N, ...],
    x = the step index t; returns the new carry and the step's records [N]."""

    def body(carry: tuple, t: jax.Array) -> tuple:
        state, est_state, alive = carry
        n = alive.shape[0]
        obs = state.obs
        est_state = jax.tree.map(lambda z, s: jnp.where(t == zero_at, z, s), fresh, est_state)
        est_state, action, out = pol.act(est_state, obs, jnp.full((n,), t == 0))
        err = out.map - obs["privileged"]["map"]
        rmse = jnp.sqrt(jnp.mean(jnp.square(err), axis=(-2, -1)))
        cmd_vx = state.info["command"][:, 0]
        phase = state.info["phase"]
        state = jax.vmap(env.step)(state, action)
        terminated = (state.done > 0) & (state.info["truncation"] == 0)
        rec = {
            "x": state.pipeline_state.qpos[:, 0],
            "vx": state.obs["privileged"]["base_vel"][:, 0],  # torso frame, after the step
            "terminated": terminated & alive,
            "alive": alive,  # alive when the step began (its obs and estimate are valid)
            "cmd_vx": cmd_vx,
            "phase": phase,
            "rmse": rmse,
            "collision": (state.metrics["body_collisions"] > 0) & alive,
            "cause": jnp.where(terminated & alive, state.info["termination_cause"], 0),
        }
        return (state, est_state, alive & ~terminated), rec

    return body


def _reset_trials(env: Any, pol: Any, keys: jax.Array, levels: jax.Array, types: jax.Array):
    """The scan's initial carry for trials on the given lanes, and the fresh estimator state."""
    reset = jax.vmap(lambda k, lv, ty: env.reset_on_lane(k, lv, ty, jnp.int32(0), render=True))
    fresh = pol.estimator.initial_state(keys.shape[0])
    return (reset(keys, levels, types), fresh, jnp.ones((keys.shape[0],), bool)), fresh


def _batch_major(tree: Any) -> Any:
    """Scan records [T, N, ...] as [N, T, ...]."""
    return jax.tree.map(lambda x: jnp.swapaxes(x, 0, 1), tree)


def make_rollout(
    env: Any, policy: Any, num_steps: int, paired_at: int | None = None
) -> Callable[..., dict[str, jax.Array]]:
    """Jitted (params, normaliser, keys [N], levels [N], types [N], zero_at []) -> per-step
    records [N, T].

    No auto-reset: after a termination the trial is over (later steps are masked by `alive`).
    At step `zero_at` (int32; -1: never) the estimator state is replaced by its initial state
    before the step is acted on: the memory ablation, for any backbone.

    With `paired_at` (a static step) the records are [2N, T] and `zero_at` is ignored: rows
    0..N-1 keep the memory, rows N..2N-1 are the same trials with the estimator state zeroed at
    step `paired_at`. Both arms share one forward walk: the steps before it run once and the
    state there is copied, so the ablation is paired on the same walk. Rerunning the trial with
    `zero_at` instead is paired only where the simulation is deterministic: on a GPU (H200,
    session 26) the two forward walks drifted apart (median 0.14 m at the switch, some trials
    falling in one arm only), which made the arms two samples, not one walk.
    """
    if paired_at is not None and not 0 < paired_at < num_steps:
        raise ValueError(f"switch step {paired_at} must be inside the rollout's 1..{num_steps - 1}")

    def run(
        params: Any,
        normaliser: Any,
        keys: jax.Array,
        levels: jax.Array,
        types: jax.Array,
        zero_at: jax.Array,
    ) -> dict[str, jax.Array]:
        pol = dataclasses.replace(policy, params=params, normaliser=normaliser)
        init, fresh = _reset_trials(env, pol, keys, levels, types)
        if paired_at is None:
            _, recs = jax.lax.scan(
                _trial_step(env, pol, fresh, zero_at), init, jnp.arange(num_steps)
            )
            return _batch_major(recs)
        never = jnp.int32(-1)
        carry, forward = jax.lax.scan(
            _trial_step(env, pol, fresh, never), init, jnp.arange(paired_at)
        )
        both = lambda a, b: jnp.concatenate([a, b], axis=0)  # noqa: E731
        twice = lambda tree: jax.tree.map(lambda x: both(x, x), tree)  # noqa: E731
        state, est_state, alive = carry
        # The second copy forgets the forward walk.
        arms = (twice(state), jax.tree.map(both, est_state, fresh), twice(alive))
        _, backward = jax.lax.scan(
            _trial_step(env, pol, twice(fresh), never), arms, jnp.arange(paired_at, num_steps)
        )
        return jax.tree.map(
            lambda f, b: jnp.concatenate([f, b], axis=1),
            twice(_batch_major(forward)),
            _batch_major(backward),
        )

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
    fell_forward: np.ndarray  # bool [N]: terminated in the forward phase (never walked back)
    fell_backward: np.ndarray  # bool [N]: terminated in the backward phase
    # float [N]: backward travel up to the end of the trial (or its fall) over the commanded
    # backward distance; NaN for a trial that fell before the switch, where no backward distance
    # was commanded, or where the fall left a non-finite position (a physics blow-up)
    backward_fraction: np.ndarray
    # bool [N]: walked back more than protocols.SEEN_MARGIN_M behind where its forward walk
    # began, onto ground the camera never saw (success does not count that travel)
    past_start: np.ndarray
    # float [N, 4] base x along the lane (m): after the first step, rearmost in the forward
    # phase up to the trial's end, at the switch (NaN for a trial that fell before it), where
    # the trial ended; int [N] that end step; float [N] the commanded
    # backward distance (m). Written per trial (stem_trials.csv), so a later rule can re-score.
    x_marks: np.ndarray
    end_step: np.ndarray
    commanded_backward: np.ndarray
    zeroed: Cell | None = None  # the same trials with the memory zeroed at the switch, if run
    # int [N]: the lane each trial ran on (trials of a lane share its terrain), or None where
    # the trials are independent; the success interval then allows for the lanes' clustering
    lane: np.ndarray | None = None
    # float [N, T_b] m: commanded minus walked backward distance after each backward step
    # (`protocols.backward_lag`), NaN from a trial's fall on; None where not recorded
    lag: np.ndarray | None = None

    @property
    def n(self) -> int:
        """Trials in the cell."""
        return int(self.success.size)

    def rate(self) -> tuple[float, float, float]:
        """Success rate and its 95% interval, in percent: Wilson's, at the effective sample size
        of the lanes' clustering where `lane` is set (`protocols.clustered_wilson_interval`)."""
        k = int(self.success.sum())
        if self.lane is None:
            lo, hi = P.wilson_interval(k, self.n)
        else:
            lo, hi = P.clustered_wilson_interval(self.success, self.lane)
        return 100.0 * k / self.n, 100.0 * float(lo), 100.0 * float(hi)

    def design_effect(self) -> float:
        """How much the lanes' clustering inflates the success rate's variance (1: none)."""
        return 1.0 if self.lane is None else P.design_effect(self.success, self.lane)

    def collision_rate(self) -> float:
        """Percent of trials with a body/leg-terrain contact in the backward phase."""
        return 100.0 * float(self.backward_collision.mean())

    def backward_rmse(self) -> float:
        """Estimator map RMSE pooled over backward steps before any termination (m)."""
        return P.pooled_rmse(self.rmse[:, self.forward_steps :])

    def fall_rates(self) -> tuple[float, float]:
        """Percent of trials that fell (or made a forbidden contact) going forward, walking back."""
        return 100.0 * float(self.fell_forward.mean()), 100.0 * float(self.fell_backward.mean())

    def past_start_rate(self) -> float:
        """Percent of all trials that backed onto the unseen ground behind their start."""
        return 100.0 * float(self.past_start.mean())

    def lag_medians(
        self, seconds: Sequence[float] = LAG_AT_S, dt: float = P.CONTROL_DT
    ) -> list[float]:
        """Median backward lag (m) over the trials still walking `seconds` after the switch,
        then at the phase's last step over the survivors (a trial that falls on that step has
        not survived); NaN past the phase or with none left."""
        if self.lag is None:
            return [float("nan")] * (len(seconds) + 1)
        n_b = self.lag.shape[1]
        survived = ~self.fell_forward & ~self.fell_backward
        # Entry k is the lag after k + 1 backward steps, so t seconds is entry t / dt - 1.
        cols = [
            self.lag[:, k] if 0 <= (k := round(t / dt) - 1) < n_b else np.array([np.nan])
            for t in seconds
        ] + [np.where(survived, self.lag[:, -1], np.nan)]
        return [
            float(np.median(c[np.isfinite(c)])) if np.isfinite(c).any() else float("nan")
            for c in cols
        ]

    def mean_backward_fraction(self) -> float:
        """Mean backward travel / commanded distance over the trials that reached the switch."""
        reached = self.backward_fraction[~self.fell_forward]
        return float(np.nanmean(reached)) if np.isfinite(reached).any() else float("nan")


def _trial_end(terminated: np.ndarray) -> np.ndarray:
    """Where each trial ended, int [N] from terminated bool [N, T]: its terminating step (x is
    recorded after that step), else the last step."""
    return np.where(terminated.any(axis=1), terminated.argmax(axis=1), terminated.shape[1] - 1)


def _backward_fraction(
    travel: np.ndarray, commanded: np.ndarray, fell_forward: np.ndarray
) -> np.ndarray:
    """Backward travel over the commanded backward distance, [N] (both m); NaN for a trial that
    fell before the switch or was commanded no distance."""
    return np.where(fell_forward | (commanded <= 0), np.nan, travel / np.maximum(commanded, 1e-9))


def cell_from_records(
    protocol: P.Protocol,
    delta: float,
    sched: P.Schedule,
    rec: dict,
    dt: float,
    lanes: np.ndarray | None = None,
) -> Cell:
    """Outcomes of one cell from the rollout records (host arrays [N, T]); `lanes` int [N] the
    lane of each trial (None: independent trials)."""
    n_f = sched.forward_steps
    terminated = np.asarray(rec["terminated"], bool)
    success = P.success(terminated, rec["x"], rec["cmd_vx"], n_f, dt)
    backward = np.arange(rec["x"].shape[1]) >= n_f
    coll = rec["collision"] & backward[None, :]
    rmse = np.where(rec["alive"], rec["rmse"], np.nan)
    fell_forward = terminated[:, :n_f].any(axis=1)
    x = np.asarray(rec["x"], np.float64)
    last = _trial_end(terminated)
    travelled = P.backward_travel(rec["x"], n_f, end=last)
    seen = P.seen_backward_travel(rec["x"], n_f, end=last)
    commanded = P.commanded_backward_distance(rec["cmd_vx"], n_f, dt)
    return Cell(
        protocol,
        delta,
        n_f,
        success,
        coll.any(axis=1),
        coll.sum(axis=1),
        rec["cause"].max(axis=1),
        rmse,
        fell_forward,
        terminated[:, n_f:].any(axis=1),
        _backward_fraction(travelled, commanded, fell_forward),
        ~fell_forward & (seen < travelled),
        np.stack(
            [
                x[:, 0],
                np.nanmin(np.where(np.arange(x.shape[1]) <= last[:, None], x, np.nan)[:, :n_f], 1),
                np.where(fell_forward, np.nan, x[:, n_f - 1]),  # a fallen robot has no switch
                np.take_along_axis(x, last[:, None], axis=1)[:, 0],
            ],
            axis=1,
        ),
        last,
        commanded,
        lane=None if lanes is None else np.asarray(lanes, np.int64),
        lag=np.where(rec["alive"][:, n_f:], P.backward_lag(x, rec["cmd_vx"], n_f, dt), np.nan),
    )


@dataclasses.dataclass
class Tracking:
    """Velocity tracking of one protocol on flat lanes: per-trial mean |v_x - v_cmd| (m/s) per
    phase over the steps after `settle_s` of each phase, before any termination."""

    protocol: P.Protocol
    settle_s: float
    forward_error: np.ndarray  # [N] m/s, NaN for a trial with no such step
    backward_error: np.ndarray  # [N] m/s
    terminated: np.ndarray  # bool [N]
    # [N] m/s over the same steps: the mean of |v_cmd| - sign(v_cmd) v_x, how much slower than
    # commanded the robot walks (negative: faster). The error says how far off, this which way:
    # a backward shortfall of 10% of the command leaves a trial short of success's 90% travel.
    forward_shortfall: np.ndarray
    backward_shortfall: np.ndarray
    # float [N]: the backward travel over seen ground up to the end of the trial (or its fall)
    # over the commanded backward distance (NaN where it fell going forward or none was
    # commanded); bool [N]: the success rule applied to these flat trials, the ceiling the 90%
    # travel bar alone sets with no terrain to fall at (the switch's turn-around counts here,
    # unlike in the speeds above)
    backward_fraction: np.ndarray
    success: np.ndarray

    @property
    def n(self) -> int:
        """Trials."""
        return int(self.terminated.size)

    @staticmethod
    def _stats(err: np.ndarray) -> tuple[float, float, int]:
        ok = err[np.isfinite(err)]
        if not ok.size:
            return float("nan"), float("nan"), 0
        return float(ok.mean()), float(ok.std(ddof=1)) if ok.size > 1 else 0.0, int(ok.size)

    def forward(self) -> tuple[float, float, int]:
        """Forward phase: (mean over trials, standard deviation across trials, trials counted)."""
        return self._stats(self.forward_error)

    def backward(self) -> tuple[float, float, int]:
        """Backward phase: (mean over trials, standard deviation across trials, trials counted)."""
        return self._stats(self.backward_error)

    def shortfalls(self) -> tuple[tuple[float, float, int], tuple[float, float, int]]:
        """Forward and backward speed shortfall (m/s): (mean, sd across trials, trials) each."""
        return self._stats(self.forward_shortfall), self._stats(self.backward_shortfall)

    def flat_success(self) -> tuple[float, float]:
        """Percent of the flat trials that pass the success rule, and the median backward
        fraction over the trials where it is finite (NaN if none is)."""
        ok = self.backward_fraction[np.isfinite(self.backward_fraction)]
        median = float(np.median(ok)) if ok.size else float("nan")
        return 100.0 * float(np.mean(self.success)), median


def tracking_from_records(
    protocol: P.Protocol, sched: P.Schedule, rec: dict, settle_s: float
) -> Tracking:
    """Per-trial tracking errors from the rollout records (host arrays [N, T]: vx and cmd_vx in
    m/s, x in m, alive and terminated bool); the first `settle_s` seconds of each phase are left
    out of the speeds. The backward fraction ends at a trial's fall, as `cell_from_records`'s."""
    vx = rec["vx"].astype(np.float64)
    err = np.abs(vx - rec["cmd_vx"])
    short = np.abs(rec["cmd_vx"]) - np.sign(rec["cmd_vx"]) * vx
    t = np.arange(err.shape[1])
    settle = round(settle_s / sched.dt)
    n_f = sched.forward_steps
    valid = rec["alive"] & ~rec["terminated"]  # a step that ends in a fall measures nothing

    def phase_mean(values: np.ndarray, mask: np.ndarray) -> np.ndarray:
        m = valid & mask[None, :]
        count = m.sum(axis=1)
        with np.errstate(invalid="ignore"):
            return np.where(
                count > 0, np.where(m, values, 0.0).sum(axis=1) / np.maximum(count, 1), np.nan
            )

    forward = (t >= settle) & (t < n_f)
    backward = t >= n_f + settle
    terminated = np.asarray(rec["terminated"], bool)
    commanded = P.commanded_backward_distance(rec["cmd_vx"], n_f, sched.dt)
    seen = P.seen_backward_travel(rec["x"], n_f, end=_trial_end(terminated))
    fraction = _backward_fraction(seen, commanded, terminated[:, :n_f].any(axis=1))
    return Tracking(
        protocol,
        settle_s,
        phase_mean(err, forward),
        phase_mean(err, backward),
        rec["terminated"].any(axis=1),
        phase_mean(short, forward),
        phase_mean(short, backward),
        fraction,
        P.success(terminated, rec["x"], rec["cmd_vx"], n_f, sched.dt),
    )


# What the first compile of a rollout takes, for the message before it: measured on a 2-core CPU
# for the tiny preset (37 s for P1); on a GPU a guess from the paper-preset update's 68.5 s
# (docs/benchmarks.md). Later protocols of the same run quote the last compile measured.
_COMPILE_GUESS_S = {"cpu": 40.0, "gpu": 60.0}


# Compiled rollouts by `rollout_key`, shared by the runs of one evaluation (`main`): runs of one
# architecture in one protocol need one compile, not one each. The persistent compilation cache
# does not serve this: a second lowering of the same rollout in one process differs from the
# first (CPU, session 30: two copies of one checkpoint wrote two cache entries, 58 and 66 s), and
# on a GPU each extra run of an arms comparison cost its own 57-70 s compile (session 29).
Compiled = dict[str, Callable[..., dict[str, jax.Array]]]

# PPO fields the deployed policy's step reads (`train.LoadedPolicy.act`); the rest is learning.
_ACT_PPO_FIELDS = ("normalize_observations", "obs_clip", "depth_dtype")


def rollout_key(policy: Any, env_cfg: Any, steps: int, switch: int | None, batch: int) -> str:
    """What a compiled rollout depends on besides its arguments (JSON): the env's config but its
    curriculum (trials reset on given lanes, `reset_on_lane`, so the curriculum's rules never
    enter a rollout: arms that differ only there share one compile), the networks' configs, the
    PPO fields the policy's step reads, the parameters' shapes, the length, switch and batch."""
    from lf2wb_jax.config import to_dict

    env = {k: v for k, v in to_dict(env_cfg).items() if k != "curriculum"}
    c = policy.config
    shapes = jax.tree.map(lambda x: f"{jnp.dtype(x.dtype)}{list(x.shape)}", policy.params)
    key = {
        "env_name": c.run.env_name,
        "env": env,
        "backbone": c.backbone,
        "estimator": to_dict(c.estimator),
        "policy": to_dict(c.policy),
        "ppo": {k: getattr(c.ppo, k) for k in _ACT_PPO_FIELDS},
        "params": [str(jax.tree.structure(shapes)), jax.tree.leaves(shapes)],
        "steps": steps,
        "switch": switch,
        "batch": batch,
    }
    return json.dumps(key, sort_keys=True, default=str)


class _Runner:
    """Runs batches of trials through compiled rollouts: prints before each compile, advances
    the progress bar per batch. One per evaluated policy; `compiled` (shared between runs) keeps
    the rollouts it compiled for the next run of the same key."""

    def __init__(
        self,
        policy: Any,
        cfg: EvalConfig,
        log: Callable[[str], None],
        progress: Any,
        compiled: Compiled | None = None,
    ) -> None:
        self.policy, self.cfg, self.log, self.progress = policy, cfg, log, progress
        self.compiled = {} if compiled is None else compiled
        self.batch = min(cfg.batch, cfg.trials)
        platform = jax.devices()[0].platform
        self.compile_guess = _COMPILE_GUESS_S.get(platform, _COMPILE_GUESS_S["gpu"])

    def compile(
        self, env: Any, env_cfg: Any, steps: int, what: str, switch: int | None = None
    ) -> Callable[..., dict[str, jax.Array]]:
        """The rollout of `steps` steps in `env` (built from `env_cfg`), compiled for one batch
        (with a message), or the one an earlier run of the same `rollout_key` compiled; with
        `switch`, the paired rollout whose second arm zeroes the memory there."""
        b, pol = self.batch, self.policy
        key = rollout_key(pol, env_cfg, steps, switch, b)
        if key in self.compiled:
            self.log(f"  the rollout of {what}: compiled for an earlier run of this architecture")
            return self.compiled[key]
        args = (
            pol.params,
            pol.normaliser,
            jax.random.split(jax.random.PRNGKey(0), b),
            jnp.zeros((b,), jnp.int32),
            jnp.zeros((b,), jnp.int32),
            jnp.int32(-1),
        )
        paired = "" if switch is None else f", twice that from the switch at step {switch}"
        self.log(
            f"  compiling the rollout of {what} ({steps} steps x {b} trials{paired}), about "
            f"{self.compile_guess:.0f} s on first run (seconds once cached)"
        )
        t0 = time.perf_counter()
        compiled = make_rollout(env, pol, steps, switch).lower(*args).compile()
        self.compile_guess = max(time.perf_counter() - t0, 1.0)
        self.log(f"  compiled in {time.perf_counter() - t0:.1f} s")
        self.compiled[key] = compiled
        return compiled

    def trials(
        self,
        rollout: Callable[..., dict[str, jax.Array]],
        key: jax.Array,
        level: int,
        lanes: np.ndarray,
        zero_at: int = -1,
        label: str = "",
        arms: int = 1,
    ) -> list[dict[str, np.ndarray]]:
        """`cfg.trials` trials (keys split from `key`) on lane `lanes[i]` of `level`: records
        [N, T] per arm (`arms` = 2 for a paired rollout's [2 x batch] rows: memory, zeroed)."""
        cfg, b, pol = self.cfg, self.batch, self.policy
        keys = jax.random.split(key, cfg.trials)
        recs = []
        for s in range(0, cfg.trials, b):
            # The last batch is padded (repeating trials) so that one compilation serves all.
            idx = np.minimum(np.arange(s, s + b), cfg.trials - 1)
            m = min(b, cfg.trials - s)
            out = rollout(
                pol.params,
                pol.normaliser,
                keys[idx],
                jnp.full((b,), level, jnp.int32),
                jnp.asarray(lanes[idx], jnp.int32),
                jnp.int32(zero_at),
            )
            out = jax.tree.map(np.asarray, out)
            rows = jax.tree.leaves(out)[0].shape[0]
            if rows != arms * b:
                raise ValueError(f"the rollout gave {rows} rows for {arms} arm(s) x {b} trials")
            recs.append([{k: v[a * b : a * b + m] for k, v in out.items()} for a in range(arms)])
            if self.progress is not None:
                self.progress.set_postfix_str(label, refresh=False)
                self.progress.update(1)
        return [
            {k: np.concatenate([r[a][k] for r in recs]) for k in recs[0][a]} for a in range(arms)
        ]


def _default_make_env(name: str, env_cfg: Any) -> Any:
    return registry.make(name, config=env_cfg)


def evaluate_run(
    run: str | Path,
    cfg: EvalConfig,
    log: Callable[[str], None] = print,
    make_env: Callable[[str, Any], Any] | None = None,
    progress: Any = None,
    compiled: Compiled | None = None,
) -> tuple[Any, list[Cell]]:
    """Evaluate one run directory (or checkpoint path) in every protocol x delta cell.

    `make_env(env_name, env_config)` builds the env (default `envs.registry.make`; tests pass a
    stand-in with the same reset_on_lane/step interface); `compiled` as in `evaluate_policy`.
    """
    from lf2wb_jax.train import load_policy

    path = Path(run)
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such run directory or checkpoint")
    try:
        policy = load_policy(path)
    except FileNotFoundError as err:
        raise FileNotFoundError(f"{path}: {err}") from None  # err names the checkpoint dir
    log(f"{path}: {policy.config.backbone} policy, checkpoint step {policy.step}")
    return policy, evaluate_policy(policy, cfg, log, make_env, progress, compiled)


def evaluate_policy(
    policy: Any,
    cfg: EvalConfig,
    log: Callable[[str], None] = print,
    make_env: Callable[[str, Any], Any] | None = None,
    progress: Any = None,
    compiled: Compiled | None = None,
) -> list[Cell]:
    """Every protocol x delta cell of a loaded policy (`train.LoadedPolicy`), in that order;
    with `cfg.zero_memory_at_switch` each cell also holds the ablation's outcomes (`Cell.zeroed`).

    `progress` (a tqdm bar or None) advances by one per rollout batch. `compiled` (a dict shared
    by the runs of one evaluation, with one `make_env`) reuses the rollouts earlier runs of the
    same `rollout_key` compiled and keeps this run's.
    """
    make_env = make_env or _default_make_env
    runner = _Runner(policy, cfg, log, progress, compiled)
    cells: list[Cell] = []
    deltas = P.parse_deltas(cfg.deltas)
    lanes = np.arange(cfg.trials) % cfg.lanes_per_delta
    for pi, protocol in enumerate(cfg.protocol_list()):
        env_cfg = eval_env_config(policy.config.env, protocol, cfg)
        env = make_env(policy.config.run.env_name, env_cfg)
        sched = protocol.schedule(env.dt)
        # With the ablation both arms run in one rollout that branches at the switch.
        switch = sched.forward_steps if cfg.zero_memory_at_switch else None
        rollout = runner.compile(env, env_cfg, sched.total_steps, protocol.label, switch)
        for di, delta in enumerate(deltas):
            t0 = time.perf_counter()
            key = jax.random.fold_in(jax.random.fold_in(jax.random.PRNGKey(cfg.seed), pi), di)
            label = f"{protocol.name} δ={delta:g}"
            recs = runner.trials(
                rollout, key, di, lanes, label=label, arms=1 + (switch is not None)
            )
            cell = cell_from_records(protocol, delta, sched, recs[0], env.dt, lanes)
            rate, lo, hi = cell.rate()
            fell_fwd, fell_bwd = cell.fall_rates()
            line = (
                f"  {protocol.label} delta={delta:g}: success {rate:.1f}% [{lo:.1f}, {hi:.1f}], "
                f"backward collisions {cell.collision_rate():.1f}%, backward RMSE "
                f"{cell.backward_rmse():.3f} m, fell going forward {fell_fwd:.1f}% / walking "
                f"back {fell_bwd:.1f}%, backed past the start {cell.past_start_rate():.1f}%"
            )
            if cfg.zero_memory_at_switch:
                cell.zeroed = cell_from_records(protocol, delta, sched, recs[1], env.dt, lanes)
                z_rate, _, _ = cell.zeroed.rate()
                line += (
                    f"; memory zeroed at the switch: success {z_rate:.1f}%, backward RMSE "
                    f"{cell.zeroed.backward_rmse():.3f} m"
                )
            cells.append(cell)
            log(f"{line} ({time.perf_counter() - t0:.1f} s)")
    return cells


def evaluate_tracking(
    policy: Any,
    cfg: EvalConfig,
    log: Callable[[str], None] = print,
    make_env: Callable[[str, Any], Any] | None = None,
    progress: Any = None,
    compiled: Compiled | None = None,
) -> list[Tracking]:
    """Velocity tracking of a loaded policy in each protocol on flat lanes: `cfg.trials` trials
    per protocol, mean |v_x - v_cmd| per phase (torso-frame forward velocity, m/s); `compiled`
    as in `evaluate_policy`."""
    make_env = make_env or _default_make_env
    runner = _Runner(policy, cfg, log, progress, compiled)
    out: list[Tracking] = []
    lanes = np.zeros(cfg.trials, np.int64)
    for pi, protocol in enumerate(cfg.protocol_list()):
        flat = P.protocol_env_config(policy.config.env, protocol, (0.0,), ("flat",), cfg.seed)
        env_cfg = _thigh_rule(flat, cfg)
        env = make_env(policy.config.run.env_name, env_cfg)
        sched = protocol.schedule(env.dt)
        what = f"{protocol.label} on flat lanes"
        rollout = runner.compile(env, env_cfg, sched.total_steps, what)
        key = jax.random.fold_in(jax.random.fold_in(jax.random.PRNGKey(cfg.seed), pi), 10_000)
        label = f"{protocol.name} flat (tracking)"
        (rec,) = runner.trials(rollout, key, 0, lanes, label=label)
        tr = tracking_from_records(protocol, sched, rec, cfg.tracking_settle_s)
        (fm, fs, _), (bm, bs, _) = tr.forward(), tr.backward()
        (fsh, _, _), (bsh, _, _) = tr.shortfalls()
        log(
            f"  {protocol.label} flat: |v_x - v_cmd| forward {fm:.3f} ± {fs:.3f} m/s, "
            f"backward {bm:.3f} ± {bs:.3f} m/s; slower than commanded by {fsh:.3f} / {bsh:.3f} "
            f"m/s ({int(tr.terminated.sum())} of {tr.n} terminated)"
        )
        out.append(tr)
    return out


# ----------------------------------------------------------------------------------------------
# Outputs


def _fmt_rate(cell: Cell) -> str:
    rate, lo, hi = cell.rate()
    return f"{rate:.1f} [{lo:.1f}, {hi:.1f}]"


def paired_successes(cell: Cell, by_lane: bool = False) -> tuple[int, int, float]:
    """(trials that succeed with the memory only, with it zeroed only, two-sided p) of a cell
    with its ablation: the arms share each trial's forward walk, so the discordant trials are
    what the memory changed. p is the exact sign test's over trials, or with `by_lane` the
    sign-flip test over the cell's lanes (`protocols.clustered_sign_test`), which allows for
    the trials of a lane sharing its terrain."""
    if cell.zeroed is None:
        raise ValueError("paired_successes: the cell has no memory-zeroed arm")
    kept, zeroed = np.asarray(cell.success, bool), np.asarray(cell.zeroed.success, bool)
    return _paired(kept, zeroed, cell, by_lane)


def paired_survival(cell: Cell, by_lane: bool = False) -> tuple[int, int, float]:
    """(trials that reached the switch and survive the walk back with the memory only, with it
    zeroed only, two-sided p as in `paired_successes`) of a cell with its ablation. Survival
    ignores the 90% travel bar: it counts the falls the memory prevents, which a more careful,
    slower walk back can hide from the success rate (session 27: 33 against 16 trials,
    p = 0.021, on the H100 at step 353 of the lineage, where the successes were 4 against 8)."""
    return _paired(*_survivors(cell)[1:], cell, by_lane)


def _survivors(cell: Cell) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(reached the switch, survived the walk back with the memory, with it zeroed), bool [N]
    each, of a cell with its ablation."""
    if cell.zeroed is None:
        raise ValueError("paired_survival: the cell has no memory-zeroed arm")
    reached = ~np.asarray(cell.fell_forward, bool)  # the same in both arms: one forward walk
    kept = reached & ~np.asarray(cell.fell_backward, bool)
    zeroed = reached & ~np.asarray(cell.zeroed.fell_backward, bool)
    return reached, kept, zeroed


def _paired(
    kept: np.ndarray, zeroed: np.ndarray, cell: Cell, by_lane: bool
) -> tuple[int, int, float]:
    """(True in kept only, True in zeroed only, two-sided p) of two bool [N] of `cell`."""
    a, b, p = P.sign_test(kept, zeroed)
    if by_lane:
        lane = getattr(cell, "lane", None)
        if lane is None:
            raise ValueError("by_lane: the cell's trials carry no lanes (Cell.lane is None)")
        p = P.clustered_sign_test(kept, zeroed, lane)
    return a, b, p


def _fmt_p(cell: Cell, paired: Callable[..., tuple[int, int, float]]) -> str:
    """'p = ...' of a paired count, and the lanes' p where the cell's trials carry lanes."""
    _, _, p = paired(cell)
    if getattr(cell, "lane", None) is None:
        return f"p = {p:.2g}"
    return f"p = {p:.2g}; by lane {paired(cell, by_lane=True)[2]:.2g}"


def _fmt_paired(cell: Cell) -> str:
    a, b, _ = paired_successes(cell)
    return f"{a} / {b} ({_fmt_p(cell, paired_successes)})"


def _fmt_survival(cell: Cell) -> str:
    a, b, _ = paired_survival(cell)
    reached, kept, zeroed = (int(np.sum(m)) for m in _survivors(cell))
    return f"{kept} / {zeroed} of {reached}; {a} / {b} ({_fmt_p(cell, paired_survival)})"


def _fmt_where(cell: Cell) -> str:
    fwd, bwd = cell.fall_rates()
    return (
        f"{fwd:.1f} / {bwd:.1f} / {cell.mean_backward_fraction():.2f} / "
        f"{cell.past_start_rate():.1f}"
    )


def _from_switch(lag: np.ndarray) -> np.ndarray:
    """[N, T_b] lag -> [N, T_b + 1] with the switch's 0 in front (NaN for an all-NaN trial)."""
    start = np.where(np.isnan(lag).all(axis=1, keepdims=True), np.nan, 0.0)
    return np.concatenate([start, lag], axis=1)


def _fmt_lag(cell: Cell) -> str:
    return " / ".join("n/a" if math.isnan(v) else f"{v:.2f}" for v in cell.lag_medians())


def _fmt_mean_sd(stats: tuple[float, float, int]) -> str:
    mean, sd, _ = stats
    return "n/a" if math.isnan(mean) else f"{mean:.3f} ± {sd:.3f}"


def paper_table(rows: Sequence[tuple[str, list[Cell]]], value: Callable[[Cell], str]) -> str:
    """Markdown in Table I's layout: a row per run, columns protocol x delta."""
    first = rows[0][1]
    head = ["Estimator backbone"] + [f"{c.protocol.name} δ={c.delta:g}" for c in first]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for label, cells in rows:
        lines.append("| " + " | ".join([label, *(value(c) for c in cells)]) + " |")
    return "\n".join(lines)


def tracking_table(rows: Sequence[tuple[str, list[Tracking]]]) -> str:
    """Markdown: a row per run and protocol, mean ± sd across trials of |v_x - v_cmd| per phase."""
    head = ["Estimator backbone", "protocol", "trials", "terminated",
            "forward |v_x - v_cmd| (m/s)", "backward |v_x - v_cmd| (m/s)",
            "forward shortfall (m/s)", "backward shortfall (m/s)",
            "flat success %", "backward travel / commanded (median)"]  # fmt: skip
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for label, tracks in rows:
        for t in tracks:
            short_f, short_b = t.shortfalls()
            flat_rate, flat_fraction = t.flat_success()
            cols = [label, t.protocol.label, str(t.n), str(int(t.terminated.sum())),
                    _fmt_mean_sd(t.forward()), _fmt_mean_sd(t.backward()),
                    _fmt_mean_sd(short_f), _fmt_mean_sd(short_b), f"{flat_rate:.1f}",
                    f"{flat_fraction:.3f}"]  # fmt: skip
            lines.append("| " + " | ".join(cols) + " |")
    return "\n".join(lines)


def write_tables(
    out_dir: Path,
    stem: str,
    rows: Sequence[tuple[str, list[Cell]]],
    cfg: EvalConfig,
    note: str,
    tracking: Sequence[tuple[str, list[Tracking]]] = (),
) -> dict[str, Path]:
    """Markdown + CSV + traces + PNG for `rows` (label, cells) into out_dir/stem.*; with
    `tracking` (label, results) also its table in the Markdown and stem_tracking.csv."""
    out_dir.mkdir(parents=True, exist_ok=True)
    device = jax.devices()[0].device_kind
    protocols = cfg.protocol_list()
    deltas = P.parse_deltas(cfg.deltas)
    paths = {
        "markdown": out_dir / f"{stem}.md",
        "csv": out_dir / f"{stem}.csv",
        "trials_csv": out_dir / f"{stem}_trials.csv",
        "traces": out_dir / f"{stem}_traces.npz",
        "figure": out_dir / f"{stem}_rmse.png",
        "lag_figure": out_dir / f"{stem}_lag.png",
    }
    # The lag with its zero at the switch in front, so that entry k is k steps after it, as the
    # RMSE traces' entry k is (a trial that never reached the switch stays NaN throughout).
    lags = {
        (label, c.protocol.name, c.delta): None if c.lag is None else _from_switch(c.lag)
        for label, cells in rows
        for c in cells
    }
    has_lag = all(v is not None for v in lags.values())
    if not has_lag:
        paths.pop("lag_figure")
    labels = ", ".join(p.label for p in protocols)
    title = rows[0][0] if len(rows) == 1 else f"{len(rows)} runs side by side"
    md = [
        f"# Policy evaluation: {title}\n",
        f"{note}Device: {device}. Protocols: {labels}. {rows[0][1][0].n} trials per cell, seed {cfg.seed}; "
        "success = no termination and backward travel over the ground of the forward walk >= 90% "
        "of the commanded distance. "
        + (
            ""
            if cfg.thigh_contact_ends
            else "Thigh contacts do not end a trial here (--thigh-contact-continues, a "
            "diagnostic): success allows them. "
        )
        + "Cells: success % [95% interval]. Trials on one lane share its terrain, so the "
        f"interval is Wilson's at the effective number of trials ({cfg.lanes_per_delta} lanes a "
        "delta; `protocols.clustered_wilson_interval`), wider than the independent trials' "
        "where lanes differ; the CSV gives each cell's design effect.\n",
        paper_table(rows, _fmt_rate),
        "\nBackward-phase body/leg collisions with the terrain (% of trials):\n",
        paper_table(rows, lambda c: f"{c.collision_rate():.1f}"),
        "\nEstimator backward-phase map RMSE (m, before any fall):\n",
        paper_table(rows, lambda c: f"{c.backward_rmse():.3f}"),
        "\nWhere trials end: % of all trials ended by a fall or a forbidden contact going "
        "forward / walking back, the backward travel up to the end of the trial (or its "
        "fall) over the commanded backward distance, mean over the trials that reached the "
        "switch, successes included, and the % of all trials that backed onto the unseen ground "
        "behind their start (travel that success does not count):\n",
        paper_table(rows, _fmt_where),
        "\nWhere the walk back loses its distance: the commanded minus the walked backward "
        "distance (m; `protocols.backward_lag`), median over the trials still walking "
        + " / ".join(f"{t:g} s" for t in LAG_AT_S)
        + " after the switch, then at the phase's end (the survivors')"
        + (f"; {paths['lag_figure'].name} plots the mean against time" if has_lag else "")
        + ":\n",
        paper_table(rows, _fmt_lag),
    ]
    zeroed = all(c.zeroed is not None for _, cells in rows for c in cells)
    if zeroed:
        md += [
            "\n## Memory zeroed at the forward->backward switch\n",
            "The same trials with the estimator state reset to its initial state at the first "
            "backward step (`--zero-memory-at-switch`): what the memory of the forward walk is "
            "worth. Success % [95% interval, as above]:\n",
            paper_table(rows, lambda c: _fmt_rate(c.zeroed)),
            "\nEstimator backward-phase map RMSE with the memory zeroed (m, before any fall):\n",
            paper_table(rows, lambda c: f"{c.zeroed.backward_rmse():.3f}"),
            "\nPaired: trials that succeed with the memory only / with it zeroed only (both arms "
            "walk each trial's forward phase once), and the two-sided p of the sign test over "
            "trials, then by lane: the sign-flip test over lanes "
            "(`protocols.clustered_sign_test`), which allows for the trials of a lane sharing "
            "its terrain, as the intervals do:\n",
            paper_table(rows, _fmt_paired),
            "\nPaired survival of the walk back, the 90% travel bar left out: of the trials that "
            "reached the switch, those that survive the backward phase with the memory / with it "
            "zeroed; then the trials that survive with the memory only / with it zeroed only, "
            "and the two-sided p's as above:\n",
            paper_table(rows, _fmt_survival),
        ]
    if tracking:
        md += [
            "\n## Velocity tracking on flat lanes\n",
            f"Mean over the steps of each phase of |v_x - v_cmd| (torso-frame forward velocity "
            f"against the command, m/s), leaving out the first {cfg.tracking_settle_s:g} s of each "
            f"phase and any step after a fall; mean ± standard deviation across {cfg.trials} "
            "trials (`--tracking`). The shortfall is the mean of |v_cmd| - sign(v_cmd) v_x over "
            "the same steps: how much slower than commanded it walks (negative: faster). The "
            "last two columns apply the success rule to these flat trials, the switch's "
            "turn-around included: what the 90% travel bar alone leaves of the success rate.\n",
            tracking_table(tracking),
        ]
    paths["markdown"].write_text("\n".join(md) + "\n")
    with paths["csv"].open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["run", "protocol", "forward_s", "backward_s", "delta", "trials", "successes",
                    "success_pct", "ci_low_pct", "ci_high_pct", "backward_collision_pct",
                    "mean_backward_collision_steps", "backward_rmse_m",
                    *[f"terminated_{c}" for c in CAUSES[1:]], "fell_forward_pct",
                    "fell_backward_pct", "mean_backward_fraction", "past_start_pct",
                    "zeroed_successes",
                    "zeroed_success_pct", "zeroed_ci_low_pct", "zeroed_ci_high_pct",
                    "zeroed_backward_rmse_m", "zeroed_fell_backward_pct",
                    "paired_memory_only", "paired_zeroed_only", "paired_p",
                    "survived_memory_only", "survived_zeroed_only", "survived_p",
                    "design_effect", "zeroed_design_effect", "paired_p_lanes",
                    "survived_p_lanes", *[f"lag_{t:g}s_m" for t in LAG_AT_S], "lag_end_m",
                    "device"])  # fmt: skip
        for label, cells in rows:
            for c in cells:
                rate, lo, hi = c.rate()
                causes = [int((c.causes == i).sum()) for i in range(1, len(CAUSES))]
                z = [""] * 12
                z_deff = "" if c.zeroed is None else f"{c.zeroed.design_effect():.3f}"
                lane_p = ["", ""]
                if c.zeroed is not None and c.lane is not None:
                    lane_p = [f"{paired_successes(c, by_lane=True)[2]:.4g}",
                              f"{paired_survival(c, by_lane=True)[2]:.4g}"]  # fmt: skip
                if c.zeroed is not None:
                    z_rate, z_lo, z_hi = c.zeroed.rate()
                    pa, pb, pp = paired_successes(c)
                    sa, sb, sp = paired_survival(c)
                    z = [int(c.zeroed.success.sum()), f"{z_rate:.2f}", f"{z_lo:.2f}",
                         f"{z_hi:.2f}", f"{c.zeroed.backward_rmse():.5f}",
                         f"{c.zeroed.fall_rates()[1]:.2f}", pa, pb, f"{pp:.4g}", sa, sb,
                         f"{sp:.4g}"]  # fmt: skip
                w.writerow([label, c.protocol.name, c.protocol.forward_s, c.protocol.backward_s,
                            c.delta, c.n, int(c.success.sum()), f"{rate:.2f}", f"{lo:.2f}",
                            f"{hi:.2f}", f"{c.collision_rate():.2f}",
                            f"{c.collision_steps.mean():.2f}", f"{c.backward_rmse():.5f}",
                            *causes, *[f"{v:.2f}" for v in c.fall_rates()],
                            f"{c.mean_backward_fraction():.4f}", f"{c.past_start_rate():.2f}",
                            *z, f"{c.design_effect():.3f}", z_deff, *lane_p,
                            *[f"{v:.4f}" for v in c.lag_medians()], device])  # fmt: skip
    # An earlier evaluation's tracking table would otherwise sit beside tables it does not match.
    (out_dir / f"{stem}_tracking.csv").unlink(missing_ok=True)
    if tracking:
        paths["tracking_csv"] = out_dir / f"{stem}_tracking.csv"
        with paths["tracking_csv"].open("w", newline="") as f:
            w = csv.writer(f)
            w.writerow(["run", "protocol", "forward_s", "backward_s", "trials", "terminated",
                        "settle_s", "forward_mean_mps", "forward_sd_mps", "forward_trials",
                        "backward_mean_mps", "backward_sd_mps", "backward_trials",
                        "forward_shortfall_mps", "backward_shortfall_mps",
                        "flat_success_pct", "median_backward_fraction", "device"])  # fmt: skip
            for label, tracks in tracking:
                for t in tracks:
                    (fm, fs, fn), (bm, bs, bn) = t.forward(), t.backward()
                    (fsh, _, _), (bsh, _, _) = t.shortfalls()
                    flat_rate, flat_fraction = t.flat_success()
                    w.writerow([label, t.protocol.name, t.protocol.forward_s,
                                t.protocol.backward_s, t.n, int(t.terminated.sum()), t.settle_s,
                                f"{fm:.5f}", f"{fs:.5f}", fn, f"{bm:.5f}", f"{bs:.5f}", bn,
                                f"{fsh:.5f}", f"{bsh:.5f}", f"{flat_rate:.2f}",
                                f"{flat_fraction:.4f}", device])  # fmt: skip
    write_trials(paths["trials_csv"], rows)
    traces = {
        f"{label}/{c.protocol.name}/{c.delta:g}": P.mean_trace(c.rmse[:, c.forward_steps :])
        for label, cells in rows
        for c in cells
    }
    traces.update(
        {
            f"lag/{label}/{name}/{delta:g}": P.mean_trace(lag)
            for (label, name, delta), lag in lags.items()
            if lag is not None
        }
    )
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
    if has_lag:
        P.plot_backward_traces(
            paths["lag_figure"],
            lags,
            protocols,
            deltas,
            [label for label, _ in rows],
            dt=0.02,
            title="Commanded minus walked backward distance (mean over the trials still walking)",
            ylabel="backward lag (m)",
        )
    return paths


def write_trials(path: Path, rows: Sequence[tuple[str, list[Cell]]]) -> None:
    """One CSV row per trial (and arm: "memory", or "zeroed" with --zero-memory-at-switch): its
    outcome, termination, end step and positions (m), enough to re-score it by another rule."""
    with path.open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["run", "protocol", "delta", "arm", "trial", "success", "cause", "end_step",
                    "x_first", "x_rear_forward", "x_switch", "x_end",
                    "commanded_backward_m", "backward_collision_steps", "lane"])  # fmt: skip
        for label, cells in rows:
            for c in cells:
                for arm, cell in (("memory", c), ("zeroed", c.zeroed)):
                    if cell is None:
                        continue
                    for i in range(cell.n):
                        w.writerow([label, c.protocol.name, c.delta, arm, i,
                                    int(cell.success[i]), CAUSES[int(cell.causes[i])],
                                    int(cell.end_step[i]),
                                    *[f"{v:.4f}" for v in cell.x_marks[i]],
                                    f"{cell.commanded_backward[i]:.4f}",
                                    int(cell.collision_steps[i]),
                                    "" if cell.lane is None else int(cell.lane[i])])  # fmt: skip


PROG = "evaluate"
# Above this many env steps a CPU evaluation takes long enough to suggest smaller options.
CPU_HINT_ENV_STEPS = 200_000
QUICK_OPTIONS = "--trials 20 --protocols P1 --deltas 0.2"


def run_label(policy: Any, run: str | Path) -> str:
    """A row label: the backbone and the run directory's name."""
    return f"{policy.config.backbone} ({Path(run).resolve().name})"


def _count(n: int, noun: str) -> str:
    return f"{n} {noun}" + ("" if n == 1 else "s")


def _plan_lines(
    cfg: EvalConfig, runs: Sequence[Path], outs: Sequence[Path], comparison: Path | None
) -> list[str]:
    """What main prints before any work: the size of the job, where it writes, and (on a CPU,
    for a large job) the options that make it small."""
    protocols, deltas = cfg.protocol_list(), P.parse_deltas(cfg.deltas)
    extras = [
        name
        for name, on in (("memory zeroed at the switch", cfg.zero_memory_at_switch),
                         ("tracking on flat lanes", cfg.tracking))
        if on
    ]  # fmt: skip
    lines = [
        f"evaluate: {_count(len(runs), 'run')} x {_count(len(protocols), 'protocol')} x "
        f"{_count(len(deltas), 'delta')} x {_count(cfg.trials, 'trial')}"
        + (f", plus {' and '.join(extras)}" if extras else "")
        + f" = {cfg.planned_env_steps() * len(runs):,} env steps"
    ]
    for run, out in zip(runs, outs, strict=True):
        lines.append(f"  results of {run} go to {out}/ (evaluation.md, .csv, ...)")
    if comparison is not None:
        lines.append(f"  the runs side by side go to {comparison}/ (comparison.md, .csv, ...)")
    if not cfg.thigh_contact_ends:
        lines.append(
            "  a diagnostic: thigh contacts do not end a trial (--thigh-contact-continues), so "
            "success allows them"
        )
    if jax.devices()[0].platform == "cpu" and cfg.planned_env_steps() > CPU_HINT_ENV_STEPS:
        lines.append(
            "  on a CPU this takes a long time; for a first look pass fewer trials, protocols "
            f"or deltas, e.g. {QUICK_OPTIONS}"
        )
    return lines


def main(argv: Sequence[str] | None = None) -> dict[str, Path]:
    """Command line: evaluate one or more runs; returns the written paths (last run / comparison)."""
    ap = argparse.ArgumentParser(
        prog="python -m lf2wb_jax.evaluate", description=__doc__.split("\n")[0]
    )
    ap.add_argument("runs", nargs="+", help="run directories (or checkpoint directories)")
    ap.add_argument(
        "--protocols",
        default=",".join(EvalConfig.protocols),
        help="comma list of P1-P5 (and names given --durations); default %(default)s",
    )
    ap.add_argument("--deltas", default=None, help="comma list in (0, 1] (default 0.2,0.4,0.6,0.8)")
    ap.add_argument(
        "--trials", type=int, default=None, help="trials per cell (default 381: +-5 points)"
    )
    ap.add_argument(
        "--p5-backward-s",
        type=float,
        default=30.0,
        help="P5's backward seconds: %(default)s as Table I's header (the paper's text says 20)",
    )
    ap.add_argument(
        "--durations",
        action="append",
        default=[],
        metavar="NAME=F,B",
        help="forward and backward seconds of a protocol (repeatable), e.g. P1=2,2",
    )
    ap.add_argument(
        "--lanes-per-delta",
        type=int,
        default=None,
        help=f"distinct lanes per delta, types cycled (default {EvalConfig.lanes_per_delta})",
    )
    ap.add_argument(
        "--batch",
        type=int,
        default=None,
        help=f"trials simulated at once (default {EvalConfig.batch})",
    )
    ap.add_argument(
        "--seed",
        type=int,
        default=None,
        help=f"seed of the trials' lanes, speeds and physics (default {EvalConfig.seed}, "
        "not one used in training)",
    )
    ap.add_argument(
        "--zero-memory-at-switch",
        action="store_true",
        help="also run every cell with the estimator state zeroed at the forward->backward "
        "switch, reported beside the normal run",
    )
    ap.add_argument(
        "--tracking",
        action="store_true",
        help="also run each protocol on flat lanes and report mean |v_x - v_cmd| and the speed "
        "shortfall (|v_cmd| - sign(v_cmd) v_x) per phase",
    )
    ap.add_argument(
        "--tracking-settle-s",
        type=float,
        default=None,
        help="seconds at the start of each phase left out of the tracking error (default 1)",
    )
    ap.add_argument(
        "--thigh-contact-continues",
        action="store_true",
        help="a diagnostic: a thigh touching the ground does not end a trial (training's rule), "
        "so success allows thigh contacts; says how many trials a thigh alone ends",
    )
    ap.add_argument(
        "--out-dir",
        type=Path,
        default=None,
        help="one run: where its evaluation.* go (default RUN_DIR/eval); several runs: where "
        "comparison.* go (default beside the first run; each run's own tables in RUN_DIR/eval)",
    )
    args = ap.parse_args(argv)
    try:
        cfg = _config_from_args(args)
    except ValueError as err:
        cli.fail(PROG, str(err))
    runs = [Path(r) for r in args.runs]
    comparison = (args.out_dir or runs[0].parent / "comparison") if len(runs) > 1 else None
    run_out = [args.out_dir if len(runs) == 1 and args.out_dir else r / "eval" for r in runs]
    # Every run is loaded before any is evaluated: a bad directory costs seconds, not the
    # minutes spent on the runs before it.
    policies = [cli.load_policy_or_exit(PROG, run) for run in runs]
    for line in _plan_lines(cfg, runs, run_out, comparison):
        print(line, flush=True)
    enable_compilation_cache()
    results, tracked, written = [], [], []
    compiled: Compiled = {}  # runs of one architecture share their rollouts' compiles
    for run, out, policy in zip(runs, run_out, policies, strict=True):
        label = run_label(policy, run)
        with tqdm(total=cfg.planned_batches(), desc=label, unit="batch", dynamic_ncols=True) as bar:
            log = lambda s: tqdm.write(s, file=sys.stdout)
            log(f"{run}: {policy.config.backbone} policy, checkpoint step {policy.step}")
            try:
                cells = evaluate_policy(policy, cfg, log, progress=bar, compiled=compiled)
                tracking = (
                    evaluate_tracking(policy, cfg, log, progress=bar, compiled=compiled)
                    if cfg.tracking
                    else []
                )
            except ValueError as err:
                bar.close()
                cli.fail(PROG, f"{run}: {err}")
        note = f"Run: {run.resolve()} (checkpoint step {policy.step}). "
        track_rows = [(label, tracking)] if cfg.tracking else []
        paths = write_tables(out, "evaluation", [(label, cells)], cfg, note, track_rows)
        (out / "eval_config.json").write_text(json.dumps(dataclasses.asdict(cfg), indent=1))
        print(paths["markdown"].read_text(), flush=True)
        results.append((label, cells))
        tracked += track_rows
        written += [*paths.values(), out / "eval_config.json"]
    if comparison is not None:
        paths = write_tables(comparison, "comparison", results, cfg, "Runs side by side. ", tracked)
        print(paths["markdown"].read_text(), flush=True)
        written += list(paths.values())
    print("evaluate: wrote\n" + "\n".join(f"  {p}" for p in written), flush=True)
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
        "zero_memory_at_switch": args.zero_memory_at_switch,
        "tracking": args.tracking,
        "thigh_contact_ends": not args.thigh_contact_continues,
    }
    if args.deltas is not None:
        kw["deltas"] = P.parse_deltas(args.deltas)
    for name in ("trials", "lanes_per_delta", "batch", "seed", "tracking_settle_s"):
        if getattr(args, name) is not None:
            kw[name] = getattr(args, name)
    return EvalConfig(**kw)


if __name__ == "__main__":
    main()
