"""Reward terms of the Lite3 env (legged_gym / PIE conventions): each a pure function, each scaled."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import NamedTuple

import jax
import jax.numpy as jnp

from envs.constants import STANDING_BASE_HEIGHT

# RewardConfig's fields that are not terms: shape parameters and the clip's settings.
_SHAPE_FIELDS = (
    "tracking_sigma",
    "base_height_target",
    "soft_dof_pos_limit",
    "air_time_target",
    "stumble_normal_z",
    "backward_position_sigma",
    "only_positive_rewards",
    "unclipped_terms",
)


@dataclass(frozen=True)
class RewardConfig:
    """Scales of the reward terms (0 switches a term off) and their shape parameters.

    As in legged_gym, the step reward is sum_i scale_i * term_i * dt, so the scales are per second
    and do not change meaning with the control rate. With `only_positive_rewards` the sum of every
    term but `termination` is clipped at 0 and the termination penalty is added after the clip
    (legged_gym's order): an alive step never scores below 0, so ending an episode early only ever
    forfeits reward, and the penalty still marks the termination.
    """

    tracking_lin_vel: float = 1.5
    tracking_ang_vel: float = 0.5
    lin_vel_z: float = -1.0
    ang_vel_xy: float = -0.05
    orientation: float = -1.0
    base_height: float = -1.0
    # legged_gym's -1. At -10 one touching shank cost 0.2 per step, five times what tracking
    # earns, so every alive step with a contact clipped to 0; in the first paper-preset run
    # (docs/training.md) body contact doubled (0.22 -> 0.47 parts per step) while the policy
    # learned to survive, and collision outweighed tracking ten to one throughout.
    collision: float = -1.0
    feet_stumble: float = -1.0
    feet_air_time: float = 1.0
    # Off by default (the paper's reward has none). Walking back, exp(-lag^2 / sigma) with lag =
    # the commanded backward distance so far minus the distance walked back since the switch
    # (m): velocity tracking cannot make up the distance lost in the reversal, so a policy that
    # tracks well ends at 0.86-0.91 of the commanded distance (session 32's review, item 2),
    # while success needs 0.9 of it, measured at the final position; half of step 104's
    # survivors missed that bar (median 0.897). Its scale is per second, as tracking's. At 1.0
    # with thigh collision (session 34, stage 7) step 64 walked back 0.91 of the distance on
    # average and succeeded at P1 in 62.5% of 64 CPU trials where step 104 had 29.7%.
    backward_position: float = 0.0
    # legged_gym's -0.01: at -0.1 the initial exploration noise (std 1 per joint, so
    # E|a_t - a_{t-1}|^2 = 24) alone cost -0.048 per step, more than tracking earns (0.04).
    action_rate: float = -0.01
    torques: float = -1e-5
    dof_acc: float = -2.5e-7
    dof_pos_limits: float = -10.0
    termination: float = -10.0
    # Shape parameters.
    tracking_sigma: float = 0.25  # (m/s)^2 and (rad/s)^2
    base_height_target: float = STANDING_BASE_HEIGHT  # m above the terrain under the base
    soft_dof_pos_limit: float = 0.9  # fraction of the joint range that is free of penalty
    air_time_target: float = 0.25  # s, swing time that earns no air-time reward
    # A foot contact stumbles when its normal's vertical part |n_z| is below this: 0.5 is a
    # normal within 60 deg of horizontal. The hfield's step faces are one-cell ramps (79 deg at
    # 0.267 m over 0.05 m), so at 0.5 a foot on a step's lip that grazes the ramp prism counts,
    # which is the placement climbing needs; legged_gym's test (horizontal force > 5x the
    # vertical) is |n_z| < 0.2 (within about 11 deg of horizontal). docs/reviews/session32_env.md
    stumble_normal_z: float = 0.5
    # m^2: a lag of 0.5 m earns exp(-1) of the term. Reversing from v_f to v_b at a m/s^2 costs
    # (v_f + v_b)^2 / (2 a), about 0.4 m at 0.6 -> 0.5 m/s and 1.5 m/s^2, so narrower widths give
    # almost no gradient just after the switch, where the distance is lost.
    backward_position_sigma: float = 0.25
    only_positive_rewards: bool = True  # legged_gym's clip of the alive total at 0
    # Terms added after that clip (`termination` always is). The clip fires on the steps whose
    # penalties outweigh what tracking earns, which on obstacles are the steps with legs on
    # step edges (17-19% of the steps of the run kept in session 29): there a second part
    # touching the terrain cost nothing. ("collision",) keeps the body-contact penalty whole.
    unclipped_terms: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        terms = [f.name for f in dataclasses.fields(self) if f.name not in _SHAPE_FIELDS]
        if not self.backward_position_sigma > 0.0:
            raise ValueError(
                f"rewards.backward_position_sigma must be > 0, got {self.backward_position_sigma!r}"
            )
        if not 0.0 <= self.stumble_normal_z <= 1.0:
            raise ValueError(
                f"rewards.stumble_normal_z must be in [0, 1], got {self.stumble_normal_z!r}"
            )
        for name in self.unclipped_terms:
            if name not in terms:
                raise ValueError(
                    f"RewardConfig.unclipped_terms: {name!r} is not a reward term ({terms})"
                )
        if self.tracking_sigma <= 0.0:
            raise ValueError(f"RewardConfig.tracking_sigma must be > 0, got {self.tracking_sigma}")
        if not 0.0 < self.soft_dof_pos_limit <= 1.0:
            raise ValueError(
                f"RewardConfig.soft_dof_pos_limit must be in (0, 1], got {self.soft_dof_pos_limit}"
            )
        if self.base_height_target <= 0.0:
            raise ValueError(
                f"RewardConfig.base_height_target must be > 0, got {self.base_height_target}"
            )


TERMS: tuple[str, ...] = tuple(
    f.name for f in dataclasses.fields(RewardConfig) if f.name not in _SHAPE_FIELDS
)


class RewardInputs(NamedTuple):
    """What the reward terms read, for one env at one control step (body-frame velocities)."""

    command: jax.Array  # [3] vx, vy (m/s), yaw rate (rad/s)
    base_lin_vel: jax.Array  # [3] m/s, body frame
    base_ang_vel: jax.Array  # [3] rad/s, body frame
    gravity: jax.Array  # [3] projected gravity, body frame (unit)
    base_height: jax.Array  # [] m above the terrain under the base
    body_collisions: jax.Array  # [] number of torso/thigh/shank parts touching the terrain
    foot_stumble: jax.Array  # [4] bool, foot pushing a vertical face
    first_contact: jax.Array  # [4] bool, foot touched down at this step
    feet_air_time: jax.Array  # [4] s of swing ending at this step
    action: jax.Array  # [12]
    last_action: jax.Array  # [12]
    torques: jax.Array  # [12] N m, mean square over the substeps is used via torques**2
    dq: jax.Array  # [12] rad/s
    last_dq: jax.Array  # [12] rad/s
    q: jax.Array  # [12] rad
    q_low: jax.Array  # [12] rad (soft limits applied inside)
    q_high: jax.Array  # [12] rad
    terminated: jax.Array  # [] bool (not set on time-outs)
    dt: float  # s, control step
    # Walking back: the commanded backward distance so far minus the distance walked back since
    # the switch (m, > 0 behind the commanded position); 0 and False going forward.
    backward_lag: jax.Array | float = 0.0
    backward_phase: jax.Array | bool = False


def _tracking_lin_vel(x: RewardInputs, cfg: RewardConfig) -> jax.Array:
    err = jnp.sum(jnp.square(x.command[:2] - x.base_lin_vel[:2]))
    return jnp.exp(-err / cfg.tracking_sigma)


def _tracking_ang_vel(x: RewardInputs, cfg: RewardConfig) -> jax.Array:
    return jnp.exp(-jnp.square(x.command[2] - x.base_ang_vel[2]) / cfg.tracking_sigma)


def _dof_pos_limits(x: RewardInputs, cfg: RewardConfig) -> jax.Array:
    mid, half = 0.5 * (x.q_high + x.q_low), 0.5 * (x.q_high - x.q_low)
    lo, hi = mid - cfg.soft_dof_pos_limit * half, mid + cfg.soft_dof_pos_limit * half
    return jnp.sum(jnp.clip(lo - x.q, 0.0) + jnp.clip(x.q - hi, 0.0))


def _feet_air_time(x: RewardInputs, cfg: RewardConfig) -> jax.Array:
    # Reward long swings only when asked to move (legged_gym's rule): a standing robot earns none.
    moving = jnp.linalg.norm(x.command[:2]) > 0.1
    air = jnp.sum((x.feet_air_time - cfg.air_time_target) * x.first_contact)
    return air * moving


def term_values(x: RewardInputs, cfg: RewardConfig) -> dict[str, jax.Array]:
    """Unscaled value of every term in TERMS (each a float32 scalar)."""
    values = {
        "tracking_lin_vel": _tracking_lin_vel(x, cfg),
        "tracking_ang_vel": _tracking_ang_vel(x, cfg),
        "lin_vel_z": jnp.square(x.base_lin_vel[2]),
        "ang_vel_xy": jnp.sum(jnp.square(x.base_ang_vel[:2])),
        "orientation": jnp.sum(jnp.square(x.gravity[:2])),
        "base_height": jnp.square(x.base_height - cfg.base_height_target),
        "collision": x.body_collisions,
        "feet_stumble": jnp.any(x.foot_stumble),
        "feet_air_time": _feet_air_time(x, cfg),
        "backward_position": jnp.where(
            x.backward_phase,
            jnp.exp(-jnp.square(x.backward_lag) / cfg.backward_position_sigma),
            0.0,
        ),
        "action_rate": jnp.sum(jnp.square(x.action - x.last_action)),
        "torques": jnp.sum(jnp.square(x.torques)),
        "dof_acc": jnp.sum(jnp.square((x.dq - x.last_dq) / x.dt)),
        "dof_pos_limits": _dof_pos_limits(x, cfg),
        "termination": x.terminated,
    }
    return {k: jnp.asarray(v, jnp.float32) for k, v in values.items()}


def _after_clip(cfg: RewardConfig | None) -> tuple[str, ...]:
    return ("termination",) + (() if cfg is None else tuple(cfg.unclipped_terms))


def alive_total(scaled: dict[str, jax.Array], cfg: RewardConfig | None = None) -> jax.Array:
    """Sum [] of every scaled term but `termination` (and `cfg.unclipped_terms`): the part of
    the step reward that `only_positive_rewards` clips at 0."""
    after = _after_clip(cfg)
    return sum(v for k, v in scaled.items() if k not in after)


def compute_reward(x: RewardInputs, cfg: RewardConfig) -> tuple[jax.Array, dict[str, jax.Array]]:
    """The step reward [] and each term's scaled contribution (`scale * value * dt`) by name."""
    values = term_values(x, cfg)
    scaled = {k: getattr(cfg, k) * v * x.dt for k, v in values.items()}
    alive = alive_total(scaled, cfg)
    if cfg.only_positive_rewards:
        alive = jnp.maximum(alive, 0.0)
    after = sum(scaled[k] for k in _after_clip(cfg))
    return jnp.asarray(alive + after, jnp.float32), scaled


def clipped_to_zero(scaled: dict[str, jax.Array], cfg: RewardConfig) -> jax.Array:
    """1.0 [] where `only_positive_rewards` replaced a negative alive total by 0 (no signal), else 0.

    `scaled` is `compute_reward`'s second output. Its mean over a window is the share of steps
    whose penalties outweighed what the task paid: the number that told session 6 exploration
    noise was hiding the tracking reward (89% at std 0.84 on random actions).
    """
    negative = alive_total(scaled, cfg) < 0.0
    return jnp.asarray(negative & cfg.only_positive_rewards, jnp.float32)
