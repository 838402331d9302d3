"""Per-environment terrain curriculum (legged_gym's rule) for the forward-then-backward task.

Each environment owns a lane (level, terrain type). When its episode ends it moves one level up
if it covered most of both the commanded forward and backward distance and was not terminated
(no fall, no body contact, no tip-over; optionally no thigh on the ground), one level down if
either phase covered little, and stays otherwise. Environments that solve the top level are sent
to a uniformly random level, so the hardest lanes never hold the whole population.
The type column never changes (types are spread evenly over environments at init).
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp

from envs.terrain import TerrainConfig


@dataclasses.dataclass(frozen=True)
class CurriculumConfig:
    """Thresholds on the covered fraction of the commanded distance (per phase, in [0, 1])."""

    promote_threshold: float = 0.8  # both phases must reach this fraction (and no termination)
    # Either phase below this: one level down. The weaker phase decides, not the mean: a robot
    # that walks forward well but cannot come back has not mastered the lane.
    demote_threshold: float = 0.4
    max_init_level: int = 4  # initial levels are uniform in [0, max_init_level]
    # Training lets a thigh touch the ground (it costs the collision term); evaluation ends the
    # trial there (protocols set episode.thigh_contact_terminates). On, an episode in which a
    # thigh touched the ground is not promoted, so a lane is passed roughly as evaluation would
    # pass it (with promote_threshold 0.9, near its travel bar; evaluation counts the final
    # position over seen ground, this the furthest one); off (default), legged_gym's rule.
    thigh_contact_blocks_promotion: bool = False

    def __post_init__(self) -> None:
        if not 0.0 < self.promote_threshold <= 1.0:
            raise ValueError(
                f"CurriculumConfig.promote_threshold={self.promote_threshold!r}: must be in (0, 1]"
            )
        if not 0.0 <= self.demote_threshold < self.promote_threshold:
            raise ValueError(
                f"CurriculumConfig.demote_threshold={self.demote_threshold!r}: must be in "
                f"[0, promote_threshold={self.promote_threshold})"
            )
        if self.max_init_level < 0:
            raise ValueError(
                f"CurriculumConfig.max_init_level={self.max_init_level!r}: must be >= 0"
            )


def tiny_config() -> CurriculumConfig:
    """Start everyone at level 0 (tests and the tiny terrain's two levels)."""
    return CurriculumConfig(max_init_level=0)


class CurriculumState(NamedTuple):
    """Lane of each environment: level int32 [N] (row along x), terrain_type int32 [N] (column)."""

    level: jax.Array
    terrain_type: jax.Array


def init_curriculum(
    rng: jax.Array, num_envs: int, cfg: CurriculumConfig, terrain_cfg: TerrainConfig
) -> CurriculumState:
    """Types spread evenly (env i gets type i mod n_types), levels uniform in [0, max_init_level]."""
    top = min(cfg.max_init_level, terrain_cfg.num_levels - 1)
    level = jax.random.randint(rng, (num_envs,), 0, top + 1, dtype=jnp.int32)
    terrain_type = jnp.arange(num_envs, dtype=jnp.int32) % terrain_cfg.num_types
    return CurriculumState(level=level, terrain_type=terrain_type)


def level_sums_by_type(
    level: jax.Array, terrain_type: jax.Array, num_types: int
) -> tuple[jax.Array, jax.Array]:
    """Level sums and env counts per terrain type, float32 [num_types] each, of [N] lanes.

    Sums rather than means, so that devices can add theirs before dividing."""
    onehot = terrain_type[:, None] == jnp.arange(num_types, dtype=terrain_type.dtype)[None, :]
    sums = jnp.sum(jnp.where(onehot, level[:, None], 0), axis=0).astype(jnp.float32)
    return sums, jnp.sum(onehot, axis=0).astype(jnp.float32)


def update_curriculum(
    state: CurriculumState,
    done: jax.Array,
    forward_progress: jax.Array,
    backward_progress: jax.Array,
    rng: jax.Array,
    cfg: CurriculumConfig,
    num_levels: int,
    terminated: jax.Array | None = None,
    thigh_contact: jax.Array | None = None,
) -> CurriculumState:
    """New lanes [N] for environments whose episode is `done` [N]; others keep theirs.

    forward_progress, backward_progress [N]: distance covered in each phase divided by the
    commanded distance of that phase (a robot that fell mid-way reports what it had covered).
    terminated [N] bool (optional): the episode ended by a termination (fall, body contact,
    tip-over), not a time-out; blocks promotion. thigh_contact [N] bool: a thigh touched the
    ground in the episode; blocks promotion where cfg.thigh_contact_blocks_promotion (needed then).
    """
    fwd = jnp.clip(forward_progress, 0.0, 1.0)
    bwd = jnp.clip(backward_progress, 0.0, 1.0)
    # As bools: `~` of an int count is a bitwise not, which would let even counts through.
    ok = jnp.ones_like(done, dtype=bool) if terminated is None else ~jnp.asarray(terminated, bool)
    if cfg.thigh_contact_blocks_promotion:
        if thigh_contact is None:
            raise ValueError(
                "CurriculumConfig.thigh_contact_blocks_promotion is on, but update_curriculum "
                "got no thigh_contact [N] to apply it to"
            )
        ok = ok & ~jnp.asarray(thigh_contact, bool)
    promote = done & ok & (fwd >= cfg.promote_threshold) & (bwd >= cfg.promote_threshold)
    demote = done & ~promote & (jnp.minimum(fwd, bwd) < cfg.demote_threshold)
    level = state.level + promote.astype(jnp.int32) - demote.astype(jnp.int32)
    random_level = jax.random.randint(rng, level.shape, 0, num_levels, dtype=jnp.int32)
    level = jnp.where(level >= num_levels, random_level, jnp.maximum(level, 0))
    return CurriculumState(level=level.astype(jnp.int32), terrain_type=state.terrain_type)
