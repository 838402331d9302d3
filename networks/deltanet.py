"""Delta-rule operators: DeltaNet, Gated DeltaNet and linear attention, recurrent and chunkwise.

Layout (fla's): q, k [B, T, H, K]; v [B, T, H, V]; beta, log_alpha [B, T, H]; resets [B, T] bool;
state [B, H, K, V] float32, the transpose of the paper's S (d_v x d_k). In this layout

    gated delta rule:  S_t = alpha_t (I - beta_t k_t k_tᵀ) S_{t-1} + beta_t k_t v_tᵀ,  o_t = S_tᵀ q_t
    delta rule:        the same with alpha_t = 1
    linear attention:  S_t = S_{t-1} + k_t v_tᵀ                         (no removal, the ablation)

with alpha_t = exp(log_alpha_t). A reset at t zeroes the state before step t is applied (the first
step of a new episode). The `*_recurrent` functions are the reference (a `lax.scan` over time);
the `*_chunk` functions are the chunkwise-parallel form (see docs/operators.md) and agree with
them on outputs, final state and every gradient. State and accumulation are float32 whatever the
input dtype; the output has v's dtype. The L2 normalisation of q, k and the sigmoid of beta belong
to the layer, not here.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from networks import _chunk

Array = jax.Array

__all__ = [
    "delta_rule_chunk",
    "delta_rule_recurrent",
    "gated_delta_rule_chunk",
    "gated_delta_rule_recurrent",
    "linear_attention_chunk",
    "linear_attention_recurrent",
]


# ----------------------------------------------------------------------------------------------
# Validation (shapes are static, so this runs once per trace, also under jit)
# ----------------------------------------------------------------------------------------------


def _require_float(name: str, x: Array) -> None:
    if not jnp.issubdtype(x.dtype, jnp.floating):
        raise ValueError(f"{name} must be a floating-point array, got dtype {x.dtype}")


def _validate(
    q: Array,
    k: Array,
    v: Array,
    beta: Array | None,
    log_alpha: Array | None,
    initial_state: Array | None,
    resets: Array | None,
) -> None:
    """Raise a ValueError naming the argument whose shape or dtype breaks the fla layout."""
    if q.ndim != 4:
        raise ValueError(f"q must have rank 4 [B, T, H, K], got shape {q.shape}")
    b, t, h, dk = q.shape
    if t < 1:
        raise ValueError(f"q must have at least one time step, got shape {q.shape}")
    if k.shape != q.shape:
        raise ValueError(f"k must have the shape of q [B, T, H, K] = {q.shape}, got {k.shape}")
    if v.ndim != 4 or v.shape[:3] != (b, t, h):
        raise ValueError(
            f"v must have shape [B, T, H, V] with [B, T, H] = {(b, t, h)} from q {q.shape}, "
            f"got {v.shape}"
        )
    dv = v.shape[3]
    for name, x in (("beta", beta), ("log_alpha", log_alpha)):
        if x is not None and x.shape != (b, t, h):
            raise ValueError(
                f"{name} must have shape [B, T, H] = {(b, t, h)} from q {q.shape}, got {x.shape}"
            )
    if initial_state is not None and initial_state.shape != (b, h, dk, dv):
        raise ValueError(
            f"initial_state must have shape [B, H, K, V] = {(b, h, dk, dv)} from q {q.shape} and "
            f"v {v.shape}, got {initial_state.shape}"
        )
    if resets is not None and resets.shape != (b, t):
        raise ValueError(
            f"resets must have shape [B, T] = {(b, t)} from q {q.shape}, got {resets.shape}"
        )
    for name, x in (
        ("q", q),
        ("k", k),
        ("v", v),
        ("beta", beta),
        ("log_alpha", log_alpha),
        ("initial_state", initial_state),
    ):
        if x is not None:
            _require_float(name, x)


def _check_chunk_size(chunk_size: object) -> int:
    # bool is an int subclass; chunk_size=True is a bug, not a chunk of one.
    if isinstance(chunk_size, bool) or not isinstance(chunk_size, int | np.integer):
        raise ValueError(f"chunk_size must be a positive integer, got {chunk_size!r}")
    if chunk_size < 1:
        raise ValueError(f"chunk_size must be a positive integer, got {chunk_size!r}")
    return int(chunk_size)


def _prepare(
    q: Array,
    k: Array,
    v: Array,
    beta: Array | None,
    log_alpha: Array | None,
    initial_state: Array | None,
    resets: Array | None,
) -> tuple:
    """Validate, then cast to the float32 working precision (resets to bool, state to zeros)."""
    q, k, v = jnp.asarray(q), jnp.asarray(k), jnp.asarray(v)
    beta = None if beta is None else jnp.asarray(beta)
    log_alpha = None if log_alpha is None else jnp.asarray(log_alpha)
    initial_state = None if initial_state is None else jnp.asarray(initial_state)
    resets = None if resets is None else jnp.asarray(resets)
    _validate(q, k, v, beta, log_alpha, initial_state, resets)
    b, _, h, dk = q.shape
    dv = v.shape[-1]

    def f32(x: Array | None) -> Array | None:
        return None if x is None else x.astype(jnp.float32)

    if initial_state is None:
        initial_state = jnp.zeros((b, h, dk, dv), jnp.float32)
    resets = None if resets is None else resets.astype(bool)
    return f32(q), f32(k), f32(v), f32(beta), f32(log_alpha), f32(initial_state), resets


# ----------------------------------------------------------------------------------------------
# The reference: a lax.scan over time
# ----------------------------------------------------------------------------------------------


@functools.partial(jax.jit, static_argnames=("delta", "out_dtype"))
def _recurrent(
    q: Array,
    k: Array,
    v: Array,
    beta: Array | None,
    log_alpha: Array | None,
    state: Array,
    resets: Array | None,
    *,
    delta: bool,
    out_dtype: jnp.dtype,
) -> tuple[Array, Array]:
    """One token at a time: reset, decay, remove (delta only), write, read. Inputs float32."""

    def time_major(x: Array | None) -> Array | None:
        return None if x is None else jnp.moveaxis(x, 1, 0)

    xs = tuple(map(time_major, (q, k, v, beta, log_alpha, resets)))

    def step(s: Array, x: tuple) -> tuple[Array, Array]:
        q_t, k_t, v_t, beta_t, log_alpha_t, reset_t = x
        if reset_t is not None:
            s = jnp.where(reset_t[:, None, None, None], 0.0, s)
        if log_alpha_t is not None:
            s = s * jnp.exp(log_alpha_t)[..., None, None]
        if delta:
            # S (I - beta k kᵀ) + beta k vᵀ = S + k uᵀ with u = beta (v - Sᵀk): one rank-1 update.
            u_t = beta_t[..., None] * (v_t - jnp.einsum("bhk,bhkv->bhv", k_t, s))
        else:
            u_t = v_t
        s = s + k_t[..., :, None] * u_t[..., None, :]
        return s, jnp.einsum("bhk,bhkv->bhv", q_t, s)

    state, o = jax.lax.scan(step, state, xs)
    return jnp.moveaxis(o, 0, 1).astype(out_dtype), state


def delta_rule_recurrent(
    q: Array,
    k: Array,
    v: Array,
    beta: Array,
    initial_state: Array | None = None,
    resets: Array | None = None,
) -> tuple[Array, Array]:
    """DeltaNet by a scan over time: (o [B, T, H, V] in v's dtype, final state [B, H, K, V] f32)."""
    args = _prepare(q, k, v, beta, None, initial_state, resets)
    return _recurrent(*args, delta=True, out_dtype=jnp.asarray(v).dtype)


def gated_delta_rule_recurrent(
    q: Array,
    k: Array,
    v: Array,
    beta: Array,
    log_alpha: Array,
    initial_state: Array | None = None,
    resets: Array | None = None,
) -> tuple[Array, Array]:
    """Gated DeltaNet by a scan over time (S_{t-1} scaled by exp(log_alpha_t) first): (o, state)."""
    args = _prepare(q, k, v, beta, log_alpha, initial_state, resets)
    return _recurrent(*args, delta=True, out_dtype=jnp.asarray(v).dtype)


def linear_attention_recurrent(
    q: Array,
    k: Array,
    v: Array,
    initial_state: Array | None = None,
    resets: Array | None = None,
) -> tuple[Array, Array]:
    """Linear attention (S_t = S_{t-1} + k_t v_tᵀ) by a scan over time: (o, final state)."""
    args = _prepare(q, k, v, None, None, initial_state, resets)
    return _recurrent(*args, delta=False, out_dtype=jnp.asarray(v).dtype)


# ----------------------------------------------------------------------------------------------
# The chunkwise-parallel form (machinery in networks/_chunk.py)
# ----------------------------------------------------------------------------------------------


def delta_rule_chunk(
    q: Array,
    k: Array,
    v: Array,
    beta: Array,
    initial_state: Array | None = None,
    resets: Array | None = None,
    chunk_size: int = 32,
) -> tuple[Array, Array]:
    """DeltaNet in chunkwise-parallel form (UT transform): (o [B, T, H, V], state [B, H, K, V])."""
    chunk_size = _check_chunk_size(chunk_size)
    args = _prepare(q, k, v, beta, None, initial_state, resets)
    return _chunk.chunk_rule(*args, chunk_size=chunk_size, out_dtype=jnp.asarray(v).dtype)


def gated_delta_rule_chunk(
    q: Array,
    k: Array,
    v: Array,
    beta: Array,
    log_alpha: Array,
    initial_state: Array | None = None,
    resets: Array | None = None,
    chunk_size: int = 32,
) -> tuple[Array, Array]:
    """Gated DeltaNet in chunkwise-parallel form (decay inside the chunk): (o, final state)."""
    chunk_size = _check_chunk_size(chunk_size)
    args = _prepare(q, k, v, beta, log_alpha, initial_state, resets)
    return _chunk.chunk_rule(*args, chunk_size=chunk_size, out_dtype=jnp.asarray(v).dtype)


def linear_attention_chunk(
    q: Array,
    k: Array,
    v: Array,
    initial_state: Array | None = None,
    resets: Array | None = None,
    chunk_size: int = 32,
) -> tuple[Array, Array]:
    """Linear attention in chunkwise-parallel form (no removal term): (o, final state)."""
    chunk_size = _check_chunk_size(chunk_size)
    args = _prepare(q, k, v, None, None, initial_state, resets)
    return _chunk.chunk_rule(*args, chunk_size=chunk_size, out_dtype=jnp.asarray(v).dtype)
