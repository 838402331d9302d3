"""PPO core: GAE, losses, normaliser against NumPy references; the window carry and replay."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.flatten_util import ravel_pytree

from lf2wb_jax import normalizer as nz
from lf2wb_jax import ppo
from networks import actor_critic as ac_lib
from tests.fixtures_train import fast_call

# ----------------------------------------------------------------------------------------------
# NumPy references (written independently of the JAX code: explicit loops)
# ----------------------------------------------------------------------------------------------


def gae_reference(rewards, values, dones, truncs, final_values, last_value, gamma, lam):
    """Per-env backward loop, episode by episode, the textbook way."""
    T, B = rewards.shape
    adv = np.zeros((T, B))
    for b in range(B):
        running = 0.0
        for t in reversed(range(T)):
            if dones[t, b]:
                next_v = final_values[t, b] if truncs[t, b] else 0.0
                running = 0.0  # the next step belongs to another episode
            else:
                next_v = values[t + 1, b] if t + 1 < T else last_value[b]
            delta = rewards[t, b] + gamma * next_v - values[t, b]
            running = delta + gamma * lam * running
            adv[t, b] = running
    return adv, adv + values


def ppo_reference(logp, old_logp, adv, v, old_v, ret, ent, eps, clip_v):
    n = logp.size
    pol = val = clip = 0.0
    for i in range(n):
        r = np.exp(logp.flat[i] - old_logp.flat[i])
        pol += min(r * adv.flat[i], min(max(r, 1 - eps), 1 + eps) * adv.flat[i])
        e = (v.flat[i] - ret.flat[i]) ** 2
        if clip_v:
            vc = old_v.flat[i] + min(max(v.flat[i] - old_v.flat[i], -eps), eps)
            e = max(e, (vc - ret.flat[i]) ** 2)
        val += e
        clip += abs(r - 1) > eps
    return -pol / n, val / n, ent.mean(), clip / n


def _random_episode_data(rng, T=17, B=5):
    dones = rng.random((T, B)) < 0.2
    truncs = dones & (rng.random((T, B)) < 0.5)
    return (
        rng.normal(size=(T, B)),
        rng.normal(size=(T, B)),
        dones,
        truncs,
        rng.normal(size=(T, B)),
        rng.normal(size=(B,)),
    )


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_gae_matches_numpy_loop(seed):
    r, v, d, tr, fv, lv = _random_episode_data(np.random.default_rng(seed))
    adv, ret = ppo.gae(
        *(jnp.asarray(x, jnp.float32) for x in (r, v, d, tr, fv, lv)), gamma=0.97, lam=0.9
    )
    adv_ref, ret_ref = gae_reference(r, v, d, tr, fv, lv, 0.97, 0.9)
    np.testing.assert_allclose(adv, adv_ref, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(ret, ret_ref, rtol=1e-5, atol=1e-5)


def test_truncation_bootstraps_with_final_value_and_termination_does_not():
    """One env, 3 steps, episode ends at t=1: a time-out bootstraps V(final_obs), a fall does not."""
    r = jnp.array([[1.0], [2.0], [3.0]])
    v = jnp.array([[0.5], [0.25], [0.75]])
    d = jnp.array([[0.0], [1.0], [0.0]])
    fv = jnp.array([[0.0], [10.0], [0.0]])
    lv = jnp.array([4.0])
    g, lam = 0.9, 0.8
    adv_tr, _ = ppo.gae(r, v, d, d, fv, lv, g, lam)  # truncated at t=1
    adv_te, _ = ppo.gae(r, v, d, jnp.zeros_like(d), fv, lv, g, lam)  # terminated at t=1
    np.testing.assert_allclose(adv_tr[1, 0], 2.0 + g * 10.0 - 0.25, rtol=1e-6)
    np.testing.assert_allclose(adv_te[1, 0], 2.0 - 0.25, rtol=1e-6)
    # t=2 starts the next episode and bootstraps from the window's last value only.
    np.testing.assert_allclose(adv_tr[2, 0], 3.0 + g * 4.0 - 0.75, rtol=1e-6)
    # t=0 sees the episode's own continuation, never the next episode.
    np.testing.assert_allclose(
        adv_tr[0, 0], (1.0 + g * 0.25 - 0.5) + g * lam * adv_tr[1, 0], rtol=1e-6
    )


def test_termination_ignores_a_non_finite_final_value():
    """V(final_obs) of a terminated step (e.g. a non-finite physics state) must not leak in."""
    r = jnp.array([[1.0], [2.0], [3.0]])
    v = jnp.array([[0.5], [0.25], [0.75]])
    d = jnp.array([[0.0], [1.0], [0.0]])
    fv = jnp.array([[0.0], [jnp.nan], [0.0]])
    adv, ret = ppo.gae(r, v, d, jnp.zeros_like(d), fv, jnp.array([4.0]), 0.9, 0.8)
    assert bool(jnp.all(jnp.isfinite(adv))) and bool(jnp.all(jnp.isfinite(ret)))
    np.testing.assert_allclose(adv[1, 0], 2.0 - 0.25, rtol=1e-6)


@pytest.mark.parametrize("clip_v", [True, False])
def test_ppo_loss_terms_match_numpy(clip_v):
    rng = np.random.default_rng(3)
    shape = (4, 6)
    logp, old = rng.normal(size=shape) * 0.3, rng.normal(size=shape) * 0.3
    adv, v, old_v, ret = (rng.normal(size=shape) for _ in range(4))
    ent = rng.normal(size=shape)
    got = ppo.ppo_loss_terms(
        *(jnp.asarray(x, jnp.float32) for x in (logp, old, adv, v, old_v, ret, ent)),
        clip_eps=0.2,
        clip_value_loss=clip_v,
    )
    want = ppo_reference(logp, old, adv, v, old_v, ret, ent, 0.2, clip_v)
    np.testing.assert_allclose(np.array(got), np.array(want), rtol=1e-5, atol=1e-6)


def test_gaussian_log_prob_entropy_kl_match_closed_forms():
    rng = np.random.default_rng(4)
    a, mu, mu2 = (rng.normal(size=(7, 3)) for _ in range(3))
    ls, ls2 = rng.normal(size=3) * 0.3, rng.normal(size=3) * 0.3
    s, s2 = np.exp(ls), np.exp(ls2)
    logp_ref = np.sum(-((a - mu) ** 2) / (2 * s**2) - np.log(s * np.sqrt(2 * np.pi)), axis=-1)
    ent_ref = np.sum(0.5 * np.log(2 * np.pi * np.e * s**2))
    kl_ref = np.sum(np.log(s2 / s) + (s**2 + (mu - mu2) ** 2) / (2 * s2**2) - 0.5, axis=-1)
    f32 = functools.partial(jnp.asarray, dtype=jnp.float32)
    np.testing.assert_allclose(
        ac_lib.gaussian_log_prob(f32(mu), f32(ls), f32(a)), logp_ref, rtol=1e-5
    )
    np.testing.assert_allclose(ac_lib.gaussian_entropy(f32(ls)), ent_ref, rtol=1e-5)
    np.testing.assert_allclose(
        ac_lib.gaussian_kl(f32(mu), f32(ls), f32(mu2), f32(ls2)), kl_ref, rtol=1e-4, atol=1e-6
    )


def test_bounds_loss_matches_numpy_and_pulls_only_past_the_bound():
    rng = np.random.default_rng(3)
    mean = rng.normal(scale=6.0, size=(7, 5, 4)).astype(np.float32)
    bound = 5.0
    ref = 0.0
    for v in mean.reshape(-1, 4):  # per sample: sum over joints of the squared excess
        ref += sum(max(abs(x) - bound, 0.0) ** 2 for x in v)
    ref /= 35
    got, grad = jax.value_and_grad(ppo.bounds_loss)(jnp.asarray(mean), bound)
    assert float(got) == pytest.approx(ref, rel=1e-5)
    inside = np.abs(mean) <= bound
    assert inside.any() and (~inside).any()
    np.testing.assert_array_equal(np.asarray(grad)[inside], 0.0)
    # Outside, the gradient points away from zero, so a descent step moves the mean back in.
    expect = 2.0 * np.sign(mean) * (np.abs(mean) - bound) / 35
    np.testing.assert_allclose(np.asarray(grad)[~inside], expect[~inside], rtol=1e-5)


def test_bounded_kl_counts_only_what_the_clip_lets_through():
    log_std_old, log_std_new = np.log([0.5, 0.6]), np.log([0.4, 0.6])

    def ref(mo, mn, b):  # KL of the two diagonal Gaussians after clipping both means, by hand
        total = 0.0
        for a, c, so, sn in zip(mo, mn, np.exp(log_std_old), np.exp(log_std_new), strict=True):
            a, c = min(max(a, -b), b), min(max(c, -b), b)
            total += np.log(sn / so) + (so**2 + (a - c) ** 2) / (2 * sn**2) - 0.5
        return total

    cases = [([1.0, -2.0], [1.5, -1.0]), ([430.0, -9.0], [400.0, -6.0]), ([4.0, 0.0], [7.0, 0.0])]
    for mo, mn in cases:
        got = ppo.bounded_gaussian_kl(
            jnp.asarray(mo),
            jnp.asarray(log_std_old),
            jnp.asarray(mn),
            jnp.asarray(log_std_new),
            5.0,
        )
        assert float(got) == pytest.approx(ref(mo, mn, 5.0), rel=1e-5)

    def ours(mo, mn):
        args = (jnp.asarray(mo), jnp.asarray(log_std_old), jnp.asarray(mn))
        return float(ppo.bounded_gaussian_kl(*args, jnp.asarray(log_std_new), 5.0))

    # Both means past the same bound: only the std's change is left, as with equal means.
    assert ours([430.0, -9.0], [400.0, -6.0]) == pytest.approx(ours([0.0, 0.0], [0.0, 0.0]))
    # Inside the bound it is the plain KL.
    plain = ac_lib.gaussian_kl(
        jnp.asarray([1.0, -2.0]), jnp.asarray(log_std_old), jnp.asarray([1.5, -1.0]),
        jnp.asarray(log_std_new),
    )  # fmt: skip
    assert ours([1.0, -2.0], [1.5, -1.0]) == pytest.approx(float(plain), rel=1e-6)


def test_adaptive_learning_rate_follows_rsl_rl_rule():
    cfg = ppo.PPOConfig(desired_kl=0.01, lr_min=1e-5, lr_max=1e-2)
    lr = jnp.asarray(1e-3)
    np.testing.assert_allclose(ppo.adapt_learning_rate(lr, jnp.asarray(0.05), cfg), 1e-3 / 1.5)
    np.testing.assert_allclose(ppo.adapt_learning_rate(lr, jnp.asarray(0.001), cfg), 1.5e-3)
    np.testing.assert_allclose(ppo.adapt_learning_rate(lr, jnp.asarray(0.01), cfg), 1e-3)
    np.testing.assert_allclose(ppo.adapt_learning_rate(lr, jnp.asarray(0.0), cfg), 1e-3)
    np.testing.assert_allclose(
        ppo.adapt_learning_rate(jnp.asarray(1e-2), jnp.asarray(1e-4), cfg), 1e-2
    )
    fixed = ppo.PPOConfig(lr_schedule="fixed")
    np.testing.assert_allclose(ppo.adapt_learning_rate(lr, jnp.asarray(0.5), fixed), 1e-3)


def test_each_part_steps_at_its_own_rate():
    """apply_updates: the estimator and the critic at their fixed rates where set, else (and the
    actor always) at the adaptive one; a rate that is not positive is refused by name."""
    params = {
        "estimator": {"w": jnp.ones(3)},
        "actor_critic": {"actor": {"w": jnp.ones(2), "log_std": jnp.zeros(2)}, "critic": {"w": jnp.ones(4)}},
    }  # fmt: skip
    updates = jax.tree.map(lambda x: jnp.full_like(x, 2.0), params)
    lr = jnp.asarray(1e-3)

    def moved(cfg):  # leaf path -> (old - new) / update: the rate the leaf stepped at
        new = ppo.apply_updates(params, updates, lr, cfg)
        steps = jax.tree.map(lambda a, b: (a - b) / 2.0, params, new)
        leaves = jax.tree_util.tree_leaves_with_path(steps)
        assert all(np.ptp(np.asarray(v)) == 0 for _, v in leaves)  # one rate per leaf
        return {jax.tree_util.keystr(k): float(v[0]) for k, v in leaves}

    both = moved(ppo.PPOConfig(estimator_learning_rate=0.3, critic_learning_rate=0.02))
    adaptive = moved(ppo.PPOConfig(estimator_learning_rate=None, critic_learning_rate=None))
    for path, rate in both.items():
        critic = path.startswith("['actor_critic']['critic']")
        expected = 0.3 if path.startswith("['estimator']") else 0.02 if critic else 1e-3
        assert rate == pytest.approx(expected, rel=1e-4), path
        assert adaptive[path] == pytest.approx(1e-3, rel=1e-4), path
    assert len(both) == 4
    with pytest.raises(ValueError, match="ppo.critic_learning_rate must be > 0"):
        ppo.PPOConfig(critic_learning_rate=0.0)


def test_explained_variance_against_numpy_and_over_devices():
    """1 - Var(R - V)/Var(R) pooled over every element, also when the envs are split over
    devices (a named vmap axis stands in for the mesh's); 1 for V = R, 0 for V = mean(R)."""
    rng = np.random.default_rng(3)
    ret = rng.normal(2.0, 1.5, size=(16, 8))
    val = ret + rng.normal(0.0, 0.7, size=ret.shape)
    expected = 1.0 - np.var(ret - val) / np.var(ret)
    ours = ppo.explained_variance(jnp.asarray(ret), jnp.asarray(val))
    assert float(ours) == pytest.approx(expected, rel=1e-5)
    shards = lambda x: jnp.asarray(x).reshape(16, 2, 4).transpose(1, 0, 2)  # 2 devices x [T, 4]
    split = jax.vmap(lambda r, v: ppo.explained_variance(r, v, "d"), axis_name="d")(
        shards(ret), shards(val)
    )
    np.testing.assert_allclose(split, expected, rtol=1e-5)
    assert float(ppo.explained_variance(jnp.asarray(ret), jnp.asarray(ret))) == 1.0
    flat = jnp.full_like(jnp.asarray(ret), ret.mean())
    assert float(ppo.explained_variance(jnp.asarray(ret), flat)) == pytest.approx(0.0, abs=1e-6)
    assert float(ppo.explained_variance(jnp.ones(5), jnp.zeros(5))) == 0.0  # Var(R) = 0


def test_normaliser_chunked_updates_equal_numpy_moments():
    rng = np.random.default_rng(5)
    data = rng.normal(size=(3, 40, 4)) * np.array([1.0, 10.0, 0.1, 3.0]) + 100.0
    state = nz.init_normaliser({"x": jnp.zeros(4)})
    for chunk in data:  # three windows of 40 samples
        state = nz.update_normaliser(state, {"x": jnp.asarray(chunk[:, None], jnp.float32)}, 2)
    flat = data.reshape(-1, 4)
    np.testing.assert_allclose(state.count, 120)
    np.testing.assert_allclose(state.mean["x"], flat.mean(0), rtol=1e-5)
    np.testing.assert_allclose(state.var["x"], flat.var(0), rtol=1e-3)
    y = nz.normalise(state, {"x": jnp.asarray(flat, jnp.float32)}, clip=100.0)["x"]
    np.testing.assert_allclose(np.mean(y, 0), 0.0, atol=1e-3)
    np.testing.assert_allclose(np.std(y, 0), 1.0, rtol=1e-3)


def _members(key, num_envs, nmb, first_block=0):
    """Env indices [nmb, num_envs / nmb] of each minibatch for one epoch key."""
    slots = ppo.minibatch_slots(key, num_envs // nmb, nmb, first_block)
    x = jnp.arange(num_envs)[None]  # [T = 1, B]
    return np.stack([np.asarray(ppo._minibatch(x, slots[m], nmb, True))[:, 0] for m in range(nmb)])


def test_minibatches_partition_environments_whole_windows():
    T, B, nmb = 3, 8, 2
    x = jnp.arange(T * B).reshape(T, B)  # x[t, b] = t * B + b
    for seed in range(4):
        slots = ppo.minibatch_slots(jax.random.key(seed), B // nmb, nmb)
        seen = []
        for j in range(nmb):
            mb = ppo._minibatch(x, slots[j], nmb, time_major=True)  # [B/nmb, T]
            envs = np.asarray(mb[:, 0])
            np.testing.assert_array_equal(envs // nmb, np.arange(B // nmb))  # one env per block
            np.testing.assert_array_equal(mb, envs[:, None] + B * np.arange(T)[None])  # time order
            flat = ppo._minibatch(jnp.arange(B), slots[j], nmb, time_major=False)
            np.testing.assert_array_equal(flat, envs)  # batch-major leaves pick the same envs
            seen += list(envs)
        assert sorted(seen) == list(range(B))


def test_minibatches_mix_terrain_types_and_reshuffle():
    # Env i has terrain type i mod 6 (envs/curriculum.py); the old rule (env i in minibatch
    # i mod M) gave each minibatch only three of the six types for every even M.
    num_types = 6
    for n, nmb in ((4096, 64), (4096, 4), (48, 4)):
        members = _members(jax.random.key(0), n, nmb)
        old = np.arange(n).reshape(n // nmb, nmb).T  # old rule: minibatch m = {i : i % nmb == m}
        assert max(len(set(row % num_types)) for row in old) == 3
        if n // nmb >= 60:  # enough blocks that every type is (overwhelmingly likely) drawn
            assert all(len(set(row % num_types)) == num_types for row in members)
    # Over epochs every env meets every minibatch and the types are spread evenly in each one.
    counts = np.zeros((4, num_types))
    partners = set()
    for e in range(300):
        members = _members(jax.random.key(e), 48, 4)
        for m in range(4):
            counts[m] += np.bincount(members[m] % num_types, minlength=num_types)
        partners.add(tuple(sorted(members[0])))
    share = counts / counts.sum(1, keepdims=True)
    np.testing.assert_allclose(share, 1 / num_types, atol=0.03)
    assert len(partners) > 250  # the minibatches are drawn afresh each epoch


def test_minibatch_assignment_is_device_count_independent():
    # Two devices, each with half the blocks, assign exactly the envs one device assigns.
    key, n, nmb = jax.random.key(3), 64, 4
    whole = _members(key, n, nmb)
    half = n // 2
    first = _members(key, half, nmb, first_block=0)
    second = _members(key, half, nmb, first_block=half // nmb) + half
    np.testing.assert_array_equal(np.concatenate([first, second], axis=1), whole)


@pytest.mark.parametrize(
    "field,value",
    [
        ("gamma", 1.5),
        ("num_minibatches", 0),
        ("clip_eps", 0.0),
        ("lr_schedule", "cosine"),
        ("schedule_kl", "both"),
        ("num_envs", 7),
        ("bounds_loss_coef", -1.0),
        ("action_bound", 0.0),
    ],
)
def test_ppo_config_rejects_bad_values(field, value):
    with pytest.raises(ValueError, match=field):
        ppo.PPOConfig(**{field: value})


# ----------------------------------------------------------------------------------------------
# The window carry and the replay, on the fake env of tests/fixtures_train.py
# ----------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def two_windows(fake_parts):
    """Two consecutive rollout windows of the fake env (K = 16 > episode length: resets inside)."""
    env, est, ac = fake_parts
    cfg = ppo.tiny_config()
    nets = ppo.Networks(est, ac)
    state = fast_call(functools.partial(ppo.init_state, cfg, env, nets), jax.random.PRNGKey(0))
    two = lambda s: (lambda a: (a, collect(a[0])))(collect(s))
    collect = functools.partial(ppo.collect_window, cfg, env, nets)
    (state1, w1, _), (_, w2, _) = fast_call(two, state)
    return cfg, nets, state, state1, w1, w2


def test_window_start_state_is_previous_window_end(two_windows):
    cfg, nets, _, state1, w1, w2 = two_windows
    # Replaying window 1 in sequence form from its stored start gives window 2's stored start.
    nobs = ppo.apply_normaliser(
        state1.normaliser, jax.tree.map(lambda x: jnp.swapaxes(x, 0, 1), w1.obs), cfg
    )
    end, _ = jax.jit(nets.estimator.sequence)(
        state1.params["estimator"], w1.est_start, ppo.deployable(nobs), w1.reset.T
    )
    np.testing.assert_allclose(w2.est_start, end, rtol=1e-5, atol=1e-6)
    np.testing.assert_array_equal(w2.est_start, state1.est_state)
    assert float(jnp.max(jnp.abs(end))) > 0.0


def test_resets_are_previous_dones_and_episodes_end_inside_windows(two_windows):
    _, _, state0, _, w1, w2 = two_windows
    np.testing.assert_array_equal(w1.reset[0], state0.prev_done)
    np.testing.assert_array_equal(w1.reset[1:], w1.done[:-1] > 0)
    np.testing.assert_array_equal(w2.reset[0], w1.done[-1] > 0)
    assert w1.done[:-1].sum() > 0 and w1.truncation.sum() > 0


def _batch(cfg, nets, state, window):
    last_value = ppo.critic_value(
        nets, state.params, ppo.apply_normaliser(state.normaliser, state.env_state.obs, cfg)
    )
    adv, ret = ppo.gae(
        window.reward,
        window.value,
        window.done,
        window.truncation,
        window.final_value,
        last_value,
        cfg.gamma,
        cfg.gae_lambda,
    )
    swap = lambda x: jnp.swapaxes(x, 0, 1)
    return ppo.Batch(
        obs=jax.tree.map(swap, window.obs),
        reset=swap(window.reset),
        action=swap(window.action),
        log_prob=swap(window.log_prob),
        action_mean=swap(window.action_mean),
        action_log_std=swap(window.action_log_std),
        value=swap(window.value),
        advantage=swap(adv),
        ret=swap(ret),
        est_start=window.est_start,
        rollout_est=jax.tree.map(swap, window.rollout_est),
    )


@pytest.fixture(scope="module")
def replay(two_windows):
    """Loss terms and gradients (w.r.t. the stored start state and the params) of window 2."""
    cfg, nets, _, state1, _, w2 = two_windows
    batch = _batch(cfg, nets, state1, w2)

    def loss_of_start(start, params):
        return ppo.minibatch_loss(
            params, cfg, nets, state1.normaliser, batch._replace(est_start=start)
        )

    (_, aux), grads = fast_call(
        jax.value_and_grad(loss_of_start, argnums=(0, 1), has_aux=True), w2.est_start, state1.params
    )
    return batch, aux, grads


def test_no_gradient_flows_into_the_previous_window(two_windows, replay):
    _, nets, _, state1, _, w2 = two_windows
    batch, _, (g_start, g_params) = replay
    np.testing.assert_array_equal(g_start, 0.0)
    assert float(jnp.linalg.norm(g_params["estimator"]["decay_logit"])) > 0.0
    # Without the stop_gradient the start state would receive gradient (the check is not vacuous).
    seq_grad = fast_call(
        jax.grad(
            lambda s: jnp.sum(
                nets.estimator.sequence(
                    state1.params["estimator"], s, ppo.deployable(batch.obs), batch.reset
                )[1].map
            )
        ),
        w2.est_start,
    )
    assert float(jnp.max(jnp.abs(seq_grad))) > 0.0


def test_replay_reproduces_rollout_policy_exactly(replay):
    """At the rollout's own parameters the `sequence` replay gives ratio 1 and KL 0 everywhere:
    the policy fed the replayed estimator (`kl_replay`) as well as the one that trains."""
    _, aux, _ = replay
    np.testing.assert_allclose(aux["ppo/kl"], 0.0, atol=1e-6)
    np.testing.assert_allclose(aux["ppo/kl_replay"], 0.0, atol=1e-6)
    np.testing.assert_allclose(aux["ppo/clip_fraction"], 0.0)


def _nudged(params, part, scale, seed):
    """`params` with every leaf of params[part] moved by scale x N(0, 1)."""
    leaves, treedef = jax.tree.flatten(params[part])
    keys = jax.random.split(jax.random.PRNGKey(seed), len(leaves))
    moved = [
        x + scale * jax.random.normal(k, x.shape, x.dtype)
        for x, k in zip(leaves, keys, strict=True)
    ]
    return dict(params, **{part: jax.tree.unflatten(treedef, moved)})


@pytest.mark.parametrize("actor_input", ["replay", "rollout"])
def test_actor_kl_leaves_out_the_estimators_steps(two_windows, replay, actor_input):
    """The actor-only KL replays the actor on the rollout's stored estimator outputs: an estimator
    change moves the replayed policy's KL but not the actor's; an actor change moves all equally.
    The KL that trains (`ppo/kl`, the ratio's) follows `actor_input`: the replayed policy's under
    "replay", the actor's alone under "rollout"."""
    import dataclasses

    cfg, nets, _, state1, _, _ = two_windows
    cfg = dataclasses.replace(cfg, actor_input=actor_input, schedule_kl="actor")
    batch, aux, _ = replay
    np.testing.assert_allclose(aux["ppo/kl_actor"], 0.0, atol=1e-6)
    loss = jax.jit(lambda p: ppo.minibatch_loss(p, cfg, nets, state1.normaliser, batch)[1])
    est_moved = loss(_nudged(state1.params, "estimator", 0.3, 1))
    assert float(est_moved["ppo/kl_replay"]) > 1e-4
    np.testing.assert_allclose(est_moved["ppo/kl_actor"], 0.0, atol=1e-7)
    trained = est_moved["ppo/kl_replay"] if actor_input == "replay" else est_moved["ppo/kl_actor"]
    np.testing.assert_allclose(est_moved["ppo/kl"], trained, rtol=1e-5, atol=1e-7)
    if actor_input == "rollout":
        np.testing.assert_array_equal(est_moved["ppo/clip_fraction"], 0.0)
    actor_moved = loss(_nudged(state1.params, "actor_critic", 0.1, 2))
    assert float(actor_moved["ppo/kl_actor"]) > 1e-4
    np.testing.assert_allclose(actor_moved["ppo/kl_actor"], actor_moved["ppo/kl"], rtol=1e-5)
    np.testing.assert_allclose(actor_moved["ppo/kl_replay"], actor_moved["ppo/kl"], rtol=1e-5)
    # Clipped means: never more than the plain KL (the clip is 1-Lipschitz), equal when no mean
    # reaches the bound, less when the bound cuts into them.
    for moved in (est_moved, actor_moved):
        for plain, bounded in (
            ("ppo/kl", "ppo/kl_bounded"),
            ("ppo/kl_replay", "ppo/kl_replay_bounded"),
        ):
            np.testing.assert_allclose(moved[bounded], moved[plain], rtol=1e-5, atol=1e-9)
    narrow = dataclasses.replace(cfg, action_bound=1e-4)
    cut = jax.jit(lambda p: ppo.minibatch_loss(p, narrow, nets, state1.normaliser, batch)[1])(
        _nudged(state1.params, "estimator", 0.3, 1)
    )
    assert float(cut["ppo/kl_replay_bounded"]) < 0.5 * float(cut["ppo/kl_replay"])


def test_rollout_actor_input_passes_the_policy_gradient_to_the_estimator(two_windows, replay):
    """At the rollout's parameters the straight-through input gives the replay form's gradients
    (value and gradient both), and with `policy_grad_into_estimator` off only the estimator's own
    loss reaches it."""
    import dataclasses

    cfg, nets, _, state1, _, _ = two_windows
    batch, _, _ = replay
    grads = {}
    for name, kw in {
        "replay": dict(actor_input="replay", schedule_kl="actor"),
        "rollout": dict(actor_input="rollout"),
        "rollout_no_pg": dict(actor_input="rollout", policy_grad_into_estimator=False),
        "est_only": dict(actor_input="rollout", policy_grad_into_estimator=False),
    }.items():
        run = dataclasses.replace(cfg, **kw)
        if name == "est_only":  # the estimator's own loss alone
            fn = lambda p, run=run: ppo.minibatch_loss(p, run, nets, state1.normaliser, batch)[1][
                "loss/estimator"
            ]
        else:
            fn = lambda p, run=run: ppo.minibatch_loss(p, run, nets, state1.normaliser, batch)[0]
        grads[name] = jax.jit(jax.grad(fn))(state1.params)
    flat = {k: ravel_pytree(g["estimator"])[0] for k, g in grads.items()}
    np.testing.assert_allclose(flat["rollout"], flat["replay"], rtol=1e-4, atol=1e-7)
    ac = {k: ravel_pytree(g["actor_critic"])[0] for k, g in grads.items()}
    np.testing.assert_allclose(ac["rollout"], ac["replay"], rtol=1e-4, atol=1e-7)
    # The policy's share is there (not vacuous) and is what switching it off removes.
    assert float(jnp.linalg.norm(flat["rollout"] - flat["rollout_no_pg"])) > 1e-6
    np.testing.assert_allclose(
        flat["rollout_no_pg"], cfg.est_coef * flat["est_only"], rtol=1e-5, atol=1e-8
    )


def test_estimator_gradient_split_adds_up_to_the_full_gradient(two_windows, replay):
    """The split's two norms and cosine against gradients taken apart with jax.grad: the
    supervised part is est_coef x grad L_est, the policy part the rest of the total's; with
    `policy_grad_into_estimator` off the policy part is exactly zero."""
    import dataclasses

    cfg, nets, _, state1, _, _ = two_windows
    batch, _, _ = replay
    for run in (cfg, dataclasses.replace(cfg, policy_grad_into_estimator=False)):
        split = jax.jit(
            lambda p, run=run: ppo.estimator_gradient_split(p, run, nets, state1.normaliser, batch)
        )(state1.params)
        loss = lambda p, run=run: ppo.minibatch_loss(p, run, nets, state1.normaliser, batch)
        total = jax.jit(jax.grad(lambda p, f=loss: f(p)[0]))(state1.params)
        own = jax.jit(jax.grad(lambda p, f=loss: f(p)[1]["loss/estimator"]))(state1.params)
        full = ravel_pytree(total["estimator"])[0]
        sup = run.est_coef * np.asarray(ravel_pytree(own["estimator"])[0], np.float64)
        pol = np.asarray(full, np.float64) - sup
        assert float(split["ppo/est_grad_norm_supervised"]) == pytest.approx(
            np.linalg.norm(sup), rel=1e-4
        )
        if run.policy_grad_into_estimator:
            assert np.linalg.norm(pol) > 1e-3 * np.linalg.norm(sup)  # the check is not vacuous
            assert float(split["ppo/est_grad_norm_policy"]) == pytest.approx(
                np.linalg.norm(pol), rel=1e-3
            )
            cosine = pol @ sup / (np.linalg.norm(pol) * np.linalg.norm(sup))
            assert float(split["ppo/est_grad_cosine"]) == pytest.approx(cosine, abs=1e-3)
        else:
            assert float(split["ppo/est_grad_norm_policy"]) == 0.0


def test_logging_the_gradient_split_leaves_the_update_unchanged(two_windows):
    """`log_gradient_split` is a resumable field (checkpoint.RESUMABLE_FIELDS): with it on or off
    the update's parameters and optimiser state are the same."""
    import dataclasses

    cfg, nets, _, state1, _, w2 = two_windows
    last_value = jnp.zeros(w2.reward.shape[1])
    out = {}
    for flag in (False, True):
        run = dataclasses.replace(cfg, log_gradient_split=flag)
        out[flag] = jax.jit(lambda s, w, run=run: ppo.optimise_window(run, nets, s, w, last_value))(
            state1, w2
        )
    (off, m_off), (on, m_on) = out[False], out[True]
    np.testing.assert_allclose(ravel_pytree(on.params)[0], ravel_pytree(off.params)[0], rtol=1e-6)
    np.testing.assert_allclose(
        ravel_pytree(on.opt_state)[0], ravel_pytree(off.opt_state)[0], rtol=1e-6, atol=1e-12
    )
    assert "ppo/est_grad_cosine" in m_on and "ppo/est_grad_cosine" not in m_off
    # The critic's explained variance, of the window's returns by its rollout values (NumPy).
    _, ret = ppo.gae(
        w2.reward, w2.value, w2.done, w2.truncation, w2.final_value, last_value, cfg.gamma,
        cfg.gae_lambda,
    )  # fmt: skip
    ret, value = np.asarray(ret, np.float64), np.asarray(w2.value, np.float64)
    expected = 1.0 - np.var(ret - value) / np.var(ret)
    assert float(m_off["ppo/value_explained_variance"]) == pytest.approx(expected, abs=1e-4)


def test_bounds_loss_in_the_update_and_the_saturation_metrics(two_windows):
    """The rollout's saturation metrics against the window's stored means; a bounds loss with a
    weight pulls the actor's means towards the bound during the update, none leaves them."""
    import dataclasses

    cfg, nets, _, state1, _, w2 = two_windows
    means = np.asarray(w2.action_mean)
    bound = float(np.median(np.abs(means)))  # about half of the samples have a joint past it
    last_value = jnp.zeros(w2.reward.shape[1])
    losses = {}
    for coef in (0.0, 30.0):
        # The second update also logs the gradient split; the first shows it can be off.
        run = dataclasses.replace(
            cfg, action_bound=bound, bounds_loss_coef=coef, log_gradient_split=coef > 0
        )
        _, metrics = jax.jit(
            lambda s, w, run=run: ppo.optimise_window(run, nets, s, w, last_value)
        )(state1, w2)
        beyond = (np.abs(means) > bound).any(axis=-1).mean()
        assert float(metrics["ppo/mean_beyond_bound"]) == pytest.approx(beyond, abs=1e-6)
        assert float(metrics["ppo/action_mean_absmax"]) == pytest.approx(np.abs(means).max())
        losses[coef] = float(metrics["loss/bounds"])  # mean over the update's minibatch steps
        # The update logs the estimator's gradient split (tested on its own above) when asked.
        assert ("ppo/est_grad_norm_supervised" in metrics) == run.log_gradient_split
        if run.log_gradient_split:
            assert float(metrics["ppo/est_grad_norm_supervised"]) > 0.0
            assert float(metrics["ppo/est_grad_norm_policy"]) > 0.0
    assert 0.0 < losses[30.0] < 0.9 * losses[0.0]


def test_schedule_kl_actor_bounded_is_the_actor_rule_inside_the_bound(two_windows):
    """With a bound no mean reaches, "actor_bounded" is "actor" bit for bit; with one that every
    mean is past, the means' moves leave its KL and the schedule no longer cuts the rate."""
    import dataclasses

    cfg, nets, _, state1, _, w2 = two_windows
    last_value = jnp.zeros(w2.reward.shape[1])
    base = dataclasses.replace(cfg, learning_rate=1e-2, desired_kl=2e-3, lr_max=1.5e-2)
    state = state1._replace(learning_rate=jnp.asarray(1e-2, jnp.float32))
    out = {}
    for name, mode, bound in (
        ("actor", "actor", 1e9),
        ("wide", "actor_bounded", 1e9),
        ("narrow", "actor_bounded", 1e-9),
    ):
        run = dataclasses.replace(base, schedule_kl=mode, action_bound=bound)
        out[name] = jax.jit(lambda s, w, run=run: ppo.optimise_window(run, nets, s, w, last_value))(
            state, w2
        )
    (a_state, a_m), (w_state, _), (n_state, n_m) = out["actor"], out["wide"], out["narrow"]
    np.testing.assert_allclose(a_m["ppo/kl_bounded"], a_m["ppo/kl_actor"], rtol=1e-6)
    assert float(w_state.learning_rate) == float(a_state.learning_rate) < 1e-2  # cut
    np.testing.assert_array_equal(ravel_pytree(w_state.params)[0], ravel_pytree(a_state.params)[0])
    # Every mean clipped to ~0: the KL left is the std's, far below the means' share.
    assert float(n_m["ppo/kl_bounded"]) < 0.1 * float(n_m["ppo/kl_actor"])
    assert float(n_state.learning_rate) == pytest.approx(1.5e-2)  # raised to lr_max, never cut
    with pytest.raises(ValueError, match="actor_bounded.*actor_input='rollout'"):
        ppo.PPOConfig(schedule_kl="actor_bounded", actor_input="replay")


def test_schedule_kl_actor_ignores_the_estimator_drift(two_windows):
    """With a fast estimator and a slow actor, the policy's KL cuts the rate while the actor's
    lets it grow (`ppo.schedule_kl`)."""
    import dataclasses

    cfg, nets, _, state1, _, w2 = two_windows
    base = dataclasses.replace(  # "replay": the estimator's steps reach the ratio's KL
        cfg,
        learning_rate=1e-6,
        lr_min=1e-7,
        estimator_learning_rate=0.3,
        desired_kl=1e-3,
        actor_input="replay",
        schedule_kl="policy",  # each mode below
    )
    last_value = jnp.zeros(w2.reward.shape[1])
    state = state1._replace(learning_rate=jnp.asarray(1e-6, jnp.float32))
    rates = {}
    for mode in ("policy", "actor"):
        run = dataclasses.replace(base, schedule_kl=mode)
        new, metrics = jax.jit(
            lambda s, w, run=run: ppo.optimise_window(run, nets, s, w, last_value)
        )(state, w2)
        rates[mode] = float(new.learning_rate)
        assert float(metrics["ppo/kl"]) > 2 * run.desired_kl  # the estimator moved the policy
    assert rates["policy"] < 1e-6  # cut by the estimator's drift
    # Raised, never cut: the actor's KL at this rate is far below desired_kl / 2 (a step whose KL
    # is exactly 0, as the first minibatch's at the rollout's own parameters, leaves the rate).
    assert rates["actor"] >= 1e-6 * 1.5


def test_real_env_window_stores_each_frame_once_and_replays_exactly(tiny_trainer):
    """Lite3 (10 Hz depth, shared clock): the window keeps one frame per camera refresh, every
    step's depth is reproduced exactly, and the replay gives ratio 1 at the rollout's params."""
    cfg, nets, env = tiny_trainer.cfg.ppo, tiny_trainer.nets, tiny_trainer.env
    state = tiny_trainer.init(jax.random.PRNGKey(0))
    period = ppo.frame_period(env, nets.estimator, state.env_state)
    assert period == env.cfg.camera.update_every > 1

    def run(s):
        s1, w, metrics = ppo.collect_window(cfg, env, nets, s)
        batch = _batch(cfg, nets, s1, w)
        _, aux = ppo.minibatch_loss(s1.params, cfg, nets, s1.normaliser, batch)
        return w, metrics, aux, s1.env_state.info["curriculum"]

    window, metrics, aux, lanes = fast_call(run, state)
    # The curriculum's metrics: the mean level, and each terrain type's against NumPy.
    level, kind = np.asarray(lanes["level"], float), np.asarray(lanes["terrain_type"])
    np.testing.assert_allclose(metrics["curriculum/level_mean"], level.mean(), rtol=1e-6)
    names = env.cfg.terrain.terrain_types
    for t, name in enumerate(names):
        key = f"curriculum/level/{name}"
        assert (key in metrics) == (t < cfg.num_envs), key
        if t < cfg.num_envs:
            np.testing.assert_allclose(metrics[key], level[kind == t].mean(), rtol=1e-6)
    k, b = cfg.window_length, cfg.num_envs
    assert window.obs["depth"].shape[:2] == (1 + -(-(k - 1) // period), b)
    assert window.obs["depth_frame_index"].shape == (k, b)
    np.testing.assert_array_equal(window.obs["depth_frame_index"][:, 0], np.arange(k) // period)
    assert float(metrics["rollout/depth_dedup_exact"]) == 1.0
    np.testing.assert_allclose(aux["ppo/kl"], 0.0, atol=1e-6)
    np.testing.assert_allclose(aux["ppo/clip_fraction"], 0.0)


def test_curriculum_metrics_add_up_over_devices():
    """Each terrain type's mean level over all envs, also when the envs are split over devices
    (a named vmap axis stands in for the mesh's); types no env holds get no metric."""
    from types import SimpleNamespace

    names = ("flat", "steps", "stairs", "gaps", "mixed", "offset_gaps")
    env = SimpleNamespace(cfg=SimpleNamespace(terrain=SimpleNamespace(terrain_types=names)))
    level = np.array([3, 1, 0, 2, 1, 0, 5, 2, 1, 0, 2, 2], np.int32)
    kind = np.arange(12, dtype=np.int32) % 6  # env i holds type i mod 6, as init_curriculum does

    def metrics(lv, ty, num_envs, axis_name=None):
        state = SimpleNamespace(info={"curriculum": {"level": lv, "terrain_type": ty}})
        cfg = SimpleNamespace(num_envs=num_envs)
        return ppo._curriculum_metrics(cfg, env, state, axis_name)

    one = metrics(jnp.asarray(level), jnp.asarray(kind), 12)
    two = jax.vmap(lambda lv, ty: metrics(lv, ty, 12, "dev"), axis_name="dev")(
        jnp.asarray(level.reshape(2, 6)), jnp.asarray(kind.reshape(2, 6))
    )
    for t, name in enumerate(names):
        want = level[kind == t].mean()
        np.testing.assert_allclose(one[f"curriculum/level/{name}"], want, rtol=1e-6)
        np.testing.assert_allclose(two[f"curriculum/level/{name}"], [want, want], rtol=1e-6)
    np.testing.assert_allclose(two["curriculum/level_mean"], [level.mean()] * 2, rtol=1e-6)
    obstacles = level[kind != 0].mean()  # every type but flat (type 0)
    np.testing.assert_allclose(one["curriculum/level_mean_obstacles"], obstacles, rtol=1e-6)
    np.testing.assert_allclose(two["curriculum/level_mean_obstacles"], [obstacles] * 2, rtol=1e-6)
    few = metrics(jnp.asarray(level[:4]), jnp.asarray(kind[:4]), 4)
    assert sorted(few) == sorted(
        [
            "curriculum/level_mean",
            "curriculum/level_mean_obstacles",
            *(f"curriculum/level/{n}" for n in names[:4]),
        ]
    )
    np.testing.assert_allclose(few["curriculum/level_mean_obstacles"], level[1:4].mean())
    lone = metrics(jnp.asarray(level[:1]), jnp.asarray(kind[:1]), 1)  # flat only: no such mean
    assert "curriculum/level_mean_obstacles" not in lone


def test_map_region_mse_splits_rows_and_the_backward_phase():
    """Front and rear thirds of the map's rows (row 0 rearmost) against NumPy, and the rear
    third over the backward-phase steps only; no clock, no backward metric."""
    rng = np.random.default_rng(0)
    pred, target = rng.normal(size=(2, 4, 6, 5, 3)).astype(np.float32)  # [B, T, H=5, W]
    phase = np.zeros((4, 6), np.float32)
    phase[:, 4:] = 1.0  # the last two steps walk back
    clock = np.stack([phase, np.zeros_like(phase), np.zeros_like(phase)], -1)
    out = ppo.map_region_mse(jnp.asarray(pred), jnp.asarray(target), jnp.asarray(clock))
    sq = (pred - target) ** 2
    np.testing.assert_allclose(out["loss/map_mse_front"], sq[..., -1:, :].mean(), rtol=1e-5)
    np.testing.assert_allclose(out["loss/map_mse_rear"], sq[..., :1, :].mean(), rtol=1e-5)
    np.testing.assert_allclose(
        out["loss/map_mse_rear_backward"], sq[:, 4:, :1, :].mean(), rtol=1e-5
    )
    assert "loss/map_mse_rear_backward" not in ppo.map_region_mse(pred, target, None)
    assert ppo.map_region_mse(pred[..., :2, :], target[..., :2, :], None) == {}
