"""Running mean/variance observation normalisation (Chan et al. parallel merge), pure and jittable.

The statistics are a pytree of the same structure as the normalised observation leaves, so a
data-parallel trainer can merge per-device batch moments with `psum` before updating.
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp


class NormaliserState(NamedTuple):
    """Running statistics: `count` scalar float32; `mean`, `var` pytrees shaped like one sample."""

    count: jax.Array
    mean: Any
    var: Any


def init_normaliser(example: Any) -> NormaliserState:
    """Zero-count statistics for samples shaped like `example` (a pytree of arrays, no batch dim)."""
    zeros = jax.tree.map(lambda x: jnp.zeros(jnp.shape(x), jnp.float32), example)
    ones = jax.tree.map(lambda x: jnp.ones(jnp.shape(x), jnp.float32), example)
    return NormaliserState(count=jnp.zeros((), jnp.float32), mean=zeros, var=ones)


def batch_moments(
    batch: Any, num_batch_dims: int, axis_name: str | None = None
) -> tuple[jax.Array, Any, Any]:
    """Count, mean and (biased) variance over the leading `num_batch_dims` axes of every leaf.

    With `axis_name` the moments are those of the union of all devices' batches (two `psum`
    passes: mean first, then centred squares, which stays accurate when |mean| >> std).
    """
    leaves = jax.tree.leaves(batch)
    n_local = jnp.asarray(math.prod(leaves[0].shape[:num_batch_dims]) if leaves else 0, jnp.float32)
    axes = tuple(range(num_batch_dims))

    def _sum(x: jax.Array) -> jax.Array:
        s = jnp.sum(x.astype(jnp.float32), axis=axes)
        return jax.lax.psum(s, axis_name) if axis_name is not None else s

    count = jax.lax.psum(n_local, axis_name) if axis_name is not None else n_local
    mean = jax.tree.map(lambda x: _sum(x) / count, batch)
    var = jax.tree.map(
        lambda x, m: _sum(jnp.square(x.astype(jnp.float32) - m)) / count, batch, mean
    )
    return count, mean, var


def update_normaliser(
    state: NormaliserState, batch: Any, num_batch_dims: int, axis_name: str | None = None
) -> NormaliserState:
    """Merge the moments of `batch` (leaves [*batch_dims, ...]) into the running statistics."""
    n_b, mean_b, var_b = batch_moments(batch, num_batch_dims, axis_name)
    total = state.count + n_b
    w_b = n_b / total

    def _mean(m_a: jax.Array, m_b: jax.Array) -> jax.Array:
        return m_a + (m_b - m_a) * w_b

    def _var(v_a: jax.Array, v_b: jax.Array, m_a: jax.Array, m_b: jax.Array) -> jax.Array:
        # Chan's merge of two groups' second moments, written with weights so it never overflows.
        w_a = state.count / total
        return w_a * v_a + w_b * v_b + w_a * w_b * jnp.square(m_b - m_a)

    mean = jax.tree.map(_mean, state.mean, mean_b)
    var = jax.tree.map(_var, state.var, var_b, state.mean, mean_b)
    return NormaliserState(count=total, mean=mean, var=var)


def normalise(
    state: NormaliserState, x: Any, clip: float = 5.0, eps: float = 1e-8, std_min: float = 1e-2
) -> Any:
    """(x - mean) / max(std, std_min), clipped to [-clip, clip]; identity before any update.

    `std_min` keeps constant features (a randomisation switched off) from being blown up.
    """

    def _one(v: jax.Array, m: jax.Array, s2: jax.Array) -> jax.Array:
        std = jnp.maximum(jnp.sqrt(s2 + eps), std_min)
        y = jnp.clip((v - m) / std, -clip, clip)
        return jnp.where(state.count > 0, y, v).astype(v.dtype)

    return jax.tree.map(_one, x, state.mean, state.var)
