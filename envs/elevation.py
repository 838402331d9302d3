"""Body-centric elevation map: terrain heights on a yaw-aligned grid around the base (privileged).

The map is the estimator's target and the critic's input. It covers terrain ahead and behind the
body (backward walking reads what lies behind), so it is centred on the base by default.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from envs.terrain import Terrain, height_at


def _require(cond: bool, field: str, value: object, why: str) -> None:
    if not cond:
        raise ValueError(f"MapConfig.{field}={value!r}: {why}")


@dataclasses.dataclass(frozen=True)
class MapConfig:
    """Map extent (m) along body x (length) and y (width), cell size (m), centre offset along x (m)."""

    length: float = 2.5
    width: float = 1.1
    resolution: float = 0.1
    center_x: float = 0.0  # body-frame x of the map centre (0: as much behind as ahead)

    def __post_init__(self) -> None:
        _require(self.resolution > 0, "resolution", self.resolution, "must be positive")
        _require(self.length > 0, "length", self.length, "must be positive")
        _require(self.width > 0, "width", self.width, "must be positive")
        for name in ("length", "width"):
            n = getattr(self, name) / self.resolution
            _require(
                abs(n - round(n)) < 1e-6,
                name,
                getattr(self, name),
                f"must be a multiple of resolution={self.resolution}",
            )


def tiny_config() -> MapConfig:
    """The paper map (25 x 11 cells is already cheap on CPU)."""
    return MapConfig()


def map_shape(cfg: MapConfig) -> tuple[int, int]:
    """(H_m along body x, W_m along body y): 25 x 11 for the paper map."""
    return round(cfg.length / cfg.resolution), round(cfg.width / cfg.resolution)


def map_points(cfg: MapConfig) -> np.ndarray:
    """Body-frame (x, y) [H_m, W_m, 2] of the cell centres; row 0 rearmost, column 0 rightmost (-y)."""
    h, w = map_shape(cfg)
    xs = cfg.center_x + (np.arange(h) + 0.5 - h / 2) * cfg.resolution
    ys = (np.arange(w) + 0.5 - w / 2) * cfg.resolution
    return np.stack(np.meshgrid(xs, ys, indexing="ij"), axis=-1).astype(np.float32)


def sample_elevation_map(
    terrain: Terrain, base_pos: jax.Array, yaw: jax.Array, cfg: MapConfig
) -> jax.Array:
    """Terrain height minus base z [H_m, W_m] at the map points rotated by yaw about the base."""
    pts = jnp.asarray(map_points(cfg))
    c, s = jnp.cos(yaw), jnp.sin(yaw)
    wx = base_pos[0] + c * pts[..., 0] - s * pts[..., 1]
    wy = base_pos[1] + s * pts[..., 0] + c * pts[..., 1]
    return height_at(terrain, jnp.stack([wx, wy], axis=-1)) - base_pos[2]
