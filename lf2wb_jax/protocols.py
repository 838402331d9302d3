"""The paper's forward/backward evaluation protocols, the success function and their statistics.

Everything here is small, pure and host-side (NumPy): the schedules are consumed by `scripted.py`,
`memory_bench.py` and `evaluate.py`, the statistics by their tables, and a protocol's env config
(`protocol_env_config`) by `evaluate.py` and the viewer's `recording.py` alike. One protocol is a forward
phase of `forward_s` seconds followed by a backward phase of `backward_s` seconds along the same
lane, without turning (paper, Sec. IV-A). Step `t` of a rollout is in the backward phase exactly
when `t >= forward_steps` (plus `pause_steps` where a protocol stands still between the phases: the
memory benchmark's "robot that waits").
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

# The paper's difficulty levels (Table I columns).
DELTAS: tuple[float, ...] = (0.2, 0.4, 0.6, 0.8)
# Success needs the backward travel to reach this fraction of the commanded backward distance.
SUCCESS_FRACTION = 0.9
# Two-sided 95% normal quantile, Phi^-1(0.975).
Z_95 = 1.959963984540054
CONTROL_DT = 0.02  # seconds; the env's 50 Hz control step
# Phase codes per step (Schedule.phase, scripted.Pose.phase).
FORWARD, BACKWARD, STANDING = 0, 1, 2


@dataclasses.dataclass(frozen=True)
class Protocol:
    """One forward -> backward schedule: `forward_s` seconds forward, then `backward_s` back;
    `pause_s` seconds standing still between the two (0 in the paper's protocols)."""

    name: str
    forward_s: float
    backward_s: float
    pause_s: float = 0.0

    def __post_init__(self) -> None:
        if not self.name:
            raise ValueError(f"Protocol.name must be non-empty, got {self.name!r}")
        if not (self.forward_s > 0 and math.isfinite(self.forward_s)):
            raise ValueError(f"Protocol.forward_s must be > 0, got {self.forward_s!r}")
        if not (self.backward_s > 0 and math.isfinite(self.backward_s)):
            raise ValueError(f"Protocol.backward_s must be > 0, got {self.backward_s!r}")
        if not (self.pause_s >= 0 and math.isfinite(self.pause_s)):
            raise ValueError(f"Protocol.pause_s must be >= 0, got {self.pause_s!r}")

    @property
    def label(self) -> str:
        """Header in the paper's style, e.g. 'P1 (F10s->B10s)', or 'P1 (F10s->S5s->B10s)' with a
        5 s pause."""
        pause = f"S{self.pause_s:g}s->" if self.pause_s else ""
        return f"{self.name} (F{self.forward_s:g}s->{pause}B{self.backward_s:g}s)"

    def with_pause(self, pause_s: float) -> Protocol:
        """This protocol with `pause_s` seconds of standing still before the backward phase,
        named e.g. 'P1_pause5' (the name unchanged for a pause of 0)."""
        name = self.name if pause_s == 0 else f"{self.name}_pause{pause_s:g}"
        return Protocol(name, self.forward_s, self.backward_s, float(pause_s))

    def schedule(self, dt: float = CONTROL_DT) -> Schedule:
        """The protocol in control steps of `dt` seconds."""
        return Schedule.from_protocol(self, dt)


def _steps(seconds: float, dt: float, what: str, allow_zero: bool = False) -> int:
    """Whole control steps in `seconds`; refuses durations that are not a multiple of `dt`."""
    n = round(seconds / dt)
    if n < (0 if allow_zero else 1) or abs(n * dt - seconds) > 1e-6 * max(1.0, seconds):
        kind = "non-negative" if allow_zero else "positive"
        raise ValueError(f"{what}={seconds!r} s is not a {kind} multiple of dt={dt!r} s")
    return n


@dataclasses.dataclass(frozen=True)
class Schedule:
    """A protocol in control steps: steps [0, forward_steps) forward, then pause_steps standing
    still, then backward_steps back (from step `backward_start`)."""

    protocol: Protocol
    dt: float
    forward_steps: int
    backward_steps: int
    pause_steps: int = 0

    @classmethod
    def from_protocol(cls, protocol: Protocol, dt: float = CONTROL_DT) -> Schedule:
        """Convert seconds to steps (every duration must be a multiple of `dt`)."""
        if not dt > 0:
            raise ValueError(f"Schedule.dt must be > 0, got {dt!r}")
        return cls(
            protocol,
            dt,
            _steps(protocol.forward_s, dt, f"{protocol.name}.forward_s"),
            _steps(protocol.backward_s, dt, f"{protocol.name}.backward_s"),
            _steps(protocol.pause_s, dt, f"{protocol.name}.pause_s", allow_zero=True),
        )

    @property
    def backward_start(self) -> int:
        """First step of the backward phase (after the forward phase and the pause)."""
        return self.forward_steps + self.pause_steps

    @property
    def total_steps(self) -> int:
        """Length of the whole rollout in control steps."""
        return self.forward_steps + self.pause_steps + self.backward_steps

    def phase(self, t: np.ndarray | int) -> np.ndarray:
        """Phase of step(s) `t` (int, any shape; jnp arrays too): int32 FORWARD (0), BACKWARD
        (1) or STANDING (2, the pause)."""
        t = np.asarray(t) if isinstance(t, int) else t
        backward = (t >= self.backward_start).astype(np.int32)
        standing = (t >= self.forward_steps) & (t < self.backward_start)
        return backward + STANDING * standing.astype(np.int32)

    def phases(self) -> np.ndarray:
        """Phase of every step, int32 [total_steps]."""
        return self.phase(np.arange(self.total_steps))

    def commanded_vx(self, forward_speed: float, backward_speed: float) -> np.ndarray:
        """Commanded body-x velocity per step, m/s [total_steps]: +forward, 0 while standing, then
        -backward speed."""
        if forward_speed < 0 or backward_speed < 0:
            raise ValueError(
                f"speeds are magnitudes, got forward={forward_speed!r} backward={backward_speed!r}"
            )
        speed = {FORWARD: forward_speed, BACKWARD: -backward_speed, STANDING: 0.0}
        phases = self.phases()
        return np.select([phases == k for k in speed], list(speed.values())).astype(np.float32)


def paper_protocols(p5_backward_s: float = 30.0) -> dict[str, Protocol]:
    """P1-P5 in seconds. P5's backward time is 30 s in Table I's header, 20 s in the text's list."""
    return {
        "P1": Protocol("P1", 10.0, 10.0),
        "P2": Protocol("P2", 20.0, 10.0),
        "P3": Protocol("P3", 20.0, 20.0),
        "P4": Protocol("P4", 30.0, 10.0),
        "P5": Protocol("P5", 30.0, p5_backward_s),
    }


PROTOCOLS: Mapping[str, Protocol] = paper_protocols()


def get_protocols(
    names: str | Iterable[str] | None = None,
    durations: Mapping[str, tuple[float, float]] | None = None,
    p5_backward_s: float = 30.0,
) -> list[Protocol]:
    """Select protocols by name ('P1,P3' or a list; None = all five), durations overridable.

    `durations` maps a name to (forward_s, backward_s); a name not in P1-P5 is allowed only there,
    which defines a custom protocol.
    """
    table = paper_protocols(p5_backward_s)

    def key(name: str) -> str:  # p1 and P1 are the paper's P1
        return name.upper() if name.upper() in table else name

    overridden = []
    for name, (fwd, bwd) in (durations or {}).items():
        table[key(name)] = Protocol(key(name), float(fwd), float(bwd))
        overridden.append(key(name))
    if names is None:
        return list(table.values())
    if isinstance(names, str):
        names = [n.strip() for n in names.split(",") if n.strip()]
    out = []
    for name in names:
        if key(name) not in table:
            raise ValueError(f"unknown protocol {name!r}; known: {', '.join(table)}")
        out.append(table[key(name)])
    if not out:
        raise ValueError("no protocol selected")
    unused = [n for n in overridden if n not in {p.name for p in out}]
    if unused:
        raise ValueError(
            f"durations given for {', '.join(unused)}, which is not among the selected protocols "
            f"({', '.join(p.name for p in out)})"
        )
    return out


def protocol_env_config(
    env_cfg: Any,
    protocol: Protocol,
    deltas: Sequence[float],
    terrain_types: Sequence[str],
    seed: int,
) -> Any:
    """A run's `EnvConfig` for one protocol: the protocol's command schedule and one level per
    delta (lanes of `terrain_types`, seed `seed`), lanes lengthened to hold the forward phase.

    The one place that builds a protocol's env, for evaluation and for the viewer's recordings:
    a protocol's forward phase is often longer than training's, and its lane must hold it at the
    top forward speed (`envs.terrain.check_lane_fits`). Only `lane_length` grows; the walked part
    of a lane is generated exactly as in training. A thigh on the ground ends a trial (a failure)
    whatever the run trained with: success means no torso or thigh contact.
    """
    terrain = env_cfg.terrain
    speed = max(env_cfg.command.forward_speed[1], terrain.max_forward_speed)
    need = terrain.start_x + protocol.forward_s * speed + terrain.end_margin
    length = max(terrain.lane_length, math.ceil(need / terrain.resolution) * terrain.resolution)
    terrain = dataclasses.replace(
        terrain,
        lane_length=round(length, 6),
        num_levels=len(deltas),
        level_deltas=tuple(float(d) for d in deltas),
        terrain_types=tuple(terrain_types),
        protocol_forward_s=max(terrain.protocol_forward_s, protocol.forward_s),
        seed=seed,
        variants=1,  # an evaluation's lanes are its own: one per (delta, lane) it asks for
    )
    # A protocol's phases are its own, whatever lengths the run trained with.
    command = dataclasses.replace(
        env_cfg.command,
        t_forward=protocol.forward_s,
        t_backward=protocol.backward_s,
        t_forward_max=None,
        t_backward_max=None,
    )
    episode = dataclasses.replace(env_cfg.episode, thigh_contact_terminates=True)
    return dataclasses.replace(env_cfg, terrain=terrain, command=command, episode=episode)


def parse_deltas(deltas: str | Sequence[float] | None) -> tuple[float, ...]:
    """Difficulty levels from '0.2,0.4' or a sequence (None = the paper's four); each in (0, 1]."""
    if deltas is None:
        return DELTAS
    if isinstance(deltas, str):
        deltas = [d for d in deltas.split(",") if d.strip()]
    try:
        out = tuple(float(d) for d in deltas)
    except ValueError:
        raise ValueError(f"difficulty deltas must be numbers in (0, 1], got {deltas!r}") from None
    if not out:
        raise ValueError("no difficulty delta selected")
    for d in out:
        if not 0.0 < d <= 1.0:
            raise ValueError(f"difficulty delta must be in (0, 1], got {d!r}")
    return out


# ----------------------------------------------------------------------------- success


# Ground behind the first recorded base position that still counts as walked on: the robot
# stood on it at the start (the hind hips are 0.17 m behind the base, the feet a little further).
SEEN_MARGIN_M = 0.25


def backward_travel(x: np.ndarray, forward_steps: int, end: np.ndarray | None = None) -> np.ndarray:
    """Distance travelled backward, metres [...]: x at the end of the forward phase minus x at
    step `end` (int [...], e.g. a trial's terminating step; default the last step).

    `x` [..., T] is the base position along the lane's forward axis *after* each step, so
    `x[..., forward_steps - 1]` is where the backward phase begins.
    """
    x = np.asarray(x, np.float64)
    if end is None:
        return x[..., forward_steps - 1] - x[..., -1]
    final = np.take_along_axis(x, np.asarray(end)[..., None], axis=-1)[..., 0]
    return x[..., forward_steps - 1] - final


def seen_backward_travel(
    x: np.ndarray, forward_steps: int, end: np.ndarray | None = None
) -> np.ndarray:
    """Backward travel over ground the robot walked on going forward, metres [...]: as
    `backward_travel`, but a walk back more than `SEEN_MARGIN_M` past the rearmost x of the
    forward phase (where the trial started) is not counted, since the forward camera never saw
    that ground and the memory holds nothing of it. Same arguments as `backward_travel`."""
    x = np.asarray(x, np.float64)
    rear = x[..., :forward_steps].min(axis=-1) - SEEN_MARGIN_M
    travelled = backward_travel(x, forward_steps, end)
    return np.minimum(travelled, x[..., forward_steps - 1] - rear)


def success(
    terminated: np.ndarray,
    x: np.ndarray,
    commanded_vx: np.ndarray,
    forward_steps: int,
    dt: float = CONTROL_DT,
    fraction: float = SUCCESS_FRACTION,
) -> np.ndarray:
    """The paper's success, bool [...]: no termination in the whole protocol, and backward travel
    over the ground walked going forward (`seen_backward_travel`) of at least `fraction` of the
    commanded backward distance. A robot that stops before the first obstacle and backs onto
    the unseen ground behind its start has not walked back over terrain it saw: it fails.

    terminated [..., T] bool (a fall or a forbidden contact at step t; time-outs are not
    terminations), x [..., T] base position along the lane after each step (m), commanded_vx
    [..., T] or [T] (m/s, negative when backward), forward_steps: where the backward phase starts.
    """
    terminated = np.asarray(terminated, bool)
    if terminated.shape[-1] <= forward_steps:
        raise ValueError(
            f"trajectory of {terminated.shape[-1]} steps has no backward phase "
            f"(forward_steps={forward_steps})"
        )
    commanded_distance = commanded_backward_distance(commanded_vx, forward_steps, dt)
    travelled = seen_backward_travel(x, forward_steps)
    return (~terminated.any(axis=-1)) & (travelled >= fraction * commanded_distance)


def commanded_backward_distance(
    commanded_vx: np.ndarray, forward_steps: int, dt: float = CONTROL_DT
) -> np.ndarray:
    """Commanded backward distance, metres [...]: the sum over the backward phase of
    max(-v_cmd, 0) dt, from commanded_vx [..., T] (m/s, negative when backward)."""
    cmd = np.asarray(commanded_vx, np.float64)[..., forward_steps:]
    return np.sum(np.maximum(-cmd, 0.0), axis=-1) * dt


def backward_lag(
    x: np.ndarray, commanded_vx: np.ndarray, forward_steps: int, dt: float = CONTROL_DT
) -> np.ndarray:
    """Commanded minus walked backward distance after each backward step, metres [..., T_b].

    Entry t is the commanded distance over backward steps 0..t (`commanded_backward_distance`'s
    sum, cut at t) minus the travel from the switch to x after that step (`backward_travel`
    ended there), so the last entry is the whole phase's shortfall: positive where the robot
    is behind the command (the turn-around, a stall), negative where ahead. x [..., T] and
    commanded_vx [..., T] or [T] as in `success`.
    """
    x = np.asarray(x, np.float64)
    cmd = np.broadcast_to(np.asarray(commanded_vx, np.float64), x.shape)[..., forward_steps:]
    commanded = np.cumsum(np.maximum(-cmd, 0.0), axis=-1) * dt
    walked = x[..., forward_steps - 1 : forward_steps] - x[..., forward_steps:]
    return commanded - walked


# ----------------------------------------------------------------------------- intervals


def wilson_interval(
    successes: np.ndarray | int, trials: np.ndarray | int, z: float = Z_95
) -> tuple[np.ndarray, np.ndarray]:
    """Wilson score interval (lo, hi) of a binomial proportion, fractions in [0, 1]."""
    k = np.asarray(successes, np.float64)
    n = np.asarray(trials, np.float64)
    if np.any(n <= 0) or np.any(k < 0) or np.any(k > n):
        raise ValueError(f"need 0 <= successes <= trials and trials > 0, got {k!r} / {n!r}")
    p = k / n
    denom = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * np.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    # At k = 0 or k = n an endpoint is exactly 0 or 1; rounding would otherwise leave 1 - 1e-16.
    lo = np.where(k == 0, 0.0, np.clip(centre - half, 0.0, 1.0))
    hi = np.where(k == n, 1.0, np.clip(centre + half, 0.0, 1.0))
    return lo, hi


def design_effect(success: np.ndarray, cluster: np.ndarray) -> float:
    """Variance inflation (>= 1) of a success rate from bool success [N] whose trials share
    clusters (int cluster [N], e.g. the lane each trial ran on): the between-cluster
    (ratio-estimator) variance of the rate over the binomial one, floored at 1."""
    s = np.asarray(success, np.float64).ravel()
    c = np.asarray(cluster).ravel()
    if s.shape != c.shape or s.size == 0:
        raise ValueError(
            f"design_effect: success {s.shape} and cluster {c.shape} must match, N > 0"
        )
    ids, inverse = np.unique(c, return_inverse=True)
    n, p = s.size, s.mean()
    if ids.size < 2 or p in (0.0, 1.0):
        return 1.0  # no between-cluster spread to estimate
    k_j = np.bincount(inverse, weights=s)
    n_j = np.bincount(inverse).astype(np.float64)
    j = ids.size
    var_cluster = j / (j - 1) * np.sum(np.square(k_j - p * n_j)) / n**2
    return max(1.0, float(var_cluster / (p * (1 - p) / n)))


def clustered_wilson_interval(
    success: np.ndarray, cluster: np.ndarray, z: float = Z_95
) -> tuple[float, float]:
    """Wilson interval (lo, hi) of the success rate of bool success [N] with trials grouped in
    clusters (int [N]), fractions: Wilson's at the effective sample size N / design effect.

    Trials on one lane share its terrain, so they are not independent: lanes that all succeed
    or all fail count as about as many trials as there are lanes, not N. Independent trials
    (one per cluster, or no spread between clusters) keep about Wilson's interval.
    """
    s = np.asarray(success, bool).ravel()
    n_eff = s.size / design_effect(s, cluster)
    lo, hi = wilson_interval(s.mean() * n_eff, n_eff, z)
    return float(lo), float(hi)


def sign_test(a: np.ndarray, b: np.ndarray) -> tuple[int, int, float]:
    """(True in a only, True in b only, two-sided exact sign-test p) of paired bool a, b [N]:
    McNemar's exact test, the discordant pairs as independent fair coins under the null."""
    a, b = np.asarray(a, bool).ravel(), np.asarray(b, bool).ravel()
    if a.shape != b.shape:
        raise ValueError(f"sign_test: the arms' shapes {a.shape} and {b.shape} differ")
    only_a, only_b = int(np.sum(a & ~b)), int(np.sum(b & ~a))
    n = only_a + only_b
    # Integer numerator and denominator: exact, and no float overflow for n > 1023.
    tail = sum(math.comb(n, i) for i in range(min(only_a, only_b) + 1)) / 2**n if n else 0.5
    return only_a, only_b, min(1.0, 2.0 * tail)


def clustered_sign_test(a: np.ndarray, b: np.ndarray, cluster: np.ndarray) -> float:
    """Two-sided p of paired bool a, b [N] whose pairs share clusters (int [N], e.g. lanes): the
    exact sign-flip test of the net count sum(a & ~b) - sum(b & ~a), flipping each cluster's
    net count as a whole.

    Under the null (the arms exchangeable within each pair) a cluster's net count is as likely
    negated, however its pairs are correlated, so the test holds its level where the sign test
    over trials does not: 4 lanes whose every discordant trial favours a give p = 2 / 2^4,
    not 2 / 2^n. With one pair per cluster it is the sign test (`sign_test`).
    """
    a, b = np.asarray(a, bool).ravel(), np.asarray(b, bool).ravel()
    c = np.asarray(cluster).ravel()
    if not a.shape == b.shape == c.shape:
        raise ValueError(
            f"clustered_sign_test: arms {a.shape}, {b.shape} and cluster {c.shape} must match"
        )
    _, inverse = np.unique(c, return_inverse=True)
    net = np.bincount(inverse, weights=a.astype(np.int64) - b).astype(np.int64)
    observed = abs(int(net.sum()))
    if observed == 0:
        return 1.0
    # The null distribution of the sum of +-|net_j|, each sign a fair coin: one convolution per
    # cluster over integer offsets, so it is exact up to float rounding (no sampling).
    sizes = np.abs(net[net != 0])
    total = int(sizes.sum())
    prob = np.zeros(2 * total + 1)
    prob[total] = 1.0
    for d in sizes:
        prob = 0.5 * (np.roll(prob, d) + np.roll(prob, -d))  # no wrap: |sum| <= total
    values = np.abs(np.arange(-total, total + 1))
    return float(min(1.0, prob[values >= observed].sum()))


def trials_for_half_width(half_width: float = 0.05, z: float = Z_95) -> int:
    """Fewest trials for which every Wilson interval (any success count) is within +-half_width."""
    if not 0.0 < half_width < 0.5:
        raise ValueError(f"half_width must be in (0, 0.5), got {half_width!r}")
    # The widest interval is at p = 1/2; the normal approximation is a safe lower start.
    n = max(1, int((z / (2 * half_width)) ** 2) - 10)
    while True:
        lo, hi = wilson_interval(np.arange(n + 1), n, z)
        if np.max(hi - lo) / 2 <= half_width:
            return n
        n += 1


# ----------------------------------------------------------------------------- RMSE


def map_rmse(pred: np.ndarray, target: np.ndarray, axes: tuple[int, ...] = (-2, -1)) -> np.ndarray:
    """RMSE over the map cells (default the last two axes), metres: [..., H, W] -> [...]."""
    err = np.asarray(pred, np.float64) - np.asarray(target, np.float64)
    return np.sqrt(np.mean(err * err, axis=axes))


def pooled_rmse(rmse_t: np.ndarray, mask: np.ndarray | None = None) -> float:
    """RMSE pooled over steps (and trials): sqrt of the mean squared per-step RMSE where `mask`.

    Pooling squares (not a mean of RMSEs) makes it the RMSE over every map cell of every step
    selected, since each step has the same number of cells. NaN where nothing is selected.
    """
    sq = np.square(np.asarray(rmse_t, np.float64))
    m = (
        np.ones(sq.shape, bool)
        if mask is None
        else np.broadcast_to(np.asarray(mask, bool), sq.shape)
    )
    m = m & np.isfinite(sq)
    return float(np.sqrt(sq[m].mean())) if m.any() else float("nan")


def mean_trace(rmse_t: np.ndarray, alive: np.ndarray | None = None) -> np.ndarray:
    """Mean over trials of per-step RMSE traces [N, T] -> [T], skipping steps after a fall.

    Where no trial is alive the trace is NaN, so a plotted curve stops there (paper, Fig. 3).
    """
    r = np.asarray(rmse_t, np.float64)
    a = np.isfinite(r) if alive is None else (np.asarray(alive, bool) & np.isfinite(r))
    count = a.sum(axis=0)
    total = np.where(a, r, 0.0).sum(axis=0)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(count > 0, total / np.maximum(count, 1), np.nan)


class GapRecall(NamedTuple):
    """What an estimator's map shows of the gaps around the body, by the cells' body-frame x:
    per bin [B], the gap cells counted, their mean true and predicted depth below the flat ground
    of their step (m, negative), and the share predicted deeper than the gap threshold."""

    x: np.ndarray  # [B] bin centres, m (negative: behind the body)
    count: np.ndarray  # [B] int
    true_depth: np.ndarray  # [B] m, NaN in an empty bin
    predicted_depth: np.ndarray  # [B] m
    detected: np.ndarray  # [B] share in [0, 1]
    # [B] m x cells: per step, the sum over the centre cells of the bin within `near_m` along x
    # of a gap cell of their column (the gap and its rims) of the height relative to the flat
    # ground, averaged over the steps; where the estimator blurs a gap whose position it is
    # unsure of, the depth spreads over the rims but this sum keeps it, where it forgets the gap
    # the sum goes to 0 (the rims bound what a bias of the flat cells can add)
    true_mass: np.ndarray
    predicted_mass: np.ndarray
    steps: int  # steps selected (the weight of the masses when profiles are pooled)


def gap_recall_profile(
    map_true: np.ndarray,
    map_pred: np.ndarray,
    offsets: np.ndarray,
    steps: np.ndarray,
    depth_m: float = 0.3,
    clip_m: float = 1.0,
    half_width_m: float = 0.25,
    bin_m: float = 0.1,
    near_m: float = 0.2,
) -> GapRecall:
    """The gap cells' predicted against true depth by body-frame x, over the selected steps.

    map_true, map_pred [T, H, W] (terrain minus base height, m), offsets [H, W, 2] the cells'
    body-frame (x, y) (m), steps [T] bool. Per step the flat ground is the median of the clipped
    true map over the centre columns (|y| <= half_width_m); a gap cell is one of those more than
    depth_m below it. Depths are relative to that flat ground, the truth clipped to +-clip_m as
    the estimator's target is; `true_mass` / `predicted_mass` sum them over the gap cells and
    their rims within near_m along x (`kept_mass` tells a blurred gap from a forgotten one).
    Ahead of the body (x > 0) the camera shows the gaps; behind it (x < 0) only the memory can,
    and walking back that is the ground the robot steps onto."""
    truth = np.clip(np.asarray(map_true, np.float64), -clip_m, clip_m)[steps]
    pred = np.asarray(map_pred, np.float64)[steps]
    x, y = np.asarray(offsets)[..., 0], np.asarray(offsets)[..., 1]
    centre = np.abs(y) <= half_width_m
    edges = np.arange(x.min() - bin_m / 2, x.max() + bin_m, bin_m)
    n_bins = len(edges) - 1
    count, true_sum, pred_sum, det, true_mass, pred_mass = (np.zeros(n_bins) for _ in range(6))
    n_steps = truth.shape[0]
    if n_steps:
        flat = np.median(truth[:, centre], axis=1)[:, None, None]
        gap = (truth < flat - depth_m) & centre[None]
        idx = np.digitize(np.broadcast_to(x, truth.shape)[gap], edges) - 1
        rel_t, rel_p = (truth - flat)[gap], (pred - flat)[gap]
        count = np.bincount(idx, minlength=n_bins)[:n_bins].astype(float)
        true_sum = np.bincount(idx, rel_t, n_bins)[:n_bins]
        pred_sum = np.bincount(idx, rel_p, n_bins)[:n_bins]
        det = np.bincount(idx, (rel_p < -depth_m).astype(float), n_bins)[:n_bins]
        # The rims: cells within near_m along x (the map's rows, axis 1) of a gap cell.
        dx = abs(float(x[1, 0] - x[0, 0])) if x.shape[0] > 1 else math.inf
        rows = int(math.floor(near_m / dx + 1e-9))  # whole rows within near_m
        pad = np.pad(gap, ((0, 0), (rows, rows), (0, 0)))
        near = np.any([pad[:, i : i + gap.shape[1]] for i in range(2 * rows + 1)], axis=0)
        near_idx = np.digitize(np.broadcast_to(x, truth.shape)[near], edges) - 1
        true_mass = np.bincount(near_idx, (truth - flat)[near], n_bins)[:n_bins] / n_steps
        pred_mass = np.bincount(near_idx, (pred - flat)[near], n_bins)[:n_bins] / n_steps
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = lambda v: np.where(count > 0, v / np.maximum(count, 1), np.nan)  # noqa: E731
        return GapRecall(
            (edges[:-1] + edges[1:]) / 2, count.astype(int), mean(true_sum), mean(pred_sum),
            mean(det), true_mass, pred_mass, n_steps,
        )  # fmt: skip


def kept_mass(r: GapRecall, lo: float, hi: float) -> float:
    """The share of the true depth below the flat ground (summed over the bins with centres in
    [lo, hi) m of body-frame x) that the prediction holds: 1 where the map keeps the gaps (blurred
    or not), 0 where it shows flat ground; NaN without true depth there."""
    sel = (r.x >= lo) & (r.x < hi)
    true = float(np.sum(r.true_mass[sel]))
    return float(np.sum(r.predicted_mass[sel])) / true if true < 0 else float("nan")


# The ground the robot walks onto next, walking back: classes of `terrain_behind`.
TERRAIN_CLASSES = ("flat", "step up", "step down", "gap")


def terrain_behind(
    map_true: np.ndarray,
    offsets: np.ndarray,
    behind_m: tuple[float, float] = (-0.7, -0.2),
    under_m: float = 0.2,
    half_width_m: float = 0.25,
    step_m: float = 0.05,
    gap_m: float = 0.3,
) -> np.ndarray:
    """Per step, the class (index into TERRAIN_CLASSES) of the ground just behind the body
    relative to the ground under it, from the true body-frame map: int [T].

    map_true [T, H, W] (terrain minus base height, m), offsets [H, W, 2] the cells' body-frame
    (x, y) (m). Over the centre columns (|y| <= half_width_m), the ground under the body is the
    median over |x| <= under_m, and the cells with x in `behind_m` (where the hind feet step
    next walking back) are compared with it: a cell more than gap_m below is a "gap", else one
    more than step_m above a "step up", else one more than step_m below a "step down", else
    "flat". A gap outranks a step, and a step up a step down."""
    truth = np.asarray(map_true, np.float64)
    x, y = np.asarray(offsets)[..., 0], np.asarray(offsets)[..., 1]
    centre = np.abs(y) <= half_width_m
    under = centre & (np.abs(x) <= under_m)
    behind = centre & (x >= behind_m[0]) & (x <= behind_m[1])
    if not under.any() or not behind.any():
        raise ValueError(
            f"terrain_behind: the map has no centre cells under the body (|x| <= {under_m}) or "
            f"behind it (x in {behind_m})"
        )
    ground = np.median(truth[:, under], axis=1)[:, None]
    rel = truth[:, behind] - ground  # [T, cells]
    return np.select(
        [rel.min(axis=1) < -gap_m, rel.max(axis=1) > step_m, rel.min(axis=1) < -step_m],
        [3, 1, 2],
        default=0,
    )


class BackwardSpeed(NamedTuple):
    """Backward-phase walking speed by the terrain behind the body (TERRAIN_CLASSES): per class
    [C], the steps counted, the mean backward speed (m/s, NaN without steps) and the share of
    those steps on which the robot stalled."""

    classes: tuple[str, ...]
    steps: np.ndarray  # [C] int
    speed: np.ndarray  # [C] m/s, positive walking back
    stalled: np.ndarray  # [C] share in [0, 1]


def backward_speed_by_terrain(
    x: np.ndarray,
    selected: np.ndarray,
    terrain: np.ndarray,
    dt: float = CONTROL_DT,
    window_s: float = 0.2,
    stall_mps: float = 0.1,
) -> BackwardSpeed:
    """The mean backward speed per terrain class over the selected steps of one trajectory.

    x [T] base position along the lane (m, the forward direction positive), selected [T] bool
    (e.g. backward-phase steps before any fall), terrain [T] class indices (`terrain_behind`).
    The speed at step t is -(x[t + k] - x[t - k]) / (2 k dt) over a centred window of about
    window_s (a gait cycle's oscillation averaged out; steps without the whole window are left
    out); a step below stall_mps is a stall."""
    x = np.asarray(x, np.float64)
    k = max(1, round(window_s / (2 * dt)))
    t = np.arange(len(x))
    inside = (t >= k) & (t < len(x) - k)
    speed = np.full(len(x), np.nan)
    speed[inside] = -(x[t[inside] + k] - x[t[inside] - k]) / (2 * k * dt)
    use = np.asarray(selected, bool) & inside
    classes = np.asarray(terrain)[use]
    v = speed[use]
    n = len(TERRAIN_CLASSES)
    steps = np.bincount(classes, minlength=n)[:n]
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = np.where(steps > 0, np.bincount(classes, v, n)[:n] / np.maximum(steps, 1), np.nan)
        slow = np.bincount(classes, (v < stall_mps).astype(float), n)[:n]
        stalled = np.where(steps > 0, slow / np.maximum(steps, 1), np.nan)
    return BackwardSpeed(TERRAIN_CLASSES, steps, mean, stalled)


def pool_backward_speeds(parts: Sequence[BackwardSpeed]) -> BackwardSpeed:
    """Several trajectories' `BackwardSpeed` as one over all their steps (step-weighted)."""
    n = len(TERRAIN_CLASSES)
    steps = np.sum([p.steps for p in parts], axis=0) if parts else np.zeros(n, int)

    def total(field: str) -> np.ndarray:
        return np.sum([np.nan_to_num(getattr(p, field)) * p.steps for p in parts], axis=0)

    with np.errstate(invalid="ignore", divide="ignore"):
        speed = np.where(steps > 0, total("speed") / np.maximum(steps, 1), np.nan)
        stalled = np.where(steps > 0, total("stalled") / np.maximum(steps, 1), np.nan)
    return BackwardSpeed(TERRAIN_CLASSES, np.asarray(steps, int), speed, stalled)


# ----------------------------------------------------------------------------- figure


def plot_backward_traces(
    path: str | Path,
    traces: Mapping[tuple[str, str, float], np.ndarray],
    protocols: Sequence[Protocol],
    deltas: Sequence[float],
    labels: Sequence[str],
    dt: float = CONTROL_DT,
    title: str | None = None,
    ylabel: str = "map RMSE (m)",
) -> None:
    """The paper's Fig. 3 as a grid (rows delta, columns protocol): mean map RMSE against time
    since the backward phase began, one curve per label. traces[(label, protocol, delta)] is
    [N, T_b] per-trial RMSE (m), NaN after a fall, so a curve stops where every trial has fallen;
    any other per-step quantity so recorded plots the same way under `ylabel`.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    # Constrained layout makes room for the suptitle, and a tight bounding box keeps a title
    # wider than a small grid whole (tight_layout clipped it at the figure's edges).
    fig, axes = plt.subplots(
        len(deltas),
        len(protocols),
        figsize=(3.2 * len(protocols), 2.4 * len(deltas)),
        squeeze=False,
        sharey=True,
        layout="constrained",
    )
    for i, d in enumerate(deltas):
        for j, p in enumerate(protocols):
            ax = axes[i][j]
            for label in labels:
                trace = mean_trace(np.atleast_2d(traces[(label, p.name, d)]))
                ax.plot(np.arange(trace.size) * dt, trace, label=label, lw=1.2)
            ax.set_title(f"{p.label}, δ={d:g}", fontsize=8)
            ax.grid(alpha=0.3)
            if i == len(deltas) - 1:
                ax.set_xlabel("time since backward start (s)")
            if j == 0:
                ax.set_ylabel(ylabel)
    axes[0][0].legend(fontsize=7)
    if title:
        import textwrap

        # Wrap to the figure's width (about 0.095 in per character at 10 pt).
        width = max(30, int(3.2 * len(protocols) / 0.095))
        fig.suptitle("\n".join(textwrap.wrap(title, width)), fontsize=10)
    fig.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(fig)
