"""The estimator (paper Sec. III-B): depth CNN and proprioception MLP -> token -> backbone -> heads.

    estimator = Estimator(EstimatorConfig())
    params = estimator.init(rng, obs_t)                    # obs_t: the env's batched obs dict [B, ...]
    state = estimator.initial_state(B)
    state, out = estimator.step(params, state, obs_t, reset_t)         # out.map [B, H_m, W_m]
    state, out = estimator.sequence(params, state, obs_window, resets)  # out.map [B, T, H_m, W_m]

Only `proprio` [.., D_o], `depth` [.., H_d, W_d] (metres) and `depth_age` [..] (seconds since the
frame was taken) are read; `privileged` never is. The frame refreshes at 10 Hz while the estimator
runs at 50 Hz, so the depth encoder receives the frame's age next to its image features: the same
frame seen 0.02 s and 0.08 s after capture means different things for a moving robot.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Callable, Mapping, Sequence
from typing import Any, NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp

from networks.backbones import BackboneConfig, make_core
from networks.backbones import tiny_config as tiny_backbone_config

Array = jax.Array
Params = Any
State = Any

# The deployable observation keys the estimator may read (never "privileged").
OBS_KEYS: tuple[str, ...] = ("proprio", "depth", "depth_age")
# Optional keys of a deduplicated window for `sequence` (the camera refreshes every few steps):
# obs["depth"] then holds the unique frames [B, F, H_d, W_d]; step t of env b sees frame
# obs[FRAME_INDEX][b, t] (int32 [B, T]), or an all-zero frame where obs[FRAME_BLANK][b, t].
FRAME_INDEX = "depth_frame_index"
FRAME_BLANK = "depth_frame_blank"


def _default_map_shape() -> tuple[int, int]:
    from envs.elevation import MapConfig, map_shape

    return map_shape(MapConfig())


@dataclasses.dataclass(frozen=True)
class EstimatorConfig:
    """Estimator sizes; defaults are the paper preset (token = 96 depth + 32 proprio = d_model 128).

    map_shape (H_m, W_m) must equal the env's `map_shape(MapConfig)` (default: computed from it).
    cnn_chunk: frames per depth-CNN pass in `sequence`, each pass rematerialised in the backward
    pass, so activation memory is bounded by one chunk (4096 envs x 320 steps = 1.3 M frames would
    otherwise keep ~64 GB of first-layer activations); 0 = all frames in one pass.
    """

    backbone: BackboneConfig = dataclasses.field(default_factory=BackboneConfig)
    cnn_channels: tuple[int, ...] = (16, 32, 32)
    cnn_kernels: tuple[int, ...] = (5, 3, 3)
    cnn_strides: tuple[int, ...] = (2, 2, 2)
    depth_features: int = 96
    proprio_hidden: tuple[int, ...] = (128,)
    proprio_features: int = 32
    map_hidden: tuple[int, ...] = (256,)
    vel_hidden: tuple[int, ...] = (64,)
    map_shape: tuple[int, int] = dataclasses.field(default_factory=_default_map_shape)
    max_depth: float = 2.0  # m: depth is divided by it (CameraConfig.max_range)
    frame_period: float = 0.1  # s: frame age is divided by it (10 Hz camera)
    cnn_chunk: int = 16384

    def __post_init__(self) -> None:
        n = len(self.cnn_channels)
        if n == 0 or len(self.cnn_kernels) != n or len(self.cnn_strides) != n:
            raise ValueError(
                "EstimatorConfig.cnn_channels/cnn_kernels/cnn_strides must be non-empty and of one "
                f"length, got {self.cnn_channels}, {self.cnn_kernels}, {self.cnn_strides}"
            )
        for name in (
            "cnn_channels",
            "cnn_kernels",
            "cnn_strides",
            "proprio_hidden",
            "map_hidden",
            "vel_hidden",
            "map_shape",
        ):
            value = getattr(self, name)
            if not all(isinstance(v, int) and v > 0 for v in value):
                raise ValueError(f"EstimatorConfig.{name} must hold positive ints, got {value!r}")
        if len(self.map_shape) != 2:
            raise ValueError(
                f"EstimatorConfig.map_shape must be (H_m, W_m), got {self.map_shape!r}"
            )
        for name in ("depth_features", "proprio_features"):
            if getattr(self, name) <= 0:
                raise ValueError(
                    f"EstimatorConfig.{name} must be positive, got {getattr(self, name)}"
                )
        for name in ("max_depth", "frame_period"):
            if not getattr(self, name) > 0:
                raise ValueError(f"EstimatorConfig.{name} must be > 0, got {getattr(self, name)}")
        if self.cnn_chunk < 0:
            raise ValueError(f"EstimatorConfig.cnn_chunk must be >= 0, got {self.cnn_chunk}")


def tiny_config(kind: str = "deltanet") -> EstimatorConfig:
    """CPU/test preset (pairs with the 12 x 16 tiny camera): token 24 + 8 = d_model 32."""
    return EstimatorConfig(
        backbone=tiny_backbone_config(kind),
        cnn_channels=(4, 8),
        cnn_kernels=(3, 3),
        cnn_strides=(2, 2),
        depth_features=24,
        proprio_hidden=(32,),
        proprio_features=8,
        map_hidden=(32,),
        vel_hidden=(16,),
        cnn_chunk=16,
    )


class EstimatorOutput(NamedTuple):
    """Estimates: map [..., H_m, W_m] (terrain z minus base z, m), base_vel [..., 3] (body frame, m/s)."""

    map: Array
    base_vel: Array


class MLP(nn.Module):
    """Dense + ELU layers, then a linear output layer of width `out`."""

    hidden: Sequence[int]
    out: int

    @nn.compact
    def __call__(self, x: Array) -> Array:
        for width in self.hidden:
            x = nn.elu(nn.Dense(width)(x))
        return nn.Dense(self.out)(x)


class DepthEncoder(nn.Module):
    """f_cnn: depth [N, H_d, W_d] (m) and frame age [N] (s) -> features [N, depth_features].

    In two halves for the deduplicated replay: `age=None` gives the image features only
    ([N, C], before the age enters); `features=` (with `depth=None`) applies the age layer to them.
    """

    cfg: EstimatorConfig

    @nn.compact
    def __call__(
        self, depth: Array | None, age: Array | None, features: Array | None = None
    ) -> Array:
        c = self.cfg
        if features is None:
            x = (depth / c.max_depth)[..., None]
            layers = zip(c.cnn_channels, c.cnn_kernels, c.cnn_strides, strict=True)
            for i, (ch, k, s) in enumerate(layers):
                conv = nn.Conv(ch, (k, k), strides=(s, s), padding="SAME", name=f"Conv_{i}")
                x = nn.elu(conv(x))
            features = x.reshape(x.shape[0], -1)
        if age is None:
            return features
        age = (age / c.frame_period)[:, None]
        dense = nn.Dense(c.depth_features, name="Dense_0")
        return nn.elu(dense(jnp.concatenate([features, age], axis=-1)))


def _chunked(fn: Callable[..., Array], chunk: int, *xs: Array) -> Array:
    """fn over the leading axis in chunks of `chunk` (padded), sequentially: bounded live memory."""
    n = xs[0].shape[0]
    if chunk == 0 or n <= chunk:
        return fn(*xs)
    num = -(-n // chunk)
    pad = lambda x: jnp.pad(x, [(0, num * chunk - n)] + [(0, 0)] * (x.ndim - 1))
    split = [pad(x).reshape(num, chunk, *x.shape[1:]) for x in xs]
    out = jax.lax.map(lambda args: fn(*args), tuple(split))
    return out.reshape(num * chunk, *out.shape[2:])[:n]


class ChunkedDepthEncoder(nn.Module):
    """The DepthEncoder over N frames in rematerialised chunks of `cfg.cnn_chunk` (same weights)."""

    cfg: EstimatorConfig

    @nn.compact
    def __call__(
        self,
        depth: Array,
        age: Array,
        frame_index: Array | None = None,
        blank: Array | None = None,
    ) -> Array:
        """depth [N, H_d, W_d] (m), age [N] (s) -> [N, depth_features].

        Deduplicated form (`frame_index` given): depth holds B x F unique frames [B, F, H_d, W_d],
        step (b, t) sees frame `frame_index[b, t]` of its env, or a blank (all-zero) frame where
        `blank[b, t]`; age, frame_index, blank are [B, T]. The CNN runs once per unique frame
        (and once on the blank frame), its features are gathered per step, then the age layer
        runs per step: the same arithmetic per step as the plain form. Returns [B * T, C].
        """
        encoder = DepthEncoder(self.cfg, parent=None)  # unbound: applied functionally per chunk
        frame = depth.reshape(-1, *depth.shape[-2:])[:1]
        init = lambda rng: encoder.init(
            rng, jnp.zeros_like(frame), jnp.zeros_like(age.reshape(-1)[:1])
        )
        params = {"params": self.param("cnn", lambda rng: init(rng)["params"])}
        chunk = self.cfg.cnn_chunk
        if frame_index is None:
            encode = lambda d, a: encoder.apply(params, d, a)
            return _chunked(jax.checkpoint(encode), chunk, depth, age)
        b, f = depth.shape[:2]
        image = jax.checkpoint(lambda d: encoder.apply(params, d, None))
        feats = _chunked(image, chunk, depth.reshape(b * f, *depth.shape[2:]))
        zero = image(jnp.zeros_like(frame))  # [1, C]: the blank frame's features
        # Gather inside the (rematerialised) chunks: no [B * T, C] copy of the features is kept.
        rows = (jnp.arange(b, dtype=jnp.int32)[:, None] * f + frame_index).reshape(-1)

        def head(row: Array, is_blank: Array, a: Array) -> Array:
            x = jnp.where(is_blank[:, None], zero, jnp.take(feats, row, axis=0))
            return encoder.apply(params, None, a, features=x)

        return _chunked(jax.checkpoint(head), chunk, rows, blank.reshape(-1), age.reshape(-1))


class EstimatorNet(nn.Module):
    """The estimator's linen module; `step` and `sequence` share every weight."""

    cfg: EstimatorConfig

    def setup(self) -> None:
        c = self.cfg
        self.proprio_encoder = MLP(c.proprio_hidden, c.proprio_features)
        self.backbone = make_core(c.backbone)
        d = c.backbone.d_model
        # The paper feeds [z_d; z_p] straight in; a projection only where widths differ.
        self.token_proj = nn.Dense(d) if c.depth_features + c.proprio_features != d else None
        self.map_head = MLP(c.map_hidden, c.map_shape[0] * c.map_shape[1])
        self.vel_head = MLP(c.vel_hidden, 3)
        self.depth_encoder = ChunkedDepthEncoder(c)

    def _tokens(self, depth: Array, age: Array, proprio: Array, *dedup: Array) -> Array:
        """[N, H_d, W_d], [N], [N, D_o] -> tokens [N, d_model] (`dedup`: ChunkedDepthEncoder's)."""
        z_d = self.depth_encoder(depth, age, *dedup)
        x = jnp.concatenate([z_d, nn.elu(self.proprio_encoder(proprio))], axis=-1)
        return x if self.token_proj is None else self.token_proj(x)

    def _heads(self, y: Array) -> EstimatorOutput:
        m = self.map_head(y).reshape(*y.shape[:-1], *self.cfg.map_shape)
        return EstimatorOutput(map=m, base_vel=self.vel_head(y))

    def step(
        self, state: State, obs: Mapping[str, Array], reset: Array
    ) -> tuple[State, EstimatorOutput]:
        x = self._tokens(obs["depth"], obs["depth_age"], obs["proprio"])
        state, y = self.backbone.step(state, x, reset)
        return state, self._heads(y)

    def sequence(
        self, state: State, obs: Mapping[str, Array], resets: Array
    ) -> tuple[State, EstimatorOutput]:
        b, t = resets.shape
        flat = lambda x: x.reshape(b * t, *x.shape[2:])
        if FRAME_INDEX in obs:  # deduplicated frames [B, F, H_d, W_d] (see `dedup_frames`)
            dedup = (obs[FRAME_INDEX], obs[FRAME_BLANK])
            x = self._tokens(obs["depth"], obs["depth_age"], flat(obs["proprio"]), *dedup)
        else:
            x = self._tokens(flat(obs["depth"]), flat(obs["depth_age"]), flat(obs["proprio"]))
        state, ys = self.backbone.sequence(state, x.reshape(b, t, -1), resets)
        return state, self._heads(ys)


class Estimator:
    """The estimator behind the backbone-style interface (a thin wrapper around EstimatorNet)."""

    # `sequence` accepts deduplicated depth (FRAME_INDEX / FRAME_BLANK, see `dedup_frames`).
    frame_dedup = True

    def __init__(self, cfg: EstimatorConfig) -> None:
        self.cfg = cfg
        self.module = EstimatorNet(cfg)

    def init(self, rng: Array, obs_example: Mapping[str, Array]) -> Params:
        """Parameters from an example step obs dict (proprio [B, D_o], depth [B, H_d, W_d], ...)."""
        obs = deployable(obs_example)
        batch = obs["proprio"].shape[0]
        init = jax.jit(functools.partial(self.module.init, method=self.module.step))
        return init(rng, self.initial_state(batch), obs, jnp.zeros((batch,), bool))

    def initial_state(self, batch: int) -> State:
        """The backbone's zero state for `batch` environments."""
        return make_core(self.cfg.backbone).initial_state(batch)

    def step(
        self, params: Params, state: State, obs_t: Mapping[str, Array], reset_t: Array
    ) -> tuple[State, EstimatorOutput]:
        """One 50 Hz step: obs_t [B, ...], reset_t bool [B] -> (state, EstimatorOutput [B, ...])."""
        return self.module.apply(params, state, deployable(obs_t), reset_t, method=self.module.step)

    def sequence(
        self, params: Params, state: State, obs: Mapping[str, Array], resets: Array
    ) -> tuple[State, EstimatorOutput]:
        """A window: obs [B, T, ...], resets bool [B, T] -> (state, EstimatorOutput [B, T, ...])."""
        return self.module.apply(
            params, state, deployable(obs), resets, method=self.module.sequence
        )


def deployable(obs: Mapping[str, Array]) -> dict[str, Array]:
    """The keys the estimator and actor may read (drops "privileged" before anything traces it)."""
    return {key: obs[key] for key in (*OBS_KEYS, FRAME_INDEX, FRAME_BLANK) if key in obs}


def dedup_frames(depth: Array, frame_start: Array) -> tuple[Array, Array, Array]:
    """Split a window's depth [B, T, H_d, W_d] into `sequence`'s deduplicated form.

    frame_start [T] bool: steps where a new frame may appear for the whole batch (the camera
    tick; step 0 is always one). Between them an env's frame may only turn blank (all zero,
    an auto-reset). Returns (frames [B, F, H_d, W_d] with F = sum(frame_start), frame_index
    [B, T], blank [B, T]). Not jittable (F is data-dependent): for tests and offline windows.
    """
    frame_start = jnp.asarray(frame_start).at[0].set(True)
    slot = jnp.cumsum(frame_start) - 1
    frames = depth[:, jnp.flatnonzero(frame_start)]
    index = jnp.broadcast_to(slot, depth.shape[:2]).astype(jnp.int32)
    seen = jnp.take_along_axis(frames, index[..., None, None], axis=1)
    blank = jnp.any(depth != seen, axis=(-2, -1))
    return frames, index, blank


def estimator_loss(
    out: EstimatorOutput,
    privileged: Mapping[str, Array],
    map_weight: float = 1.0,
    vel_weight: float = 1.0,
    mask: Array | None = None,
) -> tuple[Array, dict[str, Array]]:
    """L_est = map_weight * MSE(map) + vel_weight * MSE(base_vel), averaged over the leading dims
    (where `mask` [...] is True, if given). Returns (loss, {"map_mse", "vel_mse"})."""
    map_err = jnp.mean(jnp.square(out.map - privileged["map"]), axis=(-2, -1))
    vel_err = jnp.mean(jnp.square(out.base_vel - privileged["base_vel"]), axis=-1)
    if mask is None:
        mean = jnp.mean
    else:
        w = mask.astype(jnp.float32)
        mean = lambda x: jnp.sum(x * w) / jnp.maximum(jnp.sum(w), 1.0)
    metrics = {"map_mse": mean(map_err), "vel_mse": mean(vel_err)}
    return map_weight * metrics["map_mse"] + vel_weight * metrics["vel_mse"], metrics


def squared_norm_loss(
    out: EstimatorOutput,
    map_target: Array,
    vel_target: Array,
    map_weight: float = 1.0,
    vel_weight: float = 1.0,
) -> tuple[Array, dict[str, Array]]:
    """The paper's L_est = map_weight |m_hat - m|^2 + vel_weight |v_hat - v|^2: squared norms
    summed over the map cells [..., H_m, W_m] and velocity components [..., 3], averaged over the
    leading dims. Returns (loss, {"map_mse", "vel_mse"}: per-element means, for logging)."""
    map_sq = jnp.sum(jnp.square(out.map - map_target), axis=(-2, -1))
    vel_sq = jnp.sum(jnp.square(out.base_vel - vel_target), axis=-1)
    loss = map_weight * jnp.mean(map_sq) + vel_weight * jnp.mean(vel_sq)
    metrics = {
        "map_mse": jnp.mean(map_sq) / math.prod(map_target.shape[-2:]),
        "vel_mse": jnp.mean(vel_sq) / vel_target.shape[-1],
    }
    return loss, metrics


def example_obs(
    batch: int,
    depth_shape: tuple[int, int] = (48, 64),
    proprio_dim: int = 45,
    map_shape: tuple[int, int] | None = None,
    param_dim: int = 9,
    time: int | None = None,
) -> dict[str, Any]:
    """A zero obs dict in the env's layout ([B, ...], or [B, T, ...] with `time`), for init and
    shape checks; the privileged part is included so the critic can be initialised from it."""
    lead = (batch,) if time is None else (batch, time)
    z = lambda *shape: jnp.zeros((*lead, *shape), jnp.float32)
    return {
        "proprio": z(proprio_dim),
        "depth": z(*depth_shape),
        "depth_age": z(),
        "privileged": {
            "map": z(*(map_shape or _default_map_shape())),
            "base_vel": z(3),
            "foot_contact": z(4),
            "params": z(param_dim),
        },
    }
