"""Benchmark: depth rendering and elevation-map sampling for a batch of envs on the paper terrain.

    python benchmarks/bench_terrain.py --size full --out bench_terrain.md     (GPU: 4096 envs)
    python benchmarks/bench_terrain.py --size tiny --out /tmp/bench_terrain.md (CPU check, seconds)

Prints a Markdown table (ms per call, rays or samples per second) naming the device.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run as a script from anywhere

from envs import depth as dp  # noqa: E402
from envs import elevation as el  # noqa: E402
from envs import terrain as tr  # noqa: E402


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


def _time(fn, *args, repeats: int) -> tuple[float, float]:
    """(compile + first call seconds, mean ms per call over `repeats`)."""
    t0 = time.perf_counter()
    jax.block_until_ready(fn(*args))
    first = time.perf_counter() - t0
    t0 = time.perf_counter()
    for _ in range(repeats):
        out = fn(*args)
    jax.block_until_ready(out)
    return first, (time.perf_counter() - t0) / repeats * 1e3


def main(argv: list[str] | None = None) -> str:
    """Run the benchmark; returns (and prints, and writes to --out) the Markdown table."""
    parser = argparse.ArgumentParser()
    parser.add_argument("--size", choices=("tiny", "full"), default="tiny")
    parser.add_argument("--out", type=Path, default=None)
    parser.add_argument("--num-envs", type=int, default=None)
    parser.add_argument("--repeats", type=int, default=None)
    args = parser.parse_args(argv)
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

    @jax.jit
    def render(terrain, base, yaw):
        pos, rot = jax.vmap(dp.camera_pose, in_axes=(0, 0, None))(base, _yaw_rot(yaw), cam_cfg)
        return jax.vmap(dp.render_depth, in_axes=(None, 0, 0, None))(terrain, pos, rot, cam_cfg)

    @jax.jit
    def sample(terrain, base, yaw):
        return jax.vmap(el.sample_elevation_map, in_axes=(None, 0, 0, None))(
            terrain, base, yaw, map_cfg
        )

    d_first, d_ms = _time(render, terrain, base, yaw, repeats=repeats)
    m_first, m_ms = _time(sample, terrain, base, yaw, repeats=repeats)
    rays = n * cam_cfg.width * cam_cfg.height
    samples = n * int(np.prod(el.map_shape(map_cfg)))
    cells = tr.max_cells_crossed(
        cam_cfg.max_range / float(dp.pixel_directions(cam_cfg)[..., 0].min()),
        terrain_cfg.resolution,
    )
    device = jax.devices()[0]
    lines = [
        f"### bench_terrain ({args.size}) on {device.platform}: {device.device_kind}",
        "",
        f"terrain grid {terrain.shape[0]} x {terrain.shape[1]} vertices at {terrain_cfg.resolution} m "
        f"(generated in {gen_s:.1f} s); camera {cam_cfg.height} x {cam_cfg.width}, {cells} cell steps per ray; "
        f"map {el.map_shape(map_cfg)}",
        "",
        "| what | envs | ms / call | per second | compile + first call (s) |",
        "|---|---|---|---|---|",
        f"| render_depth (camera_pose + cast) | {n} | {d_ms:.2f} | {rays / d_ms * 1e3:.3e} rays | {d_first:.1f} |",
        f"| sample_elevation_map | {n} | {m_ms:.3f} | {samples / m_ms * 1e3:.3e} samples | {m_first:.1f} |",
        "",
    ]
    table = "\n".join(lines)
    print(table)
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(table)
    return table


if __name__ == "__main__":
    main()
