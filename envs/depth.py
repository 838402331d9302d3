"""Ray-cast depth camera against the terrain's hfield surface (exact cell walk, jittable, vmappable).

`mujoco.mjx.ray` ignores heightfields, so the camera casts its own rays. Each ray walks the grid
cells its horizontal projection crosses (a 2D DDA) and, inside each cell, tests the (at most two)
pieces of MuJoCo's two triangles that it passes over. Along a ray the surface is piecewise linear,
so the first sign change of (ray z - surface z) is the exact hit. The walk has a fixed number of
steps (`max_cells_crossed`), so it compiles to one loop and vmaps over rays and cameras.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np

from envs.terrain import Terrain, max_cells_crossed


def _require(cond: bool, field: str, value: object, why: str) -> None:
    if not cond:
        raise ValueError(f"CameraConfig.{field}={value!r}: {why}")


@dataclasses.dataclass(frozen=True)
class CameraConfig:
    """Torso-fixed forward depth camera (pinhole, square pixels), metres and degrees.

    pos is in the torso frame (x forward, y left, z up); pitch_deg > 0 tilts the view down.
    Sensor model: Gaussian noise (std, m), dropout (pixels read 0), latency (the env delays a new
    frame by one control step with latency_prob) and refresh (a new frame every update_every steps).
    """

    width: int = 64
    height: int = 48
    hfov_deg: float = 87.0
    max_range: float = 2.0
    pos: tuple[float, float, float] = (0.27, 0.0, 0.03)
    pitch_deg: float = 30.0
    noise_std: float = 0.0
    dropout_prob: float = 0.0
    latency_prob: float = 0.0
    update_every: int = 5

    def __post_init__(self) -> None:
        _require(self.width >= 1, "width", self.width, "must be >= 1")
        _require(self.height >= 1, "height", self.height, "must be >= 1")
        _require(0.0 < self.hfov_deg < 180.0, "hfov_deg", self.hfov_deg, "must be in (0, 180)")
        _require(self.max_range > 0, "max_range", self.max_range, "must be positive")
        _require(len(self.pos) == 3, "pos", self.pos, "needs 3 numbers")
        _require(-90.0 < self.pitch_deg < 90.0, "pitch_deg", self.pitch_deg, "must be in (-90, 90)")
        _require(self.noise_std >= 0, "noise_std", self.noise_std, "must be >= 0")
        _require(
            0.0 <= self.dropout_prob <= 1.0, "dropout_prob", self.dropout_prob, "must be in [0, 1]"
        )
        _require(
            0.0 <= self.latency_prob <= 1.0, "latency_prob", self.latency_prob, "must be in [0, 1]"
        )
        _require(self.update_every >= 1, "update_every", self.update_every, "must be >= 1")

    @property
    def vfov_deg(self) -> float:
        """Vertical field of view (degrees) implied by hfov and the aspect ratio."""
        t = math.tan(math.radians(self.hfov_deg) / 2) * self.height / self.width
        return math.degrees(2 * math.atan(t))


def tiny_config() -> CameraConfig:
    """A 12 x 16 camera for CPU tests."""
    return CameraConfig(width=16, height=12)


def pixel_directions(cfg: CameraConfig) -> np.ndarray:
    """Unit ray directions [H, W, 3] in the camera frame (x optical axis, y left, z up).

    Row 0 is the top of the image, column 0 its left (camera +y); rays go through pixel centres.
    """
    f = 1.0 / math.tan(math.radians(cfg.hfov_deg) / 2)  # focal length in half-widths
    half = cfg.width / 2
    cols = (np.arange(cfg.width) + 0.5 - half) / half  # -1 (left) .. 1 (right)
    rows = (np.arange(cfg.height) + 0.5 - cfg.height / 2) / half  # top .. bottom, square pixels
    y = -np.broadcast_to(cols[None, :], (cfg.height, cfg.width))
    z = -np.broadcast_to(rows[:, None], (cfg.height, cfg.width))
    d = np.stack([np.full_like(y, f), y, z], axis=-1)
    return (d / np.linalg.norm(d, axis=-1, keepdims=True)).astype(np.float32)


def camera_pose(
    base_pos: jax.Array, base_rot: jax.Array, cfg: CameraConfig
) -> tuple[jax.Array, jax.Array]:
    """Camera position [3] and camera->world rotation [3, 3] from the torso pose (body->world)."""
    p = math.radians(cfg.pitch_deg)
    # Rotation about body y by +pitch turns the optical axis (x) towards -z: looking down.
    pitch = jnp.array(
        [[math.cos(p), 0.0, math.sin(p)], [0.0, 1.0, 0.0], [-math.sin(p), 0.0, math.cos(p)]]
    )
    cam_pos = base_pos + base_rot @ jnp.asarray(cfg.pos, jnp.float32)
    return cam_pos, base_rot @ pitch


def _piece_hit(
    h4: tuple[jax.Array, ...],
    oz: jax.Array,
    dz: jax.Array,
    fx0: jax.Array,
    gx: jax.Array,
    fy0: jax.Array,
    gy: jax.Array,
    a: jax.Array,
    b: jax.Array,
) -> jax.Array:
    """First t in [a, b] where the ray reaches the cell's surface along one triangle piece, else inf."""
    h00, h01, h10, h11 = h4
    mid = 0.5 * (a + b)
    lower = (fx0 + mid * gx) >= (fy0 + mid * gy)  # which triangle the piece lies over

    def gap(t: jax.Array) -> jax.Array:
        fx, fy = fx0 + t * gx, fy0 + t * gy
        z_lower = h00 + fx * (h01 - h00) + fy * (h11 - h01)
        z_upper = h00 + fy * (h10 - h00) + fx * (h11 - h10)
        return oz + t * dz - jnp.where(lower, z_lower, z_upper)

    sa, sb = gap(a), gap(b)
    # Linear along the piece: the crossing is the interpolated root; a start already on/below
    # the surface (entering through a wall, or rounding at a shared edge) is a hit at the start.
    frac = jnp.clip(sa / jnp.where(sa - sb > 0, sa - sb, 1.0), 0.0, 1.0)
    t_cross = a + frac * (b - a)
    return jnp.where(sa <= 0, a, jnp.where(sb <= 0, t_cross, jnp.inf))


def cast_rays(terrain: Terrain, origins: jax.Array, dirs: jax.Array, max_range: float) -> jax.Array:
    """Distance (m) [N] along each normalised dir [N, 3] from origins [N, 3] to the hfield surface.

    Rays that hit nothing within max_range (or leave the grid) return max_range. Exact against
    MuJoCo's triangulation; cost is `max_cells_crossed(max_range, resolution)` cell tests per ray.
    """
    h = terrain.heights
    n_rows, n_cols = h.shape
    res = terrain.resolution
    x0, y0 = terrain.origin
    x1, y1 = x0 + (n_cols - 1) * res, y0 + (n_rows - 1) * res

    d = dirs / jnp.linalg.norm(dirs, axis=-1, keepdims=True)
    ox, oy, oz = origins[:, 0], origins[:, 1], origins[:, 2]
    dx, dy, dz = d[:, 0], d[:, 1], d[:, 2]

    # Clip the ray to the grid's footprint (slab test in x and y).
    def slab(o: jax.Array, v: jax.Array, lo: float, hi: float) -> tuple[jax.Array, jax.Array]:
        safe = jnp.where(v == 0, 1.0, v)
        ta, tb = (lo - o) / safe, (hi - o) / safe
        inside = (o >= lo) & (o <= hi)
        t_in = jnp.where(v == 0, jnp.where(inside, -jnp.inf, jnp.inf), jnp.minimum(ta, tb))
        t_out = jnp.where(v == 0, jnp.where(inside, jnp.inf, -jnp.inf), jnp.maximum(ta, tb))
        return t_in, t_out

    tx_in, tx_out = slab(ox, dx, x0, x1)
    ty_in, ty_out = slab(oy, dy, y0, y1)
    t_start = jnp.maximum(jnp.maximum(tx_in, ty_in), 0.0)
    t_end = jnp.minimum(jnp.minimum(tx_out, ty_out), max_range)

    # Starting cell, in grid units; a ray on a cell boundary moving in -x belongs to the cell below.
    u = (ox + t_start * dx - x0) / res
    v = (oy + t_start * dy - y0) / res
    c = jnp.where(dx >= 0, jnp.floor(u), jnp.ceil(u) - 1.0)
    r = jnp.where(dy >= 0, jnp.floor(v), jnp.ceil(v) - 1.0)
    c = jnp.clip(c, 0, n_cols - 2).astype(jnp.int32)
    r = jnp.clip(r, 0, n_rows - 2).astype(jnp.int32)

    step_c = jnp.where(dx > 0, 1, -1).astype(jnp.int32)
    step_r = jnp.where(dy > 0, 1, -1).astype(jnp.int32)
    inv_dx = jnp.where(dx == 0, 0.0, 1.0 / jnp.where(dx == 0, 1.0, dx))
    inv_dy = jnp.where(dy == 0, 0.0, 1.0 / jnp.where(dy == 0, 1.0, dy))
    # Ray position in grid units relative to the grid origin: fx(t) = u0 - c + t * gx.
    u0, v0 = (ox - x0) / res, (oy - y0) / res
    gx, gy = dx / res, dy / res
    flat = h.reshape(-1)

    def body(_: int, carry: tuple[jax.Array, ...]) -> tuple[jax.Array, ...]:
        c, r, t_cur, best = carry
        # Next boundary crossings from the cell index (no accumulated error).
        bx = x0 + (c + (dx > 0)).astype(jnp.float32) * res
        by = y0 + (r + (dy > 0)).astype(jnp.float32) * res
        tx = jnp.where(dx == 0, jnp.inf, (bx - ox) * inv_dx)
        ty = jnp.where(dy == 0, jnp.inf, (by - oy) * inv_dy)
        t_exit = jnp.minimum(jnp.minimum(tx, ty), t_end)
        active = t_cur <= t_end

        idx = r * n_cols + c
        h4 = (flat[idx], flat[idx + 1], flat[idx + n_cols], flat[idx + n_cols + 1])
        fx0, fy0 = u0 - c, v0 - r
        # Where the ray crosses the cell's diagonal (fx = fy) splits it into two triangle pieces.
        gdiff = gx - gy
        t_diag = jnp.where(gdiff == 0, t_exit, (fy0 - fx0) / jnp.where(gdiff == 0, 1.0, gdiff))
        t_mid = jnp.clip(t_diag, t_cur, jnp.maximum(t_cur, t_exit))
        hit1 = _piece_hit(h4, oz, dz, fx0, gx, fy0, gy, t_cur, t_mid)
        hit2 = _piece_hit(h4, oz, dz, fx0, gx, fy0, gy, t_mid, jnp.maximum(t_mid, t_exit))
        hit = jnp.where(active, jnp.minimum(hit1, hit2), jnp.inf)
        best = jnp.minimum(best, hit)

        move_x = tx <= ty
        c = jnp.clip(jnp.where(move_x, c + step_c, c), 0, n_cols - 2)
        r = jnp.clip(jnp.where(move_x, r, r + step_r), 0, n_rows - 2)
        # Past the grid edge the clipped cell repeats; t_end stops it from counting.
        t_cur = jnp.where(active, jnp.maximum(t_exit, t_cur), t_cur)
        t_cur = jnp.where(t_exit >= t_end, jnp.inf, t_cur)
        return c, r, t_cur, best

    n_steps = max_cells_crossed(float(max_range), res)
    t0 = jnp.where(t_start <= t_end, t_start, jnp.inf)
    init = (c, r, t0, jnp.full_like(ox, jnp.inf))
    _, _, _, best = jax.lax.fori_loop(0, n_steps, body, init)
    return jnp.where(best <= max_range, best, max_range)


def render_depth(
    terrain: Terrain, cam_pos: jax.Array, cam_rot: jax.Array, cfg: CameraConfig
) -> jax.Array:
    """Depth image [H, W] (m, along the optical axis, clipped to [0, max_range]) for one camera pose.

    cam_rot maps camera to world; the camera looks along its +x. No return reads max_range.
    """
    dirs_cam = pixel_directions(cfg)
    cos = dirs_cam[..., 0]
    # The far clip is on z-depth, so corner rays may travel up to max_range / cos before clipping.
    ray_range = cfg.max_range / float(cos.min())
    dirs = jnp.asarray(dirs_cam.reshape(-1, 3)) @ cam_rot.T
    origins = jnp.broadcast_to(cam_pos, dirs.shape)
    dist = cast_rays(terrain, origins, dirs, ray_range)
    depth = dist * jnp.asarray(cos.reshape(-1))
    depth = jnp.where(dist >= ray_range, cfg.max_range, depth)
    return jnp.clip(depth, 0.0, cfg.max_range).reshape(cfg.height, cfg.width)


def apply_sensor_model(depth: jax.Array, rng: jax.Array, cfg: CameraConfig) -> jax.Array:
    """Gaussian noise (cfg.noise_std m) and dropout (pixels set to 0 with cfg.dropout_prob)."""
    k_noise, k_drop = jax.random.split(rng)
    if cfg.noise_std > 0:
        depth = depth + cfg.noise_std * jax.random.normal(k_noise, depth.shape, depth.dtype)
    depth = jnp.clip(depth, 0.0, cfg.max_range)
    if cfg.dropout_prob > 0:
        # RealSense reports invalid pixels as 0: dropout mimics that, not a far reading.
        depth = jnp.where(jax.random.bernoulli(k_drop, cfg.dropout_prob, depth.shape), 0.0, depth)
    return depth
