"""Chunkwise-parallel machinery shared by the delta rule, the gated delta rule and linear attention.

Derivation and the corrections to the paper's printed equations: docs/operators.md, section
"Delta-rule operators". In short, for one chunk of C tokens with incoming state S0 [K, V]
(fla layout), per-chunk decay matrix D[t, i] = prod_{i<j<=t} alpha_j on same-segment pairs i <= t:

    A   = I + strict_lower(diag(beta) (K Kᵀ ⊙ D))       (unit lower triangular, C x C)
    W   = A⁻¹ diag(beta ⊙ gamma) K,   Ũ = A⁻¹ diag(beta) V
    U   = Ũ - W S0                                       (the per-token "new values" u_t)
    O   = diag(gamma) Q S0 + (Q Kᵀ ⊙ D) U                (D includes the diagonal: o_t reads S_t)
    S_C = gamma_C S0 + (diag(kappa) K)ᵀ U                (kappa_i = D[C, i])

gamma_t is the decay from the chunk start to t (0 after a reset inside the chunk). Linear
attention is the same with A = I, beta = 1, W = 0. Everything except the state recursion
S_{n+1} = M_n S_n + B_n is batched over all chunks at once; only that recursion is a scan.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

Array = jax.Array

# The triangular inverse amplifies rounding; keep its products in true float32 even where the
# global matmul precision allows TF32 (it is a small share of the flops).
_HIGHEST = jax.lax.Precision.HIGHEST


def _strict_lower(a: Array) -> Array:
    c = a.shape[-1]
    return jnp.where(jnp.tri(c, c, -1, dtype=bool), a, 0.0)


def _doubling_masks(c: int) -> list[np.ndarray]:
    """For s = 1, 2, 4, ..., C/2: the entries below the s-blocks inside each diagonal 2s-block."""
    t, i = np.arange(c)[:, None], np.arange(c)[None, :]
    masks, s = [], 1
    while s < c:
        masks.append((t // (2 * s) == i // (2 * s)) & (t // s != i // s))
        s *= 2
    return masks


def _blockwise_unit_lower_inverse(low: Array) -> Array:
    """(I + low)⁻¹ for strictly lower-triangular low [..., C, C], C a power of two, by doubling.

    If X inverts the diagonal s-blocks of A = I + low and E holds the blocks of low just below
    them inside each 2s-block, then (XE)² = 0 and the 2s-block inverse is (I + XE)⁻¹X = X - XEX.
    That is the blockwise inverse [[X11, 0], [-X22 L21 X11, X22]] done as dense C x C matmuls:
    log2(C) - 1 levels of two matmuls (a few fusions, quick to compile), never powers of low.
    """
    c = low.shape[-1]
    x = jnp.broadcast_to(jnp.eye(c, dtype=low.dtype), low.shape)
    for level, mask in enumerate(_doubling_masks(c)):
        e = jnp.where(mask, low, 0.0)
        if level == 0:  # X = I on 1 x 1 blocks
            x = x - e
        else:
            x = x - jnp.matmul(jnp.matmul(x, e, precision=_HIGHEST), x, precision=_HIGHEST)
    return x


@jax.custom_jvp
def unit_lower_inverse(a: Array) -> Array:
    """(I + strict_lower(a))⁻¹ for a [..., C, C] (any C); only the strictly lower part is read."""
    c = a.shape[-1]
    p = 1 << max(c - 1, 0).bit_length()
    low = _strict_lower(a)
    if p != c:  # pad with identity rows/columns: the inverse's leading C x C block is unchanged
        low = jnp.pad(low, [(0, 0)] * (low.ndim - 2) + [(0, p - c), (0, p - c)])
    return _blockwise_unit_lower_inverse(low)[..., :c, :c]


@unit_lower_inverse.defjvp
def _unit_lower_inverse_jvp(primals: tuple[Array], tangents: tuple[Array]) -> tuple[Array, Array]:
    # d(A⁻¹) = -A⁻¹ dA A⁻¹: two matmuls instead of differentiating through every doubling level;
    # linear in da, so JAX transposes it for reverse mode (-X̄ᵀ... = -Xᵀ G Xᵀ, strictly lower).
    (a,), (da,) = primals, tangents
    x = unit_lower_inverse(a)
    dx = -jnp.matmul(jnp.matmul(x, _strict_lower(da), precision=_HIGHEST), x, precision=_HIGHEST)
    return x, dx


def _to_chunks(x: Array, n: int, c: int) -> Array:
    """[B, T, H, ...] (T = n c after padding) -> [B, H, n, c, ...]."""
    b, _, h, *rest = x.shape
    x = x.reshape(b, n, c, h, *rest)
    return jnp.moveaxis(x, 3, 1)


def _from_chunks(x: Array) -> Array:
    """[B, H, n, c, ...] -> [B, n c, H, ...]."""
    b, h, n, c, *rest = x.shape
    return jnp.moveaxis(x, 1, 3).reshape(b, n * c, h, *rest)


def _pad_time(x: Array | None, pad: int) -> Array | None:
    # Padded tokens have k = 0, beta = 0, v = 0, log_alpha = 0, no reset: they leave S unchanged.
    if x is None or pad == 0:
        return x
    return jnp.pad(x, [(0, 0), (0, pad)] + [(0, 0)] * (x.ndim - 2))


def _decays(
    log_alpha: Array | None, resets: Array | None, shape: tuple[int, ...]
) -> tuple[Array, Array, Array, Array]:
    """Per-chunk decay factors, segments (resets) folded in as zeros.

    Returns (d [.., C, C], gamma [.., C], kappa [.., C], sigma [..]) over [B, H or 1, N]:
    d[t, i] = decay from i's write to t's read (i <= t, same segment), gamma[t] = decay of the
    incoming state at t, kappa[i] = decay of i's write to the chunk end, sigma = gamma[C-1].
    """
    b, n, c = shape
    causal = jnp.tri(c, c, dtype=bool)
    if resets is None:
        visible = jnp.broadcast_to(causal, (b, 1, n, c, c))
        sees_state = jnp.ones((b, 1, n, c), bool)
        to_end = sees_state
    else:
        # A reset at t starts segment seg_t; tokens of a later segment see neither the earlier
        # tokens of the chunk nor the incoming state, and only the last segment reaches S_C.
        seg = jnp.cumsum(resets, axis=-1)[:, None]  # [B, 1, N, C]
        visible = causal & (seg[..., :, None] == seg[..., None, :])
        sees_state = seg == 0
        to_end = seg == seg[..., -1:]
    if log_alpha is None:
        f = lambda m: m.astype(jnp.float32)
        return f(visible), f(sees_state), f(to_end), f(sees_state[..., -1])
    g = jnp.cumsum(log_alpha, axis=-1)  # [B, H, N, C]: log decay from the chunk start
    # Mask before exp: entries above the diagonal have g_t - g_i >= 0 and may overflow.
    diff = jnp.where(visible, g[..., :, None] - g[..., None, :], 0.0)
    d = jnp.where(visible, jnp.exp(diff), 0.0)
    gamma = jnp.where(sees_state, jnp.exp(g), 0.0)
    kappa = jnp.where(to_end, jnp.exp(jnp.where(to_end, g[..., -1:] - g, 0.0)), 0.0)
    return d, gamma, kappa, gamma[..., -1]


@functools.partial(jax.jit, static_argnames=("chunk_size", "out_dtype"))
def chunk_rule(
    q: Array,
    k: Array,
    v: Array,
    beta: Array | None,
    log_alpha: Array | None,
    state: Array,
    resets: Array | None,
    *,
    chunk_size: int,
    out_dtype: jnp.dtype,
) -> tuple[Array, Array]:
    """Chunkwise form of all three rules (beta None: linear attention; log_alpha None: no gate).

    q, k [B, T, H, K], v [B, T, H, V], beta/log_alpha [B, T, H], state [B, H, K, V], resets [B, T];
    all float32 (resets bool). Returns (o [B, T, H, V] in out_dtype, final state float32).
    """
    b, t, h, dk = q.shape
    c = chunk_size
    n = -(-t // c)
    pad = n * c - t
    q, k, v, beta, log_alpha, resets = (
        _pad_time(x, pad) for x in (q, k, v, beta, log_alpha, resets)
    )
    q, k, v = (_to_chunks(x, n, c) for x in (q, k, v))  # [B, H, N, C, K|V]
    beta, log_alpha = (None if x is None else _to_chunks(x, n, c) for x in (beta, log_alpha))
    resets = None if resets is None else resets.reshape(b, n, c)
    d, gamma, kappa, sigma = _decays(log_alpha, resets, (b, n, c))

    kd = kappa[..., None] * k  # each write as it reaches the chunk end
    if beta is not None:
        a = beta[..., :, None] * jnp.einsum("...ck,...dk->...cd", k, k) * d
        tinv = unit_lower_inverse(a)
        w = jnp.einsum("...cd,...dk->...ck", tinv, (beta * gamma)[..., None] * k)
        u_tilde = jnp.einsum("...cd,...dv->...cv", tinv, beta[..., None] * v)
        # S_{n+1} = (sigma I - KdᵀW) S_n + KdᵀŨ: the state recursion as one K x K map per chunk.
        m = sigma[..., None, None] * jnp.eye(dk, dtype=q.dtype) - jnp.einsum(
            "...ck,...cj->...kj", kd, w
        )
        bias = jnp.einsum("...ck,...cv->...kv", kd, u_tilde)
    else:
        m = jnp.broadcast_to(sigma[..., None, None], (*kd.shape[:3], 1, 1))
        bias = jnp.einsum("...ck,...cv->...kv", kd, v)

    def carry(s: Array, x: tuple[Array, Array]) -> tuple[Array, Array]:
        m_n, b_n = x
        s_next = (m_n @ s if beta is not None else m_n * s) + b_n
        return s_next, s

    # Scan over chunks only; the states entering each chunk come out stacked [N, B, H, K, V].
    state, s_in = jax.lax.scan(carry, state, (jnp.moveaxis(m, 2, 0), jnp.moveaxis(bias, 2, 0)))
    s_in = jnp.moveaxis(s_in, 0, 2)  # [B, H, N, K, V]

    u = v if beta is None else u_tilde - jnp.einsum("...ck,...kv->...cv", w, s_in)
    attn = jnp.einsum("...ck,...dk->...cd", q, k) * d
    o = gamma[..., None] * jnp.einsum("...ck,...kv->...cv", q, s_in) + jnp.einsum(
        "...cd,...dv->...cv", attn, u
    )
    return _from_chunks(o)[:, :t].astype(out_dtype), state
