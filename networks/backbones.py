"""The estimator's sequence models behind one interface: DeltaNet (the method), Gated DeltaNet,
linear attention, stacked LSTM and Transformer-XL.

    backbone = make_backbone(BackboneConfig(kind="deltanet"))
    params = backbone.init(rng, x_example)                      # x_example [B, D]
    state = backbone.initial_state(B)                           # constant size, batch on axis 0
    state, y_t = backbone.step(params, state, x_t, reset_t)     # one control step
    state, ys = backbone.sequence(params, state, xs, resets)    # a window [B, T, D]

`reset` marks the first step of a new episode: the state is cleared *before* that step. Running
`step` over a window equals `sequence` on it (outputs, final state, gradients). No backbone stops
gradients itself: the trainer detaches the carried state at a window boundary (for Transformer-XL
this detach is what makes the cached memory "stop-gradient", as in Dai et al.).
Every state leaf has the batch on axis 0, so minibatching over environments slices all of them.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from networks.layers import (
    MIXER_KINDS,
    DeltaBlock,
    LSTMLayer,
    RMSNorm,
    TransformerXLBlock,
)

Array = jax.Array
State = Any
Params = Any
LSTMState = tuple[tuple[Array, Array], ...]
TXLState = dict[str, Array]

BACKBONES: tuple[str, ...] = (
    "deltanet",
    "gated_deltanet",
    "linear_attention",
    "lstm",
    "transformer_xl",
)


@dataclasses.dataclass(frozen=True)
class BackboneConfig:
    """Sizes of the sequence model. Defaults are the paper preset.

    d_model 128, 2 layers, 4 heads of 32 (state 4 x 32 x 32 per layer, 32 KiB in all), SwiGLU 384:
    about 0.43 M parameters, the size of the 256-unit LSTM that legged-robot RL usually uses
    (rsl_rl's default), so the matched LSTM baseline is a familiar one; small enough that the
    estimator + actor step stays far below 2 ms on one CPU core.
    `lstm_hidden` / `txl_ffn_hidden` = None: sized so the LSTM / Transformer-XL match the DeltaNet
    parameter count (see `matched_lstm_hidden`, `matched_txl_ffn_hidden`).
    """

    kind: str = "deltanet"
    d_model: int = 128
    num_layers: int = 2
    num_heads: int = 4
    ffn_hidden: int = 384
    chunk_size: int = 32  # delta family: the chunkwise form's chunk length in `sequence`
    lstm_layers: int = 2
    lstm_hidden: int | None = None
    txl_window: int = 240  # memory steps each query attends to besides itself (paper: 240)
    txl_ffn_hidden: int | None = None

    def __post_init__(self) -> None:
        if self.kind not in BACKBONES:
            raise ValueError(f"BackboneConfig.kind must be one of {BACKBONES}, got {self.kind!r}")
        for name in ("d_model", "num_layers", "num_heads", "ffn_hidden", "chunk_size"):
            _check_positive(name, getattr(self, name))
        for name in ("lstm_layers", "txl_window"):
            _check_positive(name, getattr(self, name))
        for name in ("lstm_hidden", "txl_ffn_hidden"):
            if getattr(self, name) is not None:
                _check_positive(name, getattr(self, name))
        if self.d_model % self.num_heads:
            raise ValueError(
                f"BackboneConfig.d_model={self.d_model} must be divisible by num_heads={self.num_heads}"
            )
        if self.kind == "transformer_xl" and (self.d_model // self.num_heads) % 2:
            raise ValueError(
                f"BackboneConfig.d_model={self.d_model}: Transformer-XL needs an even d_model"
            )

    @property
    def head_dim(self) -> int:
        """Per-head key/value width K = V = d_model / num_heads."""
        return self.d_model // self.num_heads


def _check_positive(name: str, value: object) -> None:
    if not isinstance(value, int) or isinstance(value, bool) or value <= 0:
        raise ValueError(f"BackboneConfig.{name} must be a positive int, got {value!r}")


def tiny_config(kind: str = "deltanet") -> BackboneConfig:
    """CPU/test preset: d_model 32, 1 layer, 2 heads (2 LSTM layers), Transformer-XL window 6."""
    return BackboneConfig(
        kind=kind,
        d_model=32,
        num_layers=1,
        num_heads=2,
        ffn_hidden=64,
        chunk_size=4,
        lstm_layers=2,
        txl_window=6,
    )


# ----------------------------------------------------------------------------------------------
# Parameter matching (closed forms; tests/test_backbones.py checks them against real counts)
# ----------------------------------------------------------------------------------------------


def deltanet_param_count(cfg: BackboneConfig) -> int:
    """Parameters of the DeltaNet stack: per layer 2 norms + q,k,v,o + beta + o_norm + SwiGLU; final norm."""
    d, h, f = cfg.d_model, cfg.num_heads, cfg.ffn_hidden
    per_layer = 2 * d + 4 * d * d + (d * h + h) + cfg.head_dim + 3 * d * f
    return cfg.num_layers * per_layer + d


def matched_lstm_hidden(cfg: BackboneConfig) -> int:
    """LSTM width whose stack (cfg.lstm_layers, output projection to d_model) matches DeltaNet's count.

    Count(n) = 4n(D + n + 1) + (L - 1) 4n(2n + 1) + nD + D  (fused gates; projection n -> D).
    """
    if cfg.lstm_hidden is not None:
        return cfg.lstm_hidden
    d, layers = cfg.d_model, cfg.lstm_layers
    a = 4 + 8 * (layers - 1)
    b = 5 * d + 4 * layers
    c = d - deltanet_param_count(cfg)
    return max(1, round((-b + math.sqrt(b * b - 4 * a * c)) / (2 * a)))


def matched_txl_ffn_hidden(cfg: BackboneConfig) -> int:
    """Transformer-XL FFN width matching DeltaNet's count (it spends D^2 + 2D per layer on W_R, u, v)."""
    if cfg.txl_ffn_hidden is not None:
        return cfg.txl_ffn_hidden
    d = cfg.d_model
    fixed = cfg.num_layers * (4 * d + 5 * d * d) + d
    return max(1, round((deltanet_param_count(cfg) - fixed) / (3 * d * cfg.num_layers)))


# ----------------------------------------------------------------------------------------------
# The linen modules: `step` (x_t [B, D]) and `sequence` (xs [B, T, D]) on one set of weights
# ----------------------------------------------------------------------------------------------


class DeltaStack(nn.Module):
    """L DeltaNet-Transformer blocks + final RMSNorm; state: one [B, H, K, V] per layer."""

    cfg: BackboneConfig

    def setup(self) -> None:
        c = self.cfg
        self.blocks = [
            DeltaBlock(c.num_heads, c.ffn_hidden, c.kind, c.chunk_size, name=f"block_{i}")
            for i in range(c.num_layers)
        ]
        self.final_norm = RMSNorm()

    @nn.nowrap
    def initial_state(self, batch: int) -> tuple[Array, ...]:
        c = self.cfg
        shape = (batch, c.num_heads, c.head_dim, c.head_dim)
        return tuple(jnp.zeros(shape, jnp.float32) for _ in range(c.num_layers))

    def _run(self, state: tuple[Array, ...], xs: Array, resets: Array, chunked: bool):
        new_state = []
        for block, s in zip(self.blocks, state, strict=True):
            xs, s = block(xs, s, resets, chunked)
            new_state.append(s)
        return tuple(new_state), self.final_norm(xs)

    def step(
        self, state: tuple[Array, ...], x: Array, reset: Array
    ) -> tuple[tuple[Array, ...], Array]:
        state, ys = self._run(state, x[:, None], reset[:, None], chunked=False)
        return state, ys[:, 0]

    def sequence(
        self, state: tuple[Array, ...], xs: Array, resets: Array
    ) -> tuple[tuple[Array, ...], Array]:
        return self._run(state, xs, resets, chunked=True)


class LSTMStack(nn.Module):
    """Stacked LSTM, then a linear map hidden -> d_model; state: ((c, h) [B, n]) per layer."""

    cfg: BackboneConfig

    def setup(self) -> None:
        n = matched_lstm_hidden(self.cfg)
        self.layers = [LSTMLayer(n, name=f"lstm_{i}") for i in range(self.cfg.lstm_layers)]
        self.out = nn.Dense(self.cfg.d_model)

    @nn.nowrap
    def initial_state(self, batch: int) -> LSTMState:
        n = matched_lstm_hidden(self.cfg)
        zeros = lambda: jnp.zeros((batch, n), jnp.float32)
        return tuple((zeros(), zeros()) for _ in range(self.cfg.lstm_layers))

    def sequence(self, state: LSTMState, xs: Array, resets: Array) -> tuple[LSTMState, Array]:
        new_state = []
        for layer, carry in zip(self.layers, state, strict=True):
            carry, xs = layer(xs, carry, resets)
            new_state.append(carry)
        return tuple(new_state), self.out(xs)

    def step(self, state: LSTMState, x: Array, reset: Array) -> tuple[LSTMState, Array]:
        state, ys = self.sequence(state, x[:, None], reset[:, None])
        return state, ys[:, 0]


class TransformerXLStack(nn.Module):
    """Transformer-XL with a memory of each layer's inputs over the last `txl_window` steps.

    State: {"memory": [B, L, W, D] ring buffer, "valid": bool [B, W] (slot written in the current
    episode), "index": int32 [B] (next slot to write = oldest entry)}. A query attends to itself
    and to the W steps before it (memory and/or the current segment), never across a reset.
    """

    cfg: BackboneConfig

    def setup(self) -> None:
        c = self.cfg
        ffn = matched_txl_ffn_hidden(c)
        self.blocks = [
            TransformerXLBlock(c.num_heads, ffn, c.txl_window, name=f"block_{i}")
            for i in range(c.num_layers)
        ]
        self.final_norm = RMSNorm()

    @nn.nowrap
    def initial_state(self, batch: int) -> dict[str, Array]:
        c = self.cfg
        w = c.txl_window
        return {
            "memory": jnp.zeros((batch, c.num_layers, w, c.d_model), jnp.float32),
            "valid": jnp.zeros((batch, w), bool),
            "index": jnp.zeros((batch,), jnp.int32),
        }

    def step(self, state: TXLState, x: Array, reset: Array) -> tuple[TXLState, Array]:
        w = self.cfg.txl_window
        valid = state["valid"] & ~reset[:, None]
        index = state["index"]
        # Slot s was written (index - 1 - s) mod W + 1 steps ago; the current token is distance 0.
        ago = (index[:, None] - 1 - jnp.arange(w)[None, :]) % w + 1
        dist = jnp.concatenate([ago, jnp.zeros_like(index)[:, None]], axis=1)[:, None, :]
        mask = jnp.concatenate([valid, jnp.ones_like(valid[:, :1])], axis=1)[:, None, :]
        h = x[:, None].astype(jnp.float32)
        inputs = []
        for layer, block in enumerate(self.blocks):
            inputs.append(h[:, 0])
            h = block(h, state["memory"][:, layer], dist, mask)
        write = lambda mem, new, i: mem.at[:, i].set(new)
        memory = jax.vmap(write)(state["memory"], jnp.stack(inputs, axis=1), index)
        valid = jax.vmap(lambda v, i: v.at[i].set(True))(valid, index)
        new_state = {"memory": memory, "valid": valid, "index": (index + 1) % w}
        return new_state, self.final_norm(h[:, 0])

    def sequence(self, state: TXLState, xs: Array, resets: Array) -> tuple[TXLState, Array]:
        w, t = self.cfg.txl_window, xs.shape[1]
        index = state["index"]
        # Ring -> time order (oldest first): linear position m sits in slot (index + m) mod W.
        order = (index[:, None] + jnp.arange(w)[None, :]) % w
        memory = jnp.take_along_axis(state["memory"], order[:, None, :, None], axis=2)
        mem_valid = jnp.take_along_axis(state["valid"], order, axis=1)

        # Query i (segment position) vs key position p in [-W, T): distance i - p, window [0, W].
        key_pos = np.concatenate([np.arange(-w, 0), np.arange(t)])
        dist_np = np.arange(t)[:, None] - key_pos[None, :]
        dist = jnp.asarray(dist_np)[None]
        in_window = jnp.asarray((dist_np >= 0) & (dist_np <= w))[None]
        episode = jnp.cumsum(resets.astype(jnp.int32), axis=1)  # [B, T]: resets seen so far
        key_episode = jnp.concatenate([jnp.zeros_like(episode[:, :1]).repeat(w, 1), episode], 1)
        key_valid = jnp.concatenate([mem_valid, jnp.ones_like(resets)], axis=1)
        mask = in_window & (episode[:, :, None] == key_episode[:, None, :]) & key_valid[:, None, :]

        h = xs.astype(jnp.float32)
        new_memory = []
        for layer, block in enumerate(self.blocks):
            new_memory.append(jnp.concatenate([memory[:, layer], h], axis=1)[:, -w:])
            h = block(h, memory[:, layer], dist, mask)

        last = episode[:, -1:]
        keep = jnp.concatenate([mem_valid & (last == 0), episode == last], axis=1)[:, -w:]
        new_index = (index + t) % w
        # Time order -> ring: slot s holds linear position (s - new_index) mod W.
        back = (jnp.arange(w)[None, :] - new_index[:, None]) % w
        memory = jnp.take_along_axis(jnp.stack(new_memory, 1), back[:, None, :, None], axis=2)
        new_state = {
            "memory": memory,
            "valid": jnp.take_along_axis(keep, back, axis=1),
            "index": new_index,
        }
        return new_state, self.final_norm(h)


def make_core(cfg: BackboneConfig) -> nn.Module:
    """The linen module of a backbone (for embedding in a larger module, e.g. the estimator)."""
    if cfg.kind in MIXER_KINDS:
        return DeltaStack(cfg)
    if cfg.kind == "lstm":
        return LSTMStack(cfg)
    return TransformerXLStack(cfg)


class Backbone:
    """A backbone behind the common interface (a thin wrapper around its linen module)."""

    def __init__(self, cfg: BackboneConfig) -> None:
        self.cfg = cfg
        self.module = make_core(cfg)

    def init(self, rng: Array, x_example: Array) -> Params:
        """Parameters (a linen variables dict) from an example step input x [B, D]."""
        batch = x_example.shape[0]
        resets = jnp.zeros((batch,), bool)
        # Jitted: eager init dispatches (and compiles) every small op one by one.
        init = jax.jit(functools.partial(self.module.init, method=self.module.step))
        return init(rng, self.initial_state(batch), x_example, resets)

    def initial_state(self, batch: int) -> State:
        """The zero state for `batch` environments (a pytree of fixed size, batch on axis 0)."""
        return self.module.initial_state(batch)

    def step(self, params: Params, state: State, x_t: Array, reset_t: Array) -> tuple[State, Array]:
        """One control step: x_t [B, D], reset_t bool [B] -> (state, y_t [B, D])."""
        return self.module.apply(params, state, x_t, reset_t, method=self.module.step)

    def sequence(
        self, params: Params, state: State, xs: Array, resets: Array
    ) -> tuple[State, Array]:
        """A window: xs [B, T, D], resets bool [B, T] -> (final state, ys [B, T, D])."""
        return self.module.apply(params, state, xs, resets, method=self.module.sequence)

    def state_bytes(self, batch: int = 1) -> int:
        """Bytes of recurrent state for `batch` environments."""
        leaves = jax.tree.leaves(jax.eval_shape(functools.partial(self.initial_state, batch)))
        return sum(int(np.prod(x.shape)) * x.dtype.itemsize for x in leaves)


def make_backbone(cfg: BackboneConfig) -> Backbone:
    """The backbone that `cfg.kind` names."""
    return Backbone(cfg)
