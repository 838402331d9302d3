"""The terrain-memory benchmark: does a backbone remember the lane it walked forward over?

Supervised, no RL, no physics. A scripted walk (`scripted.py`) goes forward then backward along a
lane while the env's own sensor code produces depth, proprio and the true elevation map. Each
backbone's estimator (identical CNN, proprio MLP and heads; only the sequence model differs, with
parameter counts matched by `networks.backbones`) is trained as the trainer trains it:
- `rows` parallel streams of back-to-back P1-length episodes (10 s forward, 10 s backward), each
  stream starting at a random offset so episode starts fall anywhere inside a window;
- windows of K steps; the state is carried from window to window with stop_gradient and zeroed
  at every episode start; one Adam step per window on lambda_m MSE(map) + lambda_v MSE(base_vel)
  (the trainer's estimator loss), proprio normalised by fixed dataset statistics;
then evaluated, with windows of K and carried state (which equals step-by-step inference), on
fresh lanes generated at exactly each delta for every protocol P1-P5.

Outputs in `--out-dir`: memory_bench.md / .csv (backward-phase map RMSE per backbone, protocol
and delta, forward-phase RMSE beside it), memory_bench_traces.npz (mean per-step RMSE traces) and
memory_bench_rmse.png (RMSE along the backward path: the paper's Fig. 3, one panel per cell).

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
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from envs import terrain as terrain_lib
from lf2wb_jax import normalizer as nz
from lf2wb_jax import protocols as P
from lf2wb_jax import scripted
from networks import backbones as bb
from networks import estimator as est_lib

TRAIN_TERRAIN_TYPES = ("steps", "stairs", "gaps", "mixed", "offset_gaps")


@dataclasses.dataclass(frozen=True)
class BenchConfig:
    """Sizes and settings of one benchmark run (defaults: the `full` preset for one H100)."""

    backbones: tuple[str, ...] = bb.BACKBONES
    protocols: tuple[str, ...] = ("P1", "P2", "P3", "P4", "P5")
    p5_backward_s: float = 30.0  # Table I's header (the text's list says 20 s)
    time_scale: float = 1.0  # multiplies every duration (train episode and protocols)
    deltas: tuple[float, ...] = P.DELTAS
    terrain_types: tuple[str, ...] = TRAIN_TERRAIN_TYPES
    train_lanes: int = 512  # distinct pre-rendered training episodes
    train_delta_range: tuple[float, float] = (0.1, 1.0)  # uniform; covers every test delta
    rows: int = 64  # parallel streams (the trainer's environments)
    window: int = 320  # K (the trainer's window length)
    updates: int = 900  # windows trained per backbone = Adam steps
    learning_rate: float = 1e-3
    max_grad_norm: float = 1.0
    map_coef: float = 1.0
    vel_coef: float = 1.0
    eval_lanes: int = 32  # lanes per (protocol, delta) cell, seeds fixed
    render_batch: int = 16  # lanes rendered at once (bounds ray-casting memory)
    seed: int = 0
    terrain: terrain_lib.TerrainConfig = dataclasses.field(
        default_factory=terrain_lib.TerrainConfig
    )
    walk: scripted.ScriptedConfig = dataclasses.field(default_factory=scripted.ScriptedConfig)
    estimator: Any = dataclasses.field(default_factory=lambda: est_lib.EstimatorConfig())

    def __post_init__(self) -> None:
        for name in ("train_lanes", "rows", "window", "updates", "eval_lanes", "render_batch"):
            value = getattr(self, name)
            if not isinstance(value, int) or value < 1:
                raise ValueError(f"BenchConfig.{name} must be a positive int, got {value!r}")
        for name in self.backbones:
            if name not in bb.BACKBONES:
                raise ValueError(
                    f"BenchConfig.backbones: unknown backbone {name!r}; known {bb.BACKBONES}"
                )
        if not self.backbones:
            raise ValueError("BenchConfig.backbones is empty")
        P.get_protocols(self.protocols)  # raises on an unknown name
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

    def protocol_list(self) -> list[P.Protocol]:
        """The evaluated protocols with durations scaled by `time_scale`."""
        return [
            scale_protocol(p, self.time_scale)
            for p in P.get_protocols(self.protocols, p5_backward_s=self.p5_backward_s)
        ]

    def train_protocol(self) -> P.Protocol:
        """The training episode: P1's schedule (the env's 10 s -> 10 s), scaled."""
        return scale_protocol(P.PROTOCOLS["P1"], self.time_scale)


def scale_protocol(p: P.Protocol, scale: float) -> P.Protocol:
    """`p` with both durations multiplied by `scale`."""
    return P.Protocol(p.name, p.forward_s * scale, p.backward_s * scale)


def full_config() -> BenchConfig:
    """The GPU preset (one H100, all five backbones in about 8 minutes): see docs/evaluation.md."""
    return BenchConfig()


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
        eval_lanes=2,
        render_batch=8,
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
    heights, starts = [], []
    origin, res = None, None
    for d, t, s in zip(deltas, types, seeds, strict=True):
        lane = terrain_lib.generate_lane(cfg, float(d), t, int(s))
        heights.append(np.asarray(lane.heights))
        start_cfg = terrain_lib.single_lane_config(cfg, float(d), t, int(s))
        starts.append(np.asarray(terrain_lib.lane_start(start_cfg, 0, 0)))
        origin, res = lane.origin, lane.resolution
    return Lanes(
        np.stack(heights),
        np.stack(starts),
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
    so one compilation serves protocols of different lengths (the walk is causal: its first
    `schedule.total_steps` steps are the protocol's episode).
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
        ep = scripted.scripted_episode(k, terrain, start, num_steps, forward_steps, walk)
        # Depth frames are most of the memory: float16 keeps ~1 mm at 2 m.
        return ep._replace(frames=ep.frames.astype(jnp.float16))

    return jax.lax.map(one, (heights, starts, keys), batch_size=batch)


def window_obs(ep: scripted.Episode, ids: jax.Array, steps: jax.Array) -> dict[str, jax.Array]:
    """Estimator obs [B, K, ...] of episodes `ids` [B, K] at `steps` [B, K] from stacked episodes."""
    frame = ep.frame_index[ids, steps]
    return {
        "proprio": ep.proprio[ids, steps],
        "depth": ep.frames[ids, frame].astype(jnp.float32),
        "depth_age": ep.depth_age[ids, steps],
    }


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
    """A trained estimator and what is needed to run it."""

    kind: str
    estimator: Any
    params: Any
    normaliser: nz.NormaliserState
    params_total: int
    params_backbone: int
    final_loss: float
    seconds: float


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


def train_backbone(
    kind: str, cfg: BenchConfig, data: scripted.Episode, log: Callable[[str], None] = print
) -> Trained:
    """Train one backbone's estimator on the stacked training episodes `data` [N, T, ...]."""
    est = est_lib.Estimator(estimator_config(cfg.estimator, kind))
    n_ep, length = data.proprio.shape[:2]
    key = jax.random.PRNGKey(cfg.seed)
    k_init, k_ids, k_off = jax.random.split(key, 3)  # same streams for every backbone
    norm = proprio_normaliser(data)
    ids = stream_indices(k_ids, n_ep, cfg.rows, length, (cfg.updates + 1) * cfg.window)
    offsets = jax.random.randint(k_off, (cfg.rows,), 0, length)
    example = window_obs(data, ids[:, :1], jnp.zeros((cfg.rows, 1), jnp.int32))
    params = est.init(k_init, jax.tree.map(lambda x: x[:, 0], _normalised(norm, example)))
    opt = optax.chain(optax.clip_by_global_norm(cfg.max_grad_norm), optax.adam(cfg.learning_rate))
    opt_state = opt.init(params)

    def loss_fn(params: Any, state: Any, obs: dict, resets: jax.Array, target: dict) -> tuple:
        # Truncated BPTT as in the trainer: nothing flows into the previous window.
        state, out = est.sequence(params, jax.lax.stop_gradient(state), obs, resets)
        loss, metrics = est_lib.estimator_loss(out, target, cfg.map_coef, cfg.vel_coef)
        return loss, (state, metrics["map_mse"])

    @jax.jit
    def update(params: Any, opt_state: Any, state: Any, u: jax.Array):
        e, s, resets = window_index(ids, offsets, u, cfg.window, length)
        obs = _normalised(norm, window_obs(data, e, s))
        target = {"map": data.map[e, s], "base_vel": data.base_vel[e, s]}
        grads, (state, map_mse) = jax.grad(loss_fn, has_aux=True)(
            params, state, obs, resets, target
        )
        updates, opt_state = opt.update(grads, opt_state, params)
        return (
            optax.apply_updates(params, updates),
            opt_state,
            jax.lax.stop_gradient(state),
            map_mse,
        )

    state = est.initial_state(cfg.rows)
    t0 = time.perf_counter()
    mse = jnp.nan
    for u in range(cfg.updates):
        params, opt_state, state, mse = update(params, opt_state, state, jnp.int32(u))
        if u == 0 or (u + 1) % max(1, cfg.updates // 10) == 0:
            log(
                f"  {kind:16s} window {u + 1:5d}/{cfg.updates}  map RMSE {math.sqrt(float(mse)):.4f} m"
            )
    jax.block_until_ready(params)
    seconds = time.perf_counter() - t0
    return Trained(
        kind,
        est,
        params,
        norm,
        param_count(params),
        backbone_param_count(params),
        math.sqrt(float(mse)),
        seconds,
    )


def make_evaluator(trained: Trained, window: int) -> Callable[[scripted.Episode, int], np.ndarray]:
    """A function (stacked episodes [N, T, ...], length L <= T) -> per-step map RMSE [N, L].

    The estimator runs in windows of K with the state carried between them (no gradients), which
    equals step-by-step inference; one compilation serves every length.
    """
    est, params, norm = trained.estimator, trained.params, trained.normaliser

    @jax.jit
    def run_window(state: Any, ep: scripted.Episode, t0: jax.Array, length: jax.Array) -> tuple:
        n = ep.proprio.shape[0]
        # Steps past the end repeat the last one; their outputs are dropped.
        steps = jnp.minimum(t0 + jnp.arange(window), length - 1)[None, :].repeat(n, 0)
        ids = jnp.arange(n)[:, None].repeat(window, 1)
        obs = _normalised(norm, window_obs(ep, ids, steps))
        state, out = est.sequence(params, state, obs, steps == 0)
        err = out.map - ep.map[ids, steps]
        return state, jnp.sqrt(jnp.mean(jnp.square(err), axis=(-2, -1)))

    def evaluate(ep: scripted.Episode, length: int | None = None) -> np.ndarray:
        n, total = ep.proprio.shape[:2]
        length = total if length is None else length
        state = est.initial_state(n)
        out = []
        for t0 in range(0, length, window):
            state, rmse = run_window(state, ep, jnp.int32(t0), jnp.int32(length))
            out.append(np.asarray(rmse))
        return np.concatenate(out, axis=1)[:, :length]

    return evaluate


# ----------------------------------------------------------------------------------------------
# The whole benchmark


@dataclasses.dataclass
class CellResult:
    """One (backbone, protocol, delta) cell: traces [N, T] of per-step map RMSE (m)."""

    backbone: str
    protocol: P.Protocol
    delta: float
    forward_steps: int
    rmse: np.ndarray

    @property
    def backward_rmse(self) -> float:
        """Map RMSE pooled over the backward phase of every lane (m)."""
        return P.pooled_rmse(self.rmse[:, self.forward_steps :])

    @property
    def forward_rmse(self) -> float:
        """Map RMSE pooled over the forward phase of every lane (m)."""
        return P.pooled_rmse(self.rmse[:, : self.forward_steps])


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


def run_benchmark(
    cfg: BenchConfig, log: Callable[[str], None] = print
) -> tuple[list[Trained], list[CellResult], dict]:
    """Train every backbone, evaluate every cell; returns (trained, cells, timings in seconds)."""
    timings: dict[str, float] = {}
    dt = cfg.walk.dt
    train_sched = cfg.train_protocol().schedule(dt)
    for p in cfg.protocol_list():
        terrain_lib.check_lane_fits(cfg.terrain, p.forward_s, cfg.walk.command.forward_speed[1])
    t0 = time.perf_counter()
    lanes = train_lanes_for(cfg)
    data = render_episodes(
        lanes, train_sched, cfg.walk, jax.random.PRNGKey(cfg.seed + 1), cfg.render_batch
    )
    jax.block_until_ready(data)
    timings["render_train"] = time.perf_counter() - t0
    log(
        f"rendered {cfg.train_lanes} training episodes of {train_sched.total_steps} steps in {timings['render_train']:.1f} s"
    )

    trained = []
    for kind in cfg.backbones:
        tr = train_backbone(kind, cfg, data, log)
        timings[f"train_{kind}"] = tr.seconds
        log(
            f"trained {kind}: {tr.params_total} params ({tr.params_backbone} in the backbone), {tr.seconds:.1f} s"
        )
        trained.append(tr)
    del data

    evaluators = [make_evaluator(tr, cfg.window) for tr in trained]
    cells: list[CellResult] = []
    t_render = t_eval = 0.0
    protocols = cfg.protocol_list()
    longest = max(p.schedule(dt).total_steps for p in protocols)
    for pi, protocol in enumerate(protocols):
        sched = protocol.schedule(dt)
        for delta in P.parse_deltas(cfg.deltas):
            t0 = time.perf_counter()
            lanes = eval_lanes_for(cfg, delta)
            key = jax.random.fold_in(
                jax.random.PRNGKey(cfg.seed + 7), pi * 1000 + round(delta * 100)
            )
            ep = render_episodes(lanes, sched, cfg.walk, key, cfg.render_batch, num_steps=longest)
            jax.block_until_ready(ep)
            t1 = time.perf_counter()
            for tr, evaluate in zip(trained, evaluators, strict=True):
                rmse = evaluate(ep, sched.total_steps)
                cells.append(CellResult(tr.kind, protocol, delta, sched.forward_steps, rmse))
            t_render += t1 - t0
            t_eval += time.perf_counter() - t1
            row = "  ".join(f"{c.backbone}={c.backward_rmse:.3f}" for c in cells[-len(trained) :])
            log(f"{protocol.label} delta={delta}: backward RMSE {row}")
    timings["render_eval"], timings["evaluate"] = t_render, t_eval
    return trained, cells, timings


# ----------------------------------------------------------------------------------------------
# Outputs


def results_table(
    cells: Sequence[CellResult],
    protocols: Sequence[P.Protocol],
    deltas: Sequence[float],
    backbones: Sequence[str],
) -> str:
    """Markdown table in Table I's layout: a row per backbone, columns protocol x delta."""
    by = {(c.backbone, c.protocol.name, c.delta): c for c in cells}
    head = ["Backbone"] + [f"{p.name} δ={d:g}" for p in protocols for d in deltas]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for b in backbones:
        vals = [by[(b, p.name, d)].backward_rmse for p in protocols for d in deltas]
        best = [
            min(by[(o, p.name, d)].backward_rmse for o in backbones)
            for p in protocols
            for d in deltas
        ]
        cells_txt = [
            f"**{v:.3f}**" if v == m and len(backbones) > 1 else f"{v:.3f}"
            for v, m in zip(vals, best, strict=True)
        ]
        lines.append("| " + " | ".join([b, *cells_txt]) + " |")
    return "\n".join(lines)


def write_outputs(
    out_dir: Path,
    cfg: BenchConfig,
    trained: Sequence[Trained],
    cells: Sequence[CellResult],
    timings: dict,
    size: str,
) -> dict[str, Path]:
    """Write the Markdown and CSV tables, the traces and the Fig. 3 PNG; returns their paths."""
    out_dir.mkdir(parents=True, exist_ok=True)
    protocols = cfg.protocol_list()
    deltas = P.parse_deltas(cfg.deltas)
    device = jax.devices()[0].device_kind
    paths = {
        "markdown": out_dir / "memory_bench.md",
        "csv": out_dir / "memory_bench.csv",
        "traces": out_dir / "memory_bench_traces.npz",
        "figure": out_dir / "memory_bench_rmse.png",
        "config": out_dir / "memory_bench_config.json",
    }
    params = "\n".join(
        f"| {t.kind} | {t.params_total} | {t.params_backbone} | {t.final_loss:.4f} | {t.seconds:.1f} |"
        for t in trained
    )
    protocol_txt = ", ".join(p.label for p in protocols)
    md = (
        f"# Terrain-memory benchmark ({size})\n\n"
        f"Device: {device}. Backward-phase map RMSE (m, lower is better; best per column in bold), "
        f"{cfg.eval_lanes} lanes per cell, trained {cfg.updates} windows of K={cfg.window} on "
        f"{cfg.rows} streams of {cfg.train_protocol().label} episodes. Protocols: {protocol_txt}.\n\n"
        f"{results_table(cells, protocols, deltas, cfg.backbones)}\n\n"
        "| Backbone | parameters | in backbone | last train map RMSE (m) | train time (s) |\n|---|---|---|---|---|\n"
        f"{params}\n\nTimings (s): " + ", ".join(f"{k} {v:.1f}" for k, v in timings.items()) + "\n"
    )
    paths["markdown"].write_text(md)
    with paths["csv"].open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(
            [
                "backbone",
                "protocol",
                "forward_s",
                "backward_s",
                "delta",
                "backward_rmse_m",
                "forward_rmse_m",
                "lanes",
                "device",
            ]
        )
        for c in cells:
            w.writerow([c.backbone, c.protocol.name, c.protocol.forward_s, c.protocol.backward_s, c.delta,
                        f"{c.backward_rmse:.6f}", f"{c.forward_rmse:.6f}", c.rmse.shape[0], device])  # fmt: skip
    np.savez_compressed(
        paths["traces"],
        **{f"{c.backbone}/{c.protocol.name}/{c.delta:g}": P.mean_trace(c.rmse) for c in cells},
        dt=np.float32(cfg.walk.dt),
        forward_steps=np.array(
            [[c.protocol.name, c.forward_steps] for c in cells[:: len(trained)]]
        ),
    )
    P.plot_backward_traces(
        paths["figure"],
        {(c.backbone, c.protocol.name, c.delta): c.rmse[:, c.forward_steps :] for c in cells},
        protocols,
        deltas,
        cfg.backbones,
        dt=cfg.walk.dt,
        title="Terrain-memory benchmark: map RMSE along the backward path",
    )
    paths["config"].write_text(json.dumps(dataclasses.asdict(cfg), indent=1, default=str))
    return paths


def main(argv: Sequence[str] | None = None) -> dict[str, Path]:
    """Command line: run the benchmark and write its outputs."""
    ap = argparse.ArgumentParser(
        prog="python -m lf2wb_jax.memory_bench", description=__doc__.split("\n")[0]
    )
    ap.add_argument(
        "--size",
        choices=("tiny", "full"),
        default=None,
        help="default: full on GPU/TPU, tiny on CPU",
    )
    ap.add_argument("--out-dir", type=Path, default=Path("runs/memory_bench"))
    ap.add_argument("--out", type=Path, default=None, help="also copy the Markdown table here")
    ap.add_argument("--backbones", default=None, help=f"comma list from {','.join(bb.BACKBONES)}")
    ap.add_argument("--protocols", default=None, help="comma list, e.g. P1,P3")
    ap.add_argument("--deltas", default=None, help="comma list in (0, 1]")
    ap.add_argument("--p5-backward-s", type=float, default=None)
    ap.add_argument("--updates", type=int, default=None)
    ap.add_argument("--eval-lanes", type=int, default=None)
    ap.add_argument("--train-lanes", type=int, default=None)
    ap.add_argument("--seed", type=int, default=None)
    args = ap.parse_args(argv)
    size = args.size or default_size()
    cfg = tiny_config() if size == "tiny" else full_config()
    overrides: dict[str, Any] = {}
    if args.backbones:
        overrides["backbones"] = tuple(b.strip() for b in args.backbones.split(",") if b.strip())
    if args.protocols:
        overrides["protocols"] = tuple(p.name for p in P.get_protocols(args.protocols))
    if args.deltas:
        overrides["deltas"] = P.parse_deltas(args.deltas)
    for name in ("p5_backward_s", "updates", "eval_lanes", "train_lanes", "seed"):
        if getattr(args, name) is not None:
            overrides[name] = getattr(args, name)
    cfg = dataclasses.replace(cfg, **overrides)
    log = lambda s: print(s, flush=True)
    log(f"memory_bench size={size} device={jax.devices()[0].device_kind}")
    t0 = time.perf_counter()
    trained, cells, timings = run_benchmark(cfg, log)
    timings["total"] = time.perf_counter() - t0
    paths = write_outputs(args.out_dir, cfg, trained, cells, timings, size)
    print(paths["markdown"].read_text())
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(paths["markdown"].read_text())
    log("wrote " + ", ".join(str(p) for p in paths.values()))
    return paths


if __name__ == "__main__":
    sys.exit(0 if main() else 1)
