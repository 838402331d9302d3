"""The terrain-memory benchmark: does a backbone remember the lane it walked forward over?

Supervised, no RL, no physics. A scripted walk (`scripted.py`) goes forward then backward along a
lane while the env's own sensor code produces depth, proprio and the true elevation map. Each
backbone's estimator (identical CNN, proprio MLP and heads; only the sequence model differs, with
parameter counts matched by `networks.backbones`) is trained as the trainer trains it:
- `rows` parallel streams of back-to-back episodes on `train_walk_protocol`'s schedule (default
  P1: 10 s forward, 10 s backward, the env's episode), each stream starting at a random offset
  so episode starts fall anywhere inside a window;
- windows of K steps; the state is carried from window to window with stop_gradient and zeroed
  at every episode start; one Adam step per window on the trainer's estimator loss,
  lambda_m |m_hat - m|^2 + lambda_v |v_hat - v|^2 (squared norms averaged over steps, the map
  target clipped to +-map_target_clip m as `ppo.PPOConfig` does), proprio normalised by fixed
  dataset statistics;
- `seeds` training seeds per backbone, trained in one compiled step (one after another in it, or
  vmapped with `--seed-batching vmap`): each seed has its own initialisation and its own stream
  order over the same rendered training episodes (`--train-seed` splits them over runs: `--train-seed 1 --seeds 2` adds seeds 1-2 to a
  `--seeds 1` run, while `--seed` also moves the episodes and the evaluation walks, and
  `--trained-from RUN_A RUN_B` evaluates the split runs' seeds together as one run);
then evaluated, with windows of K and carried state (which equals step-by-step inference), on
fresh lanes generated at exactly each delta for every protocol P1-P5, and on P1 with the robot
standing still for each of `pauses` seconds between the forward and the backward phase.

Outputs in `--out-dir`: memory_bench.md / .csv (backward-phase map RMSE per backbone, protocol and
delta: mean and spread over seeds, forward-phase RMSE beside it), memory_bench_pause.csv / .png
(backward RMSE against the pause), memory_bench_recall.csv / .png (backward RMSE against the
metres walked since the recalled terrain was last in the camera's view), memory_bench_traces.npz
(mean per-step RMSE traces and the recall bins), memory_bench_rmse.png (RMSE along the backward
path: the paper's Fig. 3, one panel per cell), the config JSON and `trained/` (the estimators, so
notebook 02 can reuse them).

    python -m lf2wb_jax.memory_bench                  # size from the platform: tiny on CPU
    python -m lf2wb_jax.memory_bench --size full --out-dir runs/memory_bench
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import functools
import json
import math
import sys
import time
import zlib
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from envs import depth as depth_lib
from envs import elevation as elevation_lib
from envs import terrain as terrain_lib
from lf2wb_jax import cli, scripted
from lf2wb_jax import normalizer as nz
from lf2wb_jax import protocols as P
from networks import backbones as bb
from networks import estimator as est_lib

TRAIN_TERRAIN_TYPES = ("steps", "stairs", "gaps", "mixed", "offset_gaps")
# Recall-curve summary ranges, in units of 2 x recall_bin_m: [0, 1), [1, 2), [2, 4), ... [64, 128).
RECALL_SUMMARY_EDGES = (0, 1, 2, 4, 8, 16, 32, 64, 128)
# BenchConfig.seed_batching's choices: how the training seeds share one compiled step.
SEED_BATCHING = ("vmap", "map")
# BenchConfig fields that change how the estimators are trained (the key of a saved estimator).
_EVAL_ONLY_FIELDS = (
    "backbones", "protocols", "p5_backward_s", "deltas", "eval_lanes", "render_batch", "pauses",
    "pause_protocol", "recall_bin_m", "zeroed_reference",
)  # fmt: skip


@dataclasses.dataclass(frozen=True)
class BenchConfig:
    """Sizes and settings of one benchmark run (defaults: the `full` preset for one H100)."""

    backbones: tuple[str, ...] = bb.BACKBONES
    protocols: tuple[str, ...] = ("P1", "P2", "P3", "P4", "P5")
    p5_backward_s: float = 30.0  # Table I's header (the text's list says 20 s)
    time_scale: float = 1.0  # multiplies every duration (train episode, protocols, pauses)
    deltas: tuple[float, ...] = P.DELTAS
    terrain_types: tuple[str, ...] = TRAIN_TERRAIN_TYPES
    train_lanes: int = 512  # distinct pre-rendered training episodes
    train_delta_range: tuple[float, float] = (0.1, 1.0)  # uniform; covers every test delta
    # The protocol whose schedule the training walks follow. P1 (10 s -> 10 s) is the env's
    # episode, what the trainer's estimator sees; a longer one (P3, P5) asks the estimator to
    # recall ground seen further back, an ablation of what the training walks teach.
    train_walk_protocol: str = "P1"
    rows: int = 64  # parallel streams (the trainer's environments) per seed
    window: int = 320  # K (the trainer's window length)
    updates: int = 600  # windows trained per backbone and seed = Adam steps
    seeds: int = 3  # training seeds per backbone: seed, seed + 1, ... (trained in one step)
    # How the seeds share that step (SEED_BATCHING): "map" runs them one after another in it
    # (`lax.map`: plain convolutions on one seed's streams at a time), "vmap" batches them (each
    # layer's weights get a seed axis, so a convolution becomes a grouped one). The same
    # estimators either way (a test), so it is not part of a saved estimator's key; only the
    # speed differs: vmap's grouped convolutions made the full-size step 13x slower on an H200
    # (0.629 against 0.048 s a window, `benchmarks/bench_memory_train.py`, docs/memory.md).
    seed_batching: str = "map"
    learning_rate: float = 1e-3
    max_grad_norm: float = 1.0
    map_coef: float = 1.0  # lambda_m (the trainer's PPOConfig.map_coef)
    vel_coef: float = 1.0  # lambda_v
    # The map target (m) is clipped to +-this in training and evaluation, as the trainer clips it
    # (PPOConfig.map_target_clip); None: the raw elevation map.
    map_target_clip: float | None = 1.0
    eval_lanes: int = 32  # lanes per (protocol, delta) cell, seeds fixed
    render_batch: int = 16  # lanes rendered at once (bounds ray-casting memory)
    pauses: tuple[float, ...] = (0.0, 5.0, 10.0, 20.0)  # s standing before the backward phase
    pause_protocol: str = "P1"  # the protocol the pauses are inserted into
    recall_bin_m: float = 0.5  # width of the recall curve's distance bins (m)
    # Also evaluate every P1-P5 cell with the estimator state zeroed at the switch to walking
    # backward: the same walk with no memory of the forward phase, the reference that says how
    # much of each backbone's backward accuracy its memory gives.
    zeroed_reference: bool = True
    # The data seed: training lanes, their rendered walks and the evaluation walks. It is also the
    # first training seed (initialisation and stream order) unless `train_seed` is set, so that
    # seeds split over several runs (`seed=0, train_seed=1, seeds=2` beside `seed=0, seeds=1`)
    # are the same estimators, on the same data and walks, as one `seeds=3` run.
    seed: int = 0
    train_seed: int | None = None
    terrain: terrain_lib.TerrainConfig = dataclasses.field(
        default_factory=terrain_lib.TerrainConfig
    )
    walk: scripted.ScriptedConfig = dataclasses.field(default_factory=scripted.ScriptedConfig)
    estimator: Any = dataclasses.field(default_factory=lambda: est_lib.EstimatorConfig())

    def __post_init__(self) -> None:
        for name in (
            "train_lanes", "rows", "window", "updates", "seeds", "eval_lanes", "render_batch",
        ):  # fmt: skip
            value = getattr(self, name)
            if not isinstance(value, int) or value < 1:
                raise ValueError(f"BenchConfig.{name} must be a positive int, got {value!r}")
        if self.seed_batching not in SEED_BATCHING:
            raise ValueError(
                f"BenchConfig.seed_batching must be one of {SEED_BATCHING}, got "
                f"{self.seed_batching!r}"
            )
        if self.train_seed is not None and (
            not isinstance(self.train_seed, int) or self.train_seed < 0
        ):
            raise ValueError(
                f"BenchConfig.train_seed must be None or an int >= 0, got {self.train_seed!r}"
            )
        for name in self.backbones:
            if name not in bb.BACKBONES:
                raise ValueError(
                    f"BenchConfig.backbones: unknown backbone {name!r}; known {bb.BACKBONES}"
                )
        if not self.backbones:
            raise ValueError("BenchConfig.backbones is empty")
        P.get_protocols(self.protocols)  # raises on an unknown name
        P.get_protocols([self.pause_protocol])
        try:
            (train,) = P.get_protocols([self.train_walk_protocol])
        except ValueError as err:
            raise ValueError(f"BenchConfig.train_walk_protocol: {err}") from None
        # 'p3' is P3: one spelling, so the training key (and a saved estimator) matches either.
        object.__setattr__(self, "train_walk_protocol", train.name)
        P.parse_deltas(self.deltas)
        for t in self.terrain_types:
            if t not in terrain_lib.TERRAIN_TYPES:
                raise ValueError(f"BenchConfig.terrain_types: unknown type {t!r}")
        lo, hi = self.train_delta_range
        if not 0.0 <= lo <= hi <= 1.0:
            raise ValueError(
                f"BenchConfig.train_delta_range must be 0 <= lo <= hi <= 1, got {(lo, hi)!r}"
            )
        if not self.time_scale > 0:
            raise ValueError(f"BenchConfig.time_scale must be > 0, got {self.time_scale!r}")
        if not self.learning_rate > 0:
            raise ValueError(f"BenchConfig.learning_rate must be > 0, got {self.learning_rate!r}")
        if self.map_target_clip is not None and not self.map_target_clip > 0:
            raise ValueError(
                f"BenchConfig.map_target_clip must be > 0 or None, got {self.map_target_clip!r}"
            )
        if not self.recall_bin_m > 0:
            raise ValueError(f"BenchConfig.recall_bin_m must be > 0, got {self.recall_bin_m!r}")
        for p in self.pauses:
            if not (p >= 0 and math.isfinite(p)):
                raise ValueError(f"BenchConfig.pauses must be seconds >= 0, got {p!r}")
        if len(set(self.pauses)) != len(self.pauses):
            raise ValueError(f"BenchConfig.pauses has a repeated value: {self.pauses!r}")

    def protocol_list(self) -> list[P.Protocol]:
        """The evaluated protocols with durations scaled by `time_scale`."""
        return [
            scale_protocol(p, self.time_scale)
            for p in P.get_protocols(self.protocols, p5_backward_s=self.p5_backward_s)
        ]

    def pause_list(self) -> list[P.Protocol]:
        """`pause_protocol` with each pause inserted (named e.g. 'P1_pause5' by the unscaled
        pause), durations scaled by `time_scale`."""
        (base,) = P.get_protocols([self.pause_protocol], p5_backward_s=self.p5_backward_s)
        return [scale_protocol(base.with_pause(float(s)), self.time_scale) for s in self.pauses]

    def train_protocol(self) -> P.Protocol:
        """The training episode: `train_walk_protocol`'s schedule (P1: the env's 10 s -> 10 s),
        scaled by `time_scale`."""
        (base,) = P.get_protocols([self.train_walk_protocol], p5_backward_s=self.p5_backward_s)
        return scale_protocol(base, self.time_scale)

    def walk_protocols(self) -> list[P.Protocol]:
        """Every protocol a walk of this run follows: the evaluated ones, the paused ones and the
        training episode's (scaled)."""
        return self.protocol_list() + self.pause_list() + [self.train_protocol()]

    def check_lanes(self) -> None:
        """Raise ValueError (naming lane_length) if a lane cannot hold every walk's forward phase."""
        speed = self.walk.command.forward_speed[1]
        for p in self.walk_protocols():
            terrain_lib.check_lane_fits(self.terrain, p.forward_s, speed)

    def training_seeds(self) -> tuple[int, ...]:
        """The training seeds of every backbone: `train_seed` (default `seed`) and the next ones."""
        first = self.seed if self.train_seed is None else self.train_seed
        return tuple(first + i for i in range(self.seeds))


def scale_protocol(p: P.Protocol, scale: float) -> P.Protocol:
    """`p` with every duration (forward, pause, backward) multiplied by `scale`."""
    return P.Protocol(p.name, p.forward_s * scale, p.backward_s * scale, p.pause_s * scale)


def full_config(**overrides: Any) -> BenchConfig:
    """The GPU preset (one H100; docs/memory.md gives the time of each stage)."""
    return dataclasses.replace(BenchConfig(), **overrides)


def tiny_config(**overrides: Any) -> BenchConfig:
    """A CPU preset that runs every stage in about a minute: 0.1x durations, tiny networks."""
    terrain = dataclasses.replace(
        terrain_lib.tiny_config(), lane_length=6.0, protocol_forward_s=3.0
    )
    walk = scripted.tiny_config()
    cfg = BenchConfig(
        time_scale=0.1,
        train_lanes=8,
        rows=4,
        window=20,
        updates=6,
        seeds=2,
        eval_lanes=2,
        render_batch=8,
        recall_bin_m=0.1,
        terrain=terrain,
        walk=walk,
        estimator=est_lib.tiny_config(),
    )
    return dataclasses.replace(cfg, **overrides)


def default_size() -> str:
    """'full' on an accelerator, 'tiny' on CPU."""
    return "tiny" if jax.default_backend() == "cpu" else "full"


# ----------------------------------------------------------------------------------------------
# Data: scripted episodes on lanes at exact deltas


class Lanes(NamedTuple):
    """A batch of same-shaped lanes: heights [N, R, C], start poses [N, 3], deltas/types [N]."""

    heights: np.ndarray
    starts: np.ndarray
    deltas: np.ndarray
    types: tuple[str, ...]
    origin: tuple[float, float]
    resolution: float


def make_lanes(
    cfg: terrain_lib.TerrainConfig,
    deltas: Sequence[float],
    types: Sequence[str],
    seeds: Sequence[int],
) -> Lanes:
    """Generate one lane per (delta, type, seed) with `envs.terrain.generate_lane`."""
    heights = []
    origin, res = None, None
    for d, t, s in zip(deltas, types, seeds, strict=True):
        lane = terrain_lib.generate_lane(cfg, float(d), t, int(s))
        heights.append(np.asarray(lane.heights))
        origin, res = lane.origin, lane.resolution
    # Every one-lane terrain starts at the same pad (level 0, type 0): computed once.
    one = terrain_lib.single_lane_config(cfg, float(deltas[0]), types[0], int(seeds[0]))
    start = np.asarray(terrain_lib.lane_start(one, 0, 0))
    return Lanes(
        np.stack(heights),
        np.broadcast_to(start, (len(heights), start.shape[-1])).copy(),
        np.asarray(deltas, np.float32),
        tuple(types),
        origin,
        res,
    )


def render_episodes(
    lanes: Lanes,
    schedule: P.Schedule,
    walk: scripted.ScriptedConfig,
    key: jax.Array,
    batch: int,
    num_steps: int | None = None,
) -> scripted.Episode:
    """Scripted episodes on every lane (leading axis N), rendered `batch` lanes at a time.

    `num_steps` (>= the schedule's length) renders a longer walk that switches at the same step,
    so one compilation serves protocols of different lengths and pauses (the walk is causal: its
    first `schedule.total_steps` steps are the protocol's episode).
    """
    n = lanes.heights.shape[0]
    keys = jax.random.split(key, n)
    # lax.map compiles its body twice when batch does not divide n: use the largest divisor.
    batch = max(d for d in range(1, min(batch, n) + 1) if n % d == 0)
    return _render(
        jnp.asarray(lanes.heights),
        jnp.asarray(lanes.starts, jnp.float32),
        keys,
        jnp.int32(schedule.forward_steps),
        jnp.int32(schedule.pause_steps),
        num_steps=max(num_steps or 0, schedule.total_steps),
        walk=walk,
        origin=tuple(lanes.origin),
        resolution=float(lanes.resolution),
        batch=batch,
    )


@functools.partial(jax.jit, static_argnames=("num_steps", "walk", "origin", "resolution", "batch"))
def _render(
    heights: jax.Array,
    starts: jax.Array,
    keys: jax.Array,
    forward_steps: jax.Array,
    pause_steps: jax.Array,
    *,
    num_steps: int,
    walk: scripted.ScriptedConfig,
    origin: tuple[float, float],
    resolution: float,
    batch: int,
) -> scripted.Episode:
    """Jitted body of `render_episodes` (one compilation per episode length)."""

    def one(args: tuple[jax.Array, jax.Array, jax.Array]) -> scripted.Episode:
        h, start, k = args
        terrain = terrain_lib.Terrain(heights=h, origin=origin, resolution=resolution)
        ep = scripted.scripted_episode(
            k, terrain, start, num_steps, forward_steps, walk, pause_steps
        )
        # Depth frames are most of the memory: float16 keeps ~1 mm at 2 m.
        return ep._replace(frames=ep.frames.astype(jnp.float16))

    return jax.lax.map(one, (heights, starts, keys), batch_size=batch)


def max_window_frames(window: int, every: int) -> int:
    """Most distinct depth frames a window of `window` steps can show (camera refresh `every`):
    a frame changes only at a refresh step (an episode also starts at one), plus the first."""
    return window // every + 2


def window_obs(
    ep: scripted.Episode, ids: jax.Array, steps: jax.Array, max_frames: int | None = None
) -> dict[str, jax.Array]:
    """Estimator obs [B, K, ...] of episodes `ids` [B, K] at `steps` [B, K] from stacked episodes.

    With `max_frames`, the depth is in the estimator's deduplicated form (as the trainer stores
    it): each distinct frame of a row once, [B, max_frames, H_d, W_d], with the per-step slot in
    `FRAME_INDEX` (the CNN then runs once per frame, not once per step). Unused slots repeat the
    row's first frame; `max_frames` must be at least `max_window_frames`.
    """
    frame = ep.frame_index[ids, steps]
    obs = {"proprio": ep.proprio[ids, steps], "depth_age": ep.depth_age[ids, steps]}
    if max_frames is None:
        obs["depth"] = ep.frames[ids, frame].astype(jnp.float32)
        return obs
    b, k = ids.shape
    changed = (ids[:, 1:] != ids[:, :-1]) | (frame[:, 1:] != frame[:, :-1])
    new = jnp.concatenate([jnp.ones((b, 1), bool), changed], axis=1)
    slot = jnp.cumsum(new, axis=1, dtype=jnp.int32) - 1
    # The first step of each slot (slots past the last one stay at step 0).
    first = jnp.zeros((b, max_frames), jnp.int32)
    rows = jnp.broadcast_to(jnp.arange(b)[:, None], (b, k))
    first = first.at[rows, jnp.where(new, slot, max_frames)].set(
        jnp.broadcast_to(jnp.arange(k, dtype=jnp.int32), (b, k)), mode="drop"
    )
    slot_ep = jnp.take_along_axis(ids, first, axis=1)
    slot_frame = jnp.take_along_axis(frame, first, axis=1)
    obs["depth"] = ep.frames[slot_ep, slot_frame].astype(jnp.float32)
    obs[est_lib.FRAME_INDEX] = slot
    obs[est_lib.FRAME_BLANK] = jnp.zeros((b, k), bool)
    return obs


# ----------------------------------------------------------------------------------------------
# The recall curve: error against the metres walked since the terrain was last in view


def camera_footprint(camera: depth_lib.CameraConfig, height: float) -> tuple[float, float]:
    """Body-frame x range (near, far), m, of flat ground the camera sees along the body's centre
    line, with the body level at `height` m above the ground (pixels within max_range)."""
    cam_pos, cam_rot = depth_lib.camera_pose(
        jnp.array([0.0, 0.0, height], jnp.float32), jnp.eye(3), camera
    )
    cam_pos, cam_rot = np.asarray(cam_pos, np.float64), np.asarray(cam_rot, np.float64)
    dirs = depth_lib.pixel_directions(camera).astype(np.float64)
    w = camera.width
    centre = dirs[:, (w - 1) // 2 : w // 2 + 1]  # the middle column(s)
    world = centre @ cam_rot.T
    down = world[..., 2] < 0
    t = np.where(down, -cam_pos[2] / np.where(down, world[..., 2], -1.0), np.inf)
    depth = t * centre[..., 0]  # along the optical axis, as the camera reports it
    seen = down & (depth <= camera.max_range)
    if not seen.any():
        raise ValueError("camera_footprint: the camera sees no ground within max_range")
    x = cam_pos[0] + t[seen] * world[..., 0][seen]
    return float(x.min()), float(x.max())


def recall_distance(
    x: jax.Array, offsets: jax.Array, near: float, far: float, chunk: int = 64
) -> jax.Array:
    """Metres walked since each map row's ground was last in the camera's view: base x along the
    lane [N, T] (m, after each step), row offsets along body x [R] (m) -> [N, T, R] (m).

    Row r at step t shows the lane point X = x_t + offsets[r]; it was in view at step s <= t when
    near <= X - x_s <= far (`camera_footprint`). The result is the path length walked (sum of
    |x_u - x_{u-1}|) from the last such s to t: 0 while in view, inf if never seen.
    """
    x = jnp.asarray(x, jnp.float32)
    offsets = jnp.asarray(offsets, jnp.float32)
    n, t_len = x.shape
    odometer = jnp.concatenate(
        [jnp.zeros((n, 1), jnp.float32), jnp.cumsum(jnp.abs(jnp.diff(x, axis=1)), axis=1)], 1
    )
    steps = jnp.arange(t_len)

    def lane(args: tuple[jax.Array, jax.Array]) -> jax.Array:
        xl, cl = args

        def at(t: jax.Array) -> jax.Array:
            rel = (xl[t] + offsets)[:, None] - xl[None, :]  # [R, T]: X - x_s
            seen = (rel >= near) & (rel <= far) & (steps <= t)[None, :]
            last = jnp.max(jnp.where(seen, cl[None, :], -jnp.inf), axis=1)
            return cl[t] - last

        return jax.lax.map(at, steps, batch_size=min(chunk, t_len))

    return jax.lax.map(lane, (x, odometer))


def recall_bins(
    distance: np.ndarray, sq_err: np.ndarray, edges: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Squared error summed per distance bin: distance [...] (m), sq_err [S, ...] (m^2, one per
    seed), edges [M + 1] (m, increasing) -> (sums [S, M], counts [M]).

    Bin i holds edges[i] <= d < edges[i + 1]; samples outside the edges, with a non-finite
    distance (never seen) or a non-finite error are dropped.
    """
    d = np.asarray(distance, np.float64).ravel()
    e = np.asarray(sq_err, np.float64).reshape(-1, d.size)
    m = len(edges) - 1
    idx = np.searchsorted(np.asarray(edges, np.float64), d, side="right") - 1
    keep = np.isfinite(d) & (idx >= 0) & (idx < m) & np.isfinite(e).all(axis=0)
    counts = np.bincount(idx[keep], minlength=m)
    sums = np.stack([np.bincount(idx[keep], weights=row[keep], minlength=m) for row in e])
    return sums, counts


def pooled_bins(sums: np.ndarray, counts: np.ndarray) -> np.ndarray:
    """RMSE per bin from `recall_bins` output: sqrt(sums / counts), NaN where a bin is empty."""
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(counts > 0, np.sqrt(sums / np.maximum(counts, 1)), np.nan)


def recall_edges(cfg: BenchConfig) -> np.ndarray:
    """The recall curve's fine distance bins (m): 0 to 128 x 2 x recall_bin_m in steps of
    recall_bin_m (far beyond the longest protocol's walk)."""
    top = RECALL_SUMMARY_EDGES[-1] * 2
    return np.arange(top + 1, dtype=np.float64) * cfg.recall_bin_m


# ----------------------------------------------------------------------------------------------
# Estimators with one backbone swapped


def estimator_config(base: Any, kind: str) -> Any:
    """`base` (an EstimatorConfig) with its backbone's kind replaced; everything else shared."""
    return dataclasses.replace(base, backbone=dataclasses.replace(base.backbone, kind=kind))


def param_count(params: Any) -> int:
    """Number of scalars in a parameter pytree."""
    return int(sum(np.prod(x.shape) for x in jax.tree.leaves(params)))


def backbone_param_count(params: Any) -> int:
    """Parameters under any sub-tree named like the backbone (falls back to 0 if none is)."""
    flat = jax.tree_util.tree_flatten_with_path(params)[0]
    total = 0
    for path, leaf in flat:
        keys = [str(getattr(p, "key", getattr(p, "name", p))) for p in path]
        if any("backbone" in k or "core" in k for k in keys):
            total += int(np.prod(leaf.shape))
    return total


class Trained(NamedTuple):
    """One backbone's estimators, one per training seed (params stacked on a leading seed axis)."""

    kind: str
    estimator: Any
    params: Any  # [S, ...]
    normaliser: nz.NormaliserState
    params_total: int  # per seed
    params_backbone: int
    final_loss: tuple[float, ...]  # last training window's map RMSE (m), per seed
    seconds: float
    seeds: tuple[int, ...]
    # The layout its seeds trained in (BenchConfig.seed_batching): not part of a saved
    # estimator's key, but it sets `seconds`; files from before the field say "vmap".
    seed_batching: str = "vmap"


def _normalised(norm: nz.NormaliserState, obs: dict) -> dict:
    return dict(obs, proprio=nz.normalise(norm, {"proprio": obs["proprio"]})["proprio"])


def proprio_normaliser(ep: scripted.Episode) -> nz.NormaliserState:
    """Fixed proprio statistics of the training episodes (the trainer's running ones, converged)."""
    example = {"proprio": ep.proprio[0, 0]}
    return nz.update_normaliser(
        nz.init_normaliser(example), {"proprio": ep.proprio}, num_batch_dims=2
    )


def stream_indices(
    key: jax.Array, n_episodes: int, rows: int, length: int, horizon: int
) -> jax.Array:
    """Episode ids [rows, E] for `rows` streams of back-to-back episodes covering `horizon` steps."""
    per_row = horizon // length + 2
    return jax.random.randint(key, (rows, per_row), 0, n_episodes)


def window_index(
    ids: jax.Array, offsets: jax.Array, u: jax.Array, window: int, length: int
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """(episode ids, steps, resets) [rows, K] of window `u` of every stream (trainer layout)."""
    g = offsets[:, None] + u * window + jnp.arange(window)[None, :]
    slot, step = g // length, g % length
    return jnp.take_along_axis(ids, slot, axis=1), step, step == 0


def _stack(trees: Sequence[Any]) -> Any:
    return jax.tree.map(lambda *xs: jnp.stack(xs), *trees)


def _optimizer(cfg: BenchConfig) -> optax.GradientTransformation:
    return optax.chain(optax.clip_by_global_norm(cfg.max_grad_norm), optax.adam(cfg.learning_rate))


def map_target(elevation: jax.Array, clip: float | None) -> jax.Array:
    """The map the estimator is trained and scored on: the elevation map (m) clipped to +-clip."""
    return elevation if clip is None else jnp.clip(elevation, -clip, clip)


def estimator_loss(
    out: est_lib.EstimatorOutput, target_map: jax.Array, base_vel: jax.Array, cfg: BenchConfig
) -> tuple[jax.Array, jax.Array]:
    """The trainer's L_est (`est_lib.squared_norm_loss`, as `ppo` uses it) and the map's per-cell
    MSE, for out [..., H_m, W_m] / [..., 3]."""
    loss, terms = est_lib.squared_norm_loss(out, target_map, base_vel, cfg.map_coef, cfg.vel_coef)
    return loss, terms["map_mse"]


def make_train_step(est: Any, cfg: BenchConfig, length: int) -> Callable:
    """The jitted training step of all seeds: (params [S], opt_state [S], state [S], ids [S, rows,
    E], offsets [S, rows], data, normaliser, window u) -> (params, opt_state, state, map MSE [S]).

    The seeds run one after another (`cfg.seed_batching = "map"`) or are vmapped; `length`
    is the training episode's steps. The data are arguments, not closed-over constants: nothing
    large is baked into the program."""
    max_frames = max_window_frames(cfg.window, cfg.walk.camera.update_every)
    opt = _optimizer(cfg)

    def loss_fn(params: Any, state: Any, obs: dict, resets: jax.Array, target: dict) -> tuple:
        # Truncated BPTT as in the trainer: nothing flows into the previous window.
        state, out = est.sequence(params, jax.lax.stop_gradient(state), obs, resets)
        loss, map_mse = estimator_loss(out, target["map"], target["base_vel"], cfg)
        return loss, (state, map_mse)

    def one_seed(params, opt_state, state, ids, offsets, data, norm, u):  # noqa: ANN001, ANN202
        e, s, resets = window_index(ids, offsets, u, cfg.window, length)
        obs = _normalised(norm, window_obs(data, e, s, max_frames))
        target = {"map": map_target(data.map[e, s], cfg.map_target_clip),
                  "base_vel": data.base_vel[e, s]}  # fmt: skip
        grads, (state, map_mse) = jax.grad(loss_fn, has_aux=True)(
            params, state, obs, resets, target
        )
        updates, opt_state = opt.update(grads, opt_state, params)
        new = optax.apply_updates(params, updates)
        return new, opt_state, jax.lax.stop_gradient(state), map_mse

    if cfg.seed_batching == "vmap":
        return jax.jit(jax.vmap(one_seed, in_axes=(0, 0, 0, 0, 0, None, None, None)))

    def each_seed(params, opt_state, state, ids, offsets, data, norm, u):  # noqa: ANN001, ANN202
        per_seed = (params, opt_state, state, ids, offsets)
        return jax.lax.map(lambda xs: one_seed(*xs, data, norm, u), per_seed)

    return jax.jit(each_seed)


def init_training(
    est: Any, cfg: BenchConfig, data: scripted.Episode, norm: nz.NormaliserState
) -> tuple[Any, Any, Any, jax.Array, jax.Array]:
    """(params [S], opt_state [S], state [S], ids [S, rows, E], offsets [S, rows]) of every
    training seed: seed s alone would start from the same weights and streams."""
    n_ep, length = data.proprio.shape[:2]
    horizon = (cfg.updates + 1) * cfg.window
    keys, ids, offsets = [], [], []
    for seed in cfg.training_seeds():
        k_init, k_ids, k_off = jax.random.split(jax.random.PRNGKey(seed), 3)
        keys.append(k_init)
        ids.append(stream_indices(k_ids, n_ep, cfg.rows, length, horizon))
        offsets.append(jax.random.randint(k_off, (cfg.rows,), 0, length))
    ids, offsets = jnp.stack(ids), jnp.stack(offsets)
    example = window_obs(data, ids[0, :, :1], jnp.zeros((cfg.rows, 1), jnp.int32))
    example = jax.tree.map(lambda x: x[:, 0], _normalised(norm, example))
    # vmap draws the same initial weights as one init per key (JAX's PRNG is vmap-invariant).
    params = jax.vmap(lambda k: est.init(k, example))(jnp.stack(keys))
    opt_state = jax.vmap(_optimizer(cfg).init)(params)
    state = _stack([est.initial_state(cfg.rows)] * cfg.seeds)
    return params, opt_state, state, ids, offsets


def train_backbone(
    kind: str, cfg: BenchConfig, data: scripted.Episode, log: Callable[[str], None] = print
) -> Trained:
    """Train one backbone's estimator for every training seed on the stacked episodes `data`.

    `data` is [N, T, ...]; the seeds (in one step, `cfg.seed_batching`) differ in initialisation
    and stream order."""
    est = est_lib.Estimator(estimator_config(cfg.estimator, kind))
    norm = proprio_normaliser(data)
    params, opt_state, state, ids, offsets = init_training(est, cfg, data, norm)
    update = make_train_step(est, cfg, data.proprio.shape[1])
    t0 = time.perf_counter()
    mse = jnp.full((cfg.seeds,), jnp.nan)
    for u in range(cfg.updates):
        params, opt_state, state, mse = update(
            params, opt_state, state, ids, offsets, data, norm, jnp.int32(u)
        )
        if u == 0 or (u + 1) % max(1, cfg.updates // 10) == 0:
            rmse = np.sqrt(np.asarray(mse))
            log(
                f"  {kind:16s} window {u + 1:5d}/{cfg.updates}  map RMSE "
                + " ".join(f"{r:.4f}" for r in rmse)
                + f" m  ({time.perf_counter() - t0:.1f} s)"
            )
    jax.block_until_ready(params)
    seconds = time.perf_counter() - t0
    one = jax.tree.map(lambda x: x[0], params)
    return Trained(
        kind,
        est,
        params,
        norm,
        param_count(one),
        backbone_param_count(one),
        tuple(float(v) for v in np.sqrt(np.asarray(mse))),
        seconds,
        cfg.training_seeds(),
        cfg.seed_batching,
    )


def training_key(cfg: BenchConfig, kind: str) -> str:
    """What a trained estimator depends on (every setting but the evaluation's), as JSON."""
    fields = {k: v for k, v in dataclasses.asdict(cfg).items() if k not in _EVAL_ONLY_FIELDS}
    # The scripted walk takes its phases from the protocol (train_schedule below), never from
    # the command's drawn-phase bounds; left out, estimators saved before they existed still load.
    for name in ("t_forward_max", "t_backward_max"):
        fields["walk"]["command"].pop(name)
    # `train_seed=None` and `train_seed=seed` are one setting, kept out of the key so estimators
    # saved before the field existed still load; any other first training seed is in it.
    if cfg.train_seed in (None, cfg.seed):
        fields.pop("train_seed")
    fields.pop("seed_batching")  # how the seeds share a program, not what they learn
    # The training walk's resolved durations: P5's backward time is an evaluation field except
    # where P5 is also the training walk.
    fields["train_schedule"] = dataclasses.asdict(cfg.train_protocol())
    return json.dumps({"kind": kind, **fields}, sort_keys=True, default=str)


def save_trained(path: Path, cfg: BenchConfig, trained: Trained) -> Path:
    """Write one backbone's estimators (all seeds) and normaliser to `path` (msgpack)."""
    from flax import serialization

    blob = {
        "key": training_key(cfg, trained.kind),
        "params": jax.device_get(trained.params),
        "normaliser": jax.device_get(trained.normaliser._asdict()),
        "final_loss": list(trained.final_loss),
        "seconds": trained.seconds,
        "seeds": list(trained.seeds),
        "seed_batching": trained.seed_batching,
    }
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(serialization.msgpack_serialize(blob))
    return path


def load_trained(path: Path, cfg: BenchConfig, kind: str) -> Trained | None:
    """The estimators saved at `path` if they were trained with `cfg` (else None)."""
    from flax import serialization

    if not path.is_file():
        return None
    blob = serialization.msgpack_restore(path.read_bytes())
    if blob.get("key") != training_key(cfg, kind):
        return None
    return _trained_from_blob(cfg, kind, blob)


def _trained_from_blob(cfg: BenchConfig, kind: str, blob: dict) -> Trained:
    """`Trained` from a saved blob's params [S, ...], normaliser, final_loss, seconds, seeds."""
    params = jax.tree.map(jnp.asarray, blob["params"])
    one = jax.tree.map(lambda x: x[0], params)
    return Trained(
        kind,
        est_lib.Estimator(estimator_config(cfg.estimator, kind)),
        params,
        nz.NormaliserState(**jax.tree.map(jnp.asarray, blob["normaliser"])),
        param_count(one),
        backbone_param_count(one),
        tuple(float(v) for v in blob["final_loss"]),
        float(blob["seconds"]),
        tuple(int(s) for s in blob["seeds"]),
        str(blob.get("seed_batching", "vmap")),
    )


def _seedless(key: str) -> dict:
    """A training key's fields (JSON) without its training seeds: what runs that split one
    run's seeds (`train_seed`, `seeds`) share."""
    fields = json.loads(key)
    for name in ("seeds", "train_seed"):
        fields.pop(name, None)
    return fields


def _differences(here: Any, there: Any, prefix: str = "") -> list[str]:
    """'field: X here, Y there' for each (dotted) field where two key dicts differ."""
    if isinstance(here, dict) and isinstance(there, dict):
        return [
            line
            for k in sorted(here.keys() | there.keys())
            for line in _differences(here.get(k), there.get(k), f"{prefix}{k}.")
        ]
    return [] if here == there else [f"{prefix[:-1]}: {here!r} here, {there!r} there"]


def trained_path(source: Path, kind: str) -> Path:
    """Where a run saved `kind`'s estimators: SOURCE/trained/<kind>.msgpack, or
    SOURCE/<kind>.msgpack where SOURCE is the trained/ folder itself."""
    nested = Path(source) / "trained" / f"{kind}.msgpack"
    return nested if nested.is_file() else Path(source) / f"{kind}.msgpack"


def _same_normaliser(a: dict, b: dict) -> bool:
    """Whether two saved normalisers (nested dicts of arrays) hold the same statistics."""
    la, lb = jax.tree.leaves(a), jax.tree.leaves(b)
    return jax.tree.structure(a) == jax.tree.structure(b) and all(
        np.shape(x) == np.shape(y) and np.allclose(x, y, rtol=1e-5, atol=1e-7)
        for x, y in zip(la, lb, strict=True)
    )


def _read_sources(
    cfg: BenchConfig, kind: str, sources: Sequence[Path]
) -> dict[int, tuple[Path, int, dict]]:
    """{training seed: (file, index in it, its blob)} of `kind`'s estimators saved by the runs
    `sources`, exactly the training seeds of `cfg`; ValueError naming the source, the setting or
    the seed where they cannot be those of `cfg` (no file, other settings or training data, a
    seed twice, one missing, one not asked for)."""
    from flax import serialization

    want = _seedless(training_key(cfg, kind))
    asked = cfg.training_seeds()
    found: dict[int, tuple[Path, int, dict]] = {}
    files: dict[Path, Path] = {}
    for source in sources:
        path = trained_path(source, kind)
        if not path.is_file():
            raise ValueError(
                f"--trained-from: {source} holds no saved {kind} estimators (neither "
                f"{Path(source) / 'trained' / path.name} nor {path})"
            )
        if path.resolve() in files:
            raise ValueError(f"--trained-from: {source} and {files[path.resolve()]} are one run")
        files[path.resolve()] = Path(source)
        blob = serialization.msgpack_restore(path.read_bytes())
        diff = _differences(want, _seedless(blob.get("key", "{}")))
        if diff:
            raise ValueError(
                f"--trained-from: {path} was trained with other settings than this run's: "
                + "; ".join(diff[:4])
                + ("; ..." if len(diff) > 4 else "")
            )
        seeds = [int(v) for v in blob["seeds"]]
        extra = [v for v in seeds if v not in asked]
        if extra:
            raise ValueError(
                f"--trained-from: {path} holds training seed(s) {', '.join(map(str, extra))}, "
                f"which this run's --seeds/--train-seed do not ask for ({list(asked)})"
            )
        if found:  # the same data give the same statistics; other data, other inputs
            first_path, _, first = next(iter(found.values()))
            if not _same_normaliser(first["normaliser"], blob["normaliser"]):
                raise ValueError(
                    f"--trained-from: {path} normalised its inputs otherwise than {first_path} "
                    "(other training data?)"
                )
        for i, seed in enumerate(seeds):
            if seed in found:
                raise ValueError(
                    f"--trained-from: training seed {seed} of {kind} is in both {found[seed][0]} "
                    f"and {path}"
                )
            found[seed] = (path, i, blob)
    missing = [v for v in asked if v not in found]
    if missing:
        raise ValueError(
            f"--trained-from: no saved {kind} estimator of training seed(s) "
            f"{', '.join(map(str, missing))} (the sources hold {sorted(found) or 'none'}; "
            f"this run's --seeds/--train-seed ask for {list(asked)})"
        )
    return {v: found[v] for v in asked}


def gather_trained(cfg: BenchConfig, kind: str, sources: Sequence[Path]) -> Trained:
    """`kind`'s estimators for every training seed of `cfg`, gathered from runs that trained
    them split over `--train-seed` (params stacked [S, ...] in seed order; `seconds` the
    sources' training seconds summed), as one run of `cfg.seeds` seeds would hold them."""
    by_seed = _read_sources(cfg, kind, sources)
    seconds_per_file = {path: float(b["seconds"]) for path, _, b in by_seed.values()}
    merged = {  # the blob one run of all these seeds would have saved
        "params": _stack(
            [jax.tree.map(lambda x, i=i: x[i], b["params"]) for _, i, b in by_seed.values()]
        ),
        "normaliser": next(iter(by_seed.values()))[2]["normaliser"],
        "final_loss": [b["final_loss"][i] for _, i, b in by_seed.values()],
        "seconds": sum(seconds_per_file.values()),
        "seeds": list(by_seed),
        # One layout if the sources agree, else theirs in seed order ("vmap+map").
        "seed_batching": "+".join(
            dict.fromkeys(str(b.get("seed_batching", "vmap")) for _, _, b in by_seed.values())
        ),
    }
    return _trained_from_blob(cfg, kind, merged)


def make_eval_window(est: Any) -> Callable:
    """The jitted evaluation of one window for every seed: (params [S], normaliser, state [S],
    obs [N, K, ...], resets [N, K], target map [N, K, H_m, W_m]) -> (state [S], per-row map MSE
    [S, N, K, H_m]); its compilation depends only on (S, N, K)."""

    def run_window(params: Any, norm: Any, state: Any, obs: dict, resets: jax.Array, target):  # noqa: ANN001, ANN202
        def one(p: Any, s: Any) -> tuple:
            s, out = est.sequence(p, s, _normalised(norm, obs), resets)
            return s, jnp.mean(jnp.square(out.map - target), axis=-1)

        return jax.vmap(one)(params, state)

    return jax.jit(run_window)


class Evaluator(NamedTuple):
    """The estimator's map error on stacked episodes [N, T, ...] (see `make_evaluator`)."""

    # (episodes, length L, zero_at) -> per-row map MSE [S, N, L, H_m]
    run: Callable[..., np.ndarray]
    # (episodes, length L, zero_at) -> (normal, zeroed) per-row map MSE, each [S, N, L, H_m]
    with_zeroed: Callable[..., tuple[np.ndarray, np.ndarray]]

    def __call__(
        self, ep: scripted.Episode, length: int | None = None, zero_at: int | None = None
    ) -> np.ndarray:
        """Per-row map MSE [S, N, L, H_m] (m^2) of every seed's estimator; see `make_evaluator`."""
        return self.run(ep, length, zero_at)


def make_evaluator(
    trained: Trained, window: int, every: int, map_target_clip: float | None = None
) -> Evaluator:
    """An `Evaluator`: (stacked episodes [N, T, ...], length L <= T, zero_at) -> per-row map MSE
    [S, N, L, H_m] (m^2, mean over the W_m cells of each map row, every seed's estimator), against
    the map clipped to +-map_target_clip m (None: the raw map); `zero_at` (a step, or None)
    zeroes the estimator state before that step, as an episode start does. `with_zeroed` returns
    the normal run and the one zeroed at `zero_at` together: the zeroed run starts from the normal
    run's state at the window holding `zero_at` (everything before is the same computation), which
    saves a quarter (P1) to three fifths (P2) of a second full replay.

    The estimator runs in windows of K with the state carried between them (no gradients), which
    equals step-by-step inference; its compilation depends only on (S, N, K), so every protocol
    length (and every process, through the persistent cache) shares it. `every` is the camera's
    refresh period in steps.
    """
    est, params, norm = trained.estimator, trained.params, trained.normaliser
    max_frames = max_window_frames(window, every)
    n_seeds = jax.tree.leaves(params)[0].shape[0]
    run_window = make_eval_window(est)

    @jax.jit
    def gather(ep: scripted.Episode, t0: jax.Array, length: jax.Array, zero_at: jax.Array) -> tuple:
        n = ep.proprio.shape[0]
        # Steps past the end repeat the last one; their outputs are dropped.
        steps = jnp.minimum(t0 + jnp.arange(window), length - 1)[None, :].repeat(n, 0)
        ids = jnp.arange(n)[:, None].repeat(window, 1)
        target = map_target(ep.map[ids, steps], map_target_clip)
        # A reset flag zeroes the state before that step's input (the trainer's episode start).
        resets = (steps == 0) | (steps == zero_at)
        return window_obs(ep, ids, steps, max_frames), resets, target

    def span(
        ep: scripted.Episode, length: int, zero_at: int | None, t_from: int, t_to: int, state: Any
    ) -> tuple[Any, list[np.ndarray]]:
        """Windows starting at t_from, t_from + K, .. below t_to: (state after, their rows)."""
        at = jnp.int32(-1 if zero_at is None else zero_at)
        out = []
        for t0 in range(t_from, t_to, window):
            obs, resets, target = gather(ep, jnp.int32(t0), jnp.int32(length), at)
            state, rows = run_window(params, norm, state, obs, resets, target)
            out.append(np.asarray(rows))
        return state, out

    def checked(ep: scripted.Episode, length: int | None, zero_at: int | None) -> tuple:
        n, total = ep.proprio.shape[:2]
        length = total if length is None else length
        if zero_at is not None and not 0 <= zero_at < length:
            raise ValueError(f"evaluate: zero_at must be a step in [0, {length}), got {zero_at}")
        return length, _stack([est.initial_state(n)] * n_seeds)

    def run(ep: scripted.Episode, length: int | None = None, zero_at: int | None = None):  # noqa: ANN202
        length, state = checked(ep, length, zero_at)
        _, rows = span(ep, length, zero_at, 0, length, state)
        return np.concatenate(rows, axis=2)[:, :, :length]

    def with_zeroed(ep: scripted.Episode, length: int | None, zero_at: int):  # noqa: ANN202
        if zero_at is None:
            raise ValueError("evaluate: with_zeroed needs zero_at, a step")
        length, state = checked(ep, length, zero_at)
        fork = zero_at // window * window  # the start of the window that holds zero_at
        state, head = span(ep, length, None, 0, fork, state)
        _, normal = span(ep, length, None, fork, length, state)
        _, zeroed = span(ep, length, zero_at, fork, length, state)
        return tuple(
            np.concatenate(head + tail, axis=2)[:, :, :length] for tail in (normal, zeroed)
        )

    return Evaluator(run, with_zeroed)


def step_rmse(row_mse: np.ndarray) -> np.ndarray:
    """Per-step map RMSE [...] (m) from per-row MSE [..., H_m] (every row has W_m cells)."""
    return np.sqrt(np.mean(np.asarray(row_mse, np.float64), axis=-1))


# ----------------------------------------------------------------------------------------------
# The whole benchmark


@dataclasses.dataclass
class CellResult:
    """One (backbone, protocol, delta) cell: traces [S, N, T] of per-step map RMSE (m), for S
    training seeds and N lanes; the backward phase starts at step `backward_start`."""

    backbone: str
    protocol: P.Protocol
    delta: float
    backward_start: int
    forward_steps: int
    rmse: np.ndarray
    # The same walks with the state zeroed at backward_start (no memory of the forward phase),
    # [S, N, T] like `rmse`; None where not evaluated (pause cells, zeroed_reference off).
    zeroed_rmse: np.ndarray | None = None

    @property
    def seed_backward_rmse_zeroed(self) -> np.ndarray:
        """Backward-phase map RMSE per seed [S] (m) with the memory zeroed at the switch."""
        return pooled_backward_rmse([self], zeroed=True)

    @property
    def seed_backward_rmse(self) -> np.ndarray:
        """Map RMSE pooled over the backward phase of every lane, per seed [S] (m)."""
        return pooled_backward_rmse([self])

    @property
    def backward_rmse(self) -> float:
        """Mean over seeds of the backward-phase map RMSE (m)."""
        return float(np.mean(self.seed_backward_rmse))

    @property
    def backward_rmse_std(self) -> float:
        """Sample standard deviation over seeds of the backward-phase RMSE (m; NaN for 1 seed)."""
        v = self.seed_backward_rmse
        return float(np.std(v, ddof=1)) if v.size > 1 else float("nan")

    @property
    def forward_rmse(self) -> float:
        """Mean over seeds of the map RMSE pooled over the forward phase of every lane (m)."""
        return float(np.mean([P.pooled_rmse(r[:, : self.forward_steps]) for r in self.rmse]))


def pooled_backward_rmse(cells: Sequence[CellResult], zeroed: bool = False) -> np.ndarray:
    """Map RMSE per seed [S] (m) pooled over the backward phase of every lane of `cells` (their
    `zeroed_rmse` traces where `zeroed`); the cells may differ in length."""
    traces = []
    for c in cells:
        t = c.zeroed_rmse if zeroed else c.rmse
        if t is None:
            raise ValueError(f"{c.backbone} {c.protocol.name}: no zeroed evaluation")
        traces.append(t[:, :, c.backward_start :])
    return np.array(
        [
            P.pooled_rmse(np.concatenate([t[s].ravel() for t in traces]))
            for s in range(len(traces[0]))
        ]
    )


class Recall(NamedTuple):
    """The recall curve: fine bins `edges` [M + 1] (m) and, per (backbone, protocol, delta),
    (sums of squared row errors [S, M], sample counts [M]) over the backward phase; `zeroed`
    the same for the walks evaluated with the state zeroed at the switch (None: not evaluated)."""

    edges: np.ndarray
    bins: dict[tuple[str, str, float], tuple[np.ndarray, np.ndarray]]
    near: float
    far: float
    zeroed: dict[tuple[str, str, float], tuple[np.ndarray, np.ndarray]] | None = None

    def has_zeroed(self, backbone: str) -> bool:
        """Whether the memory-zeroed curve was evaluated for `backbone`."""
        return bool(self.zeroed) and any(k[0] == backbone for k in self.zeroed)

    def pooled(
        self,
        backbone: str,
        deltas: Sequence[float] | None = None,
        edges: np.ndarray | None = None,
        zeroed: bool = False,
    ) -> tuple[np.ndarray, np.ndarray]:
        """(RMSE per seed [S, M'], counts [M']) of one backbone over every protocol and the given
        deltas (None: all), in `edges` (a subset of the fine edges; None: the fine ones); of the
        memory-zeroed walks where `zeroed`."""
        if zeroed and not self.has_zeroed(backbone):
            raise ValueError(f"Recall.pooled: no memory-zeroed curve for {backbone!r}")
        bins = self.zeroed if zeroed else self.bins
        keys = [k for k in bins if k[0] == backbone and (deltas is None or k[2] in deltas)]
        sums = sum(bins[k][0] for k in keys)
        counts = sum(bins[k][1] for k in keys)
        if edges is not None:
            at = np.searchsorted(self.edges, edges)
            if not np.allclose(self.edges[np.minimum(at, len(self.edges) - 1)], edges):
                raise ValueError(f"Recall.pooled: edges {edges!r} are not fine-bin edges")
            sums = np.add.reduceat(sums, at[:-1], axis=1)[:, : len(edges) - 1]
            counts = np.add.reduceat(counts, at[:-1])[: len(edges) - 1]
        return pooled_bins(sums, counts), counts


class BenchResult(NamedTuple):
    """Everything a run produced: estimators, P1-P5 cells, pause cells, the recall curve and
    seconds per stage."""

    trained: list[Trained]
    cells: list[CellResult]
    pause_cells: list[CellResult]
    recall: Recall
    timings: dict[str, float]


def eval_lanes_for(cfg: BenchConfig, delta: float) -> Lanes:
    """The fixed evaluation lanes at `delta`: types cycled, seeds disjoint from training's.

    Every protocol walks the same lanes, so protocols differ only in their durations.
    """
    n = cfg.eval_lanes
    types = [cfg.terrain_types[i % len(cfg.terrain_types)] for i in range(n)]
    seeds = [10_000_000 + round(delta * 1000) * 1000 + i for i in range(n)]
    return make_lanes(cfg.terrain, [delta] * n, types, seeds)


def train_lanes_for(cfg: BenchConfig) -> Lanes:
    """The training lanes: delta uniform in `train_delta_range`, types cycled, seeds 0..N-1."""
    rng = np.random.default_rng(cfg.seed)
    n = cfg.train_lanes
    deltas = rng.uniform(*cfg.train_delta_range, size=n).round(3)
    types = [cfg.terrain_types[i % len(cfg.terrain_types)] for i in range(n)]
    return make_lanes(
        cfg.terrain, deltas.tolist(), types, [cfg.seed * 1_000_003 + i for i in range(n)]
    )


def render_training_data(cfg: BenchConfig) -> scripted.Episode:
    """The rendered training episodes [train_lanes, T, ...] (`cfg.train_protocol()`'s schedule)."""
    sched = cfg.train_protocol().schedule(cfg.walk.dt)
    key = jax.random.PRNGKey(cfg.seed + 1)
    return render_episodes(train_lanes_for(cfg), sched, cfg.walk, key, cfg.render_batch)


def get_trained(
    cfg: BenchConfig,
    kinds: Sequence[str],
    trained_dir: Path | None = None,
    log: Callable[[str], None] = print,
    timings: dict[str, float] | None = None,
    reuse: bool = True,
    sources: Sequence[Path] = (),
) -> list[Trained]:
    """Every backbone of `kinds` trained with `cfg`: loaded from `trained_dir/<kind>.msgpack`
    where one was saved with the same training settings (and `reuse`), else trained; gathered
    from the runs `sources` instead where given (`gather_trained`; nothing is loaded from
    `trained_dir` or trained then); saved in `trained_dir` either way."""
    timings = {} if timings is None else timings
    out: dict[str, Trained] = {}
    for kind in kinds:
        path = trained_dir / f"{kind}.msgpack" if trained_dir is not None else None
        # Sources are read even where trained_dir holds a gathered run: one of them may be new.
        found = (
            load_trained(path, cfg, kind) if path is not None and reuse and not sources else None
        )
        if found is not None:
            log(f"loaded {kind} ({len(found.seeds)} seeds) from {trained_dir}")
            out[kind] = found
        elif sources:
            out[kind] = gather_trained(cfg, kind, sources)
            log(f"gathered {kind} training seeds {list(out[kind].seeds)} from "
                f"{', '.join(str(s) for s in sources)}")  # fmt: skip
            if trained_dir is not None:
                save_trained(trained_dir / f"{kind}.msgpack", cfg, out[kind])
    missing = [k for k in kinds if k not in out]
    if missing:
        t0 = time.perf_counter()
        data = render_training_data(cfg)
        jax.block_until_ready(data)
        timings["render_train"] = time.perf_counter() - t0
        log(
            f"rendered {cfg.train_lanes} training episodes of {data.proprio.shape[1]} steps in "
            f"{timings['render_train']:.1f} s"
        )
        for kind in missing:
            t0 = time.perf_counter()
            tr = train_backbone(kind, cfg, data, log)
            timings[f"train_{kind}"] = time.perf_counter() - t0  # compilation included
            log(
                f"trained {kind}: {tr.params_total} params ({tr.params_backbone} in the backbone), "
                f"{len(tr.seeds)} seeds, {timings[f'train_{kind}']:.1f} s"
            )
            if trained_dir is not None:
                save_trained(trained_dir / f"{kind}.msgpack", cfg, tr)
            out[kind] = tr
        del data
    return [out[k] for k in kinds]


def cell_key(cfg: BenchConfig, protocol_name: str, delta: float) -> jax.Array:
    """The walk's key for a (protocol, delta) cell; a paused protocol walks its base's walk."""
    base = protocol_name.split("_pause")[0]
    return jax.random.fold_in(
        jax.random.fold_in(jax.random.PRNGKey(cfg.seed + 7), zlib.crc32(base.encode())),
        round(delta * 1000),
    )


def run_benchmark(
    cfg: BenchConfig,
    log: Callable[[str], None] = print,
    trained_dir: Path | None = None,
    reuse: bool = True,
    sources: Sequence[Path] = (),
) -> BenchResult:
    """Train every backbone (or load it from `trained_dir` or gather it from the runs `sources`,
    see `get_trained`), evaluate every P1-P5 cell, every pause and the recall curve."""
    timings: dict[str, float] = {}
    dt = cfg.walk.dt
    protocols, pauses = cfg.protocol_list(), cfg.pause_list()
    cfg.check_lanes()  # before any compile or render
    trained = get_trained(cfg, cfg.backbones, trained_dir, log, timings, reuse, sources)

    every = cfg.walk.camera.update_every
    evaluators = [make_evaluator(tr, cfg.window, every, cfg.map_target_clip) for tr in trained]
    near, far = camera_footprint(cfg.walk.camera, cfg.walk.body_height)
    offsets = jnp.asarray(elevation_lib.map_points(cfg.walk.map)[:, 0, 0])
    distance_fn = jax.jit(lambda x: recall_distance(x, offsets, near, far))
    recall = Recall(recall_edges(cfg), {}, near, far, {} if cfg.zeroed_reference else None)
    log(f"camera footprint along the centre line: {near:.2f} to {far:.2f} m ahead of the base")
    longest = max(p.schedule(dt).total_steps for p in protocols + pauses)
    t_render = t_eval = t_recall = 0.0

    lanes_at: dict[float, Lanes] = {}  # every protocol walks the same lanes at a delta
    # Every evaluated cell by (protocol, delta): a pause of 0 s is its protocol's cell (the same
    # name, schedule, key and lanes), so the pause pass takes it instead of computing it again.
    done: dict[tuple[P.Protocol, float], list[CellResult]] = {}

    def run_cells(group: Sequence[P.Protocol], with_recall: bool) -> list[CellResult]:
        nonlocal t_render, t_eval, t_recall
        out: list[CellResult] = []
        zeroed = with_recall and cfg.zeroed_reference  # the P1-P5 cells only, not the pauses
        for protocol in group:
            sched = protocol.schedule(dt)
            for delta in P.parse_deltas(cfg.deltas):
                if not with_recall and (protocol, delta) in done:  # pause 0 is the P1 cell itself
                    out += [dataclasses.replace(c, zeroed_rmse=None) for c in done[protocol, delta]]
                    log(f"{protocol.label} delta={delta}: the same walks as above, reused")
                    continue
                t0 = time.perf_counter()
                if delta not in lanes_at:
                    lanes_at[delta] = eval_lanes_for(cfg, delta)
                lanes = lanes_at[delta]
                key = cell_key(cfg, protocol.name, delta)
                ep = render_episodes(lanes, sched, cfg.walk, key, cfg.render_batch, longest)
                jax.block_until_ready(ep)
                t1 = time.perf_counter()
                t_render += t1 - t0
                if with_recall:
                    dist = np.asarray(distance_fn(ep.pose.pos[:, :, 0]))
                    dist = dist[:, sched.backward_start : sched.total_steps]
                t2 = time.perf_counter()
                t_recall += t2 - t1
                backs, zbacks = [], []
                for tr, evaluate in zip(trained, evaluators, strict=True):
                    if zeroed:
                        rows, z = evaluate.with_zeroed(ep, sched.total_steps, sched.backward_start)
                        zbacks.append(z[:, :, sched.backward_start :])
                    else:
                        rows, z = evaluate(ep, sched.total_steps), None
                    out.append(CellResult(tr.kind, protocol, delta, sched.backward_start,
                                          sched.forward_steps, step_rmse(rows),
                                          None if z is None else step_rmse(z)))  # fmt: skip
                    backs.append(rows[:, :, sched.backward_start :])
                t3 = time.perf_counter()
                t_eval += t3 - t2
                if with_recall:  # one binning of the cell's distances for every backbone's seeds
                    # The zeroed walks' curve separates recall (what the state kept of the
                    # forward phase) from how well the estimator does on what it sees anew.
                    for store, rows_ in ((recall.bins, backs), (recall.zeroed, zbacks)):
                        if not rows_:
                            continue
                        sums, counts = recall_bins(dist, np.concatenate(rows_), recall.edges)
                        for i, tr in enumerate(trained):
                            part = sums[i * cfg.seeds : (i + 1) * cfg.seeds]
                            store[(tr.kind, protocol.name, delta)] = (part, counts)
                    t_recall += time.perf_counter() - t3
                done[protocol, delta] = out[-len(trained) :]
                row = "  ".join(f"{c.backbone}={c.backward_rmse:.3f}" for c in out[-len(trained) :])
                log(f"{protocol.label} delta={delta}: backward RMSE {row}")
        return out

    cells = run_cells(protocols, with_recall=True)
    pause_cells = run_cells(pauses, with_recall=False)
    timings["render_eval"], timings["evaluate"], timings["recall"] = t_render, t_eval, t_recall
    return BenchResult(trained, cells, pause_cells, recall, timings)


# ----------------------------------------------------------------------------------------------
# Outputs


def _pm(mean: float, std: float) -> str:
    """'0.123 ± 0.004' (or '0.123' where the spread is undefined)."""
    return f"{mean:.3f}" if not np.isfinite(std) else f"{mean:.3f} ± {std:.3f}"


def results_table(
    cells: Sequence[CellResult],
    protocols: Sequence[P.Protocol],
    deltas: Sequence[float],
    backbones: Sequence[str],
) -> str:
    """Markdown table in Table I's layout: a row per backbone, columns protocol x delta; each
    cell the mean ± sample std over seeds, the lowest mean of each column in bold."""
    by = {(c.backbone, c.protocol.name, c.delta): c for c in cells}
    head = ["Backbone"] + [f"{p.name} δ={d:g}" for p in protocols for d in deltas]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for b in backbones:
        row = []
        for p in protocols:
            for d in deltas:
                c = by[(b, p.name, d)]
                best = min(by[(o, p.name, d)].backward_rmse for o in backbones)
                text = _pm(c.backward_rmse, c.backward_rmse_std)
                bold = c.backward_rmse == best and len(backbones) > 1
                row.append(f"**{text}**" if bold else text)
        lines.append("| " + " | ".join([b, *row]) + " |")
    return "\n".join(lines)


def zeroed_table(
    cells: Sequence[CellResult], protocols: Sequence[P.Protocol], backbones: Sequence[str]
) -> str:
    """Markdown: per backbone and protocol (every delta's lanes pooled), the backward RMSE with
    the memory kept / zeroed at the switch (m, mean over seeds) and the share of the zeroed error
    that the memory removes, 1 - kept / zeroed (per seed, then averaged)."""
    head = ["Backbone"] + [p.name for p in protocols] + ["all"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]

    for b in backbones:
        row = [b]
        groups = [[c for c in cells if c.backbone == b and c.protocol.name == p.name]
                  for p in protocols]  # fmt: skip
        for group in [*groups, [c for g in groups for c in g]]:
            kept, zero = pooled_backward_rmse(group), pooled_backward_rmse(group, zeroed=True)
            share = float(np.mean(1.0 - kept / zero))
            row.append(f"{kept.mean():.3f} / {zero.mean():.3f} ({100 * share:+.0f}%)")
        lines.append("| " + " | ".join(row) + " |")
    return "\n".join(lines)


def pause_summary(
    pause_cells: Sequence[CellResult], backbones: Sequence[str]
) -> dict[tuple[str, str], np.ndarray]:
    """Backward RMSE per seed [S] (m) for each (backbone, pause protocol), pooled over the
    lanes of every delta."""
    out = {}
    for b in backbones:
        for name in dict.fromkeys(c.protocol.name for c in pause_cells):
            group = [c for c in pause_cells if c.backbone == b and c.protocol.name == name]
            out[(b, name)] = pooled_backward_rmse(group)
    return out


def pause_table(pause_cells: Sequence[CellResult], backbones: Sequence[str]) -> str:
    """Markdown: backward RMSE (mean ± std over seeds, pooled over deltas) per backbone and pause,
    and the change from no pause."""
    if not pause_cells:
        return "(no pauses run)"
    protocols = list({c.protocol.name: c.protocol for c in pause_cells}.values())
    summary = pause_summary(pause_cells, backbones)
    head = ["Backbone"] + [f"pause {p.pause_s:g} s" for p in protocols]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for b in backbones:
        base = summary[(b, protocols[0].name)].mean()
        row = []
        for p in protocols:
            v = summary[(b, p.name)]
            std = float(np.std(v, ddof=1)) if v.size > 1 else float("nan")
            change = "" if p is protocols[0] else f" ({100 * (v.mean() / base - 1):+.0f}%)"
            row.append(_pm(float(v.mean()), std) + change)
        lines.append("| " + " | ".join([b, *row]) + " |")
    return "\n".join(lines)


def recall_table(recall: Recall, cfg: BenchConfig) -> str:
    """Markdown: backward RMSE (mean ± std over seeds, all protocols and deltas) per backbone in
    ranges of metres walked since the terrain was last in view; a row below each with the
    state zeroed at the switch where that was evaluated."""
    unit = 2 * cfg.recall_bin_m
    edges = np.asarray(RECALL_SUMMARY_EDGES, np.float64) * unit
    cols = None
    lines: list[str] = []
    for b in cfg.backbones:
        if not any(k[0] == b for k in recall.bins):
            continue
        for zeroed in (False, True) if recall.has_zeroed(b) else (False,):
            rmse, counts = recall.pooled(b, edges=edges, zeroed=zeroed)
            if cols is None:
                cols = [i for i in range(len(counts)) if counts[i] > 0]
                head = ["Backbone"] + [f"{edges[i]:g}-{edges[i + 1]:g} m" for i in cols]
                lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
            n = rmse.shape[0]
            std = np.std(rmse, axis=0, ddof=1) if n > 1 else np.full(rmse.shape[1], np.nan)
            vals = [_pm(float(np.mean(rmse[:, i])), float(std[i])) for i in cols]
            lines.append("| " + " | ".join([f"{b}, zeroed" if zeroed else b, *vals]) + " |")
    if cols is not None:
        lines.append("| samples (map rows) | " + " | ".join(f"{counts[i]:,}" for i in cols) + " |")
    return "\n".join(lines)


def _plot_setup() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_pauses(
    path: Path, pause_cells: Sequence[CellResult], backbones: Sequence[str], title: str
) -> None:
    """Backward RMSE against the pause (s), a curve per backbone, error bars the seeds' std."""
    plt = _plot_setup()
    summary = pause_summary(pause_cells, backbones)
    protocols = list({c.protocol.name: c.protocol for c in pause_cells}.values())
    fig, ax = plt.subplots(figsize=(4.8, 3.4), layout="constrained")
    xs = [p.pause_s for p in protocols]
    for b in backbones:
        vals = [summary[(b, p.name)] for p in protocols]
        err = [float(np.std(v, ddof=1)) if v.size > 1 else 0.0 for v in vals]
        ax.errorbar(xs, [v.mean() for v in vals], yerr=err, marker="o", ms=3, capsize=2, label=b)
    ax.set_xlabel("standing still before the backward phase (s)")
    ax.set_ylabel("backward map RMSE (m)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    ax.set_title(title, fontsize=8, wrap=True)
    fig.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(fig)


def plot_recall(
    path: Path, recall: Recall, backbones: Sequence[str], deltas: Sequence[float], title: str
) -> None:
    """Backward RMSE against metres walked since the terrain was in view: one panel for all
    deltas, one per delta; a curve per backbone (mean over seeds, band: the seeds' std), dashed
    in the same colour (mean only, no band) with the state zeroed at the switch where that was
    evaluated."""
    plt = _plot_setup()
    groups = [("all δ", None)] + [(f"δ={d:g}", [d]) for d in deltas]
    fig, axes = plt.subplots(
        1, len(groups), figsize=(3.2 * len(groups), 2.8), sharey=True, squeeze=False,
        layout="constrained",
    )  # fmt: skip
    centres = 0.5 * (recall.edges[:-1] + recall.edges[1:])
    for ax, (label, ds) in zip(axes[0], groups, strict=True):
        for b in backbones:
            if not any(k[0] == b for k in recall.bins):
                continue
            rmse, counts = recall.pooled(b, ds)
            ok = counts > 0
            rmse = rmse[:, ok]  # every seed is finite where a bin has samples
            mean = rmse.mean(axis=0)
            (line,) = ax.plot(centres[ok], mean, lw=1.2, label=b)
            if rmse.shape[0] > 1:
                std = rmse.std(axis=0, ddof=1)
                ax.fill_between(centres[ok], mean - std, mean + std,
                                color=line.get_color(), alpha=0.2, lw=0)  # fmt: skip
            if recall.has_zeroed(b):
                z, z_counts = recall.pooled(b, ds, zeroed=True)
                z_ok = z_counts > 0
                ax.plot(centres[z_ok], z[:, z_ok].mean(axis=0), lw=1.0, ls="--",
                        color=line.get_color(), label=f"{b}, zeroed")  # fmt: skip
        ax.set_title(label, fontsize=8)
        ax.set_xlabel("metres walked since in view")
        ax.grid(alpha=0.3)
    axes[0][0].set_ylabel("backward map RMSE (m)")
    axes[0][0].legend(fontsize=7)
    fig.suptitle(title, fontsize=9, wrap=True)
    fig.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(fig)


def write_outputs(
    out_dir: Path, cfg: BenchConfig, result: BenchResult, size: str
) -> dict[str, Path]:
    """Write the Markdown and CSV tables, the traces and the PNGs; returns their paths."""
    trained, cells, pause_cells, recall, timings = result
    out_dir.mkdir(parents=True, exist_ok=True)
    protocols = cfg.protocol_list()
    deltas = P.parse_deltas(cfg.deltas)
    device = jax.devices()[0].device_kind
    paths = {
        "markdown": out_dir / "memory_bench.md",
        "csv": out_dir / "memory_bench.csv",
        "pause_csv": out_dir / "memory_bench_pause.csv",
        "recall_csv": out_dir / "memory_bench_recall.csv",
        "traces": out_dir / "memory_bench_traces.npz",
        "figure": out_dir / "memory_bench_rmse.png",
        "pause_figure": out_dir / "memory_bench_pause.png",
        "recall_figure": out_dir / "memory_bench_recall.png",
        "config": out_dir / "memory_bench_config.json",
    }
    seeds = ", ".join(str(s) for s in cfg.training_seeds())
    params = "\n".join(
        f"| {t.kind} | {t.params_total} | {t.params_backbone} | "
        f"{' '.join(f'{v:.4f}' for v in t.final_loss)} | {t.seconds:.1f} ({t.seed_batching}) |"
        for t in trained
    )
    pause_label = pause_cells[-1].protocol.label if pause_cells else "-"
    zeroed_section = ""
    if cells and all(c.zeroed_rmse is not None for c in cells):
        zeroed_section = (
            "## What the memory is worth\n\nBackward-phase map RMSE with the estimator state kept "
            "/ zeroed at the switch to walking backward (the same walks; zeroed, the estimator "
            "knows only what it sees from then on), every δ pooled; in brackets the share of the "
            "zeroed error the memory removes.\n\n"
            f"{zeroed_table(cells, protocols, cfg.backbones)}\n\n"
        )
    zeroed_recall = ""
    if recall.zeroed:
        zeroed_recall = (
            " The 'zeroed' rows are the same walks with the state zeroed at the switch, so it "
            "holds only what the camera saw since: the gap to the row above is what the memory of "
            "the forward phase is worth for ground seen that far back."
        )
    md = (
        f"# Terrain-memory benchmark ({size})\n\n"
        f"Device: {device}. Backward-phase map RMSE (m, lower is better; best mean per column in "
        f"bold), mean ± sample std over {cfg.seeds} training seeds ({seeds}), each pooled over "
        f"{cfg.eval_lanes} lanes per cell; trained {cfg.updates} windows of K={cfg.window} on "
        f"{cfg.rows} streams per seed of {cfg.train_protocol().label} episodes. Protocols: "
        f"{', '.join(p.label for p in protocols)}.\n\n"
        f"{results_table(cells, protocols, deltas, cfg.backbones)}\n\n"
        f"## A robot that waits\n\nBackward-phase map RMSE after standing still between the "
        f"phases of {cfg.pause_protocol} (e.g. {pause_label}), pooled over δ = "
        f"{', '.join(f'{d:g}' for d in deltas)}; in brackets the change from the first pause.\n\n"
        f"{pause_table(pause_cells, cfg.backbones)}\n\n"
        f"{zeroed_section}"
        f"## Recall against distance\n\nBackward-phase RMSE of map rows whose ground was last in "
        f"the camera's view the given metres of walking ago (camera footprint {recall.near:.2f}-"
        f"{recall.far:.2f} m ahead of the base on flat ground; 0 m = in view now), all protocols "
        f"and δ pooled.{zeroed_recall}\n\n{recall_table(recall, cfg)}\n\n"
        "| Backbone | parameters | in backbone | last train map RMSE per seed (m) | train s "
        "(compile included; seed layout) |\n"
        f"|---|---|---|---|---|\n{params}\n\n"
        "Timings (s): " + ", ".join(f"{k} {v:.1f}" for k, v in timings.items()) + "\n"
    )
    paths["markdown"].write_text(md)
    _write_cells_csv(paths["csv"], cells, device)
    _write_cells_csv(paths["pause_csv"], pause_cells, device)
    with paths["recall_csv"].open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["backbone", "delta", "bin_lo_m", "bin_hi_m", "samples", "rmse_m_mean",
                    "rmse_m_std", "rmse_m_seeds", "rmse_zeroed_m_mean", "rmse_zeroed_m_std",
                    "rmse_zeroed_m_seeds", "device"])  # fmt: skip
        for b in cfg.backbones:
            for d in deltas:
                rmse, counts = recall.pooled(b, [d])
                z = recall.pooled(b, [d], zeroed=True)[0] if recall.has_zeroed(b) else None
                for i in np.flatnonzero(counts):
                    cols = _seed_columns(rmse[:, i]) + _seed_columns(None if z is None else z[:, i])
                    w.writerow([b, d, recall.edges[i], recall.edges[i + 1], counts[i], *cols,
                                device])  # fmt: skip
    traces: dict[str, np.ndarray] = {}
    for c in cells + pause_cells:
        key = f"{c.backbone}/{c.protocol.name}/{c.delta:g}"
        traces[key] = P.mean_trace(c.rmse.reshape(-1, c.rmse.shape[-1]))
        traces[key + "/seeds"] = np.stack([P.mean_trace(r) for r in c.rmse])
    for (b, p, d), (sums, counts) in recall.bins.items():
        traces[f"recall/{b}/{p}/{d:g}/sums"] = sums
        traces[f"recall/{b}/{p}/{d:g}/counts"] = counts
    for (b, p, d), (sums, _) in (recall.zeroed or {}).items():
        traces[f"recall/{b}/{p}/{d:g}/zeroed_sums"] = sums
    np.savez_compressed(
        paths["traces"],
        **traces,
        dt=np.float32(cfg.walk.dt),
        recall_edges=recall.edges,
        backward_start=np.array(
            [
                [n, b]
                for n, b in {c.protocol.name: c.backward_start for c in cells + pause_cells}.items()
            ]
        ),
    )
    n_seeds = cfg.seeds
    P.plot_backward_traces(
        paths["figure"],
        {
            (c.backbone, c.protocol.name, c.delta): c.rmse[:, :, c.backward_start :].reshape(
                -1, c.rmse.shape[-1] - c.backward_start
            )
            for c in cells
        },
        protocols,
        deltas,
        cfg.backbones,
        dt=cfg.walk.dt,
        title=f"Terrain-memory benchmark ({size}, {device}): map RMSE along the backward path, "
        f"mean of {n_seeds} seeds x {cfg.eval_lanes} lanes",
    )
    if pause_cells:
        plot_pauses(
            paths["pause_figure"],
            pause_cells,
            cfg.backbones,
            f"Backward RMSE after standing still ({cfg.pause_protocol}, {size}, {device})",
        )
    else:
        paths.pop("pause_figure")
    plot_recall(
        paths["recall_figure"],
        recall,
        cfg.backbones,
        deltas,
        f"Backward RMSE against metres walked since the terrain was in view ({size}, {device})",
    )
    paths["config"].write_text(json.dumps(dataclasses.asdict(cfg), indent=1, default=str))
    return paths


def _seed_columns(vals: np.ndarray | None) -> list[str]:
    """CSV cells mean, sample std and ';'-joined values of per-seed RMSEs [S] (m); three empty
    cells where not evaluated (None), as in the cells' CSV."""
    if vals is None:
        return ["", "", ""]
    std = np.std(vals, ddof=1) if vals.size > 1 else np.nan
    return [f"{vals.mean():.6f}", f"{std:.6f}", ";".join(f"{v:.6f}" for v in vals)]


def _write_cells_csv(path: Path, cells: Sequence[CellResult], device: str) -> None:
    """One row per cell: durations, backward RMSE (mean, std, per seed), forward RMSE."""
    with path.open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["backbone", "protocol", "forward_s", "pause_s", "backward_s", "delta",
                    "backward_rmse_m", "backward_rmse_std_m", "backward_rmse_seeds_m",
                    "forward_rmse_m", "seeds", "lanes", "backward_rmse_zeroed_seeds_m",
                    "device"])  # fmt: skip
        for c in cells:
            p = c.protocol
            zeroed = (
                ""
                if c.zeroed_rmse is None
                else ";".join(f"{v:.6f}" for v in c.seed_backward_rmse_zeroed)
            )
            w.writerow([c.backbone, p.name, p.forward_s, p.pause_s, p.backward_s, c.delta,
                        f"{c.backward_rmse:.6f}", f"{c.backward_rmse_std:.6f}",
                        ";".join(f"{v:.6f}" for v in c.seed_backward_rmse),
                        f"{c.forward_rmse:.6f}", c.rmse.shape[0], c.rmse.shape[1], zeroed,
                        device])  # fmt: skip


def _floats(text: str, what: str) -> tuple[float, ...]:
    try:
        return tuple(float(v) for v in text.split(",") if v.strip())
    except ValueError:
        raise ValueError(f"{what}: expected a comma list of numbers, got {text!r}") from None


def _config_from_args(args: argparse.Namespace, size: str) -> BenchConfig:
    """The benchmark's config from the command line; a bad value raises ValueError naming it."""
    cfg = tiny_config() if size == "tiny" else full_config()
    overrides: dict[str, Any] = {}
    if args.backbones:
        overrides["backbones"] = tuple(b.strip() for b in args.backbones.split(",") if b.strip())
    if args.protocols:
        overrides["protocols"] = tuple(p.name for p in P.get_protocols(args.protocols))
    if args.deltas:
        overrides["deltas"] = P.parse_deltas(args.deltas)
    if args.pauses is not None:
        overrides["pauses"] = _floats(args.pauses, "--pauses")
    for name in ("p5_backward_s", "updates", "seeds", "eval_lanes", "train_lanes", "rows", "seed",
                 "train_seed", "pause_protocol", "seed_batching"):  # fmt: skip
        if getattr(args, name) is not None:
            overrides[name] = getattr(args, name)
    if args.train_protocol is not None:
        try:  # the option's own name in the error; BenchConfig spells the name ('p3' is P3)
            P.get_protocols([args.train_protocol])
        except ValueError as err:
            raise ValueError(f"--train-protocol: {err}") from None
        overrides["train_walk_protocol"] = args.train_protocol
    cfg = dataclasses.replace(cfg, **overrides)
    cfg.check_lanes()  # a lane too short for a walk fails here, before anything is compiled
    return cfg


def make_parser() -> argparse.ArgumentParser:
    """The benchmark's command line (`python -m lf2wb_jax.memory_bench --help`)."""
    ap = argparse.ArgumentParser(
        prog="python -m lf2wb_jax.memory_bench", description=__doc__.split("\n")[0]
    )
    ap.add_argument(
        "--size",
        choices=("tiny", "full"),
        default=None,
        help="default: full on GPU/TPU, tiny on CPU",
    )
    ap.add_argument(
        "--out-dir",
        type=Path,
        default=Path("runs/memory_bench"),
        help="tables, CSVs, plots and trained/ (the estimators, reused by a later run; default "
        "%(default)s)",
    )
    ap.add_argument("--out", type=Path, default=None, help="also copy the Markdown table here")
    ap.add_argument("--backbones", default=None, help=f"comma list from {','.join(bb.BACKBONES)}")
    ap.add_argument("--protocols", default=None, help="comma list, e.g. P1,P3")
    ap.add_argument("--deltas", default=None, help="comma list in (0, 1]")
    ap.add_argument("--p5-backward-s", type=float, default=None)
    ap.add_argument(
        "--updates", type=int, default=None, help="Adam steps per backbone and seed (full: 600)"
    )
    ap.add_argument("--seeds", type=int, default=None, help="training seeds per backbone")
    ap.add_argument(
        "--seed-batching",
        choices=SEED_BATCHING,
        default=None,
        help="train the seeds one after another in one step (map, the default) or vmapped in it",
    )
    ap.add_argument(
        "--pauses", default=None, help="seconds standing before the backward phase, e.g. 0,5,10,20"
    )
    ap.add_argument("--pause-protocol", default=None, help="protocol the pauses go into (P1)")
    ap.add_argument("--eval-lanes", type=int, default=None, help="lanes per cell (full: 32)")
    ap.add_argument(
        "--train-lanes", type=int, default=None, help="pre-rendered training walks (full: 512)"
    )
    ap.add_argument("--rows", type=int, default=None, help="training streams per seed")
    ap.add_argument(
        "--train-protocol",
        default=None,
        help="protocol whose schedule the training walks follow (default P1, the env's episode)",
    )
    ap.add_argument(
        "--seed",
        type=int,
        default=None,
        help="seed of the training lanes, their walks and the evaluation walks; also the first "
        "training seed unless --train-seed (default 0)",
    )
    ap.add_argument(
        "--train-seed",
        type=int,
        default=None,
        help="first training seed (initialisation, stream order; default --seed): "
        "--train-seed 1 --seeds 2 trains seeds 1-2 of a --seeds 3 run, on the same data",
    )
    ap.add_argument(
        "--trained-from",
        type=Path,
        nargs="+",
        default=(),
        metavar="RUN_DIR",
        help="evaluate, as one run of --seeds N, the training seeds that these runs (their "
        "--out-dir or its trained/) trained split with --train-seed on the same settings; "
        "nothing is trained or loaded from OUT_DIR/trained/, and a seed missing, repeated or "
        "not asked for, or another setting, is an error",
    )
    ap.add_argument(
        "--retrain",
        action="store_true",
        help="train even where OUT_DIR/trained/ holds estimators trained with the same settings",
    )
    return ap


def main(argv: Sequence[str] | None = None) -> dict[str, Path]:
    """Command line: run the benchmark and write its outputs."""
    args = make_parser().parse_args(argv)
    size = args.size or default_size()
    try:  # a bad option is one line and exit code 2, before anything is compiled
        cfg = _config_from_args(args, size)
        own = (args.out_dir.resolve(), (args.out_dir / "trained").resolve())
        for source in args.trained_from:
            if Path(source).resolve() in own:
                raise ValueError(
                    f"--trained-from: {source} is this run's own --out-dir; write the gathered "
                    "run to another one"
                )
        for kind in cfg.backbones if args.trained_from else ():
            _read_sources(cfg, kind, args.trained_from)  # every seed there, before any compile
    except ValueError as err:
        cli.fail("memory_bench", str(err))
    from lf2wb_jax.jax_setup import enable_compilation_cache, set_matmul_precision

    enable_compilation_cache()
    set_matmul_precision("highest")  # as the notebooks and tests: no TF32
    log = lambda s: print(s, flush=True)
    log(f"memory_bench size={size} device={jax.devices()[0].device_kind}")
    t0 = time.perf_counter()
    result = run_benchmark(
        cfg, log, args.out_dir / "trained", reuse=not args.retrain, sources=args.trained_from
    )
    result.timings["total"] = time.perf_counter() - t0
    paths = write_outputs(args.out_dir, cfg, result, size)
    print(paths["markdown"].read_text())
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(paths["markdown"].read_text())
    log("wrote " + ", ".join(str(p) for p in paths.values()))
    return paths


if __name__ == "__main__":
    sys.exit(0 if main() else 1)
