"""The per-env curriculum rule: promotion, demotion, top-level spreading, init, bad input."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs import curriculum as cu
from envs import terrain as tr

CFG = cu.CurriculumConfig(promote_threshold=0.8, demote_threshold=0.4, max_init_level=2)
NUM_LEVELS = 5
update = jax.jit(cu.update_curriculum, static_argnums=(5, 6))


def _state(levels):
    levels = jnp.asarray(levels, jnp.int32)
    return cu.CurriculumState(
        level=levels, terrain_type=jnp.arange(len(levels), dtype=jnp.int32) % 3
    )


def test_promote_demote_stay():
    # env: 0 solved, 1 solved but terminated, 2 forward only (demoted: the weaker phase decides),
    #      3 little, 4 not done, 5 little at level 0, 6 backward short of the threshold,
    #      7 more than commanded
    state = _state([2, 2, 2, 2, 2, 0, 2, 2])
    done = jnp.array([1, 1, 1, 1, 0, 1, 1, 1], bool)
    fwd = jnp.array([0.9, 0.9, 1.0, 0.2, 0.0, 0.1, 0.9, 1.5])
    bwd = jnp.array([0.85, 0.9, 0.0, 0.3, 0.0, 0.0, 0.7, 1.2])
    terminated = jnp.array([0, 1, 1, 1, 0, 1, 0, 0], bool)
    new = update(state, done, fwd, bwd, jax.random.key(0), CFG, NUM_LEVELS, terminated)
    np.testing.assert_array_equal(np.asarray(new.level), [3, 2, 1, 1, 2, 0, 2, 3])
    np.testing.assert_array_equal(np.asarray(new.terrain_type), np.asarray(state.terrain_type))
    # Without the termination flag, progress alone decides.
    new = update(state, done, fwd, bwd, jax.random.key(0), CFG, NUM_LEVELS, None)
    assert int(new.level[1]) == 3


def test_thigh_contact_blocks_promotion_only_when_set():
    # env: 0 solved clean, 1 solved with a thigh down, 2 short both ways with a thigh down
    #      (demoted as before), 3 solved the top level with a thigh down (stays: no re-draw)
    state = _state([2, 2, 2, NUM_LEVELS - 1])
    done = jnp.ones(4, bool)
    fwd = jnp.array([0.95, 0.95, 0.1, 0.95])
    bwd = jnp.array([0.95, 0.95, 0.1, 0.95])
    thigh = jnp.array([0, 2, 1, 3], jnp.int32)  # step counts: any nonzero count blocks
    strict = dataclasses.replace(CFG, thigh_contact_blocks_promotion=True)
    args = (state, done, fwd, bwd, jax.random.key(0))
    got = update(*args, strict, NUM_LEVELS, None, thigh)
    np.testing.assert_array_equal(np.asarray(got.level), [3, 2, 1, NUM_LEVELS - 1])
    # Off (the default): the thighs are not read, legged_gym's rule (env 3 re-drawn at random).
    got = update(*args, CFG, NUM_LEVELS, None, thigh)
    np.testing.assert_array_equal(np.asarray(got.level)[:3], [3, 3, 1])
    with pytest.raises(ValueError, match="thigh_contact_blocks_promotion"):
        update(*args, strict, NUM_LEVELS, None, None)


def test_solvers_of_the_top_level_get_a_random_level():
    n = 400
    state = _state(np.full(n, NUM_LEVELS - 1))
    ones = jnp.ones(n)
    new = np.asarray(
        update(state, jnp.ones(n, bool), ones, ones, jax.random.key(1), CFG, NUM_LEVELS, None).level
    )
    assert new.min() >= 0 and new.max() <= NUM_LEVELS - 1
    counts = np.bincount(new, minlength=NUM_LEVELS)
    assert (counts > n / NUM_LEVELS / 2).all()  # spread over all levels, roughly uniformly
    # Failing at the top level demotes as usual (no random jump).
    zeros = jnp.zeros(n)
    low = np.asarray(
        update(
            state, jnp.ones(n, bool), zeros, zeros, jax.random.key(1), CFG, NUM_LEVELS, None
        ).level
    )
    assert (low == NUM_LEVELS - 2).all()


def test_init_spreads_types_and_caps_levels():
    tcfg = tr.tiny_config()
    state = cu.init_curriculum(jax.random.key(2), 60, CFG, tcfg)
    assert state.level.dtype == jnp.int32 and state.terrain_type.dtype == jnp.int32
    assert np.bincount(np.asarray(state.terrain_type)).tolist() == [10] * tcfg.num_types
    assert int(state.level.max()) <= min(CFG.max_init_level, tcfg.num_levels - 1)
    assert int(state.level.min()) >= 0


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"promote_threshold": 0.0}, "promote_threshold"),
        ({"promote_threshold": 1.2}, "promote_threshold"),
        ({"demote_threshold": 0.9}, "demote_threshold"),
        ({"max_init_level": -1}, "max_init_level"),
    ],
)
def test_bad_config_names_the_field(kwargs, field):
    with pytest.raises(ValueError, match=field):
        cu.CurriculumConfig(**kwargs)


def test_level_sums_by_type_match_numpy():
    rng = np.random.default_rng(3)
    level = rng.integers(0, 10, 37).astype(np.int32)
    kind = rng.integers(0, 5, 37).astype(np.int32)  # type 5 holds no env
    sums, counts = jax.jit(cu.level_sums_by_type, static_argnums=2)(
        jnp.asarray(level), jnp.asarray(kind), 6
    )
    assert sums.shape == counts.shape == (6,) and sums.dtype == jnp.float32
    for t in range(6):
        np.testing.assert_allclose(sums[t], level[kind == t].sum())
        np.testing.assert_allclose(counts[t], (kind == t).sum())
