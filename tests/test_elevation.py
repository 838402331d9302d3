"""Body-centric elevation map against a direct NumPy lookup of the same grid (yaw, step edges)."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs import elevation as el
from envs import terrain as tr


def _numpy_map(h, origin, res, base, yaw, length=2.5, width=1.1, cell=0.1):
    """Reference written with loops: cell centres, yaw rotation, MuJoCo's two triangles per cell."""
    n_x, n_y = round(length / cell), round(width / cell)
    out = np.empty((n_x, n_y))
    for i in range(n_x):
        for j in range(n_y):
            bx, by = -length / 2 + (i + 0.5) * cell, -width / 2 + (j + 0.5) * cell
            wx = base[0] + math.cos(yaw) * bx - math.sin(yaw) * by
            wy = base[1] + math.sin(yaw) * bx + math.cos(yaw) * by
            u, v = (wx - origin[0]) / res, (wy - origin[1]) / res
            c, r = int(math.floor(u)), int(math.floor(v))
            fx, fy = u - c, v - r
            if fx >= fy:  # triangle (r, c), (r, c + 1), (r + 1, c + 1)
                z = h[r, c] + fx * (h[r, c + 1] - h[r, c]) + fy * (h[r + 1, c + 1] - h[r, c + 1])
            else:  # triangle (r, c), (r + 1, c), (r + 1, c + 1)
                z = h[r, c] + fy * (h[r + 1, c] - h[r, c]) + fx * (h[r + 1, c + 1] - h[r + 1, c])
            out[i, j] = z - base[2]
    return out


def test_map_shape_and_points():
    cfg = el.MapConfig()
    assert el.map_shape(cfg) == (25, 11)
    pts = el.map_points(cfg)
    assert pts.shape == (25, 11, 2)
    # Centred on the base: as much behind as ahead, rows increase with body x, columns with body y.
    np.testing.assert_allclose(pts[0, 0], [-1.2, -0.5], atol=1e-6)
    np.testing.assert_allclose(pts[-1, -1], [1.2, 0.5], atol=1e-6)


def test_map_matches_numpy_lookup_with_yaw_over_step_edges(tiny_terrain_cfg, tiny_terrain):
    cfg, terrain = tiny_terrain_cfg, tiny_terrain
    h = np.asarray(terrain.heights)
    res = cfg.resolution
    rng = np.random.default_rng(0)
    # Bases right at risers and pit rims of the steps, stairs, gaps and offset-gap lanes.
    poses = []
    for name in ("steps", "stairs", "gaps", "offset_gaps"):
        j = cfg.terrain_types.index(name)
        r = round((cfg.border + (j + 0.5) * cfg.lane_width) / res)
        cols = np.nonzero(np.abs(np.diff(h[r])) > 1e-3)[0]
        margin = round(1.5 / res)  # keep the 2.5 m map (any yaw) inside the grid
        cols = cols[(cols > margin) & (cols < h.shape[1] - margin)]
        for c in rng.choice(cols, size=3, replace=False):
            base = np.array(
                [c * res + rng.uniform(-0.3, 0.3), r * res + rng.uniform(-0.2, 0.2), h[r, c] + 0.3]
            )
            poses.append((base, rng.uniform(-math.pi, math.pi)))
    assert len(poses) == 12
    bases = jnp.asarray(np.stack([p[0] for p in poses]), jnp.float32)
    yaws = jnp.asarray([p[1] for p in poses], jnp.float32)
    sample = jax.jit(
        jax.vmap(el.sample_elevation_map, in_axes=(None, 0, 0, None)), static_argnums=3
    )
    maps = np.asarray(sample(terrain, bases, yaws, el.MapConfig()))
    for k in range(len(poses)):
        expect = _numpy_map(
            h, terrain.origin, res, np.asarray(bases[k], np.float64), float(yaws[k])
        )
        np.testing.assert_allclose(maps[k], expect, atol=1e-4)
        assert np.ptp(expect) > 0.2  # the map really spans an edge


def test_yaw_pi_flips_the_map(tiny_terrain_cfg, tiny_terrain):
    cfg = tiny_terrain_cfg
    start = np.asarray(tr.lane_start(cfg, 1, cfg.terrain_types.index("steps")))
    base = jnp.asarray(
        start + np.array([cfg.start_margin + 0.2, 0.0, 0.3]), jnp.float32
    )  # past the first riser
    sample = jax.jit(el.sample_elevation_map, static_argnums=3)
    ahead = np.asarray(sample(tiny_terrain, base, jnp.float32(0.0), el.MapConfig()))
    behind = np.asarray(sample(tiny_terrain, base, jnp.float32(math.pi), el.MapConfig()))
    np.testing.assert_allclose(behind, ahead[::-1, ::-1], atol=1e-4)
    assert not np.allclose(ahead, ahead[::-1])


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"resolution": 0.0}, "resolution"),
        ({"resolution": -0.1}, "resolution"),
        ({"length": 2.55}, "length"),
    ],
)
def test_bad_map_config_names_the_field(kwargs, field):
    with pytest.raises(ValueError, match=field):
        el.MapConfig(**kwargs)
