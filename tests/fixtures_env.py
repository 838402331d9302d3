"""Shared env fixtures: the tiny Lite3 env and its jitted batched reset/step, compiled once.

Other areas reuse these: `tiny_env` (a Lite3Env on the tiny config), `tiny_env_batch`
(`TinyEnvFns`: the training stack for TINY_BATCH envs with jitted `reset(rng)` and
`step(state, action [TINY_BATCH, 12])`). Calling them with other shapes recompiles MJX (slow on
CPU): reuse these two functions with TINY_BATCH envs wherever possible.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import pytest

TINY_BATCH = 4


class TinyEnvFns(NamedTuple):
    env: Any  # Lite3Env
    train_env: Any  # AutoResetWrapper(VmapWrapper(env, TINY_BATCH))
    reset: Any  # jitted: rng [2] -> State[TINY_BATCH]
    step: Any  # jitted: (State[B], action [B, 12]) -> State[B]
    batch: int


@pytest.fixture(scope="session")
def tiny_env():
    import envs

    return envs.make(config=envs.tiny_config())


@pytest.fixture(scope="session")
def tiny_env_batch(tiny_env) -> TinyEnvFns:
    from envs.wrappers import wrap_for_training

    train_env = wrap_for_training(tiny_env, TINY_BATCH)
    return TinyEnvFns(
        tiny_env, train_env, jax.jit(train_env.reset), jax.jit(train_env.step), TINY_BATCH
    )
