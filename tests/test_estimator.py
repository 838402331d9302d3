"""The estimator (shapes against the env's map, step == sequence through the chunked CNN, frame
age used, privileged never read, overfits a fixed batch) and the actor-critic."""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from envs.elevation import MapConfig, map_shape
from networks.actor_critic import (
    ActorCritic,
    ActorCriticConfig,
    critic_extras,
    gaussian_entropy,
    gaussian_log_prob,
    sample_action,
)
from networks.actor_critic import tiny_config as tiny_ac_config
from networks.estimator import (
    Estimator,
    EstimatorConfig,
    dedup_frames,
    estimator_loss,
    example_obs,
    tiny_config,
)

jit = functools.partial(jax.jit, compiler_options={"xla_backend_optimization_level": 0})

B, T = 3, 8  # B*T = 24 frames > cnn_chunk (16): `sequence` runs the CNN in 2 padded chunks
DEPTH, PROPRIO = (12, 16), 45


def _random_obs(key, lead):
    k = jax.random.split(key, 6)
    m = map_shape(MapConfig())
    return {
        "proprio": jax.random.normal(k[0], (*lead, PROPRIO)),
        "depth": jax.random.uniform(k[1], (*lead, *DEPTH), maxval=2.0),
        "depth_age": jax.random.choice(k[2], jnp.arange(5) * 0.02, lead),
        "privileged": {
            "map": 0.3 * jax.random.normal(k[3], (*lead, *m)),
            "base_vel": jax.random.normal(k[4], (*lead, 3)),
            "foot_contact": jnp.ones((*lead, 4)),
            "params": jax.random.normal(k[5], (*lead, 9)),
        },
    }


@pytest.fixture(scope="module")
def est():
    cfg = tiny_config("deltanet")
    estimator = Estimator(cfg)
    params = estimator.init(jax.random.key(0, impl="rbg"), example_obs(B, DEPTH, PROPRIO))
    obs = _random_obs(jax.random.key(1), (B, T))
    resets = jnp.zeros((B, T), bool).at[1, 3].set(True)
    return estimator, params, obs, resets, jit(estimator.sequence)


def test_output_shapes_match_the_env_map(est):
    estimator, params, obs, resets, sequence = est
    h_m, w_m = map_shape(MapConfig())
    assert estimator.cfg.map_shape == (h_m, w_m)
    state, out = sequence(params, estimator.initial_state(B), obs, resets)
    assert out.map.shape == (B, T, h_m, w_m) and out.base_vel.shape == (B, T, 3)
    assert jax.tree.map(jnp.shape, state) == jax.tree.map(jnp.shape, estimator.initial_state(B))
    obs_t = jax.tree.map(lambda x: x[:, 0], obs)
    shapes = jax.eval_shape(estimator.step, params, state, obs_t, resets[:, 0])[1]
    assert shapes.map.shape == (B, h_m, w_m) and shapes.base_vel.shape == (B, 3)


def test_step_over_window_equals_sequence(est):
    """Per-step CNN (B frames) + recurrent form == chunked CNN over B*T frames + chunkwise form."""
    estimator, params, obs, resets, sequence = est

    @jit
    def scan_steps(params, obs, resets):
        def body(s, inp):
            return estimator.step(params, s, *inp)

        xs = jax.tree.map(lambda x: jnp.swapaxes(x, 0, 1), (obs, resets))
        state, out = jax.lax.scan(body, estimator.initial_state(B), xs)
        return state, jax.tree.map(lambda x: jnp.swapaxes(x, 0, 1), out)

    s_a, out_a = scan_steps(params, obs, resets)
    s_b, out_b = sequence(params, estimator.initial_state(B), obs, resets)
    for a, b in zip(jax.tree.leaves((s_a, out_a)), jax.tree.leaves((s_b, out_b)), strict=True):
        np.testing.assert_allclose(a, b, rtol=2e-4, atol=2e-5)


def test_deduplicated_frames_equal_per_step_depth_and_step(est):
    """A 10 Hz-style window (a new frame every 5 steps, blanks after resets) given as unique frames
    + per-step index/blank: `sequence` == per-step depth `sequence` == `step`, gradients too."""
    estimator, params, obs, resets, sequence = est
    fresh = jnp.arange(T) % 5 == 2  # + step 0: frames start at steps 0, 2, 7
    slot = jnp.cumsum(fresh.at[0].set(True)) - 1
    depth = obs["depth"][:, jnp.array([0, 2, 7])][:, slot]
    blank = jnp.zeros((B, T), bool).at[1, 4:7].set(True).at[2, :2].set(True)
    plain = dict(obs, depth=jnp.where(blank[..., None, None], 0.0, depth))
    frames, index, is_blank = dedup_frames(plain["depth"], fresh)
    assert frames.shape == (B, 3, *DEPTH) and bool(jnp.any(is_blank))
    dedup = dict(plain, depth=frames, depth_frame_index=index, depth_frame_blank=is_blank)
    state = estimator.initial_state(B)

    def loss(p, o):
        s, out = estimator.sequence(p, state, o, resets)
        return jnp.sum(jnp.square(out.map)) + jnp.sum(out.base_vel), (s, out)

    grad = jit(jax.grad(loss, has_aux=True))
    (g_a, (s_a, out_a)), (g_b, (s_b, out_b)) = grad(params, plain), grad(params, dedup)
    for a, b in zip(jax.tree.leaves((s_a, out_a)), jax.tree.leaves((s_b, out_b)), strict=True):
        np.testing.assert_array_equal(a, b)  # same per-step arithmetic, only the CNN deduplicated
    for a, b in zip(jax.tree.leaves(g_a), jax.tree.leaves(g_b), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-5 * float(jnp.max(jnp.abs(a))))

    def body(s, inp):
        return estimator.step(params, s, *inp)

    xs = jax.tree.map(lambda x: jnp.swapaxes(x, 0, 1), (plain, resets))
    s_c, out_c = jit(lambda xs: jax.lax.scan(body, state, xs))(xs)
    out_c = jax.tree.map(lambda x: jnp.swapaxes(x, 0, 1), out_c)
    for a, b in zip(jax.tree.leaves((s_c, out_c)), jax.tree.leaves((s_b, out_b)), strict=True):
        np.testing.assert_allclose(a, b, rtol=2e-4, atol=2e-5)


def test_privileged_never_read_and_frame_age_used(est):
    estimator, params, obs, resets, sequence = est
    state = estimator.initial_state(B)
    _, out = sequence(params, state, obs, resets)
    poisoned = dict(
        obs, privileged=jax.tree.map(lambda x: jnp.full_like(x, jnp.nan), obs["privileged"])
    )
    _, out_p = sequence(params, state, poisoned, resets)
    for a, b in zip(out, out_p, strict=True):
        assert np.all(np.isfinite(b))
        np.testing.assert_array_equal(a, b)
    # The same frames reported older: the estimate changes (the encoder reads depth_age).
    _, out_old = sequence(params, state, dict(obs, depth_age=obs["depth_age"] + 0.08), resets)
    assert not np.allclose(out.map, out_old.map, atol=1e-4)


def test_small_estimator_overfits_a_fixed_batch():
    """A fixed window: the estimator loss falls by 10x within 300 Adam steps."""
    cfg = tiny_config("deltanet")
    estimator = Estimator(cfg)
    obs = _random_obs(jax.random.key(2), (2, 6))
    resets = jnp.zeros((2, 6), bool)
    params = estimator.init(jax.random.key(3, impl="rbg"), jax.tree.map(lambda x: x[:, 0], obs))
    opt = optax.adam(3e-3)

    def loss_fn(p):
        _, out = estimator.sequence(p, estimator.initial_state(2), obs, resets)
        return estimator_loss(out, obs["privileged"])[0]

    @jit
    def train(p):
        def body(carry, _):
            p, o = carry
            loss, g = jax.value_and_grad(loss_fn)(p)
            u, o = opt.update(g, o, p)
            return (optax.apply_updates(p, u), o), loss

        _, losses = jax.lax.scan(body, (p, opt.init(p)), None, length=300)
        return losses

    losses = np.asarray(train(params))
    assert np.all(np.isfinite(losses))
    assert losses[-10:].mean() < losses[0] / 10, (losses[0], losses[-10:].mean())


def test_estimator_loss_and_mask():
    m = (3, 2)
    priv = {"map": jnp.ones((2, 4, *m)), "base_vel": jnp.zeros((2, 4, 3))}
    out = type("Out", (), {})()
    out.map, out.base_vel = priv["map"], priv["base_vel"] + 2.0
    loss, metrics = estimator_loss(out, priv, map_weight=1.0, vel_weight=0.5)
    np.testing.assert_allclose(loss, 0.5 * 4.0)
    assert float(metrics["map_mse"]) == 0.0
    mask = jnp.zeros((2, 4), bool).at[0, 0].set(True)
    out.base_vel = out.base_vel.at[1].add(10.0)  # masked out
    np.testing.assert_allclose(estimator_loss(out, priv, mask=mask)[1]["vel_mse"], 4.0)


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"cnn_kernels": (3,)}, "cnn_channels"),
        ({"map_shape": (25, 0)}, "map_shape"),
        ({"frame_period": 0.0}, "frame_period"),
        ({"cnn_chunk": -1}, "cnn_chunk"),
    ],
)
def test_estimator_config_validation_names_the_field(kwargs, field):
    with pytest.raises(ValueError, match=field):
        EstimatorConfig(**kwargs)


@pytest.mark.parametrize("min_std", [-0.1, 1.0, 2.0])
def test_actor_std_floor_must_lie_below_the_initial_std(min_std):
    with pytest.raises(ValueError, match="min_std"):
        ActorCriticConfig(min_std=min_std)


def test_actor_critic_shapes_and_gaussian():
    ac = ActorCritic(tiny_ac_config())
    obs = _random_obs(jax.random.key(4), (5,))
    params = ac.init(jax.random.key(5, impl="rbg"), obs)
    log_std_ref = jnp.linspace(-1.0, 0.5, 12)

    @jit
    def run(params, obs, key):
        priv = obs["privileged"]
        mean, log_std = ac.actor(params, priv["map"], priv["base_vel"], obs["proprio"])
        _, log_std2 = ac.actor(params, priv["map"] + 1.0, priv["base_vel"], obs["proprio"] * 2)
        value = ac.critic(
            params,
            priv["map"],
            priv["base_vel"],
            obs["proprio"],
            priv["params"],
            critic_extras(priv),
        )
        k1, k2 = jax.random.split(key)
        action = sample_action(k1, mean, log_std_ref)
        log_p = gaussian_log_prob(mean, log_std_ref, action)
        ref = jax.scipy.stats.norm.logpdf(action, mean, jnp.exp(log_std_ref)).sum(-1)
        draws = sample_action(k2, jnp.zeros((20000, 12)), log_std_ref)
        mc_entropy = -jnp.mean(gaussian_log_prob(jnp.zeros(12), log_std_ref, draws))
        return mean, log_std, log_std2, value, log_p, ref, mc_entropy, gaussian_entropy(log_std_ref)

    mean, log_std, log_std2, value, log_p, ref, mc, entropy = run(params, obs, jax.random.key(6))
    assert mean.shape == (5, 12) and log_std.shape == (12,) and value.shape == (5,)
    np.testing.assert_array_equal(log_std, log_std2)  # state-independent std
    np.testing.assert_allclose(log_p, ref, rtol=1e-5)  # against jax.scipy's normal density
    np.testing.assert_allclose(entropy, mc, rtol=2e-2)  # against a Monte-Carlo estimate
    # The std's floor (min_std): a parameter below it reads as the floor and gets no gradient;
    # above it the parameter is the log-std, with gradient 1.
    floor = math.log(ac.cfg.min_std)
    raw = params["actor"]["params"]["log_std"]
    params["actor"]["params"]["log_std"] = raw.at[:6].set(floor - 3.0)
    priv = obs["privileged"]

    def total_log_std(p):
        return jnp.sum(ac.actor(p, priv["map"], priv["base_vel"], obs["proprio"])[1])

    _, floored = ac.actor(params, priv["map"], priv["base_vel"], obs["proprio"])
    np.testing.assert_allclose(floored[:6], floor, rtol=1e-6)
    np.testing.assert_array_equal(floored[6:], raw[6:])
    grad = jax.grad(total_log_std)(params)["actor"]["params"]["log_std"]
    np.testing.assert_array_equal(grad, [0.0] * 6 + [1.0] * 6)
