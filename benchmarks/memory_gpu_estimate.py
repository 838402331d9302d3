"""The CPU measurements behind docs/memory.md's estimate of `benchmarks/memory_gpu.sh` on one H100.

Every full-size program the GPU script compiles is lowered here from abstract inputs (nothing is
rendered or trained) and compiled with the persistent cache off; XLA's cost analysis gives its
FLOPs and bytes accessed. They are converted with this project's H100 calibrations
(docs/memory.md, "How the time was estimated"):

    run time per call = max(FLOPs / 20 TFLOP/s, bytes / 3.35 TB/s)   (+ 15 us per loop step)
    compile time      = 1.1 x the CPU compile time

    python benchmarks/memory_gpu_estimate.py --out docs/tables/memory_gpu_estimate_cpu.md
    python benchmarks/memory_gpu_estimate.py --trainer   # also the trainer's compile (calibration)

About 6 minutes on a 2-core CPU (10 more with --trainer).
"""

from __future__ import annotations

import argparse
import functools
import math
import os
import sys
import tempfile
import time

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))
from benchmarks._report import emit  # noqa: E402

sys.path.insert(0, os.path.dirname(__file__))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

FLOPS_PER_S = 20e12  # float32 (TF32 off), about 30% of the H100's peak
BYTES_PER_S = 3.35e12  # H100 HBM3; reproduces the chunk form's 10.19 ms (docs/benchmarks.md)
COMPILE_FACTOR = 1.1  # trainer update: 68.5 s on the H100 (session 1) / 61.4 s on this CPU
LOOP_STEP_S = 15e-6  # one iteration of an XLA while loop on a GPU (scan steps)


def _cost(compiled: object) -> tuple[float, float]:
    ca = compiled.cost_analysis()
    ca = ca[0] if isinstance(ca, list) else ca
    return float(ca.get("flops", 0.0)), float(ca.get("bytes accessed", 0.0))


def _measure(name: str, lowered_fn, calls: int, loop_steps: int = 0) -> dict:
    """Compile `lowered_fn()` (a jax Lowered), time it, read its cost; the H100 estimate."""
    print(f"[estimate] {name}", file=sys.stderr, flush=True)
    t0 = time.perf_counter()
    compiled = lowered_fn().compile()
    compile_s = time.perf_counter() - t0
    flops, nbytes = _cost(compiled)
    per_call = max(flops / FLOPS_PER_S, nbytes / BYTES_PER_S) + loop_steps * LOOP_STEP_S
    return {
        "name": name,
        "compile_s": compile_s,
        "gflop": flops / 1e9,
        "gbytes": nbytes / 1e9,
        "ms": 1e3 * per_call,
        "calls": calls,
        "gpu_s": COMPILE_FACTOR * compile_s + calls * per_call,
    }


def memory_bench_rows(kinds: list[str]) -> list[dict]:
    """Notebook 01's programs (the memory benchmark at full size) and notebook 02's render."""
    from envs import elevation as elevation_lib
    from lf2wb_jax import memory_bench as mb
    from networks import estimator as est_lib

    cfg = mb.full_config()
    dt = cfg.walk.dt
    t0 = time.perf_counter()
    lanes = mb.make_lanes(cfg.terrain, [0.5] * 16, ["mixed"] * 16, list(range(16)))
    lane_s = (time.perf_counter() - t0) / 16
    n_lanes = cfg.train_lanes + cfg.eval_lanes * len(cfg.deltas)
    rows = [
        {
            "name": f"lanes generated on the host ({n_lanes} x {1e3 * lane_s:.1f} ms)",
            "compile_s": 0.0,
            "gflop": 0.0,
            "gbytes": 0.0,
            "ms": 1e3 * lane_s,
            "calls": n_lanes,
            "gpu_s": n_lanes * lane_s,
        }  # fmt: skip
    ]
    shape = lanes.heights.shape[1:]
    protocols = cfg.protocol_list() + cfg.pause_list()
    longest = max(p.schedule(dt).total_steps for p in protocols)

    def render(n: int, steps: int, batch: int):  # noqa: ANN202
        args = (
            jax.ShapeDtypeStruct((n, *shape), jnp.float32),
            jax.ShapeDtypeStruct((n, 3), jnp.float32),
            jax.eval_shape(lambda: jax.random.split(jax.random.PRNGKey(0), n)),
            jax.ShapeDtypeStruct((), jnp.int32),
            jax.ShapeDtypeStruct((), jnp.int32),
        )
        static = dict(num_steps=steps, walk=cfg.walk, origin=tuple(lanes.origin),
                      resolution=float(lanes.resolution), batch=batch)  # fmt: skip
        return args, static

    train_steps = cfg.train_protocol().schedule(dt).total_steps
    # The walk's filters are scans over the episode (3 per lane batch), the rest is vectorised.
    for n, steps, batch, calls, what in (
        (cfg.train_lanes, train_steps, cfg.render_batch, 1, "training walks"),
        (cfg.eval_lanes, longest, cfg.render_batch, len(protocols) * len(cfg.deltas),
         "evaluation walks, every cell"),
        (cfg.eval_lanes, 6000, 8, 4, "notebook 02's walks (10-60 s forward)"),
    ):  # fmt: skip
        args, static = render(n, steps, batch)
        loops = 3 * steps * math.ceil(n / batch)
        rows.append(_measure(f"render: {what}, {n} lanes x {steps} steps", lambda a=args, s=static:
                             mb._render.lower(*a, **s), calls, loops))  # fmt: skip

    train_args, train_static = render(cfg.train_lanes, train_steps, cfg.render_batch)
    data = jax.eval_shape(functools.partial(mb._render, **train_static), *train_args)
    norm = jax.eval_shape(mb.proprio_normaliser, data)
    eval_ep = jax.eval_shape(
        functools.partial(mb._render, **render(cfg.eval_lanes, longest, cfg.render_batch)[1]),
        *render(cfg.eval_lanes, longest, cfg.render_batch)[0],
    )
    every = cfg.walk.camera.update_every
    k = cfg.window
    ids = jnp.zeros((cfg.eval_lanes, k), jnp.int32)
    obs = jax.eval_shape(
        lambda ep: mb.window_obs(ep, ids, ids, mb.max_window_frames(k, every)), eval_ep
    )
    resets = jax.ShapeDtypeStruct((cfg.eval_lanes, k), bool)
    target = jax.ShapeDtypeStruct((cfg.eval_lanes, k, *eval_ep.map.shape[2:]), jnp.float32)
    windows = sum(math.ceil(p.schedule(dt).total_steps / k) * len(cfg.deltas) for p in protocols)
    for kind in kinds:
        est = est_lib.Estimator(mb.estimator_config(cfg.estimator, kind))
        params, opt_state, state, s_ids, offsets = jax.eval_shape(
            lambda d, n, e=est: mb.init_training(e, cfg, d, n), data, norm
        )
        step = mb.make_train_step(est, cfg, train_steps)
        u = jax.ShapeDtypeStruct((), jnp.int32)
        loops = 4 * cfg.window * est.cfg.backbone.lstm_layers if kind == "lstm" else 0
        rows.append(_measure(
            f"train step {kind} ({cfg.seeds} seeds x {cfg.rows} streams x {k} steps)",
            lambda st=step, a=(params, opt_state, state, s_ids, offsets, data, norm, u): st.lower(*a),
            cfg.updates, loops,
        ))  # fmt: skip
        eval_state = jax.eval_shape(
            lambda e=est: mb._stack([e.initial_state(cfg.eval_lanes)] * cfg.seeds)
        )
        run = mb.make_eval_window(est)
        loops = 2 * k * est.cfg.backbone.lstm_layers if kind == "lstm" else 0
        rows.append(_measure(
            f"evaluation window {kind} ({cfg.seeds} seeds x {cfg.eval_lanes} lanes x {k} steps)",
            lambda r=run, a=(params, norm, eval_state, obs, resets, target): r.lower(*a),
            windows, loops,
        ))  # fmt: skip
    near, far = mb.camera_footprint(cfg.walk.camera, cfg.walk.body_height)
    offs = jnp.asarray(elevation_lib.map_points(cfg.walk.map)[:, 0, 0])
    x = jax.ShapeDtypeStruct((cfg.eval_lanes, longest), jnp.float32)
    fn = jax.jit(lambda x: mb.recall_distance(x, offs, near, far))
    loops = cfg.eval_lanes * math.ceil(longest / 64)
    rows.append(_measure(f"recall distances ({cfg.eval_lanes} lanes x {longest} steps)",
                         lambda: fn.lower(x), len(cfg.protocols) * len(cfg.deltas), loops))  # fmt: skip
    return rows


def estimator_rows(kinds: list[str]) -> list[dict]:
    """bench_estimator.py --size full --part train: one row per backbone and horizon."""
    import bench_estimator as be

    envs, k = be.SIZES["full"]["envs"], be.SIZES["full"]["window"]
    rows = []
    variants = [(kind, {}) for kind in kinds]
    if "transformer_xl" in kinds:
        base_w = be._configs("full", "transformer_xl")[0].backbone.txl_window
        variants += [
            ("transformer_xl", {"txl_window": h})
            for h in be.SIZES["full"]["horizons"]
            if h != base_w
        ]
    for kind, kw in variants:
        est_cfg, _ = be._configs("full", kind, **kw)
        est = be.Estimator(est_cfg)
        obs1 = be.example_obs(1, be.DEPTH["full"], be.PROPRIO, est_cfg.map_shape)
        params = jax.eval_shape(lambda o, e=est: e.init(jax.random.key(0, impl="rbg"), o), obs1)
        state = jax.tree.map(
            lambda x: jax.ShapeDtypeStruct((envs, *x.shape[1:]), x.dtype), est.initial_state(1)
        )
        obs = jax.eval_shape(
            lambda key, c=est_cfg: be._train_obs(key, envs, k, "full", c.map_shape, "dedup"),
            jax.random.key(1),
        )
        resets = jax.ShapeDtypeStruct((envs, k), bool)

        def loss(params, state, obs, resets, e=est):  # noqa: ANN001, ANN202
            _, out = e.sequence(params, jax.lax.stop_gradient(state), obs, resets)
            return be.estimator_loss(out, obs["privileged"])[0]

        fn = jax.jit(jax.value_and_grad(loss))
        loops = 4 * k * est_cfg.backbone.lstm_layers if kind == "lstm" else 0
        label = kind if not kw else f"{kind} W={kw['txl_window']}"
        rows.append(_measure(f"bench_estimator {label} ({envs} envs x {k})",
                             lambda f=fn, a=(params, state, obs, resets): f.lower(*a), 6, loops))  # fmt: skip
    return rows


def trainer_row() -> dict:
    """The paper preset's training update (the compile-time calibration)."""
    from lf2wb_jax import config as config_lib
    from lf2wb_jax import train

    trainer = train.build_trainer(config_lib.paper_config())
    state = jax.eval_shape(trainer.init_fn, jax.random.PRNGKey(0))
    return _measure("trainer update, paper preset (calibration)",
                    lambda: trainer.update_fn.lower(state), 0)  # fmt: skip


def _cpu_name() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            return next(
                line.split(":", 1)[1].strip() for line in f if line.startswith("model name")
            )
    except (OSError, StopIteration):
        return jax.devices("cpu")[0].device_kind


def table(rows: list[dict]) -> str:
    """Markdown: one row per program with the CPU measurements and the H100 estimate."""
    cpu = _cpu_name()
    out = [
        f"### Programs of benchmarks/memory_gpu.sh at full size, measured on this CPU ({cpu}, "
        f"{os.cpu_count()} cores), estimated for one H100",
        "",
        "| program | CPU compile s | GFLOP / call | GB accessed / call | H100 ms / call (est.) "
        "| calls | H100 s (est.) |",
        "|---|---:|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        out.append(
            f"| {r['name']} | {r['compile_s']:.1f} | {r['gflop']:.1f} | {r['gbytes']:.2f} | "
            f"{r['ms']:.2f} | {r['calls']} | {r['gpu_s']:.1f} |"
        )
    total = sum(r["gpu_s"] for r in rows if "calibration" not in r["name"])
    out += [
        "",
        f"Sum of the rows: {total:.0f} s. Not in the rows: process starts and imports (~10 s per "
        "process, 3 processes), the wheels' install (~20 s), plots and binning (~10 s), the "
        "bundle (~5 s). H100 estimate per call = max(FLOPs / 20 TFLOP/s, bytes / 3.35 TB/s) + "
        "15 us per loop step; compile = 1.1 x the CPU compile (docs/memory.md).",
    ]
    return "\n".join(out)


def main() -> None:
    """Command line: measure, print the table, optionally write it."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", default=None, help="also write the Markdown table here")
    ap.add_argument("--trainer", action="store_true", help="also compile the paper trainer")
    ap.add_argument(
        "--backbones", default="deltanet,gated_deltanet,linear_attention,lstm,transformer_xl"
    )
    args = ap.parse_args()
    from lf2wb_jax.jax_setup import set_matmul_precision

    set_matmul_precision("highest")
    # Fresh compiles: a private, never-written cache (the persistent one would hide compile time).
    jax.config.update("jax_compilation_cache_dir", tempfile.mkdtemp())
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1e9)
    kinds = [k.strip() for k in args.backbones.split(",") if k.strip()]
    rows = memory_bench_rows(kinds) + estimator_rows(kinds)
    if args.trainer:
        rows.append(trainer_row())
    text = table(rows) + "\n"
    emit(text, args.out)


if __name__ == "__main__":
    main()
