"""The asymmetric actor-critic (paper Sec. III-C): a deployable Gaussian actor on the estimates and
proprioception, a training-only critic on the privileged state.

    ac = ActorCritic(ActorCriticConfig())
    params = ac.init(rng, obs_example)                    # {"actor": ..., "critic": ...}
    mean, log_std = ac.actor(params, out.map, out.base_vel, obs["proprio"])
    value = ac.critic(params, priv["map"], priv["base_vel"], obs["proprio"], priv["params"],
                      critic_extras(priv))
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

Array = jax.Array
Params = Any

_ACTIVATIONS = {"elu": nn.elu, "tanh": jnp.tanh, "relu": nn.relu, "silu": nn.silu}
# Privileged leaves the critic reads beside map, velocity and params, in this order when present:
# foot contact [4] and the episode clock [3] (phase, time to the switch, time left, as fractions),
# so the value can anticipate the forward -> backward switch and the time-out.
CRITIC_EXTRA_KEYS: tuple[str, ...] = ("foot_contact", "episode_clock")


def critic_extras(privileged: Mapping[str, Any]) -> Array | None:
    """The extra critic inputs [.., E] present in `privileged` (see CRITIC_EXTRA_KEYS), or None."""
    parts = [privileged[k] for k in CRITIC_EXTRA_KEYS if k in privileged]
    return jnp.concatenate(parts, axis=-1) if parts else None


@dataclasses.dataclass(frozen=True)
class ActorCriticConfig:
    """MLP sizes (paper preset: legged_gym/rsl_rl's 512-256-128 ELU), action count, initial std."""

    actor_hidden: tuple[int, ...] = (512, 256, 128)
    critic_hidden: tuple[int, ...] = (512, 256, 128)
    num_actions: int = 12
    init_std: float = 1.0  # in action units (joint-target offsets / action_scale)
    # Floor of the std, in action units (Brax PPO floors its softplus scale at 1e-3): the learned
    # log-std is otherwise unbounded below, and as the std shrinks the same action error gives
    # ever larger log-probabilities, ratios and KL (which drives the adaptive learning rate).
    # 0 turns the floor off.
    min_std: float = 0.01
    activation: str = "elu"

    def __post_init__(self) -> None:
        for name in ("actor_hidden", "critic_hidden"):
            value = getattr(self, name)
            if not value or not all(isinstance(v, int) and v > 0 for v in value):
                raise ValueError(f"ActorCriticConfig.{name} must be positive ints, got {value!r}")
        if not isinstance(self.num_actions, int) or self.num_actions <= 0:
            raise ValueError(f"ActorCriticConfig.num_actions must be > 0, got {self.num_actions!r}")
        if not self.init_std > 0:
            raise ValueError(f"ActorCriticConfig.init_std must be > 0, got {self.init_std!r}")
        if not 0 <= self.min_std < self.init_std:
            raise ValueError(
                f"ActorCriticConfig.min_std must be in [0, init_std = {self.init_std}), "
                f"got {self.min_std!r}"
            )
        if self.activation not in _ACTIVATIONS:
            raise ValueError(
                f"ActorCriticConfig.activation must be one of {tuple(_ACTIVATIONS)}, "
                f"got {self.activation!r}"
            )


def tiny_config() -> ActorCriticConfig:
    """CPU/test preset: two hidden layers of 32."""
    return ActorCriticConfig(actor_hidden=(32, 32), critic_hidden=(32, 32))


class _MLP(nn.Module):
    """Orthogonal-init MLP (gain sqrt 2 hidden, `out_gain` on the output layer, zero biases)."""

    hidden: Sequence[int]
    out: int
    activation: str
    out_gain: float

    @nn.compact
    def __call__(self, x: Array) -> Array:
        act = _ACTIVATIONS[self.activation]
        for width in self.hidden:
            x = act(nn.Dense(width, kernel_init=nn.initializers.orthogonal(math.sqrt(2)))(x))
        return nn.Dense(self.out, kernel_init=nn.initializers.orthogonal(self.out_gain))(x)


def _flat_inputs(*parts: Array, map_ndim: int = 2) -> Array:
    """Concatenate [vec(map) [.., H_m W_m], rest...] along the feature axis."""
    m, *rest = parts
    m = m.reshape(*m.shape[:-map_ndim], -1)
    return jnp.concatenate([m, *rest], axis=-1)


class Actor(nn.Module):
    """pi(a | m_hat, v_hat, o): Gaussian with an MLP mean and a learned state-independent log-std."""

    cfg: ActorCriticConfig

    @nn.compact
    def __call__(self, map_hat: Array, vel_hat: Array, proprio: Array) -> tuple[Array, Array]:
        c = self.cfg
        # Output gain 0.01 (Andrychowicz et al. 2021): initial actions near zero, i.e. default pose.
        mean = _MLP(c.actor_hidden, c.num_actions, c.activation, 0.01, name="mlp")(
            _flat_inputs(map_hat, vel_hat, proprio)
        )
        log_std = self.param(
            "log_std", nn.initializers.constant(math.log(c.init_std)), (c.num_actions,)
        )
        if c.min_std > 0:  # below the floor the parameter gets no gradient and the std stays there
            log_std = jnp.maximum(log_std, math.log(c.min_std))
        return mean, log_std


class Critic(nn.Module):
    """V(m, v, o, params): MLP on the privileged state -> scalar value."""

    cfg: ActorCriticConfig

    @nn.compact
    def __call__(
        self,
        map_true: Array,
        base_vel: Array,
        proprio: Array,
        params: Array,
        extra: Array | None = None,
    ) -> Array:
        c = self.cfg
        rest = (base_vel, proprio, params) if extra is None else (base_vel, proprio, params, extra)
        x = _flat_inputs(map_true, *rest)
        return _MLP(c.critic_hidden, 1, c.activation, 1.0, name="mlp")(x)[..., 0]


class ActorCritic:
    """Actor and critic with separate parameter trees {"actor": ..., "critic": ...}."""

    def __init__(self, cfg: ActorCriticConfig) -> None:
        self.cfg = cfg
        self.actor_module = Actor(cfg)
        self.critic_module = Critic(cfg)

    def init(self, rng: Array, obs_example: Mapping[str, Any]) -> Params:
        """Parameters from an example obs dict (the privileged map stands in for the map estimate)."""
        priv = obs_example["privileged"]
        ra, rc = jax.random.split(rng)
        actor = jax.jit(self.actor_module.init)(
            ra, priv["map"], priv["base_vel"], obs_example["proprio"]
        )
        critic = jax.jit(self.critic_module.init)(
            rc,
            priv["map"],
            priv["base_vel"],
            obs_example["proprio"],
            priv["params"],
            critic_extras(priv),
        )
        return {"actor": actor, "critic": critic}

    def actor(
        self, params: Params, map_hat: Array, vel_hat: Array, proprio: Array
    ) -> tuple[Array, Array]:
        """map_hat [.., H_m, W_m], vel_hat [.., 3], proprio [.., D_o] -> (mean [.., A], log_std [A])."""
        return self.actor_module.apply(params["actor"], map_hat, vel_hat, proprio)

    def critic(
        self,
        params: Params,
        map_true: Array,
        base_vel: Array,
        proprio: Array,
        params_vec: Array,
        extra: Array | None = None,
    ) -> Array:
        """Privileged map [.., H_m, W_m], base_vel [.., 3], proprio [.., D_o], params [.., P],
        extras [.., E] (`critic_extras`, optional) -> value [..]."""
        return self.critic_module.apply(
            params["critic"], map_true, base_vel, proprio, params_vec, extra
        )


def gaussian_log_prob(mean: Array, log_std: Array, action: Array) -> Array:
    """log N(action; mean, diag(exp(log_std))^2) summed over the action axis: [.., A] -> [..]."""
    z = (action - mean) * jnp.exp(-log_std)
    return jnp.sum(-0.5 * z * z - log_std - 0.5 * math.log(2 * math.pi), axis=-1)


def gaussian_entropy(log_std: Array) -> Array:
    """Entropy of the diagonal Gaussian (nats), summed over the action axis: [.., A] -> [..]."""
    return jnp.sum(log_std + 0.5 * (1.0 + math.log(2 * math.pi)), axis=-1)


def sample_action(rng: Array, mean: Array, log_std: Array) -> Array:
    """A draw from the policy: mean + std * eps, [.., A]."""
    return mean + jnp.exp(log_std) * jax.random.normal(rng, mean.shape, mean.dtype)


def gaussian_kl(mean_old: Array, log_std_old: Array, mean_new: Array, log_std_new: Array) -> Array:
    """KL(old || new) of two diagonal Gaussians (nats), summed over the action axis: [.., A] -> [..]."""
    var_old, var_new = jnp.exp(2.0 * log_std_old), jnp.exp(2.0 * log_std_new)
    return jnp.sum(
        log_std_new
        - log_std_old
        + (var_old + jnp.square(mean_old - mean_new)) / (2.0 * var_new)
        - 0.5,
        axis=-1,
    )
