"""Re-expressing a policy for another default pose / action scale commands the same targets."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from envs.lite3 import PROPRIO_SIZE, ControlConfig
from lf2wb_jax import action_map
from lf2wb_jax import normalizer as nz
from networks.actor_critic import Actor, tiny_config

MAP_SHAPE = (5, 3)


def _proprio(rng: np.random.Generator, n: int, q, last_target_offset, ctl: ControlConfig):
    """[n, 45] proprio of physical states (joint angles q, last targets - q0_old) under `ctl`."""
    q0, s = np.asarray(ctl.default_pose), np.asarray(ctl.joint_action_scale)
    old_q0 = np.asarray(ControlConfig().default_pose)
    last_action = (old_q0 + last_target_offset - q0) / s  # the action that gave those targets
    head = rng.standard_normal((n, 6))  # gravity, angular velocity: the same physical state
    dq, command = rng.standard_normal((n, 12)), rng.standard_normal((n, 3))
    return np.concatenate([head, q - q0, dq, last_action, command], axis=-1).astype(np.float32)


def test_remapped_policy_commands_the_same_targets_from_the_same_state():
    old = ControlConfig()
    new = ControlConfig(default_pose_hind=(0.0, -0.75, 1.3), action_scale=0.125, hipx_scale=0.8)
    cfg = tiny_config()
    actor = Actor(cfg)
    n = 64
    map_hat, vel_hat = jnp.ones((n, *MAP_SHAPE)) * 0.1, jnp.ones((n, 3)) * 0.2
    actor_params = actor.init(jax.random.PRNGKey(0), map_hat, vel_hat, jnp.zeros((n, PROPRIO_SIZE)))
    # A trained-looking output layer: a bias far from zero, so a missed shift would show.
    rng = np.random.default_rng(0)
    leaf = actor_params["params"]["mlp"]["Dense_2"]
    leaf["bias"] = jnp.asarray(rng.uniform(-1, 1, 12), jnp.float32)
    leaf["kernel"] = jnp.asarray(rng.standard_normal(leaf["kernel"].shape) * 0.3, jnp.float32)
    params = {"actor_critic": {"actor": actor_params}, "estimator": {"w": jnp.ones(3)}}
    normaliser = nz.NormaliserState(
        count=jnp.asarray(100.0),
        mean={"proprio": jnp.asarray(rng.normal(0, 0.3, PROPRIO_SIZE), jnp.float32)},
        var={"proprio": jnp.asarray(rng.uniform(0.2, 2.0, PROPRIO_SIZE), jnp.float32)},
    )
    moved, moved_norm = action_map.remap_policy(params, normaliser, old, new)

    q = np.asarray(old.default_pose) + rng.normal(0, 0.2, (n, 12))
    offset = rng.normal(0, 0.2, (n, 12))
    seed = 3
    p_old = _proprio(np.random.default_rng(seed), n, q, offset, old)
    p_new = _proprio(np.random.default_rng(seed), n, q, offset, new)
    x_old = nz.normalise(normaliser, {"proprio": jnp.asarray(p_old)})["proprio"]
    x_new = nz.normalise(moved_norm, {"proprio": jnp.asarray(p_new)})["proprio"]
    np.testing.assert_allclose(x_new, x_old, atol=1e-5)  # the networks read the same inputs

    def targets(p, ctl, x):
        mean, log_std = actor.apply(p["actor_critic"]["actor"], map_hat, vel_hat, x)
        q0, s = np.asarray(ctl.default_pose), np.asarray(ctl.joint_action_scale)
        return q0 + s * np.asarray(mean), np.asarray(log_std)

    t_old, std_old = targets(params, old, x_old)
    t_new, std_new = targets(moved, new, x_new)
    assert np.abs(t_old - np.asarray(old.default_pose)).max() > 0.05  # not near the pose alone
    np.testing.assert_allclose(t_new, t_old, atol=2e-5)
    np.testing.assert_array_equal(std_new, std_old)  # noise kept in action units
    assert moved["estimator"] is params["estimator"]
    # Unchanged control: nothing moves.
    same, same_norm = action_map.remap_policy(params, normaliser, old, ControlConfig())
    assert same is params and same_norm is normaliser
