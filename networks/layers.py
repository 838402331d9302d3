"""Layers shared by the backbones: RMSNorm, SwiGLU, the delta-rule mixer and block, the LSTM layer,
Transformer-XL's relative-position attention block.

Shapes: `B` batch, `T` time, `D` model width, `H` heads, `K = V = D / H` head width. Every layer
works on `[B, T, D]`; a control step is the `T = 1` case, so `step` and `sequence` share weights
and code paths. Recurrent state is float32 whatever the activation dtype.
"""

from __future__ import annotations

import math
from typing import Literal

import flax.linen as nn
import jax
import jax.numpy as jnp

from networks import deltanet

Array = jax.Array
MixerKind = Literal["deltanet", "gated_deltanet", "linear_attention"]
MIXER_KINDS: tuple[str, ...] = ("deltanet", "gated_deltanet", "linear_attention")

# Masked attention logits: finite (so 0 * -inf never produces NaN in the backward pass) and far
# below any real logit, so exp() underflows to exactly 0.
_MASKED_LOGIT = -1e30


def l2_normalize(x: Array, eps: float = 1e-6) -> Array:
    """Unit L2 norm along the last axis, computed in float32 (fla's habit: bf16 norms drift)."""
    x = x.astype(jnp.float32)
    return x * jax.lax.rsqrt(jnp.sum(x * x, axis=-1, keepdims=True) + eps)


class RMSNorm(nn.Module):
    """RMSNorm over the last axis with a learned scale (computed in float32, returned in x's dtype)."""

    eps: float = 1e-6

    @nn.compact
    def __call__(self, x: Array) -> Array:
        scale = self.param("scale", nn.initializers.ones, (x.shape[-1],), jnp.float32)
        x32 = x.astype(jnp.float32)
        y = x32 * jax.lax.rsqrt(jnp.mean(x32 * x32, axis=-1, keepdims=True) + self.eps)
        return (y * scale).astype(x.dtype)


class SwiGLU(nn.Module):
    """LLaMA feed-forward: down(silu(gate(x)) * up(x)), hidden width `hidden`, no biases."""

    hidden: int

    @nn.compact
    def __call__(self, x: Array) -> Array:
        gate = nn.Dense(self.hidden, use_bias=False, name="gate")(x)
        up = nn.Dense(self.hidden, use_bias=False, name="up")(x)
        return nn.Dense(x.shape[-1], use_bias=False, name="down")(nn.silu(gate) * up)


def _inverse_softplus(x: Array) -> Array:
    return x + jnp.log(-jnp.expm1(-x))


def _dt_bias_init(key: Array, shape: tuple[int, ...], dtype: jnp.dtype = jnp.float32) -> Array:
    """Mamba2's dt bias: softplus(dt_bias) log-uniform in [1e-3, 1e-1]."""
    log_dt = jax.random.uniform(key, shape, minval=math.log(1e-3), maxval=math.log(1e-1))
    return _inverse_softplus(jnp.exp(log_dt)).astype(dtype)


def _a_log_init(key: Array, shape: tuple[int, ...], dtype: jnp.dtype = jnp.float32) -> Array:
    """Mamba2's A: log of a per-head rate uniform in [1, 16]."""
    return jnp.log(jax.random.uniform(key, shape, minval=1.0, maxval=16.0)).astype(dtype)


class DeltaMixer(nn.Module):
    """The DeltaNet mixer (paper Sec. III-B): q, k = L2norm(SiLU(W x)), v = W x, beta = sigmoid(w x)
    per head, the delta rule per head, RMSNorm on the read-out, output projection.

    `kind` selects the family member: "deltanet" (the method), "gated_deltanet" (Mamba2 decay
    log alpha = -exp(A_log) softplus(a(x) + dt_bias)), "linear_attention" (additive, no beta).
    Sows `beta_values` [B, T, H], `keys` [B, T, H, K] and, for the gated kind, `log_alpha_values` [B, T, H] into
    the "intermediates" collection, so tests inspect the real layer.
    """

    num_heads: int
    kind: MixerKind = "deltanet"
    chunk_size: int = 32

    @nn.compact
    def __call__(self, x: Array, state: Array, resets: Array, chunked: bool) -> tuple[Array, Array]:
        """x [B, T, D] (already normalised), state [B, H, K, V], resets [B, T] -> (y, state)."""
        b, t, d = x.shape
        h = self.num_heads
        dense = lambda n, name: nn.Dense(n, use_bias=False, name=name)
        q = l2_normalize(nn.silu(dense(d, "q")(x)).reshape(b, t, h, d // h))
        k = l2_normalize(nn.silu(dense(d, "k")(x)).reshape(b, t, h, d // h))
        v = dense(d, "v")(x).reshape(b, t, h, d // h)
        self.sow("intermediates", "keys", k)

        if self.kind == "linear_attention":
            op = deltanet.linear_attention_chunk if chunked else deltanet.linear_attention_recurrent
            extra: tuple[Array, ...] = ()
        else:
            beta = nn.sigmoid(nn.Dense(h, name="beta")(x).astype(jnp.float32))
            self.sow("intermediates", "beta_values", beta)
            if self.kind == "deltanet":
                op = deltanet.delta_rule_chunk if chunked else deltanet.delta_rule_recurrent
                extra = (beta,)
            elif self.kind == "gated_deltanet":
                a_log = self.param("A_log", _a_log_init, (h,))
                dt_bias = self.param("dt_bias", _dt_bias_init, (h,))
                a = nn.Dense(h, name="a")(x).astype(jnp.float32)
                log_alpha = -jnp.exp(a_log) * nn.softplus(a + dt_bias)
                self.sow("intermediates", "log_alpha_values", log_alpha)
                op = (
                    deltanet.gated_delta_rule_chunk
                    if chunked
                    else deltanet.gated_delta_rule_recurrent
                )
                extra = (beta, log_alpha)
            else:
                raise ValueError(f"DeltaMixer.kind must be one of {MIXER_KINDS}, got {self.kind!r}")

        kwargs = {"chunk_size": self.chunk_size} if chunked else {}
        o, state = op(q, k, v, *extra, initial_state=state, resets=resets, **kwargs)
        # Per-head RMSNorm on the read-out (shared scale over heads, as fla's o_norm): the state's
        # read-out grows with how much was written, the norm keeps the residual stream's scale.
        o = RMSNorm(name="o_norm")(o).reshape(b, t, d)
        return dense(d, "o")(o), state


class DeltaBlock(nn.Module):
    """LLaMA-style block with the mixer in place of attention: x + mixer(RMSNorm x), then
    x + SwiGLU(RMSNorm x)."""

    num_heads: int
    ffn_hidden: int
    kind: MixerKind = "deltanet"
    chunk_size: int = 32

    @nn.compact
    def __call__(self, x: Array, state: Array, resets: Array, chunked: bool) -> tuple[Array, Array]:
        """x [B, T, D], state [B, H, K, V], resets [B, T] -> (x [B, T, D], state)."""
        mixer = DeltaMixer(self.num_heads, self.kind, self.chunk_size, name="mixer")
        dx, state = mixer(RMSNorm(name="attn_norm")(x), state, resets, chunked)
        x = x + dx
        x = x + SwiGLU(self.ffn_hidden, name="ffn")(RMSNorm(name="ffn_norm")(x))
        return x, state


class LSTMLayer(nn.Module):
    """One LSTM layer over a sequence: the input projection runs as one matmul over [B, T], only
    the recurrent part is scanned. Carry (c, h), each [B, hidden], zeroed where resets is True."""

    hidden: int

    @nn.compact
    def __call__(
        self, xs: Array, carry: tuple[Array, Array], resets: Array
    ) -> tuple[tuple[Array, Array], Array]:
        """xs [B, T, D_in], carry (c, h) [B, hidden], resets [B, T] -> (carry, hs [B, T, hidden])."""
        n = self.hidden
        w_x = self.param("w_x", nn.initializers.lecun_normal(), (xs.shape[-1], 4 * n))
        w_h = self.param("w_h", nn.initializers.orthogonal(), (n, 4 * n))
        # Forget-gate bias 1 (Jozefowicz et al. 2015): remember by default at initialisation.
        bias_init = lambda key, shape: jnp.zeros(shape).at[n : 2 * n].set(1.0)
        bias = self.param("bias", bias_init, (4 * n,))
        gx = jnp.einsum("btd,dg->btg", xs.astype(jnp.float32), w_x) + bias

        def cell(carry: tuple[Array, Array], inp: tuple[Array, Array]):
            c, h = carry
            g, reset = inp
            keep = (~reset)[:, None].astype(jnp.float32)
            c, h = c * keep, h * keep
            i, f, u, o = jnp.split(g + h @ w_h, 4, axis=-1)
            c = nn.sigmoid(f) * c + nn.sigmoid(i) * jnp.tanh(u)
            h = nn.sigmoid(o) * jnp.tanh(c)
            return (c, h), h

        carry, hs = jax.lax.scan(cell, carry, (jnp.swapaxes(gx, 0, 1), jnp.swapaxes(resets, 0, 1)))
        return carry, jnp.swapaxes(hs, 0, 1)


def sinusoid_embedding(positions: Array, dim: int) -> Array:
    """Transformer-XL's relative position embedding R: [sin(p w), cos(p w)], positions [N] -> [N, dim]."""
    inv_freq = 1.0 / (10000.0 ** (jnp.arange(0, dim, 2, dtype=jnp.float32) / dim))
    angles = positions.astype(jnp.float32)[:, None] * inv_freq[None, :]
    return jnp.concatenate([jnp.sin(angles), jnp.cos(angles)], axis=-1)


class RelativeAttention(nn.Module):
    """Transformer-XL attention (Dai et al. 2019, Sec. 3.3): logits (q_i + u).k_j + (q_i + v).W_R R_{i-j}.

    Distances run 0..`max_distance`; the caller supplies each query-key distance and a validity
    mask (window, episode boundaries, causality), so the same layer serves step and sequence.
    """

    num_heads: int
    max_distance: int

    @nn.compact
    def __call__(self, xq: Array, xkv: Array, dist: Array, mask: Array) -> Array:
        """xq [B, Tq, D], xkv [B, Tk, D], dist int [B|1, Tq, Tk], mask bool [B|1, Tq, Tk] -> [B, Tq, D]."""
        b, tq, d = xq.shape
        h, dh = self.num_heads, d // self.num_heads
        dense = lambda name: nn.Dense(d, use_bias=False, name=name)
        q = dense("q")(xq).reshape(b, tq, h, dh)
        k = dense("k")(xkv).reshape(b, -1, h, dh)
        v = dense("v")(xkv).reshape(b, -1, h, dh)
        u_bias = self.param("u_bias", nn.initializers.zeros, (h, dh))
        v_bias = self.param("v_bias", nn.initializers.zeros, (h, dh))
        rel = sinusoid_embedding(jnp.arange(self.max_distance + 1), d)
        r = dense("r")(rel).reshape(-1, h, dh)  # [P, H, dh], P = max_distance + 1

        content = jnp.einsum("bqhd,bkhd->bhqk", q + u_bias, k)
        by_distance = jnp.einsum("bqhd,phd->bhqp", q + v_bias, r)  # [B, H, Tq, P]
        idx = jnp.clip(dist, 0, self.max_distance)[:, None]  # [B|1, 1, Tq, Tk]
        idx = jnp.broadcast_to(idx, (b, h, *idx.shape[2:]))
        position = jnp.take_along_axis(by_distance, idx, axis=-1)
        logits = (content + position) / math.sqrt(dh)
        logits = jnp.where(mask[:, None], logits, _MASKED_LOGIT)
        probs = jax.nn.softmax(logits, axis=-1)
        o = jnp.einsum("bhqk,bkhd->bqhd", probs, v).reshape(b, tq, d)
        return dense("o")(o)


class TransformerXLBlock(nn.Module):
    """Pre-norm Transformer-XL block with a SwiGLU FFN (the delta block with attention back in).

    The memory holds each layer's *input* at earlier steps; it is normalised with the same
    RMSNorm as the current tokens, as in pre-norm Transformer-XL variants used in RL (GTrXL).
    """

    num_heads: int
    ffn_hidden: int
    max_distance: int

    @nn.compact
    def __call__(self, x: Array, memory: Array, dist: Array, mask: Array) -> Array:
        """x [B, T, D], memory [B, M, D] (keys = [memory, x]), dist/mask [B|1, T, M + T] -> [B, T, D]."""
        norm = RMSNorm(name="attn_norm")
        kv = norm(jnp.concatenate([memory, x], axis=1))
        xq = kv[:, memory.shape[1] :]
        attn = RelativeAttention(self.num_heads, self.max_distance, name="attn")
        x = x + attn(xq, kv, dist, mask)
        return x + SwiGLU(self.ffn_hidden, name="ffn")(RMSNorm(name="ffn_norm")(x))
