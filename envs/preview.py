"""Preview PNGs a person can check: a lane at each delta, a depth image and the elevation map on it.

    python -m envs.preview --out DIR [--type mixed] [--deltas 0.2 0.4 0.6 0.8] [--seed 0]

Writes DIR/lane_<type>_delta<d>.png per delta: side view and top view of the lane, the depth image
from a pose just before the first obstacle, and the elevation map beside the true terrain under it.
"""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from envs import depth as dp
from envs import elevation as el
from envs import terrain as tr


def preview_pose(cfg: tr.TerrainConfig, ahead: float = 0.5) -> np.ndarray:
    """Base position (x, y, z) [3] on a single-lane grid, `ahead` m past the start (standing height)."""
    start = np.asarray(tr.lane_start(cfg, 0, 0))
    return start + np.array([ahead, 0.0, 0.32])


def render_preview(
    terrain_cfg: tr.TerrainConfig, delta: float, terrain_type: str, seed: int, path: Path
) -> Path:
    """Draw one lane's four panels into `path` (PNG) and return the path."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    lane_cfg = tr.single_lane_config(terrain_cfg, delta, terrain_type, seed)
    terrain = tr.generate_terrain(lane_cfg)
    h = np.asarray(terrain.heights)
    res = terrain.resolution
    x0, x1, y0, y1 = terrain.extent
    base = preview_pose(lane_cfg)
    cam_cfg, map_cfg = dp.CameraConfig(), el.MapConfig()
    cam_pos, cam_rot = dp.camera_pose(jnp.asarray(base, jnp.float32), jnp.eye(3), cam_cfg)
    depth = np.asarray(
        jax.jit(dp.render_depth, static_argnums=3)(terrain, cam_pos, cam_rot, cam_cfg)
    )
    emap = np.asarray(
        el.sample_elevation_map(terrain, jnp.asarray(base, jnp.float32), 0.0, map_cfg)
    )
    # The truth under the map, sampled 5x finer than the map itself.
    fx = np.arange(-map_cfg.length / 2, map_cfg.length / 2, 0.02)
    fy = np.arange(-map_cfg.width / 2, map_cfg.width / 2, 0.02)
    pts = np.stack(np.meshgrid(base[0] + fx, base[1] + fy, indexing="ij"), -1)
    truth = np.asarray(tr.height_at(terrain, jnp.asarray(pts, jnp.float32))) - base[2]

    fig = plt.figure(figsize=(14, 8), constrained_layout=True)
    grid = fig.add_gridspec(3, 3, height_ratios=[1.0, 1.0, 1.4])
    side = fig.add_subplot(grid[0, :])
    row = round((base[1] - y0) / res)
    xs = x0 + np.arange(h.shape[1]) * res
    side.fill_between(xs, h[row], h.min() - 0.1, color="0.6", step=None)
    side.plot(xs, h[row], "k", lw=0.8)
    side.plot(float(cam_pos[0]), float(cam_pos[2]), "r^", label="camera")
    side.plot(base[0], base[2], "bo", label="base")
    side.set(
        xlabel="x (m)",
        ylabel="z (m)",
        title=f"{terrain_type} lane, delta = {delta:g}: side view at y = {base[1]:.2f} m",
    )
    side.legend(loc="upper right")
    top = fig.add_subplot(grid[1, :])
    im = top.imshow(h, origin="lower", extent=(x0, x1, y0, y1), cmap="viridis", aspect="auto")
    top.add_patch(
        plt.Rectangle((base[0] - 1.25, base[1] - 0.55), 2.5, 1.1, fill=False, ec="r", lw=1.2)
    )
    top.set(xlabel="x (m)", ylabel="y (m)", title="top view (red: elevation map window)")
    fig.colorbar(im, ax=top, label="height (m)", shrink=0.8)
    ax = fig.add_subplot(grid[2, 0])
    im = ax.imshow(depth, cmap="viridis_r", vmin=0, vmax=cam_cfg.max_range)
    ax.set(
        title=f"depth {cam_cfg.height}x{cam_cfg.width}, pitch {cam_cfg.pitch_deg:g} deg down",
        xlabel="column",
        ylabel="row",
    )
    fig.colorbar(im, ax=ax, label="m", shrink=0.8)
    lo, hi = float(min(emap.min(), truth.min())), float(max(emap.max(), truth.max()))
    for k, (img, title) in enumerate(
        ((emap, "elevation map (25 x 11)"), (truth, "true terrain under it"))
    ):
        ax = fig.add_subplot(grid[2, 1 + k])
        # Body x up the page (ahead at the top), body y to the left: a view from above.
        im = ax.imshow(
            img[::-1, ::-1],
            cmap="viridis",
            vmin=lo,
            vmax=hi,
            extent=(map_cfg.width / 2, -map_cfg.width / 2, -map_cfg.length / 2, map_cfg.length / 2),
        )
        ax.set(title=title + ", z - base z", xlabel="body y (m)", ylabel="body x (m)")
        fig.colorbar(im, ax=ax, label="m", shrink=0.8)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def main(argv: list[str] | None = None) -> list[Path]:
    """CLI: write one preview PNG per delta; returns the paths."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--type", default="mixed", choices=tr.TERRAIN_TYPES)
    parser.add_argument("--deltas", type=float, nargs="+", default=[0.2, 0.4, 0.6, 0.8])
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    # Paper geometry, a 12 m lane so the side view stays readable.
    cfg = dataclasses.replace(tr.TerrainConfig(), lane_length=12.0, protocol_forward_s=8.0)
    paths = []
    for delta in args.deltas:
        name = f"lane_{args.type}_delta{delta:g}.png"
        paths.append(render_preview(cfg, delta, args.type, args.seed, args.out / name))
        print(paths[-1])
    return paths


if __name__ == "__main__":
    main()
