"""The auto-reset's sparse path (gather the done envs, reset R of them, scatter back) gives the
same state as the full path (reset every env, select where done), for any done mask: none, up to
the capacity R, and above it (where the wrapper falls back to the full path).

"The same": obs, info, reward, done, metrics and qpos/qvel bit for bit. The kinematic caches of
the pipeline state (e.g. xipos) may differ in the last bit, because XLA compiles a vmap over R
envs differently from one over N (seen on CPU: 1 ulp of xipos for a reset computed in a batch of
2 rather than 4); the next mjx.step recomputes them from qpos, so one step later the whole state
is bit for bit the same again.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs.wrappers import AutoResetWrapper, VmapWrapper, default_reset_capacity

pytestmark = pytest.mark.slow

CAPACITY = 2  # below TINY_BATCH (4), so counts 3 and 4 take the fallback


@pytest.fixture(scope="module")
def mid_episode(tiny_env_batch):
    """A batch two steps into its episodes, with progress, truncation and levels spread so the
    curriculum promotes, demotes and re-draws top-level lanes."""
    fns = tiny_env_batch
    s = fns.reset(jax.random.PRNGKey(3))
    for _ in range(2):
        s = fns.step(s, jnp.zeros((fns.batch, 12)))
    env, n = fns.env, fns.batch
    k_fwd, k_bwd, k_lvl = jax.random.split(jax.random.PRNGKey(4), 3)
    commanded = s.info["speeds"] * jnp.array(
        [env.cfg.command.t_forward, env.cfg.command.t_backward]
    )
    info = dict(
        s.info,
        forward_progress=jax.random.uniform(k_fwd, (n,), maxval=1.2) * commanded[:, 0],
        backward_progress=jax.random.uniform(k_bwd, (n,), maxval=1.2) * commanded[:, 1],
        truncation=jnp.array([1.0, 0.0, 1.0, 1.0]),
        curriculum=dict(
            s.info["curriculum"],
            level=jax.random.randint(k_lvl, (n,), 0, env.cfg.terrain.num_levels, jnp.int32),
        ),
    )
    return s.replace(info=info)


@pytest.fixture(scope="module")
def resets(tiny_env):
    """Jitted (state, done [B]) -> state: the full path, R-capacity wrapper, its sparse path."""
    n = 4
    full = AutoResetWrapper(VmapWrapper(tiny_env, n), reset_capacity=n)
    sparse = AutoResetWrapper(VmapWrapper(tiny_env, n), reset_capacity=CAPACITY)

    def on(fn):
        return jax.jit(lambda s, d: fn(s.replace(done=d.astype(jnp.float32))))

    def subset(s):
        done, args = sparse._reset_inputs(s)
        return sparse._reset_subset(s, done, args)

    return on(full._reset_done), on(sparse._reset_done), on(subset)


def _masks(n: int) -> list[np.ndarray]:
    """Two random done masks of every count 0..n (duplicates where there are fewer)."""
    rng = np.random.default_rng(0)
    out = []
    for count in range(n + 1):
        for _ in range(2):
            mask = np.zeros(n, bool)
            mask[rng.choice(n, count, replace=False)] = True
            out.append(mask)
    return out


def _assert_same(a, b, ulp_in_pipeline: int = 0) -> None:
    """Every leaf equal; pipeline_state float leaves other than qpos/qvel within `ulp_in_pipeline`."""
    la, lb = jax.tree.leaves_with_path(a), jax.tree.leaves_with_path(b)
    assert [p for p, _ in la] == [p for p, _ in lb]
    for (path, x), (_, y) in zip(la, lb, strict=True):
        name = jax.tree_util.keystr(path)
        x, y = np.asarray(x), np.asarray(y)
        cache = name.startswith(".pipeline_state") and not name.endswith((".qpos", ".qvel"))
        if ulp_in_pipeline and cache and np.issubdtype(x.dtype, np.floating):
            np.testing.assert_array_max_ulp(x, y, maxulp=ulp_in_pipeline)
        else:
            np.testing.assert_array_equal(x, y, err_msg=name)


def test_sparse_reset_equals_full_reset_for_any_done_count(tiny_env_batch, mid_episode, resets):
    full, sparse, subset = resets
    zeros = jnp.zeros((tiny_env_batch.batch, 12))
    for mask in _masks(4):
        done = jnp.asarray(mask)
        want = full(mid_episode, done)
        _assert_same(sparse(mid_episode, done), want, ulp_in_pipeline=2)
        if mask.sum() <= CAPACITY:  # the sparse path itself, not the fallback
            got = subset(mid_episode, done)
            _assert_same(got, want, ulp_in_pipeline=2)
            _assert_same(tiny_env_batch.step(got, zeros), tiny_env_batch.step(want, zeros))
        # The reset envs start a new episode, on the lane the curriculum gave them.
        step = np.asarray(want.info["step"])
        assert (step[mask] == 0).all() and (step[~mask] == 2).all()
    # The fixture moves lanes (so the curriculum's keys and update are part of what is compared).
    all_done = full(mid_episode, jnp.ones(4, bool)).info["curriculum"]["level"]
    assert (np.asarray(all_done) != np.asarray(mid_episode.info["curriculum"]["level"])).any()


def test_zero_done_leaves_the_state_alone(mid_episode, resets):
    _, sparse, subset = resets
    done = jnp.zeros(4, bool)
    _assert_same(sparse(mid_episode, done), mid_episode.replace(done=done.astype(jnp.float32)))
    _assert_same(subset(mid_episode, done), mid_episode.replace(done=done.astype(jnp.float32)))


def test_thigh_contacts_reach_the_curriculum_when_they_block_promotion(
    tiny_env, mid_episode, resets
):
    """The episode's thigh-contact count (info) is what the curriculum's
    thigh_contact_blocks_promotion reads: every env solved its lane, two with a thigh down."""
    import dataclasses

    import envs

    n = 4
    info = dict(
        mid_episode.info,
        forward_progress=jnp.full(n, 100.0),  # m: past every commanded distance
        backward_progress=jnp.full(n, 100.0),
        truncation=jnp.ones(n),  # timed out, not terminated
        thigh_contact_steps=jnp.array([0, 3, 0, 1], jnp.int32),
        curriculum=dict(mid_episode.info["curriculum"], level=jnp.zeros(n, jnp.int32)),
    )
    state = mid_episode.replace(info=info, done=jnp.ones(n))
    cfg = tiny_env.cfg
    strict = dataclasses.replace(
        cfg, curriculum=dataclasses.replace(cfg.curriculum, thigh_contact_blocks_promotion=True)
    )
    levels = {}
    for name, env in (("default", tiny_env), ("strict", envs.make(config=strict))):
        _, args = AutoResetWrapper(VmapWrapper(env, n), reset_capacity=n)._reset_inputs(state)
        levels[name] = np.asarray(args[1]).tolist()
    assert levels == {"default": [1, 1, 1, 1], "strict": [1, 0, 1, 0]}, levels
    # The new episodes count afresh, on the full and the sparse reset path alike.
    full, sparse, _ = resets
    for reset in (full, sparse):
        fresh = reset(state, jnp.array([True, True, False, False]))
        counts = np.asarray(fresh.info["thigh_contact_steps"])
        np.testing.assert_array_equal(counts, [0, 0, 0, 1])


def test_reset_capacity_default_and_bounds(tiny_env):
    assert [default_reset_capacity(n) for n in (4, 16, 1024, 4096, 8192)] == [4, 16, 64, 256, 512]
    assert AutoResetWrapper(VmapWrapper(tiny_env, 4), reset_capacity=99).reset_capacity == 4
    with pytest.raises(ValueError, match="reset_capacity"):
        AutoResetWrapper(VmapWrapper(tiny_env, 4), reset_capacity=0)
