"""Parameter counts of the backbones, the estimator and the actor-critic at each preset.

    python -m networks.params            # prints the Markdown table used in docs/networks.md

Counting uses `jax.eval_shape` on `init`, so nothing is allocated or compiled.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from networks.backbones import BACKBONES, BackboneConfig, make_backbone
from networks.backbones import tiny_config as tiny_backbone_config


def count_params(tree: Any) -> int:
    """Number of scalars in a pytree of arrays (or of ShapeDtypeStructs)."""
    return sum(int(np.prod(x.shape)) for x in jax.tree.leaves(tree))


def backbone_param_count(cfg: BackboneConfig) -> int:
    """Parameters of the backbone `cfg` describes (no allocation)."""
    backbone = make_backbone(cfg)
    x = jax.ShapeDtypeStruct((1, cfg.d_model), jnp.float32)
    return count_params(jax.eval_shape(backbone.init, jax.random.key(0), x))


def presets() -> dict[str, BackboneConfig]:
    """The two named backbone presets (the kind is replaced per row)."""
    return {"tiny": tiny_backbone_config(), "paper": BackboneConfig()}


def param_table() -> str:
    """Markdown table: parameters and state bytes per backbone and preset, relative to DeltaNet."""
    rows = [
        "| preset | backbone | parameters | vs DeltaNet | state bytes / env |",
        "|---|---|---:|---:|---:|",
    ]
    for name, base in presets().items():
        reference = backbone_param_count(dataclasses.replace(base, kind="deltanet"))
        for kind in BACKBONES:
            cfg = dataclasses.replace(base, kind=kind)
            n = backbone_param_count(cfg)
            state = make_backbone(cfg).state_bytes(1)
            rows.append(
                f"| {name} | {kind} | {n:,} | {100 * (n / reference - 1):+.1f}% | {state:,} |"
            )
    return "\n".join(rows)


def estimator_table() -> str:
    """Markdown table: estimator (per backbone) and actor/critic parameter counts per preset."""
    from networks.actor_critic import ActorCritic, ActorCriticConfig
    from networks.actor_critic import tiny_config as tiny_ac_config
    from networks.estimator import Estimator, EstimatorConfig, example_obs
    from networks.estimator import tiny_config as tiny_est_config

    rows = ["| preset | part | parameters |", "|---|---|---:|"]
    for name, est_cfg, ac_cfg, depth_shape in (
        ("tiny", tiny_est_config(), tiny_ac_config(), (12, 16)),
        ("paper", EstimatorConfig(), ActorCriticConfig(), (48, 64)),
    ):
        obs = example_obs(1, depth_shape=depth_shape, map_shape=est_cfg.map_shape)
        for kind in BACKBONES:
            cfg = dataclasses.replace(
                est_cfg, backbone=dataclasses.replace(est_cfg.backbone, kind=kind)
            )
            n = count_params(jax.eval_shape(Estimator(cfg).init, jax.random.key(0), obs))
            rows.append(f"| {name} | estimator ({kind}) | {n:,} |")
        ac = jax.eval_shape(ActorCritic(ac_cfg).init, jax.random.key(0), obs)
        rows.append(f"| {name} | actor | {count_params(ac['actor']):,} |")
        rows.append(f"| {name} | critic | {count_params(ac['critic']):,} |")
    return "\n".join(rows)


if __name__ == "__main__":
    print(param_table())
    print()
    print(estimator_table())
