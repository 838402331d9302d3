"""Re-express a trained policy for another joint-target map (default pose, action scale).

The env turns an action into PD targets q* = q0 + s * a (`envs.lite3.ControlConfig`: q0 the
default pose, s the per-joint action scale) and shows the policy q - q0 and its last action a.
A warm start onto a config with another q0 or s (e.g. a better-balanced hind pose) would make
the same network command other targets and read other inputs. `remap_policy` changes the
actor's output layer and the observation normaliser so that, for the same physical state, the
warm-started policy reads the same normalised inputs and its mean commands the same targets:
a_new = k * a_old + c with k = s_old / s_new and c = (q0_old - q0_new) / s_new, per joint.

The exploration noise is kept in action units (log_std unchanged), so a smaller action scale
does give smaller noise in target space, which is what it is changed for. Not exact where the
action clip (+-action_clip, in the new units) or the normaliser's std floor bites. Adam's
moments are left as they are (Adam's step does not depend on the gradient's scale).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from envs.lite3 import PROPRIO_JOINT_POS, PROPRIO_LAST_ACTION, ControlConfig
from lf2wb_jax import normalizer as nz


def action_map_change(old: ControlConfig, new: ControlConfig) -> tuple[np.ndarray, np.ndarray]:
    """(k, c), each [12]: the same targets need a_new = k * a_old + c (k 1, c 0 if unchanged)."""
    s_old, s_new = np.asarray(old.joint_action_scale), np.asarray(new.joint_action_scale)
    q0_old, q0_new = np.asarray(old.default_pose), np.asarray(new.default_pose)
    return s_old / s_new, (q0_old - q0_new) / s_new


def output_layer(mlp: dict[str, Any]) -> str:
    """The name of an actor MLP's output layer: the Dense_<i> with the largest i."""
    return max(mlp, key=lambda name: int(name.rsplit("_", 1)[1]))


def _is_identity(k: np.ndarray, c: np.ndarray) -> bool:
    """Whether (k, c) leaves every action as it is."""
    return bool(np.all(k == 1.0) and np.all(c == 0.0))


def remap_policy(
    params: dict[str, Any], normaliser: nz.NormaliserState, old: ControlConfig, new: ControlConfig
) -> tuple[dict[str, Any], nz.NormaliserState]:
    """(params, normaliser) of a policy trained under `old`, re-expressed for `new` (see above).

    `params` is the trainer's tree ({"actor_critic": {"actor": ...}, ...}); the proprio
    statistics must be the env's 45-vector layout (`envs.lite3.PROPRIO_SIZE`).
    """
    k, c = action_map_change(old, new)
    if _is_identity(k, c):
        return params, normaliser
    actor = params["actor_critic"]["actor"]["params"]
    out_name = output_layer(actor["mlp"])
    out = actor["mlp"][out_name]
    kernel, bias = np.asarray(out["kernel"]), np.asarray(out["bias"])
    new_out = {
        "kernel": (kernel * k).astype(kernel.dtype),
        "bias": (bias * k + c).astype(bias.dtype),
    }
    mlp = dict(actor["mlp"], **{out_name: new_out})
    actor_params = dict(params["actor_critic"]["actor"], params=dict(actor, mlp=mlp))
    params = dict(params, actor_critic=dict(params["actor_critic"], actor=actor_params))

    mean = np.array(normaliser.mean["proprio"], copy=True)
    var = np.array(normaliser.var["proprio"], copy=True)
    if mean.shape[-1] <= PROPRIO_LAST_ACTION.stop:
        raise ValueError(
            f"remap_policy: proprio statistics of shape {mean.shape} are not the env's layout"
        )
    # q - q0_new = (q - q0_old) + (q0_old - q0_new): the joint-position channels shift.
    mean[..., PROPRIO_JOINT_POS] += np.asarray(old.default_pose) - np.asarray(new.default_pose)
    # The last action is an action: it maps as the actor's output does.
    mean[..., PROPRIO_LAST_ACTION] = mean[..., PROPRIO_LAST_ACTION] * k + c
    var[..., PROPRIO_LAST_ACTION] *= k**2
    dtype = normaliser.mean["proprio"].dtype
    normaliser = normaliser._replace(
        mean=dict(normaliser.mean, proprio=mean.astype(dtype)),
        var=dict(normaliser.var, proprio=var.astype(dtype)),
    )
    return params, normaliser
