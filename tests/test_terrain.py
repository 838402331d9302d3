"""Terrain generation, the hfield convention (CPU MuJoCo as the oracle), lane layout, bad input."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from envs import terrain as tr
from tests.fixtures_terrain import hfield_model, mj_ray_distances


def _flat_spots(cfg, terrain, per_lane=2):
    """World (x, y, z) of vertices whose +-4 vertex neighbourhood is flat, a few per lane."""
    h = np.asarray(terrain.heights)
    res = cfg.resolution
    spots = []
    for j in range(cfg.num_types):
        r = round((cfg.border + (j + 0.5) * cfg.lane_width) / res)
        row = h[r]
        for i in range(cfg.num_levels):
            c0 = round((cfg.border + i * cfg.lane_length) / res)
            cols = np.arange(c0 + 4, c0 + round(cfg.lane_length / res) - 4)
            flat = [
                c
                for c in cols
                if np.ptp(row[c - 4 : c + 5]) == 0 and np.ptp(h[r - 4 : r + 5, c]) == 0
            ]
            # Prefer spots off the zero level, so a flipped or transposed grid would show.
            flat.sort(key=lambda c: -abs(row[c]))
            chosen: list[int] = []
            for c in flat:  # keep spheres well apart (they must only touch the ground)
                if len(chosen) < per_lane and all(abs(c - o) > 10 for o in chosen):
                    chosen.append(c)
            spots += [(c * res, r * res, float(row[c])) for c in chosen]
    return np.array(spots)


def test_sphere_drops_rest_on_known_cells(tiny_terrain_cfg, tiny_terrain):
    cfg, terrain = tiny_terrain_cfg, tiny_terrain
    spots = _flat_spots(cfg, terrain)
    assert (
        len(np.unique(np.round(spots[:, 2], 3))) >= 4
    )  # steps, pit floors, pads: distinct heights
    radius = 0.04
    asset, geom = tr.hfield_mjcf(terrain)
    bodies = "".join(
        f'<body pos="{x} {y} {z + 0.15}"><freejoint/><geom type="sphere" size="{radius}" mass="0.1"/></body>'
        for x, y, z in spots
    )
    xml = (
        '<mujoco><option timestep="0.002"/><asset>'
        + asset
        + "</asset><worldbody>"
        + geom
        + bodies
        + "</worldbody></mujoco>"
    )
    model = mujoco.MjModel.from_xml_string(xml)
    data = mujoco.MjData(model)
    mujoco.mj_step(model, data, nstep=600)
    rest = data.xpos[1:]
    np.testing.assert_allclose(rest[:, 2], spots[:, 2] + radius, atol=3e-3)
    np.testing.assert_allclose(rest[:, :2], spots[:, :2], atol=1e-2)


def test_xml_and_spec_routes_compile_to_the_same_hfield(tiny_terrain, tiny_hfield):
    model_spec, _ = tiny_hfield
    asset, geom = tr.hfield_mjcf(tiny_terrain)
    model_xml = mujoco.MjModel.from_xml_string(
        f"<mujoco><asset>{asset}</asset><worldbody>{geom}</worldbody></mujoco>"
    )
    a = tr.hfield_asset(tiny_terrain)
    np.testing.assert_allclose(model_spec.hfield_data, a["data"], atol=1e-6)
    np.testing.assert_allclose(model_xml.hfield_data, a["data"], atol=1e-6)
    np.testing.assert_allclose(model_xml.hfield_size[0], a["size"])
    # The compiled surface reproduces the grid: pos_z + size_z * data = heights.
    z = model_spec.geom_pos[0, 2] + model_spec.hfield_size[0, 2] * model_spec.hfield_data
    np.testing.assert_allclose(
        z.reshape(tiny_terrain.shape), np.asarray(tiny_terrain.heights), atol=2e-6
    )


def _numpy_triangle_height(h, origin, res, x, y):
    """Reference: MuJoCo's triangle surface by explicit barycentric interpolation (loops)."""
    out = np.empty(len(x))
    for i, (px, py) in enumerate(zip(x, y, strict=True)):
        u, v = (px - origin[0]) / res, (py - origin[1]) / res
        c, r = min(int(np.floor(u)), h.shape[1] - 2), min(int(np.floor(v)), h.shape[0] - 2)
        fx, fy = u - c, v - r
        p00, p11 = np.array([0, 0, h[r, c]]), np.array([1, 1, h[r + 1, c + 1]])
        p3 = np.array([1, 0, h[r, c + 1]]) if fx >= fy else np.array([0, 1, h[r + 1, c]])
        n = np.cross(p11 - p00, p3 - p00)
        out[i] = p00[2] - (n[0] * fx + n[1] * fy) / n[2]
    return out


def test_height_at_matches_mujoco_surface_on_random_grid():
    rng = np.random.default_rng(1)
    h = rng.uniform(-0.5, 0.5, (23, 31)).astype(np.float32)
    terrain = tr.Terrain(heights=jnp.asarray(h), origin=(-1.3, 2.1), resolution=0.07)
    model, data = hfield_model(terrain)
    x0, x1, y0, y1 = terrain.extent
    n = 400
    x, y = rng.uniform(x0, x1, n), rng.uniform(y0, y1, n)
    ours = np.asarray(
        jax.jit(tr.height_at)(terrain, jnp.asarray(np.stack([x, y], -1), jnp.float32))
    )
    # Vertical mj_ray from above: MuJoCo's own surface.
    top = 2.0
    dist = mj_ray_distances(
        model, data, np.stack([x, y, np.full(n, top)], -1), np.tile([0, 0, -1.0], (n, 1)), 10.0
    )
    np.testing.assert_allclose(ours, top - dist, atol=2e-5)
    np.testing.assert_allclose(
        ours, _numpy_triangle_height(h, terrain.origin, 0.07, x, y), atol=2e-5
    )


def test_generation_is_deterministic_and_seeded(tiny_terrain_cfg, tiny_terrain):
    again = tr.generate_terrain(tiny_terrain_cfg)
    np.testing.assert_array_equal(np.asarray(again.heights), np.asarray(tiny_terrain.heights))
    other = tr.generate_terrain(dataclasses.replace(tiny_terrain_cfg, seed=7))
    assert not np.array_equal(np.asarray(other.heights), np.asarray(tiny_terrain.heights))


def _features(prof, res):
    """(riser heights, [(gap opening m, rim before, rim after, floor)]) of a 1D lane profile."""
    d = np.diff(prof.astype(np.float64))
    gaps, risers, k = [], [], 1
    while k < len(prof):
        if d[k - 1] < -0.9:  # a drop of more than 0.9 m opens a pit (floors are >= 1 m down)
            k1 = k
            while k1 < len(prof) and prof[k1] == prof[k]:
                k1 += 1
            if k1 < len(prof):  # a pit cut by the lane's end has no far rim
                gaps.append(((k1 - k + 1) * res, prof[k - 1], prof[k1], prof[k]))
            k = k1 + 1
        else:
            if abs(d[k - 1]) > 1e-6:
                risers.append(d[k - 1])
            k += 1
    return np.array(risers), gaps


@pytest.mark.parametrize("delta", [0.2, 0.6, 1.0])
def test_obstacle_sizes_scale_with_delta(delta):
    cfg = tr.TerrainConfig()
    res = cfg.resolution
    rng = np.random.default_rng(3)
    pad = round(cfg.start_pad / res)

    steps = tr.lane_profile(cfg, delta, "steps", rng)
    assert np.all(steps[:pad] == 0)
    risers, gaps = _features(steps, res)
    assert len(risers) >= 8 and not gaps
    np.testing.assert_allclose(np.abs(risers), 0.8 * delta, atol=1e-5)

    stairs, _ = _features(tr.lane_profile(cfg, delta, "stairs", rng), res)
    np.testing.assert_allclose(np.abs(stairs), 0.8 * delta / tr.STAIR_RISERS, atol=1e-5)

    for kind in ("gaps", "offset_gaps", "mixed"):
        prof = tr.lane_profile(cfg, delta, kind, rng)
        _, gaps = _features(prof, res)
        assert len(gaps) >= 3, kind
        for opening, before, after, floor in gaps:
            assert opening == pytest.approx(round(1.1 * delta / res) * res, abs=1e-6)
            assert floor <= min(before, after) - 1.0 + 1e-6
            offset = abs(after - before)
            if kind == "offset_gaps":
                assert 0.35 * delta - 1e-5 <= offset <= 0.7 * delta + 1e-5
            else:
                assert offset < 1e-6
    assert np.all(tr.lane_profile(cfg, delta, "flat", rng) == 0)


def test_lane_start_is_on_the_pad_of_its_lane(tiny_terrain_cfg, tiny_terrain):
    cfg = tiny_terrain_cfg
    levels, types = np.meshgrid(np.arange(cfg.num_levels), np.arange(cfg.num_types), indexing="ij")
    start = np.asarray(jax.jit(tr.lane_start, static_argnums=0)(cfg, levels, types))
    assert start.shape == (cfg.num_levels, cfg.num_types, 3)
    # Inside the right lane, on flat ground at the reported z, with the map's 1.25 m behind flat too.
    np.testing.assert_allclose(
        start[..., 0],
        cfg.border + levels * cfg.lane_length + cfg.start_pad - cfg.start_margin,
        atol=1e-5,
    )
    np.testing.assert_allclose(
        start[..., 1], cfg.border + (types + 0.5) * cfg.lane_width, atol=1e-5
    )
    height_at = jax.jit(tr.height_at)
    for dx in (-1.2, 0.0, cfg.start_margin - 0.1):
        xy = jnp.asarray(start[..., :2] + np.array([dx, 0.0]), jnp.float32)
        np.testing.assert_allclose(
            np.asarray(height_at(tiny_terrain, xy)), start[..., 2], atol=1e-6
        )
    # The lane ahead really is its type at its level's difficulty (the steps lane rises by 0.8 delta).
    j = cfg.terrain_types.index("steps")
    for i, delta in enumerate(cfg.deltas):
        xs = start[i, j, 0] + np.arange(0, cfg.lane_length - cfg.start_x, cfg.resolution)
        z = np.asarray(
            height_at(
                tiny_terrain, jnp.asarray(np.stack([xs, np.full_like(xs, start[i, j, 1])], -1))
            )
        )
        assert np.abs(z).max() == pytest.approx(0.8 * delta, abs=1e-5)


def test_variants_add_lanes_beside_the_ones_a_grid_without_them_has(tiny_terrain_cfg):
    """terrain.variants: lanes of one (level, type) side by side; variant 0 is the 1-variant
    grid's lane (so a run's old grid is unchanged), the others are other draws of that lane."""
    cfg = tiny_terrain_cfg
    one = np.asarray(tr.generate_terrain(cfg).heights)
    three_cfg = dataclasses.replace(cfg, variants=3)
    three = np.asarray(tr.generate_terrain(three_cfg).heights)
    assert three.shape[1] == one.shape[1]
    assert three.shape[0] - 1 == 3 * (one.shape[0] - 1) - 4 * round(cfg.border / cfg.resolution)
    levels, types = np.meshgrid(np.arange(cfg.num_levels), np.arange(cfg.num_types), indexing="ij")
    for v in range(3):
        start = np.asarray(tr.lane_start(three_cfg, levels, types, v))
        np.testing.assert_allclose(
            start[..., 1], cfg.border + (3 * types + v + 0.5) * cfg.lane_width, atol=1e-5
        )
    base = np.asarray(tr.lane_start(cfg, levels, types))
    nl, res = round(cfg.lane_length / cfg.resolution), cfg.resolution

    def profile(h, start_xy):
        r, c = np.round(np.asarray(start_xy) / res).astype(int)
        return h[r, c : c + nl - round(cfg.start_x / res)]

    j = cfg.terrain_types.index("steps")
    for i in range(cfg.num_levels):
        np.testing.assert_array_equal(
            profile(three, np.asarray(tr.lane_start(three_cfg, i, j, 0))[[1, 0]]),
            profile(one, base[i, j, [1, 0]]),
        )
        other = profile(three, np.asarray(tr.lane_start(three_cfg, i, j, 1))[[1, 0]])
        assert not np.array_equal(other, profile(one, base[i, j, [1, 0]]))
        assert np.abs(other).max() == pytest.approx(0.8 * cfg.deltas[i], abs=1e-5)


def test_paper_preset_fits_the_longest_protocol():
    cfg = tr.TerrainConfig()
    tr.check_lane_fits(cfg, 30.0, 1.0)
    assert cfg.lane_width == 2.0 and cfg.resolution == 0.05
    assert cfg.num_levels * cfg.num_types >= 60
    assert len(cfg.terrain_types) >= 5


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"resolution": 0.0}, "resolution"),
        ({"resolution": -0.05}, "resolution"),
        ({"num_levels": 2, "level_deltas": (0.5, 1.2)}, "level_deltas"),
        ({"num_levels": 1, "level_deltas": (-0.1,)}, "level_deltas"),
        ({"protocol_forward_s": 40.0}, "lane_length"),
        ({"lane_length": 20.0}, "lane_length"),
        ({"pit_depth": 0.5}, "pit_depth"),
        ({"terrain_types": ("flat", "lava")}, "terrain_types"),
        ({"lane_width": 1.01}, "lane_width"),
        ({"variants": 0}, "variants"),
    ],
)
def test_bad_config_names_the_field(kwargs, field):
    with pytest.raises(ValueError, match=field):
        tr.TerrainConfig(**kwargs)


def test_bad_lane_requests_raise():
    cfg = tr.tiny_config()
    with pytest.raises(ValueError, match="lane_length"):
        tr.check_lane_fits(cfg, 30.0, 1.0)
    with pytest.raises(ValueError, match="delta"):
        tr.generate_lane(cfg, 1.5, "steps", seed=0)
    with pytest.raises(ValueError, match="delta"):
        tr.lane_profile(cfg, -0.2, "gaps", np.random.default_rng(0))


def test_generate_lane_builds_exactly_the_asked_delta():
    cfg = tr.tiny_config()
    lane_cfg = tr.single_lane_config(cfg, 0.4, "gaps", seed=3)
    lane = tr.generate_lane(cfg, 0.4, "gaps", seed=3)
    assert lane.shape == lane_cfg.grid_shape
    prof = np.asarray(lane.heights)[
        round(lane_cfg.border / cfg.resolution + 0.5 * cfg.lane_width / cfg.resolution)
    ]
    _, gaps = _features(prof, cfg.resolution)
    assert gaps and all(g[0] == pytest.approx(round(0.44 / 0.05) * 0.05) for g in gaps)
