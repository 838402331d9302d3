"""Estimator benchmarks: (a) CPU batch-1 latency of estimator + actor per control step, as the robot
runs it, at steps 1, 100, 1000 and 3000 of an episode; (b) accelerator fwd+bwd of the estimator
over a training window (time, memory) per backbone, and over memory horizons 80-640 steps.

    python benchmarks/bench_estimator.py --size tiny --out /tmp/est.md           # CPU check, < 1 min
    python benchmarks/bench_estimator.py --size full --part cpu --out cpu.md      # paper sizes, 1 core
    python benchmarks/bench_estimator.py --size full --part train --out train.md  # on the GPU

The CPU part pins the process to one core (sched_setaffinity) and XLA to one thread
(--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1) before JAX starts.

The training part times value-and-gradient of the estimator loss over a [envs, K] window with a
carried state, with the depth in the trainer's layout (each 10 Hz frame stored once, the CNN run
once per frame: `--frames dedup`; `--frames plain` gives every step its own copy). Memory is XLA's
buffer assignment for the compiled step (arguments + outputs + temporaries: what the step needs,
independent of what else the process holds); where the device reports it, the process's peak
(monotone over the run) is printed beside it; OOM rows say so. The horizon sweep sets
Transformer-XL's memory W to each horizon (its KV cache, and the attention over it, grow with W);
the recurrent backbones carry a constant state and have no horizon parameter, so their one
measurement holds for every horizon.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time

SIZES = {
    # steps: episode steps at which the per-step latency is measured; reps: timed steps there.
    "tiny": {
        "steps": (1, 100),
        "reps": 30,
        "envs": 4,
        "window": 16,
        "horizons": (8, 32),
        "long_window": None,
    },
    "full": {
        "steps": (1, 100, 1000, 3000),
        "reps": 500,
        # The paper preset's 1024 envs (4096 until session 5): XLA's buffer assignment for all
        # 4096 envs x 320 steps is 76 GB (DeltaNet) to 311 GB (Transformer-XL W = 640) on a CPU
        # compile, beyond one 80 GB card (the trainer replays 64-env minibatches).
        "envs": 1024,
        "window": 320,
        "horizons": (80, 160, 240, 320, 640),
        "long_window": 3000,
    },
}


def _parse() -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--size", choices=tuple(SIZES), default="tiny")
    p.add_argument("--part", choices=("all", "cpu", "train"), default="all")
    p.add_argument(
        "--backbones", default="deltanet,gated_deltanet,linear_attention,lstm,transformer_xl"
    )
    p.add_argument("--envs", type=int, default=None, help="override the training batch")
    p.add_argument(
        "--horizons", default=None, help="comma list of Transformer-XL memory steps (80,...,640)"
    )
    p.add_argument("--frames", choices=("dedup", "plain"), default="dedup")
    p.add_argument("--out", default=None, help="also write the Markdown tables to this file")
    p.add_argument("--table-only", action="store_true", help=argparse.SUPPRESS)
    return p.parse_args()


ARGS = _parse() if __name__ == "__main__" else None
if ARGS is not None and ARGS.part == "cpu":
    # Before JAX starts: one XLA CPU thread, one core (threads inherit the affinity).
    flags = "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1"
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " " + flags).strip()
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})

import dataclasses  # noqa: E402

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))
from benchmarks._report import emit  # noqa: E402
from networks.actor_critic import ActorCritic, ActorCriticConfig  # noqa: E402
from networks.actor_critic import tiny_config as tiny_ac  # noqa: E402
from networks.estimator import (  # noqa: E402
    FRAME_BLANK,
    FRAME_INDEX,
    Estimator,
    EstimatorConfig,
    estimator_loss,
    example_obs,
)
from networks.estimator import tiny_config as tiny_est  # noqa: E402

DEPTH = {"tiny": (12, 16), "full": (48, 64)}
PROPRIO = 45


def _configs(
    size: str, kind: str, **backbone_overrides
) -> tuple[EstimatorConfig, ActorCriticConfig]:
    est, ac = (
        (tiny_est(kind), tiny_ac()) if size == "tiny" else (EstimatorConfig(), ActorCriticConfig())
    )
    bb = dataclasses.replace(est.backbone, kind=kind, **backbone_overrides)
    return dataclasses.replace(est, backbone=bb), ac


def _random_obs(key: jax.Array, lead: tuple[int, ...], size: str, map_shape) -> dict:
    k = jax.random.split(key, 4)
    return {
        "proprio": jax.random.normal(k[0], (*lead, PROPRIO)),
        "depth": jax.random.uniform(k[1], (*lead, *DEPTH[size]), maxval=2.0),
        "depth_age": jax.random.uniform(k[2], lead, maxval=0.1),
        "privileged": {
            "map": jax.random.normal(k[3], (*lead, *map_shape)),
            "base_vel": jnp.zeros((*lead, 3)),
        },
    }


def _jit(size: str, fn, **kw):
    """jax.jit; at --size tiny with XLA's LLVM optimisation off (a smoke run: compile time rules)."""
    if size == "tiny":
        kw["compiler_options"] = {"xla_backend_optimization_level": 0}
    return jax.jit(fn, **kw)


def _state_bytes(state) -> int:
    return sum(x.size * x.dtype.itemsize for x in jax.tree.leaves(state))


# ----------------------------------------------------------------------------------------------
# (a) CPU per-step latency at batch 1
# ----------------------------------------------------------------------------------------------


def _latency_rows(size: str, kind: str, overrides: dict) -> list[str]:
    """Table rows for one backbone: latency at each measured episode step."""
    spec = SIZES[size]
    est_cfg, ac_cfg = _configs(size, kind, **overrides)
    est, ac = Estimator(est_cfg), ActorCritic(ac_cfg)
    obs = example_obs(1, DEPTH[size], PROPRIO, est_cfg.map_shape)
    key = jax.random.key(0, impl="rbg")  # cheaper to compile than threefry; init only
    params = {"est": est.init(key, obs), "ac": ac.init(jax.random.fold_in(key, 1), obs)}
    print(f"[cpu] {kind} {overrides or ''}", file=sys.stderr, flush=True)

    def policy_step(params, state, obs, reset):
        state, out = est.step(params["est"], state, obs, reset)
        mean, _ = ac.actor(params["ac"], out.map, out.base_vel, obs["proprio"])
        return state, mean

    step_fn = _jit(size, policy_step, donate_argnums=1)
    state = est.initial_state(1)
    reset, no_reset = jnp.ones((1,), bool), jnp.zeros((1,), bool)
    # A pool of random observations, cycled (the step's cost does not depend on the values).
    rng = np.random.default_rng(0)
    pool = [
        {
            "proprio": jnp.asarray(rng.normal(size=(1, PROPRIO)), jnp.float32),
            "depth": jnp.asarray(rng.uniform(0, 2, size=(1, *DEPTH[size])), jnp.float32),
            "depth_age": jnp.asarray(rng.uniform(0, 0.1, size=(1,)), jnp.float32),
        }
        for _ in range(16)
    ]
    jax.block_until_ready(step_fn(params, est.initial_state(1), pool[0], reset))  # compile
    done, rows = 0, []
    label = kind if not overrides else f"{kind} (W={overrides['txl_window']})"
    for at in spec["steps"]:
        while done < at - 1:  # advance the episode to step `at` (untimed)
            state, _ = step_fn(params, state, pool[done % 16], reset if done == 0 else no_reset)
            done += 1
        times = []
        for i in range(spec["reps"]):
            r = reset if done + i == 0 else no_reset
            t0 = time.perf_counter()
            state, action = step_fn(params, state, pool[(done + i) % 16], r)
            action.block_until_ready()
            times.append(time.perf_counter() - t0)
        done += spec["reps"]
        p50, p99 = np.percentile(np.asarray(times) * 1e3, [50, 99])
        rows.append(f"| {label} | {at} | {p50:.3f} | {p99:.3f} | {_state_bytes(state):,} |")
    return rows


def cpu_latency(size: str, kinds: list[str]) -> str:
    spec = SIZES[size]
    cpu = jax.devices("cpu")[0]
    rows = [
        f"### Per-step latency, estimator + actor, batch 1 ({cpu.device_kind}, 1 thread)",
        "",
        "| backbone | episode step | p50 ms | p99 ms | state bytes |",
        "|---|---:|---:|---:|---:|",
    ]
    variants = [(k, {}) for k in kinds]
    if "transformer_xl" in kinds and spec["long_window"]:
        variants.append(("transformer_xl", {"txl_window": spec["long_window"]}))
    for kind, overrides in variants:
        with jax.default_device(cpu):
            rows += _latency_rows(size, kind, overrides)
    rows.append("")
    rows.append(
        f"Each row: {spec['reps']} consecutive steps from that episode step on (the state keeps "
        "evolving; the estimator + deterministic actor mean, jitted, state donated). "
        "Transformer-XL's cache is a fixed ring buffer, so its cost is set by the window W, "
        "not by the step count; the W-row beside the paper's shows the cost of a long memory."
    )
    return "\n".join(rows)


# ----------------------------------------------------------------------------------------------
# (b) training-side fwd+bwd over a window
# ----------------------------------------------------------------------------------------------


def _train_obs(key: jax.Array, envs: int, window: int, size: str, map_shape, frames: str) -> dict:
    """A random training window [envs, K, ...]; with `frames="dedup"` the depth is stored once per
    camera refresh (every 5th step), as the trainer's window holds it."""
    obs = _random_obs(key, (envs, window), size, map_shape)
    if frames == "plain":
        return obs
    every = 5
    n_frames = -(-window // every)
    obs["depth"] = obs["depth"][:, ::every][:, :n_frames]
    obs[FRAME_INDEX] = jnp.broadcast_to(
        jnp.arange(window, dtype=jnp.int32) // every, (envs, window)
    )
    obs[FRAME_BLANK] = jnp.zeros((envs, window), bool)
    return obs


def _train_step_stats(
    size: str, kind: str, envs: int, window: int, frames: str = "dedup", **overrides
) -> dict:
    print(f"[train] {kind} {overrides or ''}", file=sys.stderr, flush=True)
    t_start = time.perf_counter()
    est_cfg, _ = _configs(size, kind, **overrides)
    est = Estimator(est_cfg)
    obs1 = example_obs(1, DEPTH[size], PROPRIO, est_cfg.map_shape)
    params = est.init(jax.random.key(0, impl="rbg"), obs1)
    state = jax.tree.map(lambda x: jnp.zeros((envs, *x.shape[1:]), x.dtype), est.initial_state(1))
    make_obs = _jit(size, lambda k: _train_obs(k, envs, window, size, est_cfg.map_shape, frames))
    obs = make_obs(jax.random.key(1))
    resets = jnp.zeros((envs, window), bool).at[:, 0].set(True)

    def loss(params, state, obs, resets):
        _, out = est.sequence(params, jax.lax.stop_gradient(state), obs, resets)
        return estimator_loss(out, obs["privileged"])[0]

    grad = _jit(size, jax.value_and_grad(loss))
    t0 = time.perf_counter()
    compiled = grad.lower(params, state, obs, resets).compile()
    compile_s = time.perf_counter() - t0
    mem = compiled.memory_analysis()
    need = None
    if mem is not None:
        need = mem.temp_size_in_bytes + mem.argument_size_in_bytes + mem.output_size_in_bytes
    times = []
    try:  # an OOM at run time still leaves the compiled program's memory to report
        jax.block_until_ready(compiled(params, state, obs, resets))
        for _ in range(5 if size == "full" else 3):
            t0 = time.perf_counter()
            jax.block_until_ready(compiled(params, state, obs, resets))
            times.append(time.perf_counter() - t0)
    except Exception as e:  # noqa: BLE001
        if "RESOURCE_EXHAUSTED" not in str(e) and "out of memory" not in str(e).lower():
            raise
    del obs
    stats = jax.devices()[0].memory_stats() or {}
    return {
        "ms": 1e3 * float(np.median(times)) if times else None,
        "bytes": need,
        "peak": stats.get("peak_bytes_in_use"),
        "state": _state_bytes(state) // envs,
        "compile_s": compile_s,
        "total_s": time.perf_counter() - t_start,
    }


def _fmt(stats: dict | str) -> str:
    if isinstance(stats, str):
        return f"{stats} | - | - | - | -"
    gib = lambda b: "n/a" if b is None else f"{b / 2**30:.3f}"
    ms = "OOM at run" if stats["ms"] is None else f"{stats['ms']:.1f}"
    return (
        f"{ms} | {gib(stats['bytes'])} | {gib(stats['peak'])} | "
        f"{stats['state']:,} | {stats['compile_s']:.1f}"
    )


def _progress(row: str) -> None:
    """Each row on stderr as it is measured: a run cut off by a time limit keeps what it did."""
    print(row, file=sys.stderr, flush=True)


def _safe(fn, *a, **kw):
    try:
        return fn(*a, **kw)
    except Exception as e:  # XLA reports OOM as a runtime error; keep the other rows
        msg = str(e)
        return (
            "OOM"
            if "RESOURCE_EXHAUSTED" in msg or "out of memory" in msg.lower()
            else (f"error: {type(e).__name__}")
        )


def train_step(
    size: str,
    kinds: list[str],
    envs: int | None,
    horizons: tuple[int, ...] | None = None,
    frames: str = "dedup",
) -> str:
    """Markdown tables: fwd+bwd time and memory per backbone, then over Transformer-XL horizons."""
    spec = SIZES[size]
    envs = envs or spec["envs"]
    horizons = horizons or spec["horizons"]
    k = spec["window"]
    dev = jax.devices()[0]
    device = (
        dev.device_kind
        if dev.device_kind == dev.platform
        else f"{dev.device_kind} ({dev.platform})"
    )
    layout = "each frame once (trainer layout)" if frames == "dedup" else "a frame per step"
    head = "| ms / window | XLA memory GiB | process peak GiB | state bytes / env | compile s |"
    rule = "---:|---:|---:|---:|---:|"
    rows = [
        f"### Estimator fwd+bwd over a {k}-step window, {envs} envs, depth {layout} ({device})",
        "",
        "| backbone " + head,
        "|---|" + rule,
    ]
    results = {}
    t_all = time.perf_counter()
    for kind in kinds:
        results[kind] = _safe(_train_step_stats, size, kind, envs, k, frames)
        rows.append(f"| {kind} | {_fmt(results[kind])} |")
        _progress(rows[-1])
    if "transformer_xl" in kinds:
        default_w = _configs(size, "transformer_xl")[0].backbone.txl_window
        rows += [
            "",
            f"### Memory horizon (window {k}, {envs} envs, {device}): Transformer-XL with memory "
            "W = horizon",
            "",
            "| horizon (steps) | seconds at 50 Hz " + head,
            "|---:|---:|" + rule,
        ]
        for h in horizons:
            if h == default_w:
                stats = results["transformer_xl"]  # the row above: the same program
            else:
                stats = _safe(_train_step_stats, size, "transformer_xl", envs, k, frames,
                              txl_window=h)  # fmt: skip
            rows.append(f"| {h} | {h * 0.02:g} | {_fmt(stats)} |")
            _progress(rows[-1])
        flat = [kk for kk in kinds if kk != "transformer_xl"]
        if flat:
            rows += [
                "",
                f"{', '.join(flat)}: no horizon parameter; the state they carry from window to "
                "window is the constant size in the first table, so their rows there hold for "
                "every horizon.",
            ]
    total = sum(
        r["total_s"] for r in results.values() if isinstance(r, dict)
    )  # (horizon rows excluded)
    rows += ["", f"Wall time of this part: {time.perf_counter() - t_all:.0f} s "
             f"(backbone rows {total:.0f} s)."]  # fmt: skip
    return "\n".join(rows)


def main(args: argparse.Namespace) -> None:
    kinds = [k.strip() for k in args.backbones.split(",") if k.strip()]
    parts = [
        f"## bench_estimator --size {args.size} (jax {jax.__version__}, "
        f"default device: {jax.devices()[0].device_kind})"
    ]
    if args.part == "cpu":
        parts.append(cpu_latency(args.size, kinds))
    elif args.part == "all":  # the pinned CPU part in its own process, training unpinned here
        cmd = [sys.executable, __file__, "--size", args.size, "--part", "cpu"]
        cmd += ["--backbones", args.backbones, "--table-only"]
        parts.append(subprocess.run(cmd, check=True, capture_output=True, text=True).stdout.strip())
    if args.part in ("all", "train"):
        horizons = None
        if args.horizons:
            horizons = tuple(int(h) for h in args.horizons.split(",") if h.strip())
        parts.append(train_step(args.size, kinds, args.envs, horizons, args.frames))
    if args.table_only:
        parts = parts[1:]
    text = "\n\n".join(parts) + "\n"
    emit(text, args.out)


if __name__ == "__main__":
    main(ARGS)
