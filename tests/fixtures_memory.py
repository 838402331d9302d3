"""Memory-benchmark fixtures: one scripted episode on a tiny lane, rendered once per session."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import NamedTuple

import jax
import numpy as np
import pytest

from envs import terrain as tr
from lf2wb_jax import scripted

FORWARD_STEPS, BACKWARD_STEPS = 60, 40


class ScriptedCase(NamedTuple):
    terrain: tr.Terrain
    start: np.ndarray
    cfg: scripted.ScriptedConfig
    episode: scripted.Episode


def scripted_case(delta: float, terrain_type: str, seed: int, latency: float) -> ScriptedCase:
    """A scripted walk (noise-free depth, so it can be checked exactly) on one tiny lane."""
    tcfg = tr.tiny_config()
    lane = tr.generate_lane(tcfg, delta, terrain_type, seed)
    start = np.asarray(tr.lane_start(tr.single_lane_config(tcfg, delta, terrain_type, seed), 0, 0))
    base = scripted.tiny_config()
    cfg = dataclasses.replace(base, camera=dataclasses.replace(base.camera, latency_prob=latency))
    n = FORWARD_STEPS + BACKWARD_STEPS
    fn = jax.jit(lambda h, k: scripted.scripted_episode(
        k, tr.Terrain(h, lane.origin, lane.resolution), start, n, FORWARD_STEPS, cfg
    ))  # fmt: skip
    episode = jax.tree.map(np.asarray, fn(lane.heights, jax.random.PRNGKey(seed)))
    return ScriptedCase(lane, start, cfg, episode)


@pytest.fixture(scope="session")
def scripted_steps() -> ScriptedCase:
    """A walk over a 0.6-difficulty lane of steps, with dropped depth refreshes."""
    return scripted_case(0.6, "steps", 3, latency=0.3)


def make_tiny_checkpoint(run_dir: Path) -> Path:
    """A run directory holding a freshly initialised tiny policy, saved with the trainer's API
    (config.json + an Orbax checkpoint with the "policy" item), as `train.load_policy` reads it."""
    from envs import randomize
    from envs.constants import NUM_JOINTS
    from envs.elevation import map_shape
    from lf2wb_jax import checkpoint as ckpt
    from lf2wb_jax import config as config_lib
    from lf2wb_jax import normalizer as nz
    from lf2wb_jax import ppo, train
    from networks.estimator import example_obs

    cfg = config_lib.tiny_config()
    cfg = dataclasses.replace(cfg, run=dataclasses.replace(cfg.run, run_dir=str(run_dir)))
    env_cfg = cfg.env
    n_sub = env_cfg.control.n_substeps
    sample = randomize.sample_params(jax.random.PRNGKey(0), env_cfg.randomization, n_sub)
    nets = train.build_networks(cfg, NUM_JOINTS)
    obs = example_obs(
        1,
        depth_shape=(env_cfg.camera.height, env_cfg.camera.width),
        proprio_dim=scripted.PROPRIO_SIZE,
        map_shape=map_shape(env_cfg.map),
        param_dim=randomize.params_vector(sample, n_sub).shape[0],
    )
    params = ppo.init_params(nets, jax.random.PRNGKey(0), obs)
    normaliser = nz.init_normaliser(jax.tree.map(lambda x: x[0], ppo.normaliser_inputs(obs)))
    run_dir.mkdir(parents=True, exist_ok=True)
    config_lib.save_config(cfg, run_dir / train.CONFIG_FILE, "tiny")
    manager = ckpt.open_manager(run_dir / train.CHECKPOINT_DIR)
    policy = {"params": params, "normaliser": normaliser._asdict()}
    ckpt.save(manager, 1, {"params": params}, config_lib.to_dict(cfg), policy=policy)
    manager.wait_until_finished()
    manager.close()
    return run_dir


@pytest.fixture(scope="session")
def tiny_run_dir(tmp_path_factory) -> Path:
    """A tiny run directory with one checkpoint of an untrained policy."""
    return make_tiny_checkpoint(tmp_path_factory.mktemp("tiny_run") / "run")
