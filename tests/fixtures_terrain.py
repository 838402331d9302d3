"""Shared terrain fixtures: the tiny lane grid and its CPU MuJoCo hfield model (built once)."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from envs import terrain as tr


@pytest.fixture(scope="session")
def tiny_terrain_cfg() -> tr.TerrainConfig:
    return tr.tiny_config()


@pytest.fixture(scope="session")
def tiny_terrain(tiny_terrain_cfg) -> tr.Terrain:
    return tr.generate_terrain(tiny_terrain_cfg)


def hfield_model(terrain: tr.Terrain) -> tuple[mujoco.MjModel, mujoco.MjData]:
    """CPU MuJoCo model holding only the terrain's hfield (via MjSpec), forward-computed."""
    spec = mujoco.MjSpec()
    tr.add_hfield_to_spec(spec, terrain)
    model = spec.compile()
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    return model, data


@pytest.fixture(scope="session")
def tiny_hfield(tiny_terrain):
    return hfield_model(tiny_terrain)


def mj_ray_distances(model, data, origins, dirs, max_range: float) -> np.ndarray:
    """CPU MuJoCo ray distances [N] along unit dirs, max_range where nothing is hit within range."""
    out = np.empty(len(origins))
    geom = np.zeros(1, np.int32)
    for i, (o, d) in enumerate(
        zip(np.asarray(origins, np.float64), np.asarray(dirs, np.float64), strict=True)
    ):
        d = d / np.linalg.norm(d)
        x = mujoco.mj_ray(model, data, o, d, None, 1, -1, geom)
        out[i] = max_range if (x < 0 or x > max_range) else x
    return out
