"""Batching and auto-reset for the Lite3 env (Brax `Wrapper`s), and the training stack.

The depth camera runs on a clock shared by the whole batch (`info["clock"]`, never reset by the
auto-reset), so a 10 Hz tick is one scalar predicate for all envs: `VmapWrapper.step` renders
every env's frame under one `lax.cond` on tick steps and skips the ray cast entirely otherwise.
(A per-env predicate under `vmap` would turn the cond into a select and render every step.)
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
from brax.envs.base import State, Wrapper

from envs.curriculum import CurriculumState, init_curriculum, update_curriculum
from envs.lite3 import CAUSE_FALL, Lite3Env


def _where(done: jax.Array, new: Any, old: Any) -> Any:
    """Per-env select over pytrees with a leading batch axis: `new` where done, else `old`."""

    def pick(n: jax.Array, o: jax.Array) -> jax.Array:
        d = jnp.reshape(done, done.shape + (1,) * (n.ndim - done.ndim))
        return jnp.where(d, n, o)

    return jax.tree.map(pick, new, old)


class VmapWrapper(Wrapper):
    """A batch of `batch_size` Lite3 envs: reset(rng [2]) -> State[B]; step(State[B], [B, 12])."""

    def __init__(self, env: Lite3Env, batch_size: int) -> None:
        if batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        super().__init__(env)
        self.batch_size = batch_size

    def reset(self, rng: jax.Array) -> State:
        """Reset every env on a lane from the curriculum's initial distribution (types spread)."""
        env = self.env
        k_lane, k_env = jax.random.split(rng)
        lanes = init_curriculum(k_lane, self.batch_size, env.cfg.curriculum, env.cfg.terrain)
        clock = jnp.zeros(self.batch_size, jnp.int32)
        return jax.vmap(lambda k, lv, ty, c: env.reset_on_lane(k, lv, ty, c, render=True))(
            jax.random.split(k_env, self.batch_size), lanes.level, lanes.terrain_type, clock
        )

    def step(self, state: State, action: jax.Array) -> State:
        """One control step for the whole batch; depth rendered only on the shared 10 Hz tick."""
        if action.shape != (self.batch_size, self.env.action_size):
            raise ValueError(
                f"action must have shape ({self.batch_size}, {self.env.action_size}), "
                f"got {tuple(action.shape)}"
            )
        state = jax.vmap(self.env.physics_step)(state, action)
        tick = state.info["clock"][0] % self.env.cfg.camera.update_every == 0
        return jax.lax.cond(
            tick, jax.vmap(self.env.depth_refresh), jax.vmap(self.env.depth_age_step), state
        )


class AutoResetWrapper(Wrapper):
    """Full reset of finished envs on their (updated) curriculum lane, inside the jitted step.

    On a step where done = 1 the returned obs/info/pipeline_state are the new episode's first;
    reward, done, metrics (the finished episode's statistics), info["truncation"],
    info["termination_cause"] and info["final_obs"] (the last obs of the finished episode,
    without depth) describe the step that ended it.
    """

    def __init__(self, env: VmapWrapper) -> None:
        super().__init__(env)
        self.lite3: Lite3Env = env.env

    def reset(self, rng: jax.Array) -> State:
        """Reset the batch (lanes from the curriculum's initial distribution)."""
        return self.env.reset(rng)

    def step(self, state: State, action: jax.Array) -> State:
        """Step the batch, then reset the envs that finished (curriculum updated first)."""
        state = self.env.step(state, action)
        done = state.done > 0.5
        return jax.lax.cond(jnp.any(done), self._reset_done, lambda s: s, state)

    def _reset_done(self, state: State) -> State:
        env, info = self.lite3, state.info
        done = state.done > 0.5
        keys = jax.vmap(lambda k: jax.random.split(k, 2))(info["rng"])
        k_cur = jax.random.fold_in(keys[0, 1], 1)
        commanded = info["speeds"] * jnp.array(
            [env.cfg.command.t_forward, env.cfg.command.t_backward]
        )
        frac = jnp.stack([info["forward_progress"], info["backward_progress"]], -1) / jnp.maximum(
            commanded, 1e-6
        )
        lanes = update_curriculum(
            CurriculumState(info["curriculum"]["level"], info["curriculum"]["terrain_type"]),
            done,
            frac[:, 0],
            frac[:, 1],
            k_cur,
            env.cfg.curriculum,
            env.cfg.terrain.num_levels,
            fell=info["termination_cause"] == CAUSE_FALL,
        )
        fresh = jax.vmap(lambda k, lv, ty, clk: env.reset_on_lane(k, lv, ty, clk, render=False))(
            keys[:, 1], lanes.level, lanes.terrain_type, info["clock"]
        )
        new_info = _where(done, fresh.info, info)
        for key in ("final_obs", "truncation", "termination_cause"):
            new_info[key] = info[key]
        return state.replace(
            pipeline_state=_where(done, fresh.pipeline_state, state.pipeline_state),
            obs=_where(done, fresh.obs, state.obs),
            info=new_info,
        )


def wrap_for_training(env: Lite3Env, num_envs: int) -> AutoResetWrapper:
    """The training stack: AutoResetWrapper(VmapWrapper(env, num_envs))."""
    return AutoResetWrapper(VmapWrapper(env, num_envs))
