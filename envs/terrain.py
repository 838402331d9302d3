"""The terrain world: one height grid of step-and-gap lanes, shared by physics, depth and the map.

Conventions (see docs/terrain.md):
- World x runs along every lane (the robot walks forward in +x), y across, z up.
- `Terrain.heights[r, c]` is the height (metres) of the grid *vertex* at
  `(origin[0] + c * resolution, origin[1] + r * resolution)`: rows along y, columns along x, which
  is exactly MuJoCo's hfield order (`hfield_data[r * ncol + c]`, row 0 at the hfield's -y side).
- Between vertices the surface is MuJoCo's: each cell is split along its diagonal from vertex
  (r, c) to (r + 1, c + 1) into two planar triangles (engine_ray.c, `mj_rayHfield`).
- Lanes: difficulty levels follow one another along x, terrain types sit side by side along y.
  Lane (level i, type j) spans x in [border + i * lane_length, border + (i + 1) * lane_length) and
  y in [border + j * lane_width, border + (j + 1) * lane_width). A flat border at z = 0 surrounds
  the whole grid so that rays and map samples near the edges still see ground.

Generation runs once in NumPy (deterministic from the seed); lookups are pure JAX.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

TERRAIN_TYPES: tuple[str, ...] = ("flat", "steps", "stairs", "gaps", "mixed", "offset_gaps")

# Stairs: a flight of this many risers whose total rise is step(delta), on treads of this length.
STAIR_RISERS = 3
STAIR_TREAD = 0.3
# Offset gaps: |edge offset| is drawn from this fraction range of edge_offset(delta).
OFFSET_FRACTION = (0.5, 1.0)
# hfield base thickness below the lowest point (MuJoCo requires size[3] > 0) and the smallest
# elevation range (size[2] > 0 also for a flat grid).
HFIELD_BASE = 0.1
HFIELD_MIN_RANGE = 1e-3


def _require(cond: bool, field: str, value: Any, why: str) -> None:
    if not cond:
        raise ValueError(f"TerrainConfig.{field}={value!r}: {why}")


def _is_multiple(value: float, step: float) -> bool:
    return abs(value / step - round(value / step)) < 1e-6


@dataclasses.dataclass(frozen=True)
class TerrainConfig:
    """The lane grid: levels x types lanes of step-and-gap terrain (m; defaults: the paper preset).

    The lane must hold `protocol_forward_s` seconds of walking at `max_forward_speed` from the start
    pose plus `end_margin` (so the 1.25 m of map ahead of the body stays on the lane).
    """

    resolution: float = 0.05  # m between grid vertices (hfield cell size)
    lane_length: float = 34.0  # m along x
    lane_width: float = 2.0  # m along y
    num_levels: int = 10
    terrain_types: tuple[str, ...] = TERRAIN_TYPES
    # Difficulty of each level; None = i / (num_levels - 1): level 0 is flat (delta = 0, where a
    # robot that cannot walk yet learns to), the top level is delta = 1 (one level: delta = 1).
    level_deltas: tuple[float, ...] | None = None
    start_pad: float = 3.0  # m of flat ground at the lane's -x end
    start_margin: float = 1.0  # m between the start pose and the first obstacle
    max_forward_speed: float = 1.0  # m/s, the fastest forward command
    protocol_forward_s: float = 30.0  # s, the longest forward phase the lane must hold (P4/P5)
    end_margin: float = 1.5  # m of lane beyond the farthest reachable base position
    max_step: float = 0.8  # m, step height at delta = 1
    max_gap: float = 1.1  # m, gap width at delta = 1
    max_edge_offset: float = 0.7  # m, largest height difference of a gap's two edges at delta = 1
    pit_depth: float = 1.0  # m, pit floor below the lower edge of a gap
    platform_length: tuple[float, float] = (1.2, 2.4)  # m, flat run between obstacles (uniform)
    border: float = 2.0  # m of flat ground around the grid
    seed: int = 0
    # Lanes per (level, type), side by side; each episode walks one drawn at reset. With 1 (every
    # run before session 32) 1024 envs walk 60 layouts from one start, and step 104 of the lineage
    # passed its own two level-2 lanes at P1 in 48% of trials, the same grid from four other
    # seeds in 14%, fresh lanes in 8% (benchmarks/training_lanes.py, docs/training.md session
    # 33). Variant 0 is the lane a 1-variant grid has.
    variants: int = 1

    def __post_init__(self) -> None:
        res = self.resolution
        _require(res > 0, "resolution", res, "must be positive")
        for name in ("lane_length", "lane_width", "start_pad", "border"):
            value = getattr(self, name)
            _require(value > 0, name, value, "must be positive")
            _require(
                _is_multiple(value, res), name, value, f"must be a multiple of resolution={res}"
            )
        _require(self.num_levels >= 1, "num_levels", self.num_levels, "must be >= 1")
        _require(self.variants >= 1, "variants", self.variants, "must be >= 1")
        _require(len(self.terrain_types) >= 1, "terrain_types", self.terrain_types, "is empty")
        for t in self.terrain_types:
            _require(
                t in TERRAIN_TYPES,
                "terrain_types",
                self.terrain_types,
                f"{t!r} not in {TERRAIN_TYPES}",
            )
        if self.level_deltas is not None:
            _require(
                len(self.level_deltas) == self.num_levels,
                "level_deltas",
                self.level_deltas,
                f"needs one delta per level (num_levels={self.num_levels})",
            )
            for d in self.level_deltas:
                _require(
                    0.0 <= d <= 1.0,
                    "level_deltas",
                    self.level_deltas,
                    "each delta must be in [0, 1]",
                )
        _require(
            0 < self.start_margin < self.start_pad,
            "start_margin",
            self.start_margin,
            f"must be in (0, start_pad={self.start_pad})",
        )
        _require(
            self.max_forward_speed > 0,
            "max_forward_speed",
            self.max_forward_speed,
            "must be positive",
        )
        _require(
            self.protocol_forward_s > 0,
            "protocol_forward_s",
            self.protocol_forward_s,
            "must be positive",
        )
        _require(self.end_margin >= 0, "end_margin", self.end_margin, "must be >= 0")
        for name in ("max_step", "max_gap", "max_edge_offset"):
            value = getattr(self, name)
            _require(value >= 0, name, value, "must be >= 0")
        _require(
            self.pit_depth >= 1.0, "pit_depth", self.pit_depth, "pits must be at least 1 m deep"
        )
        lo, hi = self.platform_length
        _require(0 < lo <= hi, "platform_length", self.platform_length, "needs 0 < low <= high")
        check_lane_fits(self, self.protocol_forward_s, self.max_forward_speed)

    @property
    def num_types(self) -> int:
        """Number of terrain types (lanes side by side along y)."""
        return len(self.terrain_types)

    @property
    def deltas(self) -> tuple[float, ...]:
        """Difficulty delta in [0, 1] of each level."""
        if self.level_deltas is not None:
            return tuple(float(d) for d in self.level_deltas)
        if self.num_levels == 1:
            return (1.0,)
        return tuple(i / (self.num_levels - 1) for i in range(self.num_levels))

    @property
    def start_x(self) -> float:
        """Start pose x (m) measured from the lane's -x end."""
        return self.start_pad - self.start_margin

    @property
    def grid_shape(self) -> tuple[int, int]:
        """(n_rows along y, n_cols along x) of the whole grid, in vertices."""
        width = self.num_types * self.variants * self.lane_width
        n_rows = round((2 * self.border + width) / self.resolution) + 1
        n_cols = round((2 * self.border + self.num_levels * self.lane_length) / self.resolution) + 1
        return n_rows, n_cols


def check_lane_fits(cfg: TerrainConfig, forward_s: float, speed: float | None = None) -> None:
    """Raise ValueError (naming lane_length) if a lane cannot hold `forward_s` s at `speed` m/s."""
    speed = cfg.max_forward_speed if speed is None else speed
    need = cfg.start_x + forward_s * speed + cfg.end_margin
    if cfg.lane_length + 1e-9 < need:
        raise ValueError(
            f"TerrainConfig.lane_length={cfg.lane_length!r}: too short for {forward_s} s forward at "
            f"{speed} m/s (needs >= {need:.2f} m = start {cfg.start_x} + {forward_s * speed:.2f} "
            f"+ end_margin {cfg.end_margin})"
        )


def tiny_config() -> TerrainConfig:
    """A small grid for CPU tests: 2 levels x all types, 8 m lanes, 1 m wide (161 x 361 vertices).

    Both levels have obstacles (delta 0.5 and 1), so every test sees steps and pits on any lane.
    """
    return TerrainConfig(
        lane_length=8.0,
        lane_width=1.0,
        num_levels=2,
        level_deltas=(0.5, 1.0),
        start_pad=2.0,
        start_margin=0.8,
        protocol_forward_s=5.0,
        border=1.0,
        platform_length=(1.0, 1.6),
    )


@struct.dataclass
class Terrain:
    """The height grid (a pytree whose only leaf is `heights`; the geometry is static).

    heights: [n_rows, n_cols] float32 metres, rows along world y, columns along world x.
    origin: world (x, y) of vertex (0, 0).  resolution: metres between vertices.
    """

    heights: jax.Array
    origin: tuple[float, float] = struct.field(pytree_node=False)
    resolution: float = struct.field(pytree_node=False)

    @property
    def shape(self) -> tuple[int, int]:
        """(n_rows, n_cols) of the vertex grid."""
        return tuple(self.heights.shape)

    @property
    def extent(self) -> tuple[float, float, float, float]:
        """(x_min, x_max, y_min, y_max) in metres of the grid's vertices."""
        n_rows, n_cols = self.heights.shape
        x0, y0 = self.origin
        return (x0, x0 + (n_cols - 1) * self.resolution, y0, y0 + (n_rows - 1) * self.resolution)


# ------------------------------------------------------------------------------------------------
# Generation (NumPy, once)


def _snap(x: float, res: float) -> int:
    return int(round(x / res))


def lane_profile(
    cfg: TerrainConfig, delta: float, terrain_type: str, rng: np.random.Generator
) -> np.ndarray:
    """Heights [n] (m) of one lane along x at vertices k * resolution, k < lane_length / resolution.

    The profile is constant across the lane's width. Obstacles start at `start_pad`; between them
    lie flat platforms of `platform_length`. Vertical faces become one-cell slopes (the hfield has
    heights only at vertices); a gap of width w has its two rim vertices w apart.
    """
    if not 0.0 <= delta <= 1.0:
        raise ValueError(f"delta={delta!r}: must be in [0, 1]")
    if terrain_type not in TERRAIN_TYPES:
        raise ValueError(f"terrain_type={terrain_type!r}: not in {TERRAIN_TYPES}")
    res = cfg.resolution
    n = _snap(cfg.lane_length, res)
    step, gap, offset = cfg.max_step * delta, cfg.max_gap * delta, cfg.max_edge_offset * delta
    # Keep the running level near 0 so stairs and offsets do not drift into towers or canyons.
    bound = max(step, offset)

    level = np.zeros(n)  # level[k]: height from vertex k on (piecewise constant, set by events)
    pits: list[tuple[int, int]] = []  # (rim vertex before, rim vertex after)
    cur = 0.0

    def set_level(k: int, h: float) -> None:
        level[max(k, 0) :] = h

    def pick_dir(h: float) -> float:
        sign = 1.0 if rng.random() < 0.5 else -1.0
        if abs(cur + sign * h) > bound + 1e-9:
            sign = -sign
        return sign

    k = _snap(cfg.start_pad, res)
    while k < n:
        kind = terrain_type
        if kind == "flat":
            break
        if kind == "mixed":
            kind = ("steps", "gaps")[int(rng.integers(2))]
        if kind == "steps":
            cur += pick_dir(step) * step
            set_level(k, cur)
        elif kind == "stairs":
            sign = pick_dir(step)
            for i in range(STAIR_RISERS):
                cur += sign * step / STAIR_RISERS
                set_level(k + i * _snap(STAIR_TREAD, res), cur)
            k += (STAIR_RISERS - 1) * _snap(STAIR_TREAD, res)
        elif kind in ("gaps", "offset_gaps"):
            width = _snap(gap, res)
            if kind == "offset_gaps":
                mag = offset * rng.uniform(*OFFSET_FRACTION)
                cur += pick_dir(mag) * mag
            pits.append((k, k + width))
            set_level(k + width, cur)
            k += width
        k += _snap(rng.uniform(*cfg.platform_length), res)

    heights = level.copy()
    for k0, k1 in pits:
        if k1 - k0 >= 2:  # a gap narrower than two cells has no vertex inside it
            rim_low = min(level[k0], level[min(k1, n - 1)])
            heights[k0 + 1 : min(k1, n)] = rim_low - cfg.pit_depth
    return heights.astype(np.float32)


def _lane_rng(
    cfg: TerrainConfig, level: int, type_index: int, variant: int = 0
) -> np.random.Generator:
    # Variant 0 keeps the seed sequence of grids without variants: their lanes are unchanged.
    tail = [variant] if variant else []
    return np.random.default_rng([cfg.seed, level, type_index, *tail])


def lane_row(cfg: TerrainConfig, terrain_type: Any, variant: Any = 0) -> Any:
    """Index (along y) of lane (terrain_type, variant) in the grid's rows of lanes."""
    return terrain_type * cfg.variants + variant


def generate_terrain(cfg: TerrainConfig) -> Terrain:
    """Build the whole grid: lane (level i, type j, variant v) at difficulty cfg.deltas[i], seeded
    by (seed, i, j) for variant 0 and (seed, i, j, v) for the others."""
    res = cfg.resolution
    n_rows, n_cols = cfg.grid_shape
    heights = np.zeros((n_rows, n_cols), np.float32)
    b, nl, nw = _snap(cfg.border, res), _snap(cfg.lane_length, res), _snap(cfg.lane_width, res)
    for i, delta in enumerate(cfg.deltas):
        for j, name in enumerate(cfg.terrain_types):
            for v in range(cfg.variants):
                prof = lane_profile(cfg, delta, name, _lane_rng(cfg, i, j, v))
                r = lane_row(cfg, j, v)
                heights[b + r * nw : b + (r + 1) * nw, b + i * nl : b + (i + 1) * nl] = prof[
                    None, :
                ]
    return Terrain(heights=jnp.asarray(heights), origin=(0.0, 0.0), resolution=float(res))


def generate_lane(cfg: TerrainConfig, delta: float, terrain_type: str, seed: int) -> Terrain:
    """One lane at exactly difficulty `delta` with a border around it; its start is `lane_start(cfg, 0, 0)`
    of a one-level one-type config (see `single_lane_config`)."""
    lane_cfg = single_lane_config(cfg, delta, terrain_type, seed)
    return generate_terrain(lane_cfg)


def single_lane_config(
    cfg: TerrainConfig, delta: float, terrain_type: str, seed: int
) -> TerrainConfig:
    """`cfg` reduced to one lane (one level at `delta`, one type): for evaluation at an exact delta."""
    if not 0.0 <= delta <= 1.0:
        raise ValueError(f"delta={delta!r}: must be in [0, 1]")
    return dataclasses.replace(
        cfg,
        num_levels=1,
        terrain_types=(terrain_type,),
        level_deltas=(float(delta),),
        seed=seed,
        variants=1,
    )


def lane_start(
    cfg: TerrainConfig, level: jax.Array, terrain_type: jax.Array, variant: jax.Array | int = 0
) -> jax.Array:
    """Start pose (x, y, ground z) [..., 3] on the pad of lane (level, type index, variant);
    jittable.

    The pad is flat at z = 0, the robot faces +x, centred across the lane.
    """
    level = jnp.asarray(level, jnp.float32)
    row = jnp.asarray(lane_row(cfg, jnp.asarray(terrain_type), jnp.asarray(variant)), jnp.float32)
    x = cfg.border + level * cfg.lane_length + cfg.start_x
    y = cfg.border + (row + 0.5) * cfg.lane_width
    return jnp.stack([x, y, jnp.zeros_like(x)], axis=-1)


# ------------------------------------------------------------------------------------------------
# Lookups (JAX, jittable, vmappable)


def height_at(terrain: Terrain, xy: jax.Array) -> jax.Array:
    """Height (m) [...] of MuJoCo's triangulated hfield surface at world points xy [..., 2].

    Points outside the grid take the height of the nearest edge of the grid.
    """
    h = terrain.heights
    n_rows, n_cols = h.shape
    u = (xy[..., 0] - terrain.origin[0]) / terrain.resolution
    v = (xy[..., 1] - terrain.origin[1]) / terrain.resolution
    u = jnp.clip(u, 0.0, n_cols - 1.0)
    v = jnp.clip(v, 0.0, n_rows - 1.0)
    c = jnp.clip(jnp.floor(u).astype(jnp.int32), 0, n_cols - 2)
    r = jnp.clip(jnp.floor(v).astype(jnp.int32), 0, n_rows - 2)
    fx, fy = u - c, v - r
    return triangle_height(h, r, c, fx, fy)


def triangle_height(
    h: jax.Array, r: jax.Array, c: jax.Array, fx: jax.Array, fy: jax.Array
) -> jax.Array:
    """Height inside cell (r, c) at fractional position (fx, fy) in [0, 1]^2, MuJoCo's triangles.

    The diagonal runs from vertex (r, c) to (r + 1, c + 1); fx >= fy is the triangle
    {(r, c), (r + 1, c + 1), (r, c + 1)}, fx < fy the triangle {(r, c), (r + 1, c + 1), (r + 1, c)}.
    """
    h00, h01 = h[r, c], h[r, c + 1]  # h01: one column over (+x)
    h10, h11 = h[r + 1, c], h[r + 1, c + 1]  # h10: one row over (+y)
    lower = h00 + fx * (h01 - h00) + fy * (h11 - h01)
    upper = h00 + fy * (h10 - h00) + fx * (h11 - h10)
    return jnp.where(fx >= fy, lower, upper)


# ------------------------------------------------------------------------------------------------
# MuJoCo hfield


def hfield_asset(terrain: Terrain) -> dict[str, Any]:
    """MuJoCo hfield attributes + geom placement that reproduce `terrain` exactly.

    Returns nrow, ncol, size (x half-extent, y half-extent, elevation range, base thickness),
    data (float32 [nrow * ncol] in [0, 1], MuJoCo's compiled `hfield_data` order: row 0 at -y),
    pos (geom position: grid centre in x, y and the lowest height in z).
    MuJoCo renormalises elevation data to [0, 1] when it compiles, so the surface is
    pos_z + size[2] * data; we hand it data already in [0, 1] so that step is the identity.
    """
    h = np.asarray(terrain.heights, np.float64)
    n_rows, n_cols = h.shape
    lo, hi = float(h.min()), float(h.max())
    span = max(hi - lo, HFIELD_MIN_RANGE)
    data = ((h - lo) / span).astype(np.float32)
    half_x = 0.5 * (n_cols - 1) * terrain.resolution
    half_y = 0.5 * (n_rows - 1) * terrain.resolution
    return {
        "nrow": n_rows,
        "ncol": n_cols,
        "size": (half_x, half_y, span, HFIELD_BASE),
        "data": data.reshape(-1),
        "pos": (terrain.origin[0] + half_x, terrain.origin[1] + half_y, lo),
    }


def hfield_mjcf(terrain: Terrain, name: str = "terrain") -> tuple[str, str]:
    """(asset XML, geom XML) snippets with the elevation inline (fine for small grids).

    MJCF's `elevation` attribute lists rows from +y to -y (like an image), the reverse of the
    compiled order, so the rows are flipped here. For big grids prefer `add_hfield_to_spec`.
    """
    a = hfield_asset(terrain)
    rows = a["data"].reshape(a["nrow"], a["ncol"])[::-1]
    elevation = " ".join(f"{v:.7g}" for v in rows.reshape(-1))
    size = " ".join(f"{v:.9g}" for v in a["size"])
    pos = " ".join(f"{v:.9g}" for v in a["pos"])
    asset = f'<hfield name="{name}" nrow="{a["nrow"]}" ncol="{a["ncol"]}" size="{size}" elevation="{elevation}"/>'
    geom = f'<geom name="{name}" type="hfield" hfield="{name}" pos="{pos}"/>'
    return asset, geom


def add_hfield_to_spec(spec: Any, terrain: Terrain, name: str = "terrain") -> Any:
    """Add the hfield asset and its world geom to a `mujoco.MjSpec`; returns the geom spec."""
    import mujoco

    a = hfield_asset(terrain)
    hf = spec.add_hfield()
    hf.name, hf.nrow, hf.ncol = name, a["nrow"], a["ncol"]
    hf.size = list(a["size"])
    hf.userdata = a["data"].tolist()  # MjSpec userdata is in compiled order (row 0 at -y)
    geom = spec.worldbody.add_geom()
    geom.name, geom.type, geom.hfieldname = name, mujoco.mjtGeom.mjGEOM_HFIELD, name
    geom.pos = list(a["pos"])
    return geom


def max_cells_crossed(max_range: float, resolution: float) -> int:
    """Upper bound on grid cells a ray segment of horizontal length <= max_range can visit."""
    return int(math.ceil(max_range / resolution * math.sqrt(2.0))) + 2
