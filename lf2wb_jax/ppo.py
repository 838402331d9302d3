"""Windowed recurrent PPO with a jointly trained estimator (the paper's "Training Details").

One update = one rollout window of K steps per environment with the estimator in `step` mode,
then epochs x minibatches over ENVIRONMENTS; each minibatch replays its whole windows with the
backbone's `sequence` form from the window-start estimator state (stored, stop_gradient). The
estimator state is carried from window to window and zeroed at episode starts (reset_t =
done_{t-1}). Loss = PPO clip + c_V value + entropy bonus + alpha (lambda_m map MSE + lambda_v vel MSE).

Everything here is a pure function of a `TrainState`; `make_train_step` returns `init_fn` and an
`update_fn` that runs data parallel with `jax.shard_map` over a mesh axis of environments (params
replicated, gradients and statistics averaged over the global batch).

Minibatches are whole windows of environments, reshuffled every epoch (purejaxrl's rule: shuffle
environments, never time). The environments are cut into consecutive blocks of num_minibatches;
each epoch draws a random permutation per block (keyed by the epoch and the block's global index)
and minibatch m takes the env at position perm[m] of every block. So every minibatch holds one env
of each block, which mixes the terrain types (env i has type i mod 6; the old rule, env i in
minibatch i mod M, gave every minibatch only {flat, stairs, mixed} or {steps, gaps, offset gaps}
for even M), and, with a contiguous split of environments over devices in whole blocks, each device
holds an equal share of every minibatch and 1 and D devices compute the same update to
floating-point tolerance.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Callable
from typing import Any, Literal, NamedTuple

import jax
import jax.numpy as jnp
import optax
from jax.flatten_util import ravel_pytree
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from envs.curriculum import level_sums_by_type
from lf2wb_jax import normalizer as nz
from networks.actor_critic import (
    critic_extras,
    gaussian_entropy,
    gaussian_kl,
    gaussian_log_prob,
    sample_action,
)
from networks.estimator import squared_norm_loss

ENV_AXIS = "envs"
DEPLOYABLE_KEYS = ("proprio", "depth", "depth_age")
# A deduplicated window (see `frame_period`) also carries, per step, which stored frame it sees
# and whether that frame is blank (networks/estimator.py's FRAME_INDEX / FRAME_BLANK).
FRAME_KEYS = ("depth_frame_index", "depth_frame_blank")


@dataclasses.dataclass(frozen=True)
class PPOConfig:
    """PPO + estimator-loss hyperparameters (legged_gym / PIE-style defaults; K = 320 as in the paper)."""

    # The paper preset's 1024 envs, not 4096: measured side by side on one GPU from the same
    # warm start, 1024 envs (4x as many policy updates per env step) learnt faster per env step
    # and, the two sharing the GPU, per minute (docs/training.md, docs/tables/schedules.md).
    num_envs: int = 1024
    window_length: int = 320  # K, control steps per rollout window (6.4 s at 50 Hz)
    # 4 epochs x 16 minibatches of 64 whole windows: 64 gradient steps per 0.33 M env steps,
    # 195 per million (rsl_rl's legged_gym setting takes about 200; 5 x 4 took 15, too few to
    # learn from the data). Each epoch still reads every window once, so the learner's cost
    # hardly grows with the minibatch count (docs/training.md has the measurement).
    num_epochs: int = 4
    num_minibatches: int = 16
    gamma: float = 0.99
    gae_lambda: float = 0.95
    clip_eps: float = 0.2
    value_coef: float = 1.0  # c_V
    entropy_coef: float = 0.01  # c_H
    clip_value_loss: bool = True  # rsl_rl's clipped value loss
    # A penalty on the actor's mean beyond +-action_bound (rl_games' bounds loss):
    # coef x mean over samples of sum over joints of relu(|mu| - bound)^2. The env clips actions
    # at env.control.action_clip, so a mean past it changes nothing the robot does; without a
    # pull back it drifts (session 23: means of 50-85 before falls) and those few samples carry
    # the mean KL that holds the adaptive rate at its floor. 1e-3, gentle: on the H100 from
    # the iteration-241 warm start it brought the largest mean from ~400 to ~45 in 15 updates
    # (session 24, docs/training.md). 0: off (the lineage's first 258 iterations).
    bounds_loss_coef: float = 1e-3
    # The bound (action units): None takes env.control.action_clip in the trainer
    # (`train.ppo_config`); a PPOConfig used on its own reads None as no bound.
    action_bound: float | None = None
    normalize_advantages: bool = True  # over the whole window (global batch)
    learning_rate: float = 1e-3
    lr_schedule: Literal["fixed", "adaptive"] = "adaptive"
    desired_kl: float = 0.01  # target of the adaptive-KL schedule
    # Which KL drives the schedule: "actor", the actor's alone (replayed on the rollout's stored
    # estimator outputs), or "policy", the whole policy's (rsl_rl's rule; it includes the
    # estimator's own fixed-rate steps, through the latent it feeds the actor, which no cut of
    # the actor's rate undoes: measured, they alone gave KL 0.039 per update and the "policy"
    # rule cut the rate to lr_min within one update; docs/training.md, session 7). Both logged.
    # "actor_bounded": the actor's KL with both means clipped to +-action_bound first, a proxy
    # for the change the env's clip lets through: a mean moving from 430 to 400 is no change to
    # the robot, and at iteration 241 0.4% of the rollout's samples had such means (session 23).
    # It under-counts moves of a mean within a few std past the bound (the env clips the sampled
    # action, so there the share of samples at the clip still changes). Needs actor_input
    # "rollout" (there the actor's KL is the ratio's own). The default since session 24: on the
    # H100, from the same warm start, "actor" kept the rate at its 1e-5 floor for 15 of 15
    # updates and "actor_bounded" (with the bounds loss) took it to 1.7e-4-5.8e-4 by update 3.
    schedule_kl: Literal["policy", "actor", "actor_bounded"] = "actor_bounded"
    # What the actor reads during the update: "rollout", the estimator outputs the rollout
    # computed (stored in the window), with the replayed estimator's gradient passed straight
    # through (forward: the rollout's value; backward: d/d(replay)); or "replay", the outputs of
    # the estimator being trained (the original form). Under "replay" the importance ratio holds
    # the estimator's own fixed-rate steps: measured, they alone gave KL 0.04-0.8 and clipped
    # 24-26% of the samples per update (zero gradient there) with the actor frozen
    # (docs/training.md, sessions 7, 8, 10), and any rollout/replay mismatch (TF32 on a GPU) sits
    # in the ratio too. Under "rollout" the ratio is the actor's own change, exactly 1 at the
    # rollout's parameters.
    actor_input: Literal["rollout", "replay"] = "rollout"
    lr_min: float = 1e-5
    lr_max: float = 1e-2
    max_grad_norm: float = 1.0  # clipped per part (estimator, actor-critic), not jointly
    # The estimator's own fixed learning rate (None: it follows the policy's adaptive one). The
    # adaptive-KL rate reacts to the policy's KL and may climb to lr_max, far above what a
    # supervised sequence model tolerates. 1e-3 for a fresh run, whose estimator starts from
    # nothing (at 1e-4 the tiny preset's estimator loss does not fall by 30% in 8 updates).
    # A warm start that already maps well takes 1e-4: between rollouts the estimator's steps
    # then move the policy (`ppo/kl_replay_bounded`) about 10x less (0.02 against 0.17-0.24 on
    # the H100 from iteration 241; session 24), the lineage's setting since then.
    estimator_learning_rate: float | None = 1e-3
    # The critic's own fixed learning rate (None: it follows the actor's adaptive one, as rsl_rl
    # does). The adaptive rate answers the actor's KL, and at 1e-4-4e-4 (steps 90-104) the critic
    # did not lower its error on its own targets within an update (`loss/value` over
    # `advantage_std_raw`^2 stayed 0.96-1.04; docs/reviews/session32_ppo.md item 4). Brax's PPO
    # steps actor and critic at one fixed rate; `ppo/value_explained_variance` says which helps.
    critic_learning_rate: float | None = None
    est_coef: float = 1.0  # alpha
    # L_est = lambda_m |m_hat - m|^2 + lambda_v |v_hat - v|^2, squared norms (the paper's), i.e.
    # summed over the 275 map cells and the 3 velocity components, averaged over steps.
    map_coef: float = 1.0  # lambda_m
    vel_coef: float = 1.0  # lambda_v
    # The map target is clipped to +-this (m): a 1.3 m pit would otherwise dominate the squared
    # error while the policy only needs to know "deep"; legged_gym clips its height samples too.
    map_target_clip: float = 1.0
    policy_grad_into_estimator: bool = True  # PPO gradients also shape the estimator
    # Log the estimator's gradient split (`estimator_gradient_split`) on each update's first
    # minibatch: one forward and two backward passes more, and more to compile.
    log_gradient_split: bool = True
    normalize_observations: bool = True
    obs_clip: float = 5.0
    # Depth is most of a window's memory (48x64 per step): float16 halves it; the rollout feeds
    # the estimator the same rounded frames the replay sees, so the importance ratio stays exact.
    depth_dtype: Literal["float32", "float16", "bfloat16"] = "float16"

    def __post_init__(self) -> None:
        positive_ints = ("num_envs", "window_length", "num_epochs", "num_minibatches")
        for name in positive_ints:
            value = getattr(self, name)
            if not isinstance(value, int) or value < 1:
                raise ValueError(f"ppo.{name} must be a positive integer, got {value!r}")
        for name in ("gamma", "gae_lambda"):
            value = getattr(self, name)
            if not 0.0 <= value <= 1.0:
                raise ValueError(f"ppo.{name} must be in [0, 1], got {value!r}")
        for name in (
            "clip_eps",
            "learning_rate",
            "desired_kl",
            "lr_min",
            "lr_max",
            "map_target_clip",
        ):
            value = getattr(self, name)
            if not value > 0.0:
                raise ValueError(f"ppo.{name} must be > 0, got {value!r}")
        for name in (
            "value_coef",
            "entropy_coef",
            "est_coef",
            "map_coef",
            "vel_coef",
            "bounds_loss_coef",
        ):
            value = getattr(self, name)
            if not value >= 0.0:
                raise ValueError(f"ppo.{name} must be >= 0, got {value!r}")
        for name in ("estimator_learning_rate", "critic_learning_rate"):
            value = getattr(self, name)
            if value is not None and not value > 0.0:
                raise ValueError(f"ppo.{name} must be > 0 or None, got {value!r}")
        if not self.max_grad_norm > 0.0:
            raise ValueError(f"ppo.max_grad_norm must be > 0, got {self.max_grad_norm!r}")
        if not self.obs_clip > 0.0:
            raise ValueError(f"ppo.obs_clip must be > 0, got {self.obs_clip!r}")
        if self.action_bound is not None and not self.action_bound > 0.0:
            raise ValueError(f"ppo.action_bound must be > 0 or None, got {self.action_bound!r}")
        if self.actor_input not in ("rollout", "replay"):
            raise ValueError(
                f"ppo.actor_input must be 'rollout' or 'replay', got {self.actor_input!r}"
            )
        if self.schedule_kl not in ("policy", "actor", "actor_bounded"):
            raise ValueError(
                "ppo.schedule_kl must be 'policy', 'actor' or 'actor_bounded', got "
                f"{self.schedule_kl!r}"
            )
        if self.schedule_kl == "actor_bounded" and self.actor_input != "rollout":
            raise ValueError(
                "ppo.schedule_kl='actor_bounded' (the default) needs ppo.actor_input='rollout', "
                f"got {self.actor_input!r}: with 'replay' pass ppo.schedule_kl='actor' or 'policy'"
            )
        if self.lr_min > self.lr_max:
            raise ValueError(f"ppo.lr_min ({self.lr_min}) must be <= ppo.lr_max ({self.lr_max})")
        if self.lr_schedule not in ("fixed", "adaptive"):
            raise ValueError(
                f"ppo.lr_schedule must be 'fixed' or 'adaptive', got {self.lr_schedule!r}"
            )
        if self.depth_dtype not in ("float32", "float16", "bfloat16"):
            raise ValueError(
                f"ppo.depth_dtype must be float32/float16/bfloat16, got {self.depth_dtype!r}"
            )
        if self.num_envs % self.num_minibatches:
            raise ValueError(
                f"ppo.num_envs ({self.num_envs}) must be divisible by ppo.num_minibatches "
                f"({self.num_minibatches})"
            )


def tiny_config() -> PPOConfig:
    """A CPU-sized PPO config: 8 environments, 16-step windows, 2 epochs x 2 minibatches."""
    return PPOConfig(num_envs=8, window_length=16, num_epochs=2, num_minibatches=2)


# ----------------------------------------------------------------------------------------------
# Pure building blocks (GAE, Gaussian policy, losses)
# ----------------------------------------------------------------------------------------------


def gae(
    rewards: jax.Array,
    values: jax.Array,
    dones: jax.Array,
    truncations: jax.Array,
    final_values: jax.Array,
    last_value: jax.Array,
    gamma: float,
    lam: float,
) -> tuple[jax.Array, jax.Array]:
    """GAE advantages and return targets, time-major [T, B], with truncation bootstrapping.

    At a step that ended its episode the next value is V(final_obs) if it was a time-out and 0
    if it was a termination; elsewhere it is the value of the next step (`last_value` [B] after
    the window). The advantage recursion is cut at every episode end.
    """
    dones = dones.astype(values.dtype)
    truncations = truncations.astype(values.dtype)
    next_values = jnp.concatenate([values[1:], last_value[None]], axis=0)
    # A select, not truncations * final_values: V(final_obs) of a termination must not enter at
    # all (0 * NaN is NaN, e.g. after a non-finite physics state).
    bootstrap = jnp.where(truncations > 0, final_values, 0.0)
    next_values = jnp.where(dones > 0, bootstrap, next_values)
    deltas = rewards + gamma * next_values - values
    decay = gamma * lam * (1.0 - dones)

    def _back(acc: jax.Array, x: tuple[jax.Array, jax.Array]) -> tuple[jax.Array, jax.Array]:
        delta, d = x
        acc = delta + d * acc
        return acc, acc

    _, advantages = jax.lax.scan(_back, jnp.zeros_like(last_value), (deltas, decay), reverse=True)
    return advantages, advantages + values


class PPOLossTerms(NamedTuple):
    """Scalar loss terms of one minibatch (already averaged over its steps)."""

    policy: jax.Array  # -E[min(r A, clip(r) A)]
    value: jax.Array  # E[(V - R)^2] (clipped form when enabled)
    entropy: jax.Array  # E[H(pi)]
    clip_fraction: jax.Array  # share of steps where the ratio left [1 - eps, 1 + eps]


def ppo_loss_terms(
    log_prob: jax.Array,
    old_log_prob: jax.Array,
    advantages: jax.Array,
    values: jax.Array,
    old_values: jax.Array,
    returns: jax.Array,
    entropy: jax.Array,
    clip_eps: float,
    clip_value_loss: bool,
) -> PPOLossTerms:
    """The clipped-surrogate, value and entropy terms; every input has the same shape [...]."""
    ratio = jnp.exp(log_prob - old_log_prob)
    surrogate = jnp.minimum(
        ratio * advantages, jnp.clip(ratio, 1 - clip_eps, 1 + clip_eps) * advantages
    )
    value_err = jnp.square(values - returns)
    if clip_value_loss:
        clipped = old_values + jnp.clip(values - old_values, -clip_eps, clip_eps)
        value_err = jnp.maximum(value_err, jnp.square(clipped - returns))
    return PPOLossTerms(
        policy=-jnp.mean(surrogate),
        value=jnp.mean(value_err),
        entropy=jnp.mean(entropy),
        clip_fraction=jnp.mean((jnp.abs(ratio - 1.0) > clip_eps).astype(jnp.float32)),
    )


def action_bound(cfg: PPOConfig) -> float:
    """The bound of the bounds loss and the bounded KLs (action units); inf where unset."""
    return math.inf if cfg.action_bound is None else float(cfg.action_bound)


def bounds_loss(mean: jax.Array, bound: float) -> jax.Array:
    """Mean over samples of sum over the last axis of relu(|mean| - bound)^2 ([..., A] -> [])."""
    excess = jnp.maximum(jnp.abs(mean) - bound, 0.0)
    return jnp.mean(jnp.sum(jnp.square(excess), axis=-1))


def bounded_gaussian_kl(
    mean_old: jax.Array,
    log_std_old: jax.Array,
    mean_new: jax.Array,
    log_std_new: jax.Array,
    bound: float,
) -> jax.Array:
    """KL(old || new) with both means clipped to +-bound first, summed over actions [.., A] ->
    [..]: a proxy for the change the env's action clip lets through (two means far past the same
    bound act alike, so only the std term is left; moves within a few std past it are
    under-counted)."""
    clip = functools.partial(jnp.clip, min=-bound, max=bound)
    return gaussian_kl(clip(mean_old), log_std_old, clip(mean_new), log_std_new)


def adapt_learning_rate(lr: jax.Array, kl: jax.Array, cfg: PPOConfig) -> jax.Array:
    """rsl_rl's adaptive schedule: lr / 1.5 if KL > 2 kl*, lr * 1.5 if 0 < KL < kl* / 2."""
    if cfg.lr_schedule == "fixed":
        return lr
    lr = jnp.where(kl > 2.0 * cfg.desired_kl, jnp.maximum(cfg.lr_min, lr / 1.5), lr)
    return jnp.where(
        (kl < 0.5 * cfg.desired_kl) & (kl > 0.0), jnp.minimum(cfg.lr_max, lr * 1.5), lr
    )


# ----------------------------------------------------------------------------------------------
# State and rollout data
# ----------------------------------------------------------------------------------------------


class TrainState(NamedTuple):
    """Everything a run needs to continue exactly (checkpointed as one pytree).

    Per-environment leaves lead with the global env axis [N, ...] (sharded over the mesh).
    """

    params: Any  # {"estimator": ..., "actor_critic": ...}
    opt_state: Any
    normaliser: nz.NormaliserState  # {"proprio": [D_o], "params": [P]} statistics
    env_state: Any  # brax State[N] (includes the curriculum state in its info)
    est_state: Any  # estimator state at the start of the next window, [N, ...] leaves
    prev_done: jax.Array  # [N] bool: reset flag of the next window's first step
    episode_return: jax.Array  # [N] float32 running return of the current episode
    episode_length: jax.Array  # [N] float32 running length (steps) of the current episode
    action_keys: jax.Array  # [N, 2] uint32 per-env sampling keys (device-count independent)
    rng: jax.Array  # [2] uint32, replicated: minibatch order
    learning_rate: jax.Array  # [] float32 (moved by the adaptive-KL schedule)
    iteration: jax.Array  # [] int32 updates done


class Window(NamedTuple):
    """One rollout window, time-major [K, B, ...]; `est_start` leads with [B, ...]."""

    obs: Any  # raw deployable + privileged obs (depth stored in ppo.depth_dtype)
    reset: jax.Array  # [K, B] bool, reset_t = done_{t-1}
    action: jax.Array  # [K, B, A]
    log_prob: jax.Array  # [K, B]
    action_mean: jax.Array  # [K, B, A]
    action_log_std: jax.Array  # [K, B, A]
    value: jax.Array  # [K, B]
    reward: jax.Array  # [K, B]
    done: jax.Array  # [K, B]
    truncation: jax.Array  # [K, B]
    final_value: jax.Array  # [K, B] V(final_obs), used where truncation = 1
    est_start: Any  # estimator state before step 0 (stop_gradient'ed in the loss)
    # The rollout's estimator outputs (map, base_vel) [K, B, ...], the actor's latent inputs:
    # the actor-only KL replays the actor on them (None: not stored, no actor-only KL).
    rollout_est: Any = None


class Networks(NamedTuple):
    """The learnable parts as the contract in docs/architecture.md describes them."""

    estimator: Any
    actor_critic: Any


def deployable(obs: dict) -> dict:
    """The observation keys the estimator and actor may see (no privileged information)."""
    return {k: obs[k] for k in (*DEPLOYABLE_KEYS, *FRAME_KEYS) if k in obs}


def frame_period(env: Any, estimator: Any, env_state: Any) -> int | None:
    """Control steps per depth frame when the window can store each frame once, else None.

    The camera refreshes every `env.cfg.camera.update_every` steps on a clock shared by the
    batch (`info["clock"]`, a refresh where clock % period == 0); between refreshes an env's
    frame only changes by turning blank (an auto-reset's zero frame). Then the window keeps
    the frames of the refresh steps [F, B, H, W] (F = 1 + ceil((K - 1) / period)) instead of
    K per env, and the estimator's `sequence` runs its CNN once per frame (it must declare
    `frame_dedup = True`). Envs or estimators without these get the plain per-step window.
    """
    camera = getattr(getattr(env, "cfg", None), "camera", None)
    period = getattr(camera, "update_every", None)
    info = getattr(env_state, "info", None)
    if not getattr(estimator, "frame_dedup", False) or not isinstance(info, dict):
        return None
    if "clock" not in info or not isinstance(period, int) or period <= 1:
        return None
    return period


def normaliser_inputs(obs: dict) -> dict:
    """The observation leaves that get running-statistics normalisation."""
    return {"proprio": obs["proprio"], "params": obs["privileged"]["params"]}


def apply_normaliser(state: nz.NormaliserState, obs: dict, cfg: PPOConfig) -> dict:
    """`obs` with proprio and privileged params normalised (maps and velocities stay in SI units)."""
    if not cfg.normalize_observations:
        return obs
    n = nz.normalise(state, normaliser_inputs(obs), clip=cfg.obs_clip)
    privileged = dict(obs["privileged"], params=n["params"])
    return dict(obs, proprio=n["proprio"], privileged=privileged)


def _quantise_depth(obs: dict, cfg: PPOConfig) -> dict:
    """Round depth to the storage dtype (the estimator sees what the replay will see)."""
    if "depth" not in obs or cfg.depth_dtype == "float32":
        return obs
    return dict(obs, depth=obs["depth"].astype(cfg.depth_dtype))


def _empty_frames(obs: dict, num_frames: int, cfg: PPOConfig) -> tuple:
    """The rollout's frame store: (frames [F, B, H, W], current frame [B, H, W], slot [])."""
    depth = _quantise_depth(obs, cfg)["depth"]
    buffer = jnp.zeros((num_frames, *depth.shape), depth.dtype)
    return buffer, jnp.zeros_like(depth), jnp.zeros((), jnp.int32)


def _as_f32_depth(obs: dict) -> dict:
    return dict(obs, depth=obs["depth"].astype(jnp.float32)) if "depth" in obs else obs


def _reduce(x: jax.Array, axis_name: str | None, op: str = "mean") -> jax.Array:
    if axis_name is None:
        return x
    return jax.lax.pmean(x, axis_name) if op == "mean" else jax.lax.psum(x, axis_name)


def _pooled_moments(x: jax.Array, axis_name: str | None) -> tuple[jax.Array, jax.Array]:
    """Mean and variance [] of every element of `x` over all devices (equal shards)."""
    mean = _reduce(jnp.mean(x), axis_name)
    return mean, _reduce(jnp.mean(jnp.square(x - mean)), axis_name)


def _all_finite(tree: Any) -> jax.Array:
    leaves = [
        jnp.all(jnp.isfinite(x))
        for x in jax.tree.leaves(tree)
        if jnp.issubdtype(x.dtype, jnp.inexact)
    ]
    return jnp.all(jnp.stack(leaves)) if leaves else jnp.array(True)


# ----------------------------------------------------------------------------------------------
# Policy evaluation shared by rollout and replay
# ----------------------------------------------------------------------------------------------


def policy_values(
    nets: Networks, params: Any, est_out: Any, nobs: dict
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Actor mean/log_std [.., A] and critic value [..] from normalised obs and estimator output."""
    ac = nets.actor_critic
    mean, log_std = ac.actor(params["actor_critic"], est_out.map, est_out.base_vel, nobs["proprio"])
    log_std = jnp.broadcast_to(log_std, mean.shape)
    value = critic_value(nets, params, nobs)
    return mean, log_std, value


def critic_value(nets: Networks, params: Any, nobs: dict) -> jax.Array:
    """V(privileged map, base velocity, proprio, physical params, contact and clock) [..]."""
    priv = nobs["privileged"]
    return nets.actor_critic.critic(
        params["actor_critic"],
        priv["map"],
        priv["base_vel"],
        nobs["proprio"],
        priv["params"],
        critic_extras(priv),
    )


def collect_window(
    cfg: PPOConfig,
    env: Any,
    nets: Networks,
    state: TrainState,
    axis_name: str | None = None,
) -> tuple[TrainState, Window, dict]:
    """Run K steps of all (local) environments; returns the advanced state, the window, metrics.

    The estimator runs in `step` mode from `state.est_state`; the state after the window is
    carried (stop_gradient) into the next one.
    """
    params = jax.lax.stop_gradient(state.params)
    period = frame_period(env, nets.estimator, state.env_state)
    num_steps = cfg.window_length
    num_frames = 1 if period is None else 1 + -(-(num_steps - 1) // period)

    def _store_depth(
        frames: tuple, obs: dict, t: jax.Array, clock: jax.Array
    ) -> tuple[tuple, dict]:
        """The deduplicated depth store: the frame of each refresh step, once (see frame_period)."""
        if period is None:
            return frames, obs
        buffer, current, slot = frames
        depth = obs["depth"]
        fresh = (t == 0) | (clock[0] % period == 0)
        slot = jnp.where(t == 0, 0, slot + fresh.astype(jnp.int32))
        current = jnp.where(fresh, depth, current)
        buffer = jax.lax.dynamic_update_index_in_dim(buffer, current, slot, 0)
        blank = jnp.any(depth != current, axis=(-2, -1))
        exact = jnp.all(jnp.where(blank[:, None, None], depth == 0, True))
        step_obs = {key: v for key, v in obs.items() if key != "depth"}
        step_obs[FRAME_KEYS[0]] = jnp.broadcast_to(slot, blank.shape)
        step_obs[FRAME_KEYS[1]] = blank
        return (buffer, current, slot), dict(step_obs, _dedup_exact=exact)

    def _one_step(carry: tuple, t: jax.Array) -> tuple[tuple, tuple]:
        env_state, est_state, reset, keys, ep_ret, ep_len, frames = carry
        obs = _quantise_depth(env_state.obs, cfg)
        nobs = apply_normaliser(state.normaliser, _as_f32_depth(obs), cfg)
        est_state, est_out = nets.estimator.step(
            params["estimator"], est_state, deployable(nobs), reset
        )
        mean, log_std, value = policy_values(nets, params, est_out, nobs)
        split = jax.vmap(jax.random.split)(keys)
        keys, sample_keys = split[:, 0], split[:, 1]
        action = jax.vmap(sample_action)(sample_keys, mean, log_std)
        log_prob = gaussian_log_prob(mean, log_std, action)
        next_state = env.step(env_state, action)
        done = next_state.done.astype(jnp.float32)
        truncation = next_state.info["truncation"].astype(jnp.float32)
        final_nobs = apply_normaliser(state.normaliser, next_state.info["final_obs"], cfg)
        final_value = critic_value(nets, params, final_nobs)
        ep_ret = ep_ret + next_state.reward
        ep_len = ep_len + 1.0
        finished = (
            jnp.sum(done),
            jnp.sum(done * ep_ret),
            jnp.sum(done * ep_len),
        )
        env_metrics = {k: jnp.mean(v) for k, v in next_state.metrics.items()}
        physics_ok = jnp.all(jnp.isfinite(next_state.reward)) & _all_finite(next_state.obs)
        ep_ret = ep_ret * (1.0 - done)
        ep_len = ep_len * (1.0 - done)
        frames, stored_obs = _store_depth(frames, obs, t, env_state.info.get("clock"))
        step_data = (
            stored_obs,
            reset,
            action,
            log_prob,
            mean,
            log_std,
            value,
            next_state.reward,
            done,
            truncation,
            final_value,
            (est_out.map, est_out.base_vel),
        )
        carry = (next_state, est_state, done > 0, keys, ep_ret, ep_len, frames)
        return carry, (step_data, finished, env_metrics, physics_ok)

    carry0 = (
        state.env_state,
        state.est_state,
        state.prev_done,
        state.action_keys,
        state.episode_return,
        state.episode_length,
        _empty_frames(state.env_state.obs, num_frames, cfg) if period is not None else (),
    )
    carry, (data, finished, env_metrics, physics_ok) = jax.lax.scan(
        _one_step, carry0, jnp.arange(num_steps, dtype=jnp.int32)
    )
    env_state, est_state, prev_done, keys, ep_ret, ep_len, frames = carry
    window = Window(*data[:-1], est_start=state.est_state, rollout_est=data[-1])
    dedup_metrics = {}
    if period is not None:
        obs = dict(window.obs, depth=frames[0])  # [F, B, H, W]: time-major like the rest
        exact = obs.pop("_dedup_exact")
        window = window._replace(obs=obs)
        # 1.0 unless a frame changed between refreshes other than to blank (replay inexact).
        dedup_metrics["rollout/depth_dedup_exact"] = _reduce(
            jnp.mean(exact.astype(jnp.float32)), axis_name
        )
    new_state = state._replace(
        env_state=env_state,
        est_state=jax.lax.stop_gradient(est_state),
        prev_done=prev_done,
        action_keys=keys,
        episode_return=ep_ret,
        episode_length=ep_len,
    )
    count = _reduce(jnp.sum(finished[0]), axis_name, "sum")
    safe = jnp.maximum(count, 1.0)
    metrics = {
        "rollout/reward_per_step": _reduce(jnp.mean(window.reward), axis_name),
        "rollout/done_fraction": _reduce(jnp.mean(window.done), axis_name),
        "rollout/truncation_fraction": _reduce(jnp.mean(window.truncation), axis_name),
        "episode/count": count,
        "episode/return": _reduce(jnp.sum(finished[1]), axis_name, "sum") / safe,
        "episode/length": _reduce(jnp.sum(finished[2]), axis_name, "sum") / safe,
        "env/physics_finite": _reduce(jnp.all(physics_ok).astype(jnp.float32), axis_name),
    }
    metrics.update(dedup_metrics)
    for name, v in env_metrics.items():
        metrics[f"env/{name}"] = _reduce(jnp.mean(v), axis_name)
    metrics.update(_curriculum_metrics(cfg, env, env_state, axis_name))
    return new_state, window, metrics


def _curriculum_metrics(
    cfg: PPOConfig, env: Any, env_state: Any, axis_name: str | None
) -> dict[str, jax.Array]:
    """The lanes' mean level, and per terrain type (`curriculum/level/<type>`) where the env
    names its types: the mean hides which types lag (flat lanes promote on anything)."""
    info = env_state.info if isinstance(env_state.info, dict) else {}
    curriculum = info.get("curriculum")
    get = curriculum.get if isinstance(curriculum, dict) else lambda k: getattr(curriculum, k, None)
    level, terrain_type = get("level"), get("terrain_type")
    if level is None:
        return {}
    out = {"curriculum/level_mean": _reduce(jnp.mean(level.astype(jnp.float32)), axis_name)}
    terrain = getattr(getattr(env, "cfg", None), "terrain", None)
    names = tuple(getattr(terrain, "terrain_types", ()))
    if terrain_type is None or not names:
        return out
    sums, counts = level_sums_by_type(level, terrain_type, len(names))
    sums, counts = _reduce(sums, axis_name, "sum"), _reduce(counts, axis_name, "sum")
    # Env i holds type i mod T (envs.curriculum.init_curriculum; a compact resume keeps the
    # lanes): with fewer envs than types the last types hold none and get no metric (a NaN would
    # stop training as a divergence).
    for t, name in enumerate(names[: cfg.num_envs]):
        out[f"curriculum/level/{name}"] = sums[t] / jnp.maximum(counts[t], 1.0)
    # Flat lanes are flat at every level and climb to the top on anything (then re-draw): about
    # 6 of 9 from step 38 on, which lifted level_mean by half a level. The obstacles' mean is
    # the curve that says whether the curriculum moves (session 32's review, item 5).
    held = names[: cfg.num_envs]
    if "flat" in held and len(held) > 1:
        obstacle = jnp.asarray([name != "flat" for name in names], jnp.float32)
        out["curriculum/level_mean_obstacles"] = jnp.sum(sums * obstacle) / jnp.maximum(
            jnp.sum(counts * obstacle), 1.0
        )
    return out


# ----------------------------------------------------------------------------------------------
# Optimisation
# ----------------------------------------------------------------------------------------------


class Batch(NamedTuple):
    """A minibatch of whole windows, batch-major [Bm, K, ...]."""

    obs: Any
    reset: jax.Array
    action: jax.Array
    log_prob: jax.Array
    action_mean: jax.Array
    action_log_std: jax.Array
    value: jax.Array
    advantage: jax.Array
    ret: jax.Array
    est_start: Any  # [Bm, ...]
    rollout_est: Any = None  # (map, base_vel) [Bm, K, ...] of the rollout, or None


def map_region_mse(
    pred: jax.Array, target: jax.Array, clock: jax.Array | None
) -> dict[str, jax.Array]:
    """Map MSE (m^2 per cell) of the front and rear thirds of the map's rows, and of the rear
    third in the backward phase: what the estimator recalls of ground it walked over.

    pred, target [..., H_m, W_m] (row 0 rearmost, `envs.elevation.map_points`); clock [..., 3]
    the privileged episode clock (phase first) or None. A map of fewer than 3 rows gives {}."""
    rows = pred.shape[-2] // 3
    if rows == 0:
        return {}
    sq = jnp.square(pred - target)
    out = {
        "loss/map_mse_front": jnp.mean(sq[..., -rows:, :]),
        "loss/map_mse_rear": jnp.mean(sq[..., :rows, :]),
    }
    if clock is not None:
        # The whole-map mean hides the recall: in the backward phase the rear third is ground
        # the camera saw only on the way forward (session 25's recordings: gaps there were
        # predicted 0.5 m shallower than they are).
        back = (clock[..., 0] > 0.5).astype(jnp.float32)
        rear = jnp.mean(sq[..., :rows, :], axis=(-2, -1))
        count = jnp.sum(back)
        out["loss/map_mse_rear_backward"] = jnp.where(
            count > 0, jnp.sum(rear * back) / jnp.maximum(count, 1.0), 0.0
        )
    return out


def minibatch_loss(
    params: Any,
    cfg: PPOConfig,
    nets: Networks,
    normaliser: nz.NormaliserState,
    batch: Batch,
) -> tuple[jax.Array, dict]:
    """Total loss of one minibatch and its scalar terms; replays windows with `sequence`."""
    nobs = apply_normaliser(normaliser, _as_f32_depth(batch.obs), cfg)
    start = jax.lax.stop_gradient(batch.est_start)  # truncated BPTT: nothing flows to window w-1
    _, est_out = nets.estimator.sequence(params["estimator"], start, deployable(nobs), batch.reset)
    policy_in = actor_input(est_out, batch.rollout_est, cfg)
    mean, log_std, value = policy_values(nets, params, policy_in, nobs)
    log_prob = gaussian_log_prob(mean, log_std, batch.action)
    terms = ppo_loss_terms(
        log_prob,
        batch.log_prob,
        batch.advantage,
        value,
        batch.value,
        batch.ret,
        gaussian_entropy(log_std),
        cfg.clip_eps,
        cfg.clip_value_loss,
    )
    priv = batch.obs["privileged"]
    map_target = jnp.clip(priv["map"], -cfg.map_target_clip, cfg.map_target_clip)
    est_loss, est_terms = squared_norm_loss(
        est_out, map_target, priv["base_vel"], cfg.map_coef, cfg.vel_coef
    )
    map_mse, vel_mse = est_terms["map_mse"], est_terms["vel_mse"]
    region_mse = map_region_mse(est_out.map, map_target, priv.get("episode_clock"))
    bound = action_bound(cfg)
    bounds = bounds_loss(mean, bound)
    total = (
        terms.policy
        + cfg.value_coef * terms.value
        - cfg.entropy_coef * terms.entropy
        + cfg.est_coef * est_loss
        + cfg.bounds_loss_coef * bounds
    )
    kl = jnp.mean(gaussian_kl(batch.action_mean, batch.action_log_std, mean, log_std))
    kl_bounded = jnp.mean(
        bounded_gaussian_kl(batch.action_mean, batch.action_log_std, mean, log_std, bound)
    )
    aux = {
        "loss/total": total,
        "loss/policy": terms.policy,
        "loss/value": terms.value,
        "loss/entropy": terms.entropy,
        "loss/estimator": est_loss,
        "loss/map_mse": map_mse,
        "loss/vel_mse": vel_mse,
        **region_mse,
        "loss/bounds": bounds,
        "ppo/kl": kl,
        "ppo/kl_bounded": kl_bounded,
        "ppo/clip_fraction": terms.clip_fraction,
    }
    if batch.rollout_est is not None:
        # Under "rollout" the ratio's KL already is the actor's own: no second actor pass.
        rollout = cfg.actor_input == "rollout"
        aux["ppo/kl_actor"] = kl if rollout else frozen_actor_kl(params, nets, nobs, batch)
        # The whole policy's drift, the estimator's steps included, whichever input trains.
        if rollout:
            replayed = (est_out.map, est_out.base_vel)
            aux["ppo/kl_replay"], aux["ppo/kl_replay_bounded"] = frozen_actor_kls(
                params, nets, nobs, batch, replayed, bound
            )
        else:
            aux["ppo/kl_replay"], aux["ppo/kl_replay_bounded"] = kl, kl_bounded
    return total, aux


def estimator_gradient_split(
    params: Any,
    cfg: PPOConfig,
    nets: Networks,
    normaliser: nz.NormaliserState,
    batch: Batch,
    axis_name: str | None = None,
) -> dict[str, jax.Array]:
    """Where the estimator's gradient on one minibatch comes from: its supervised loss
    (est_coef x L_est) against the rest of the total (the actor's terms reach it through
    `policy_grad_into_estimator`). Returns [] each: `ppo/est_grad_norm_supervised`,
    `ppo/est_grad_norm_policy` (global L2 norms over the estimator's parameters, before clipping)
    and `ppo/est_grad_cosine` between the two; the two gradients add up to the full one.
    """

    def parts(est_params: Any) -> jax.Array:
        total, aux = minibatch_loss(
            {**params, "estimator": est_params}, cfg, nets, normaliser, batch
        )
        supervised = cfg.est_coef * aux["loss/estimator"]
        return jnp.stack([supervised, total - supervised])

    _, pullback = jax.vjp(parts, params["estimator"])  # one forward, two backward passes
    flat = lambda g: ravel_pytree(_reduce(g, axis_name))[0]
    supervised = flat(pullback(jnp.array([1.0, 0.0]))[0])
    policy = flat(pullback(jnp.array([0.0, 1.0]))[0])
    n_sup, n_pol = jnp.linalg.norm(supervised), jnp.linalg.norm(policy)
    return {
        "ppo/est_grad_norm_supervised": n_sup,
        "ppo/est_grad_norm_policy": n_pol,
        "ppo/est_grad_cosine": jnp.vdot(supervised, policy) / jnp.maximum(n_sup * n_pol, 1e-30),
    }


def actor_input(est_out: Any, rollout_est: Any, cfg: PPOConfig) -> Any:
    """The estimator outputs (map, base_vel) [Bm, K, ...] the actor and its loss see (`actor_input`).

    "rollout": forward value = the rollout's stored outputs, gradient = the replay's (straight
    through), so the ratio is the actor's own; "replay": the replayed outputs. Without
    `policy_grad_into_estimator` no PPO gradient reaches the estimator either way.
    """
    sg = jax.lax.stop_gradient
    if cfg.actor_input == "replay" or rollout_est is None:
        return est_out if cfg.policy_grad_into_estimator else sg(est_out)
    stored = type(est_out)(*rollout_est)
    if not cfg.policy_grad_into_estimator:
        return sg(stored)
    return jax.tree.map(lambda r, e: sg(r) + (e - sg(e)), stored, est_out)


def frozen_actor_kl(
    params: Any, nets: Networks, nobs: dict, batch: Batch, est: Any = None
) -> jax.Array:
    """Mean KL(rollout || actor) [] with the actor fed estimator outputs `est` (map, base_vel)
    [Bm, K, ...]; no gradient flows from it.

    `est` None: the rollout's stored outputs, so the KL is what the actor's own parameters
    changed, without the estimator's steps (which move the policy through the latent whatever
    the actor's rate); the replayed outputs give the whole policy's drift.
    """
    return frozen_actor_kls(params, nets, nobs, batch, est, math.inf)[0]


def frozen_actor_kls(
    params: Any, nets: Networks, nobs: dict, batch: Batch, est: Any, bound: float
) -> tuple[jax.Array, jax.Array]:
    """`frozen_actor_kl` and the same with both means clipped to +-bound (`bounded_gaussian_kl`),
    [] each, from one actor pass."""
    est_map, est_vel = jax.lax.stop_gradient(batch.rollout_est if est is None else est)
    mean, log_std = nets.actor_critic.actor(
        jax.lax.stop_gradient(params["actor_critic"]), est_map, est_vel, nobs["proprio"]
    )
    log_std = jnp.broadcast_to(log_std, mean.shape)
    old = (batch.action_mean, batch.action_log_std)
    return (
        jnp.mean(gaussian_kl(*old, mean, log_std)),
        jnp.mean(bounded_gaussian_kl(*old, mean, log_std, bound)),
    )


def explained_variance(
    returns: jax.Array, values: jax.Array, axis_name: str | None = None
) -> jax.Array:
    """1 - Var(R - V) / Var(R) over all elements (and devices): 1 for a critic that predicts its
    targets, 0 for one no better than their mean, below 0 for worse; 0 where Var(R) = 0."""

    var_r = _pooled_moments(returns, axis_name)[1]
    var_err = _pooled_moments(returns - values, axis_name)[1]
    return jnp.where(var_r > 0.0, 1.0 - var_err / jnp.where(var_r > 0, var_r, 1.0), 0.0)


PARTS = ("estimator", "actor_critic")  # the parameter subtrees, each clipped and stepped apart


def make_optimizer(cfg: PPOConfig) -> optax.GradientTransformation:
    """Per part (estimator, actor-critic): global-norm clipping then Adam's scaling.

    Learning rates are applied outside (the actor-critic's is adaptive). Clipping each part on its
    own keeps the estimator's supervised gradient, whose scale has nothing to do with the policy's,
    from shrinking the policy step under one joint norm.
    """
    part = optax.chain(optax.clip_by_global_norm(cfg.max_grad_norm), optax.scale_by_adam(eps=1e-8))
    return optax.multi_transform({name: part for name in PARTS}, {name: name for name in PARTS})


def apply_updates(params: Any, updates: Any, lr: jax.Array, cfg: PPOConfig) -> Any:
    """params - rate * update per part: the estimator and the critic at their own rates (if set),
    the rest (the actor always) at the adaptive `lr`."""

    def step(p: Any, u: Any, fixed: float | None) -> Any:
        rate = lr if fixed is None else fixed
        return jax.tree.map(lambda a, b: a - rate * b, p, u)

    fixed = {"critic": cfg.critic_learning_rate}  # within actor_critic; the rest at `lr`
    ac, ac_up = params["actor_critic"], updates["actor_critic"]
    return {
        "estimator": step(params["estimator"], updates["estimator"], cfg.estimator_learning_rate),
        "actor_critic": {k: step(v, ac_up[k], fixed.get(k)) for k, v in ac.items()},
    }


def minibatch_slots(
    key: jax.Array, num_blocks: int, num_minibatches: int, first_block: jax.Array | int = 0
) -> jax.Array:
    """[num_minibatches, num_blocks] int32: minibatch m takes position slots[m, q] of block q.

    Blocks are consecutive runs of num_minibatches environments; block q (local) has the global
    index first_block + q and its own random permutation from `key`, so the assignment depends on
    the global env index only, not on how many devices share the blocks.
    """
    blocks = first_block + jnp.arange(num_blocks)
    perms = jax.vmap(lambda q: jax.random.permutation(jax.random.fold_in(key, q), num_minibatches))(
        blocks
    )
    return perms.T.astype(jnp.int32)


def _minibatch(tree: Any, slots: jax.Array, num_minibatches: int, time_major: bool) -> Any:
    """The environments q * num_minibatches + slots[q] of every block q, batch-major [Bm, ...].

    `slots` [num_blocks] is one row of `minibatch_slots`; time-major leaves [T, B, ...] come back
    as [Bm, T, ...] with time in order, batch-major leaves [B, ...] as [Bm, ...].
    """
    index = jnp.arange(slots.shape[0]) * num_minibatches + slots

    def _take(x: jax.Array) -> jax.Array:
        if time_major:
            return jnp.swapaxes(jnp.take(x, index, axis=1), 0, 1)
        return jnp.take(x, index, axis=0)

    return jax.tree.map(_take, tree)


def window_batch(
    cfg: PPOConfig, window: Window, last_value: jax.Array, axis_name: str | None = None
) -> Batch:
    """A window as one time-major Batch [K, B, ...]: GAE advantages (normalised over all devices'
    envs if `cfg.normalize_advantages`) and returns; est_start stays in the window."""
    advantages, returns = gae(
        window.reward,
        window.value,
        window.done,
        window.truncation,
        window.final_value,
        last_value,
        cfg.gamma,
        cfg.gae_lambda,
    )
    if cfg.normalize_advantages:
        mean, var = _pooled_moments(advantages, axis_name)
        advantages = (advantages - mean) / (jnp.sqrt(var) + 1e-8)
    return Batch(
        obs=window.obs,
        reset=window.reset,
        action=window.action,
        log_prob=window.log_prob,
        action_mean=window.action_mean,
        action_log_std=window.action_log_std,
        value=window.value,
        advantage=advantages,
        ret=returns,
        est_start=None,
        rollout_est=window.rollout_est,
    )


def minibatch_of(
    time_major: Batch, window: Window, slots: jax.Array, num_minibatches: int
) -> Batch:
    """The batch-major minibatch [Bm, K, ...] that `slots` [num_blocks] (a row of
    `minibatch_slots`) picks, with its envs' window-start estimator states."""
    batch = _minibatch(time_major, slots, num_minibatches, time_major=True)
    return batch._replace(est_start=_minibatch(window.est_start, slots, num_minibatches, False))


def optimise_window(
    cfg: PPOConfig,
    nets: Networks,
    state: TrainState,
    window: Window,
    last_value: jax.Array,
    axis_name: str | None = None,
) -> tuple[TrainState, dict]:
    """GAE, then epochs x minibatches of PPO on one window; returns the new state and metrics."""
    time_major = window_batch(cfg, window, last_value, axis_name)
    tx = make_optimizer(cfg)
    grad_fn = jax.value_and_grad(minibatch_loss, has_aux=True)

    def _sgd_step(carry: tuple, slots: jax.Array) -> tuple[tuple, dict]:
        params, opt_state, lr = carry
        batch = minibatch_of(time_major, window, slots, cfg.num_minibatches)
        (_, aux), grads = grad_fn(params, cfg, nets, state.normaliser, batch)
        # Local minibatch shares are equal, so the mean of local means is the global mean.
        grads = _reduce(grads, axis_name)
        aux = _reduce(aux, axis_name)
        if cfg.schedule_kl == "actor":
            schedule_kl = aux["ppo/kl_actor"]
        elif cfg.schedule_kl == "actor_bounded":  # under "rollout": the actor's own, clipped
            schedule_kl = aux["ppo/kl_bounded"]
        else:
            schedule_kl = aux["ppo/kl"]
        lr = adapt_learning_rate(lr, schedule_kl, cfg)
        updates, opt_state = tx.update(grads, opt_state, params)
        params = apply_updates(params, updates, lr, cfg)
        norms = {f"ppo/grad_norm_{name}": optax.tree.norm(grads[name]) for name in PARTS}
        aux = dict(aux, **{"ppo/grad_norm": optax.tree.norm(grads)}, **norms)
        return (params, opt_state, lr), aux

    # Epochs x minibatches as one flat scan (one loop level less to compile): each epoch draws a
    # fresh assignment of environments to minibatches and visits every minibatch once.
    rng, epoch_rng = jax.random.split(state.rng)
    epoch_keys = jax.random.split(epoch_rng, cfg.num_epochs)
    num_local = window.reward.shape[1]
    num_blocks = num_local // cfg.num_minibatches
    first = 0 if axis_name is None else jax.lax.axis_index(axis_name) * num_blocks
    slots = jax.vmap(lambda k: minibatch_slots(k, num_blocks, cfg.num_minibatches, first))(
        epoch_keys
    ).reshape(-1, num_blocks)  # [epochs x minibatches, blocks]
    # The balance of the estimator's two teachers, on the first minibatch at the update's
    # starting parameters (one extra forward and two backward passes of 1 / (epochs x
    # minibatches) of the data): a policy share far above the supervised one would train the
    # map head for the actor rather than for the map the paper's recall needs.
    split = {}
    if cfg.log_gradient_split:
        probe = minibatch_of(time_major, window, slots[0], cfg.num_minibatches)
        split = estimator_gradient_split(
            state.params, cfg, nets, state.normaliser, probe, axis_name
        )
    (params, opt_state, lr), aux = jax.lax.scan(
        _sgd_step, (state.params, state.opt_state, state.learning_rate), slots
    )
    metrics = {k: jnp.mean(v) for k, v in aux.items()}
    metrics.update(split)
    # How far the rollout's action means reach past the env's clip (see `bounds_loss_coef`).
    beyond = jnp.any(jnp.abs(window.action_mean) > action_bound(cfg), axis=-1)
    metrics["ppo/mean_beyond_bound"] = _reduce(jnp.mean(beyond.astype(jnp.float32)), axis_name)
    absmax = jnp.max(jnp.abs(window.action_mean))
    metrics["ppo/action_mean_absmax"] = (
        absmax if axis_name is None else jax.lax.pmax(absmax, axis_name)
    )
    # The first minibatch is replayed at the rollout's own parameters, so its KL and clip
    # fraction measure how far the replay (chunkwise `sequence`, other batch shapes, TF32 on a
    # GPU) is from the rollout (`step`): 0 on a CPU. A floor here, not the update, is what would
    # hold the adaptive learning rate down (session 5's 4096-env arm sat at lr_min, KL 0.011-0.082).
    # Under actor_input="rollout" the ratio never sees the replay (exactly 0 here); the replay's
    # mismatch is then `kl_replay_first_minibatch`.
    metrics["ppo/kl_first_minibatch"] = aux["ppo/kl"][0]
    metrics["ppo/clip_fraction_first_minibatch"] = aux["ppo/clip_fraction"][0]
    if "ppo/kl_replay" in aux:
        metrics["ppo/kl_replay_first_minibatch"] = aux["ppo/kl_replay"][0]
    # Fresh statistics only after the update: rollout and replay both used the same ones.
    normaliser = state.normaliser
    if cfg.normalize_observations:
        normaliser = nz.update_normaliser(normaliser, normaliser_inputs(window.obs), 2, axis_name)
    metrics["ppo/learning_rate"] = lr
    metrics["ppo/advantage_std_raw"] = jnp.sqrt(
        _pooled_moments(time_major.ret - window.value, axis_name)[1]
    )
    metrics["ppo/value_explained_variance"] = explained_variance(
        time_major.ret, window.value, axis_name
    )
    metrics["params/finite"] = _all_finite(params).astype(jnp.float32)
    new_state = state._replace(
        params=params,
        opt_state=opt_state,
        normaliser=normaliser,
        rng=rng,
        learning_rate=lr,
        iteration=state.iteration + 1,
    )
    return new_state, metrics


def update_local(
    cfg: PPOConfig, env: Any, nets: Networks, state: TrainState, axis_name: str | None = None
) -> tuple[TrainState, dict]:
    """One full update on the local shard: rollout window, bootstrap value, optimisation."""
    state, window, rollout_metrics = collect_window(cfg, env, nets, state, axis_name)
    nobs = apply_normaliser(state.normaliser, state.env_state.obs, cfg)
    last_value = critic_value(nets, jax.lax.stop_gradient(state.params), nobs)
    state, opt_metrics = optimise_window(cfg, nets, state, window, last_value, axis_name)
    return state, {**rollout_metrics, **opt_metrics}


# ----------------------------------------------------------------------------------------------
# Initialisation and the jitted, sharded entry points
# ----------------------------------------------------------------------------------------------


def init_params(nets: Networks, rng: jax.Array, obs: dict) -> Any:
    """Parameters of the estimator and actor-critic from one batched example obs [1, ...]."""
    k_est, k_ac = jax.random.split(rng)
    return {
        "estimator": nets.estimator.init(k_est, deployable(obs)),
        "actor_critic": nets.actor_critic.init(k_ac, obs),
    }


def init_state(
    cfg: PPOConfig, env: Any, nets: Networks, rng: jax.Array, lanes: Any | None = None
) -> TrainState:
    """A fresh TrainState for `cfg.num_envs` environments (global, unsharded computation).

    `lanes` = (level [N], terrain_type [N]) starts every env on that curriculum lane (the env's
    `reset_on_lanes`; a resumed compact checkpoint) instead of the initial distribution. An env
    with `stagger_first_episodes` (the Lite3 stack) then cuts each first episode to a random
    share of its phases, so time-outs and switches do not stay in step across the batch.
    """
    k_env, k_params, k_act, k_rng = jax.random.split(rng, 4)
    env_state = env.reset(k_env) if lanes is None else env.reset_on_lanes(k_env, *lanes)
    if hasattr(env, "stagger_first_episodes"):  # the Lite3 stack (a test's fake env has none)
        # A key of its own, so the episodes and every other draw are what they were without.
        env_state = env.stagger_first_episodes(jax.random.fold_in(k_env, 0x57A6), env_state)
    n = cfg.num_envs
    lead = jax.tree.leaves(env_state)[0].shape[0]
    if lead != n:
        raise ValueError(f"env.reset gave {lead} environments, ppo.num_envs is {n}")
    example = jax.tree.map(lambda x: x[:1], env_state.obs)
    params = init_params(nets, k_params, example)
    opt_state = make_optimizer(cfg).init(params)
    norm_example = jax.tree.map(lambda x: x[0], normaliser_inputs(env_state.obs))
    return TrainState(
        params=params,
        opt_state=opt_state,
        normaliser=nz.init_normaliser(norm_example),
        env_state=env_state,
        est_state=nets.estimator.initial_state(n),
        prev_done=jnp.ones((n,), bool),
        episode_return=jnp.zeros((n,), jnp.float32),
        episode_length=jnp.zeros((n,), jnp.float32),
        action_keys=jax.random.split(k_act, n),
        rng=k_rng,
        learning_rate=jnp.asarray(cfg.learning_rate, jnp.float32),
        iteration=jnp.zeros((), jnp.int32),
    )


def state_specs(state: TrainState) -> TrainState:
    """PartitionSpecs: per-environment fields split over the env axis, the rest replicated."""
    per_env = P(ENV_AXIS)
    rep = P()
    env_fields = (
        "env_state",
        "est_state",
        "prev_done",
        "episode_return",
        "episode_length",
        "action_keys",
    )
    return TrainState(
        **{
            name: jax.tree.map(lambda _, s=(per_env if name in env_fields else rep): s, value)
            for name, value in state._asdict().items()
        }
    )


def state_shardings(state: TrainState, mesh: Mesh) -> TrainState:
    """NamedShardings of a TrainState on `mesh` (see `state_specs`)."""
    return jax.tree.map(
        lambda s: NamedSharding(mesh, s), state_specs(state), is_leaf=lambda x: isinstance(x, P)
    )


def make_train_step(
    cfg: PPOConfig,
    env: Any,
    estimator: Any,
    actor_critic: Any,
    mesh: Mesh | None = None,
    donate: bool = True,
    local_env: Any | None = None,
) -> tuple[Callable[[jax.Array], TrainState], Callable[[TrainState], tuple[TrainState, dict]]]:
    """`(init_fn, update_fn)`: jitted init (rng -> TrainState) and one sharded update.

    `env` is the batched training env over all `cfg.num_envs` (its `reset(rng)` -> State[N]
    builds the initial state); `local_env` is the same env batched over one device's share
    (num_envs / devices), whose `step(State[B], action [B, A])` runs inside the update (default
    `env`, fine when its step does not check the batch size). `mesh` has one axis named "envs"
    (default: all devices); `num_envs` must split into `num_minibatches` equal shares on every
    device. `donate` lets the update reuse the input state's buffers.
    """
    from lf2wb_jax.sharding import make_mesh

    mesh = mesh if mesh is not None else make_mesh()
    num_shards = mesh.shape[ENV_AXIS]
    if cfg.num_envs % (num_shards * cfg.num_minibatches):
        raise ValueError(
            f"ppo.num_envs ({cfg.num_envs}) must be divisible by devices x minibatches "
            f"({num_shards} x {cfg.num_minibatches})"
        )
    nets = Networks(estimator=estimator, actor_critic=actor_critic)
    abstract = jax.eval_shape(functools.partial(init_state, cfg, env, nets), jax.random.PRNGKey(0))
    shardings = state_shardings(abstract, mesh)
    specs = state_specs(abstract)
    init_fn = jax.jit(functools.partial(init_state, cfg, env, nets), out_shardings=shardings)

    local = jax.shard_map(
        functools.partial(update_local, cfg, local_env or env, nets, axis_name=ENV_AXIS),
        mesh=mesh,
        in_specs=(specs,),
        out_specs=(specs, P()),
        check_vma=False,
    )
    update_fn = jax.jit(
        local,
        in_shardings=(shardings,),
        out_shardings=(shardings, NamedSharding(mesh, P())),
        donate_argnums=(0,) if donate else (),
    )
    return init_fn, update_fn
