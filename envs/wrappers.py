"""Batching and auto-reset for the Lite3 env (Brax `Wrapper`s), and the training stack.

The depth camera runs on a clock shared by the whole batch (`info["clock"]`, never reset by the
auto-reset), so a 10 Hz tick is one scalar predicate for all envs: `VmapWrapper.step` renders
every env's frame under one `lax.cond` on tick steps and skips the ray cast entirely otherwise.
(A per-env predicate under `vmap` would turn the cond into a select and render every step.)

The auto-reset likewise costs what actually resets: `AutoResetWrapper` gathers the done envs
into a fixed-capacity slot array (`reset_capacity` R, default max(16, N // 16)), builds R fresh
episodes and scatters them back; a step with more than R done envs takes the full path (a fresh
episode built for all N, selected per env) under `lax.cond`. Both paths give every reset env
the same first state: same keys, same curriculum update, same obs/info/qpos/qvel (XLA may round
derived kinematics such as xipos differently for a batch of R than of N, in the last bit; the
next physics step recomputes them: tests/test_autoreset.py).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

# MJX before Brax (whose env base imports it), through the one module that silences its banner.
import envs._mjx  # noqa: F401

# isort: split
import jax
import jax.numpy as jnp
from brax.envs.base import State, Wrapper

from envs.curriculum import CurriculumState, init_curriculum, update_curriculum
from envs.lite3 import Lite3Env, episode_durations, full_length


def _where(done: jax.Array, new: Any, old: Any) -> Any:
    """Per-env select over pytrees with a leading batch axis: `new` where done, else `old`."""

    def pick(n: jax.Array, o: jax.Array) -> jax.Array:
        d = jnp.reshape(done, done.shape + (1,) * (n.ndim - done.ndim))
        return jnp.where(d, n, o)

    return jax.tree.map(pick, new, old)


def _scatter(index: jax.Array, new: Any, old: Any) -> Any:
    """`old` [N, ...] with rows `index` [R] replaced by `new` [R, ...]; indices >= N are dropped."""
    return jax.tree.map(lambda n, o: o.at[index].set(n, mode="drop"), new, old)


def default_reset_capacity(batch_size: int) -> int:
    """Reset slots per step: max(16, N // 16), at most N (at N = 4096: 256, 6% of the batch)."""
    return min(batch_size, max(16, batch_size // 16))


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
        return self.reset_on_lanes(k_env, lanes.level, lanes.terrain_type)

    def reset_on_lanes(self, rng: jax.Array, level: jax.Array, terrain_type: jax.Array) -> State:
        """Reset env i on lane (level[i], terrain_type[i]) (int32 [B] each), depth rendered.

        A resumed compact checkpoint restarts its envs this way, on the lanes they had reached.
        """
        env = self.env
        clock = jnp.zeros(self.batch_size, jnp.int32)
        return jax.vmap(lambda k, lv, ty, c: env.reset_on_lane(k, lv, ty, c, render=True))(
            jax.random.split(rng, self.batch_size), level, terrain_type, clock
        )

    def stagger_first_episodes(self, rng: jax.Array, state: State) -> State:
        """A freshly reset batch whose episodes each last a random share of their phases
        (`Lite3Env.stagger`) where EpisodeConfig.stagger_first (else `state` as it is): the
        trainer's start, so the batch does not time out and switch in step from then on."""
        env = self.env
        if not env.cfg.episode.stagger_first:
            return state
        return jax.vmap(env.stagger)(jax.random.split(rng, self.batch_size), state)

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

    `reset_capacity` R (default `default_reset_capacity(N)`): fresh episodes built per step. Up
    to R done envs are gathered, reset and scattered back; more than R take the full path (N
    fresh episodes, selected per env). R >= N always takes the full path (the old behaviour).
    """

    def __init__(self, env: VmapWrapper, reset_capacity: int | None = None) -> None:
        super().__init__(env)
        self.lite3: Lite3Env = env.env
        n = env.batch_size
        if reset_capacity is None:
            reset_capacity = default_reset_capacity(n)
        if reset_capacity < 1:
            raise ValueError(f"reset_capacity must be >= 1, got {reset_capacity}")
        self.reset_capacity = min(int(reset_capacity), n)

    def reset(self, rng: jax.Array) -> State:
        """Reset the batch (lanes from the curriculum's initial distribution)."""
        return self.env.reset(rng)

    def step(self, state: State, action: jax.Array) -> State:
        """Step the batch, then reset the envs that finished (curriculum updated first)."""
        state = self.env.step(state, action)
        done = state.done > 0.5
        return jax.lax.cond(jnp.any(done), self._reset_done, lambda s: s, state)

    def _reset_inputs(self, state: State) -> tuple[jax.Array, tuple[jax.Array, ...]]:
        """done [N] and the per-env reset_on_lane arguments (keys, level, type, clock), each [N]."""
        env, info = self.lite3, state.info
        done = state.done > 0.5
        keys = jax.vmap(lambda k: jax.random.split(k, 2))(info["rng"])
        k_cur = jax.random.fold_in(keys[0, 1], 1)
        # Distances commanded in this episode's own phases (m), what the progress is a share of.
        commanded = info["speeds"] * episode_durations(info["schedule"], env.cfg)
        frac = jnp.stack([info["forward_progress"], info["backward_progress"]], -1) / jnp.maximum(
            commanded, 1e-6
        )
        # Over all N (cheap, elementwise): the curriculum's random top-level draw is one
        # [N]-shaped randint, so each env's lane is the same whichever reset path runs.
        # A staggered first episode (shorter than any the config draws) leaves its level alone.
        counted = done & full_length(info["schedule"], env.cfg)
        lanes = update_curriculum(
            CurriculumState(info["curriculum"]["level"], info["curriculum"]["terrain_type"]),
            counted,
            frac[:, 0],
            frac[:, 1],
            k_cur,
            env.cfg.curriculum,
            env.cfg.terrain.num_levels,
            terminated=info["truncation"] < 0.5,
            thigh_contact=info["thigh_contact_steps"] > 0,
        )
        return done, (keys[:, 1], lanes.level, lanes.terrain_type, info["clock"])

    def _fresh(self, args: tuple[jax.Array, ...]) -> State:
        """New episodes (no depth render) for a batch of reset_on_lane arguments [M]."""
        env = self.lite3
        return jax.vmap(lambda k, lv, ty, clk: env.reset_on_lane(k, lv, ty, clk, render=False))(
            *args
        )

    def _merge(self, state: State, fresh: State, put: Callable[[Any, Any], Any]) -> State:
        """`state` with pipeline_state/obs/info from `fresh` where `put(new, old)` puts them."""
        info = state.info
        new_info = put(fresh.info, info)
        for key in ("final_obs", "truncation", "termination_cause"):
            new_info[key] = info[key]
        return state.replace(
            pipeline_state=put(fresh.pipeline_state, state.pipeline_state),
            obs=put(fresh.obs, state.obs),
            info=new_info,
        )

    def _reset_all(self, state: State, done: jax.Array, args: tuple[jax.Array, ...]) -> State:
        """The full path: a fresh episode for every env, kept where done."""
        return self._merge(state, self._fresh(args), lambda new, old: _where(done, new, old))

    def _reset_subset(self, state: State, done: jax.Array, args: tuple[jax.Array, ...]) -> State:
        """The sparse path (valid for sum(done) <= R): fresh episodes for the done envs only."""
        n = done.shape[0]
        # Unused slots point past the batch: gathered clipped (a wasted reset), dropped on scatter.
        (index,) = jnp.nonzero(done, size=self.reset_capacity, fill_value=n)
        picked = tuple(jnp.take(a, index, axis=0, mode="clip") for a in args)
        return self._merge(state, self._fresh(picked), lambda new, old: _scatter(index, new, old))

    def _reset_done(self, state: State) -> State:
        """Reset the done envs: the sparse path if at most R are done, else the full one."""
        done, args = self._reset_inputs(state)
        if self.reset_capacity >= done.shape[0]:
            return self._reset_all(state, done, args)
        return jax.lax.cond(
            jnp.sum(done) <= self.reset_capacity,
            self._reset_subset,
            self._reset_all,
            state,
            done,
            args,
        )


def wrap_for_training(
    env: Lite3Env, num_envs: int, reset_capacity: int | None = None
) -> AutoResetWrapper:
    """The training stack: AutoResetWrapper(VmapWrapper(env, num_envs), reset_capacity)."""
    return AutoResetWrapper(VmapWrapper(env, num_envs), reset_capacity)
