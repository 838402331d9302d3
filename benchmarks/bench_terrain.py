"""Benchmark: depth rendering (each ray-cast form) and elevation-map sampling on the paper terrain.

    python benchmarks/bench_terrain.py --size full --out bench_terrain.md     (GPU: 4096 envs)
    python benchmarks/bench_terrain.py --size tiny --out /tmp/bench_terrain.md (CPU check, seconds)
    python benchmarks/bench_terrain.py --size full --variants dda,columns --physics

Ray-cast forms (`--variants`, comma list, default all): `dda` (the cell walk, a loop of
`max_cells_crossed` steps), `dda_unroll8` (the same loop unrolled by 8), `columns` (the default:
one min-reduction over the major-axis columns, one 6-wide height-patch gather per column).
`--physics` adds one MJX physics control step (`Lite3Env.physics_step`, everything but depth) for
the same number of envs: the bar is render < physics step. Prints a Markdown table naming the
device (ms per call, rays or samples per second, compiled temp memory, and on GPU the process's
peak device memory after the row, which only grows from row to row) and writes it to --out.
"""

from __future__ import annotations

import argparse
import functools
import sys
import time
from collections.abc import Callable
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run as a script from anywhere

from benchmarks._report import emit  # noqa: E402
from envs import depth as dp  # noqa: E402
from envs import elevation as el  # noqa: E402
from envs import terrain as tr  # noqa: E402

# name -> (cast form, what it does). The forms that lost on the H100 (8 scalar gathers per column,
# loops over groups of columns, casting pixels in range bins) are in docs/benchmarks.md.
VARIANTS: dict[str, tuple[Callable, str]] = {
    "dda": (dp._cast_rays_dda, "cell walk, the CPU default"),
    "dda_unroll8": (functools.partial(dp._cast_rays_dda, unroll=8), "cell walk, unrolled 8"),
    "columns": (dp._cast_rays_columns, "6-wide gather per column, the GPU default"),
}


def _poses(cfg: tr.TerrainConfig, n: int, seed: int = 0) -> tuple[jax.Array, jax.Array]:
    """n base positions [n, 3] spread over all lanes and yaws [n] near 0 (walking along x)."""
    rng = np.random.default_rng(seed)
    start = np.asarray(
        tr.lane_start(cfg, rng.integers(0, cfg.num_levels, n), rng.integers(0, cfg.num_types, n))
    )
    offset = np.column_stack(
        [
            rng.uniform(0, cfg.lane_length - cfg.start_x - 1.5, n),
            rng.uniform(-0.3, 0.3, n),
            np.full(n, 0.32),
        ]
    )
    return jnp.asarray(start + offset, jnp.float32), jnp.asarray(rng.normal(0, 0.2, n), jnp.float32)


def _yaw_rot(yaw: jax.Array) -> jax.Array:
    c, s = jnp.cos(yaw), jnp.sin(yaw)
    z, o = jnp.zeros_like(c), jnp.ones_like(c)
    return jnp.stack(
        [jnp.stack([c, -s, z], -1), jnp.stack([s, c, z], -1), jnp.stack([z, z, o], -1)], -2
    )


def _peak_bytes() -> int | None:
    """Peak device memory of this process so far (GPU), None where the backend does not say."""
    stats = jax.devices()[0].memory_stats() or {}
    return stats.get("peak_bytes_in_use")


def _measure(fn: Callable, *args: object, repeats: int) -> dict[str, float | int | None]:
    """Compile fn (jitted) for args; compile s, temp bytes, mean ms per call, peak device bytes."""
    t0 = time.perf_counter()
    compiled = jax.jit(fn).lower(*args).compile()
    jax.block_until_ready(compiled(*args))
    first = time.perf_counter() - t0
    mem = compiled.memory_analysis()
    t0 = time.perf_counter()
    for _ in range(repeats):
        out = compiled(*args)
    jax.block_until_ready(out)
    return {
        "ms": (time.perf_counter() - t0) / repeats * 1e3,
        "first_s": first,
        "temp": None if mem is None else mem.temp_size_in_bytes,
        "peak": _peak_bytes(),
    }


def _physics_step_fn(size: str, n: int) -> tuple[Callable, tuple]:
    """One vmapped `Lite3Env.physics_step` for n envs with zero actions, and its arguments."""
    import envs  # the env stack is heavy; only --physics needs it

    cfg = envs.tiny_config() if size == "tiny" else envs.default_config()
    env = envs.make(config=cfg)
    state = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(0), n))
    action = jnp.zeros((n, env.action_size))
    return jax.vmap(env.physics_step), (state, action)


def _mib(b: int | None) -> str:
    return "-" if b is None else f"{b / 2**20:,.1f}"


def main(argv: list[str] | None = None) -> str:
    """Run the benchmark; returns (and prints, and writes to --out) the Markdown table."""
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--size", choices=("tiny", "full"), default="tiny")
    parser.add_argument("--out", type=Path, default=None)
    parser.add_argument("--num-envs", type=int, default=None)
    parser.add_argument("--repeats", type=int, default=None)
    parser.add_argument("--variants", default=",".join(VARIANTS), help="comma list of cast forms")
    parser.add_argument("--physics", action="store_true", help="also time one physics step")
    args = parser.parse_args(argv)
    variants = [v for v in args.variants.split(",") if v]
    unknown = sorted(set(variants) - set(VARIANTS))
    if unknown:
        parser.error(f"--variants: unknown {unknown}; choose from {list(VARIANTS)}")
    full = args.size == "full"
    terrain_cfg = tr.TerrainConfig() if full else tr.tiny_config()
    cam_cfg = dp.CameraConfig() if full else dp.tiny_config()
    map_cfg = el.MapConfig()
    n = args.num_envs or (4096 if full else 64)
    repeats = args.repeats or (20 if full else 3)

    t0 = time.perf_counter()
    terrain = tr.generate_terrain(terrain_cfg)
    gen_s = time.perf_counter() - t0
    base, yaw = _poses(terrain_cfg, n)
    rays = n * cam_cfg.width * cam_cfg.height
    ray_range = cam_cfg.max_range / float(dp.pixel_directions(cam_cfg)[..., 0].min())
    cells = tr.max_cells_crossed(ray_range, terrain_cfg.resolution)
    columns = dp.max_columns_crossed(ray_range, terrain_cfg.resolution)

    def work(name: str) -> str:
        cast, what = VARIANTS[name]
        return (
            f"{what}: {cells} cell steps"
            if name.startswith("dda")
            else f"{what}: {columns} columns"
        )

    def render_with(cast: Callable) -> Callable:
        def render(terrain: tr.Terrain, base: jax.Array, yaw: jax.Array) -> jax.Array:
            pos, rot = jax.vmap(dp.camera_pose, in_axes=(0, 0, None))(base, _yaw_rot(yaw), cam_cfg)
            return jax.vmap(dp._render_depth, in_axes=(None, 0, 0, None, None))(
                terrain, pos, rot, cam_cfg, cast
            )

        return render

    def sample(terrain: tr.Terrain, base: jax.Array, yaw: jax.Array) -> jax.Array:
        return jax.vmap(el.sample_elevation_map, in_axes=(None, 0, 0, None))(
            terrain, base, yaw, map_cfg
        )

    rows = []
    for name in variants:
        what = f"render_depth, {name} ({work(name)})"
        try:
            r = _measure(render_with(VARIANTS[name][0]), terrain, base, yaw, repeats=repeats)
        except Exception as e:  # noqa: BLE001 -- an out-of-memory form must not hide the others
            rows.append(f"| {what} | {n} | failed: {type(e).__name__}: {str(e)[:120]} | | | | |")
            continue
        rows.append(
            f"| {what} | {n} | {r['ms']:.2f} | {rays / r['ms'] * 1e3:.3e} rays | "
            f"{_mib(r['temp'])} | {_mib(r['peak'])} | {r['first_s']:.1f} |"
        )
        print(rows[-1], flush=True)
    r = _measure(sample, terrain, base, yaw, repeats=repeats)
    samples = n * int(np.prod(el.map_shape(map_cfg)))
    rows.append(
        f"| sample_elevation_map | {n} | {r['ms']:.3f} | {samples / r['ms'] * 1e3:.3e} samples | "
        f"{_mib(r['temp'])} | {_mib(r['peak'])} | {r['first_s']:.1f} |"
    )
    if args.physics:
        step, step_args = _physics_step_fn(args.size, n)
        r = _measure(step, *step_args, repeats=repeats)
        rows.append(
            f"| physics_step (MJX control step, no depth) | {n} | {r['ms']:.2f} | "
            f"{n / r['ms'] * 1e3:.3e} env steps | {_mib(r['temp'])} | {_mib(r['peak'])} | "
            f"{r['first_s']:.1f} |"
        )

    device = jax.devices()[0]
    lines = [
        f"### bench_terrain ({args.size}) on {device.platform}: {device.device_kind} "
        f"(jax {jax.__version__})",
        "",
        f"terrain grid {terrain.shape[0]} x {terrain.shape[1]} vertices at "
        f"{terrain_cfg.resolution} m (generated in {gen_s:.1f} s); camera {cam_cfg.height} x "
        f"{cam_cfg.width}, rays cast to {ray_range:.2f} m; map {el.map_shape(map_cfg)}; mean of "
        f"{repeats} calls after compiling. Temp = compiled temp buffers (XLA memory_analysis); "
        "peak = the process's peak device memory after the row (GPU only; it never decreases, so "
        "a row's figure bounds that row's need from above only where it rose).",
        "",
        "| what | envs | ms / call | per second | temp MiB | peak MiB | compile + first call (s) |",
        "|---|---|---|---|---|---|---|",
        *rows,
        "",
    ]
    table = "\n".join(lines)
    emit(table, args.out)
    return table


if __name__ == "__main__":
    main()
