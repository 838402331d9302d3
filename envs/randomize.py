"""Domain randomisation of the Lite3 env: ranges, per-episode draws, and applying them to MJX."""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import jax
import jax.numpy as jnp

from envs._mjx import mjx

# Order of the privileged parameter vector obs["privileged"]["params"].
PARAM_NAMES: tuple[str, ...] = (
    "friction",
    "added_mass",
    "com_x",
    "com_y",
    "com_z",
    "motor_strength",
    "kp_scale",
    "kd_scale",
    "delay",
)
NUM_PARAMS: int = len(PARAM_NAMES)


def _check_range(name: str, lo_hi: tuple[float, float], lo_bound: float | None = None) -> None:
    lo, hi = lo_hi
    if not lo <= hi or (lo_bound is not None and lo < lo_bound):
        raise ValueError(f"RandomizationConfig.{name} must be an ordered range, got {lo_hi!r}")


@dataclass(frozen=True)
class RandomizationConfig:
    """Per-episode randomisation ranges (uniform); `enabled=False` uses the nominal values."""

    enabled: bool = True
    friction: tuple[float, float] = (0.5, 1.25)  # terrain contact friction coefficient
    added_mass: tuple[float, float] = (-1.0, 3.0)  # kg added to the torso (5.6 kg nominal)
    com_shift: tuple[float, float] = (-0.03, 0.03)  # m, torso com offset, each axis
    motor_strength: tuple[float, float] = (0.8, 1.2)  # torque multiplier before clipping
    kp_scale: tuple[float, float] = (0.75, 1.25)
    kd_scale: tuple[float, float] = (0.5, 1.5)
    # The action of step t reaches the motors after `delay` of that step (0: at once, 1: a whole
    # step late). Drawn in whole physics substeps, so 0, 0.25, ..., 1.0 with 4 substeps.
    max_delay: float = 1.0
    push_interval_s: float = 8.0  # a push every this many seconds (<= 0: never)
    push_vel: float = 1.0  # m/s, each horizontal base velocity component ~ U(-push_vel, push_vel)

    def __post_init__(self) -> None:
        _check_range("friction", self.friction, 0.0)
        _check_range("added_mass", self.added_mass)
        _check_range("com_shift", self.com_shift)
        _check_range("motor_strength", self.motor_strength, 0.0)
        _check_range("kp_scale", self.kp_scale, 0.0)
        _check_range("kd_scale", self.kd_scale, 0.0)
        if not 0.0 <= self.max_delay <= 1.0:
            raise ValueError(
                f"RandomizationConfig.max_delay must be in [0, 1], got {self.max_delay}"
            )
        if self.push_vel < 0.0:
            raise ValueError(f"RandomizationConfig.push_vel must be >= 0, got {self.push_vel}")


class DomainParams(NamedTuple):
    """One episode's physical parameters (scalars, or [3] for com_shift)."""

    friction: jax.Array
    added_mass: jax.Array
    com_shift: jax.Array  # [3] m
    motor_strength: jax.Array
    kp_scale: jax.Array
    kd_scale: jax.Array
    delay_substeps: jax.Array  # int32 in [0, n_substeps]


def nominal_params() -> DomainParams:
    """The unrandomised parameters (friction 1, no added mass or com shift, gains x1, no delay)."""
    one = jnp.float32(1.0)
    return DomainParams(one, jnp.float32(0.0), jnp.zeros(3), one, one, one, jnp.int32(0))


def sample_params(rng: jax.Array, cfg: RandomizationConfig, n_substeps: int) -> DomainParams:
    """Draw one episode's parameters uniformly from the config's ranges."""
    if not cfg.enabled:
        return nominal_params()
    keys = jax.random.split(rng, 7)

    def u(k: jax.Array, lo_hi: tuple[float, float], shape: tuple[int, ...] = ()) -> jax.Array:
        return jax.random.uniform(k, shape, minval=lo_hi[0], maxval=lo_hi[1])

    max_sub = int(round(cfg.max_delay * n_substeps))
    return DomainParams(
        friction=u(keys[0], cfg.friction),
        added_mass=u(keys[1], cfg.added_mass),
        com_shift=u(keys[2], cfg.com_shift, (3,)),
        motor_strength=u(keys[3], cfg.motor_strength),
        kp_scale=u(keys[4], cfg.kp_scale),
        kd_scale=u(keys[5], cfg.kd_scale),
        delay_substeps=jax.random.randint(keys[6], (), 0, max_sub + 1, dtype=jnp.int32),
    )


def params_vector(p: DomainParams, n_substeps: int) -> jax.Array:
    """The privileged parameter vector [NUM_PARAMS] in PARAM_NAMES order (delay in steps)."""
    delay = p.delay_substeps.astype(jnp.float32) / n_substeps
    scalars = [p.friction, p.added_mass]
    tail = [p.motor_strength, p.kp_scale, p.kd_scale, delay]
    return jnp.concatenate([jnp.stack(scalars), p.com_shift, jnp.stack(tail)]).astype(jnp.float32)


def apply_to_model(
    model: mjx.Model, p: DomainParams, torso_body: int, terrain_geom: int
) -> mjx.Model:
    """The MJX model with this episode's friction, torso mass and torso com (only these fields).

    Robot geoms have a tiny friction and MuJoCo takes the larger geom friction per contact, so
    setting the terrain geom's sliding friction sets every contact's.
    """
    friction = model.geom_friction.at[terrain_geom, 0].set(p.friction)
    mass = model.body_mass.at[torso_body].add(p.added_mass)
    ipos = model.body_ipos.at[torso_body].add(p.com_shift)
    return model.tree_replace({"geom_friction": friction, "body_mass": mass, "body_ipos": ipos})


def push_velocity(rng: jax.Array, cfg: RandomizationConfig) -> jax.Array:
    """A random horizontal push [2] m/s added to the base velocity (zeros when disabled)."""
    if not cfg.enabled or cfg.push_vel == 0.0:
        return jnp.zeros(2)
    return jax.random.uniform(rng, (2,), minval=-cfg.push_vel, maxval=cfg.push_vel)
