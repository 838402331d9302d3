"""Trainer fixtures: a small fake env + networks that follow docs/architecture.md's contracts,
and the tiny trainer compiled once per session.

The fake task is a memory task in miniature: a per-episode height `c` is visible in the depth
image only during the first steps of an episode; the privileged map is `c` everywhere, and the
reward asks for action[0] == c, so the estimator has to remember what it saw.
"""

from __future__ import annotations

import dataclasses
from typing import Any, NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp
import pytest
from brax.envs.base import State

PROPRIO_DIM = 5
DEPTH_SHAPE = (3, 4)
MAP_SHAPE = (2, 3)
NUM_PARAMS = 2
ACTION_DIM = 3
SEE_STEPS = 3  # c is visible in depth for the first steps of an episode


@dataclasses.dataclass(frozen=True)
class FakeEnvConfig:
    """Episode length (steps) and random start offsets so episodes end at different times."""

    episode_length: int = 12
    dt: float = 0.02


class FakeEnv:
    """Single-environment Brax-protocol env (vmappable): state in `info`, obs as in the contract."""

    def __init__(self, cfg: FakeEnvConfig | None = None) -> None:
        self.cfg = cfg or FakeEnvConfig()
        self.action_size = ACTION_DIM
        self.dt = self.cfg.dt

    def _obs(self, x: jax.Array, v: jax.Array, t: jax.Array, c: jax.Array, p: jax.Array) -> dict:
        visible = (t < SEE_STEPS).astype(jnp.float32)
        return {
            "proprio": jnp.stack([x, v, t / self.cfg.episode_length, jnp.sin(t), p[0]]),
            "depth": jnp.full(DEPTH_SHAPE, c * visible + 1.0),
            "depth_age": jnp.asarray(0.02, jnp.float32) * jnp.mod(t, 5.0),
            "privileged": {
                "map": jnp.full(MAP_SHAPE, c),
                "base_vel": jnp.stack([v, 0.5 * v, -v]),
                "foot_contact": jnp.ones((4,)),
                "params": p,
            },
        }

    def reset(self, rng: jax.Array) -> State:
        k_c, k_p, k_t, k_next = jax.random.split(rng, 4)
        c = jax.random.uniform(k_c, (), minval=-1.0, maxval=1.0)
        p = jax.random.normal(k_p, (NUM_PARAMS,)) * jnp.array([2.0, 0.1]) + jnp.array([5.0, 1.0])
        t = jnp.zeros(())
        x, v = jnp.zeros(()), jnp.zeros(())
        # A random time budget de-synchronises episode ends across environments.
        limit = jax.random.randint(
            k_t, (), self.cfg.episode_length // 2, self.cfg.episode_length + 1
        )
        info = {
            "x": x,
            "v": v,
            "t": t,
            "c": c,
            "p": p,
            "limit": limit.astype(jnp.float32),
            "rng": k_next,
        }
        return State(
            pipeline_state=None,
            obs=self._obs(x, v, t, c, p),
            reward=jnp.zeros(()),
            done=jnp.zeros(()),
            metrics={"reward/track": jnp.zeros(())},
            info=info,
        )

    def step(self, state: State, action: jax.Array) -> State:
        i = state.info
        v = 0.8 * i["v"] + 0.2 * jnp.tanh(action[1])
        x = i["x"] + v
        t = i["t"] + 1.0
        track = -jnp.square(action[0] - i["c"])
        reward = 1.0 + track - 0.1 * jnp.square(x) - 0.01 * jnp.sum(jnp.square(action))
        terminated = jnp.abs(x) > 3.0
        truncated = (t >= i["limit"]) & ~terminated
        info = dict(i, x=x, v=v, t=t, truncation=truncated.astype(jnp.float32))
        return state.replace(
            obs=self._obs(x, v, t, i["c"], i["p"]),
            reward=reward,
            done=(terminated | truncated).astype(jnp.float32),
            metrics={"reward/track": track},
            info=info,
        )


class FakeTrainingEnv:
    """Vmap + auto-reset, as `envs.wrap_for_training`: final_obs, truncation, reset on done."""

    def __init__(self, env: FakeEnv, num_envs: int) -> None:
        self.env, self.num_envs = env, num_envs
        self.action_size, self.dt = env.action_size, env.dt

    def reset(self, rng: jax.Array) -> State:
        state = jax.vmap(self.env.reset)(jax.random.split(rng, self.num_envs))
        n = self.num_envs
        final_obs = {k: v for k, v in state.obs.items() if k != "depth"}
        state.info.update(truncation=jnp.zeros((n,)), final_obs=final_obs)
        return state

    def step(self, state: State, action: jax.Array) -> State:
        state = jax.vmap(self.env.step)(state, action)
        fresh = jax.vmap(self.env.reset)(state.info["rng"])
        done = state.done > 0

        def pick(new: jax.Array, old: jax.Array) -> jax.Array:
            return jnp.where(done.reshape(done.shape + (1,) * (old.ndim - 1)), new, old)

        final_obs = {k: v for k, v in state.obs.items() if k != "depth"}
        obs = jax.tree.map(pick, fresh.obs, state.obs)
        info = {k: jax.tree.map(pick, fresh.info[k], state.info[k]) for k in fresh.info}
        info.update(truncation=state.info["truncation"], final_obs=final_obs)
        return state.replace(obs=obs, info=info)


class EstimatorOutput(NamedTuple):
    map: jax.Array
    base_vel: jax.Array


class _Encoder(nn.Module):
    width: int = 16

    @nn.compact
    def __call__(self, obs: dict) -> jax.Array:
        depth = obs["depth"].reshape(obs["depth"].shape[:-2] + (-1,))
        x = jnp.concatenate([depth, obs["proprio"], obs["depth_age"][..., None]], axis=-1)
        return jnp.tanh(nn.Dense(self.width)(x))


class _Heads(nn.Module):
    @nn.compact
    def __call__(self, h: jax.Array) -> EstimatorOutput:
        m = nn.Dense(MAP_SHAPE[0] * MAP_SHAPE[1])(h).reshape(h.shape[:-1] + MAP_SHAPE)
        return EstimatorOutput(map=m, base_vel=nn.Dense(3)(h))


class FakeEstimator:
    """A leaky-integrator memory h_t = a h_{t-1} + (1 - a) enc(x_t), zeroed where reset_t."""

    width = 16

    def __init__(self) -> None:
        self.encoder, self.heads = _Encoder(self.width), _Heads()

    def init(self, rng: jax.Array, obs: dict) -> Any:
        k1, k2 = jax.random.split(rng)
        return {
            "encoder": self.encoder.init(k1, obs),
            "heads": self.heads.init(k2, jnp.zeros((1, self.width))),
            "decay_logit": jnp.full((self.width,), 2.0),
        }

    def initial_state(self, batch: int) -> jax.Array:
        return jnp.zeros((batch, self.width))

    def _cell(self, params: Any, h: jax.Array, z: jax.Array, reset: jax.Array) -> jax.Array:
        a = jax.nn.sigmoid(params["decay_logit"])
        h = jnp.where(reset[:, None], 0.0, h)
        return a * h + (1.0 - a) * z

    def step(self, params: Any, state: jax.Array, obs: dict, reset: jax.Array) -> tuple:
        h = self._cell(params, state, self.encoder.apply(params["encoder"], obs), reset)
        return h, self.heads.apply(params["heads"], h)

    def sequence(self, params: Any, state: jax.Array, obs: dict, resets: jax.Array) -> tuple:
        z = self.encoder.apply(params["encoder"], obs)  # [B, T, D]

        def body(h: jax.Array, x: tuple) -> tuple:
            h = self._cell(params, h, *x)
            return h, h

        h, hs = jax.lax.scan(body, state, (jnp.swapaxes(z, 0, 1), jnp.swapaxes(resets, 0, 1)))
        return h, self.heads.apply(params["heads"], jnp.swapaxes(hs, 0, 1))


class _MLP(nn.Module):
    out: int

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        return nn.Dense(self.out)(jnp.tanh(nn.Dense(32)(x)))


class FakeActorCritic:
    """MLP actor on (map_hat, vel_hat, proprio) with a learned log_std; MLP critic on privileged."""

    def __init__(self) -> None:
        self.actor_net, self.critic_net = _MLP(ACTION_DIM), _MLP(1)

    @staticmethod
    def _flat(*xs: jax.Array, map_ndim: int = 2) -> jax.Array:
        m = xs[0].reshape(xs[0].shape[:-map_ndim] + (-1,))
        return jnp.concatenate([m, *xs[1:]], axis=-1)

    def init(self, rng: jax.Array, obs: dict) -> Any:
        k1, k2 = jax.random.split(rng)
        priv = obs["privileged"]
        return {
            "actor": self.actor_net.init(
                k1, self._flat(priv["map"], priv["base_vel"], obs["proprio"])
            ),
            "critic": self.critic_net.init(
                k2,
                self._flat(
                    priv["map"],
                    priv["base_vel"],
                    obs["proprio"],
                    priv["params"],
                    priv["foot_contact"],  # the critic extras (networks.actor_critic)
                ),
            ),
            "log_std": jnp.full((ACTION_DIM,), -0.5),
        }

    def actor(self, params: Any, map_hat, vel_hat, proprio) -> tuple[jax.Array, jax.Array]:
        mean = self.actor_net.apply(params["actor"], self._flat(map_hat, vel_hat, proprio))
        return mean, params["log_std"]

    def critic(self, params: Any, priv_map, base_vel, proprio, params_vec, extra=None) -> jax.Array:
        parts = (priv_map, base_vel, proprio, params_vec) + (() if extra is None else (extra,))
        x = self._flat(*parts)
        return self.critic_net.apply(params["critic"], x)[..., 0]


def make_fake(num_envs: int, episode_length: int = 12) -> tuple:
    """(training env, estimator, actor_critic) of the fake task."""
    env = FakeTrainingEnv(FakeEnv(FakeEnvConfig(episode_length=episode_length)), num_envs)
    return env, FakeEstimator(), FakeActorCritic()


@pytest.fixture(scope="session")
def fake_parts():
    """The fake env (8 envs) and networks, shared by the PPO tests."""
    return make_fake(8)


def fake_train_config(run_dir, **overrides):
    """The tiny TrainConfig (its ppo/run sections drive the fake env) writing to `run_dir`."""
    from lf2wb_jax.config import make_config

    base = {"run.iterations": 4, "run.checkpoint_every": 2, "run.progress": False}
    return make_config("tiny", run_dir=str(run_dir), overrides={**base, **overrides})


@pytest.fixture(scope="session")
def fake_trainer(tmp_path_factory):
    """The trainer on the fake env, built once; its update compiles on first use and is reused."""
    from lf2wb_jax import ppo
    from lf2wb_jax.train import build_trainer

    cfg = fake_train_config(tmp_path_factory.mktemp("unused"))
    env, est, ac = make_fake(cfg.ppo.num_envs)
    return build_trainer(cfg, env=env, local_env=env, nets=ppo.Networks(est, ac))


@pytest.fixture(scope="session")
def tiny_trainer():
    """The real tiny trainer (Lite3 MJX env + DeltaNet estimator), built once per session."""
    from lf2wb_jax.config import make_config
    from lf2wb_jax.train import build_trainer

    return build_trainer(make_config("tiny", overrides={"run.progress": False}))


def fast_call(fn, *args):
    """jit + compile `fn` for `args` with XLA optimisation off (CPU tests: compile dominates)."""
    from lf2wb_jax.train import FAST_COMPILE_OPTIONS

    return jax.jit(fn).lower(*args).compile(dict(FAST_COMPILE_OPTIONS))(*args)
