"""Deployment export: the per-step policy with its memory state, as ONNX and as `jax.export`.

    python -m lf2wb_jax.export RUN_DIR --out DIR [--format onnx|jax|all] [--force]

writes into DIR (docs/deployment.md describes the layout and how to run it):
    policy.onnx          the step graph, weights inside (onnxruntime, C++ or Python)
    policy.jax_export    the same step as a serialized `jax.export.Exported` (CPU and CUDA)
    policy.json          inputs/outputs (names, shapes, dtypes), state size, robot constants
    initial_state.npz    the recurrent state to feed at the start of an episode (and on reset)

One step is a pure function of explicit tensors, batch 1, no batch axis:
    (proprio [D_o], depth [H_d, W_d] (m), depth_age [] (s), state.* ...)
      -> (joint_targets [12] (rad), action [12], map [H_m, W_m] (m), base_vel [3] (m/s), next_state.* ...)
with the trainer's observation normalisation folded in (feed raw SI values, exactly as the env
produces them) and the deterministic (mean) action. The caller owns the state: it feeds
`next_state.*` back as `state.*` next step, and the initial state again when an episode restarts.

The ONNX path goes through jax2onnx on a *pre-lowered* jaxpr (see `_simplify_for_onnx`): the
networks are traced by JAX first, so jax2onnx only ever sees lax primitives (never its patched
Flax layers), and the few lax forms that jax2onnx 0.17.1 lowers wrongly or onnxruntime cannot
run (scans, batch-only dot_general, NHWC pooling, vmapped scatter, bool select) are rewritten
into equivalent ones first.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import importlib
import io
import itertools
import json
import logging
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import jax
import jax.extend.core as jex
import jax.numpy as jnp
import numpy as np

from lf2wb_jax import cli

Array = jax.Array

FORMATS: tuple[str, ...] = ("onnx", "jax", "all")
ONNX_FILE = "policy.onnx"
JAX_FILE = "policy.jax_export"
META_FILE = "policy.json"
STATE_FILE = "initial_state.npz"
ARTIFACT_FILES: tuple[str, ...] = (ONNX_FILE, JAX_FILE, META_FILE, STATE_FILE)
METADATA_FORMAT = "lf2wb_jax.policy_export"
METADATA_VERSION = 1
STATE_PREFIX = "state."
NEXT_STATE_PREFIX = "next_state."

# The env's proprioception layout (envs/lite3.py `_observe`), for the deployment side's encoder.
PROPRIO_LAYOUT: tuple[tuple[str, int, str], ...] = (
    ("gravity", 3, "unit gravity vector in the torso frame"),
    ("ang_vel", 3, "torso angular velocity, torso frame, rad/s"),
    ("joint_pos", 12, "q - default_pose, rad, joint_names order"),
    ("joint_vel", 12, "dq, rad/s, joint_names order"),
    ("last_action", 12, "the previous step's `action` output"),
    ("command", 3, "vx (m/s), vy (m/s), yaw rate (rad/s), torso frame"),
)


# Python modules each format needs. ONNX comes with the `export` extra (jax2onnx, onnx,
# onnxruntime: hundreds of MB, and jax2onnx pins orbax-checkpoint), so the default install does
# not carry it; flatbuffers (jax.export's serializer, 0.3 MB of pure Python) is a dependency.
FORMAT_MODULES: dict[str, tuple[str, ...]] = {"onnx": ("onnx", "jax2onnx"), "jax": ("flatbuffers",)}
INSTALL_HINT = {
    "onnx": 'pip install -e ".[export]" (or --format jax for the jax.export artifact alone)',
    "jax": "pip install flatbuffers (a dependency of lf2wb-jax: pip install -e .)",
}


class ExportError(ValueError):
    """A bad export request: no checkpoint, unknown format, an occupied output directory."""


@dataclasses.dataclass(frozen=True)
class ExportConfig:
    """What to write: `format` onnx|jax|all, the ONNX opset, the `jax.export` target platforms."""

    format: str = "all"
    opset: int = 23
    jax_platforms: tuple[str, ...] = ("cpu", "cuda")

    def __post_init__(self) -> None:
        if self.format not in FORMATS:
            raise ExportError(f"ExportConfig.format must be one of {FORMATS}, got {self.format!r}")
        if not isinstance(self.opset, int) or not 17 <= self.opset <= 23:
            raise ExportError(f"ExportConfig.opset must be an int in [17, 23], got {self.opset!r}")
        if not self.jax_platforms or any(
            p not in ("cpu", "cuda", "rocm", "tpu") for p in self.jax_platforms
        ):
            raise ExportError(
                f"ExportConfig.jax_platforms must name cpu/cuda/rocm/tpu, got {self.jax_platforms!r}"
            )

    @property
    def formats(self) -> tuple[str, ...]:
        """The concrete formats ("onnx", "jax") this config writes."""
        return ("onnx", "jax") if self.format == "all" else (self.format,)


@dataclasses.dataclass(frozen=True)
class TensorSpec:
    """One named input or output of the exported step: shape (no batch axis), dtype, meaning."""

    name: str
    shape: tuple[int, ...]
    dtype: str
    description: str = ""

    @property
    def nbytes(self) -> int:
        """Size in bytes."""
        return int(np.prod(self.shape, dtype=np.int64)) * np.dtype(self.dtype).itemsize

    def as_struct(self) -> jax.ShapeDtypeStruct:
        """The spec as a `jax.ShapeDtypeStruct` (tracing, export)."""
        return jax.ShapeDtypeStruct(self.shape, np.dtype(self.dtype))

    def to_json(self) -> dict[str, Any]:
        """The spec as a JSON object."""
        return {
            "name": self.name,
            "shape": list(self.shape),
            "dtype": self.dtype,
            "description": self.description,
        }


@dataclasses.dataclass(frozen=True, eq=False)
class PolicyStep:
    """The deployable step: `fn(*inputs) -> outputs` over flat arrays named by the specs."""

    fn: Callable[..., tuple[Array, ...]]
    inputs: tuple[TensorSpec, ...]
    outputs: tuple[TensorSpec, ...]
    initial_state: dict[str, np.ndarray]  # "state.<path>" -> array
    metadata: dict[str, Any]

    @property
    def state_names(self) -> tuple[str, ...]:
        """Input names of the recurrent state, in input order."""
        return tuple(s.name for s in self.inputs if s.name.startswith(STATE_PREFIX))

    @property
    def state_bytes(self) -> int:
        """Bytes of recurrent state (constant: it is the whole memory of the policy)."""
        return sum(s.nbytes for s in self.inputs if s.name.startswith(STATE_PREFIX))


# ----------------------------------------------------------------------------------------------
# The step function around a loaded policy
# ----------------------------------------------------------------------------------------------


def _path_name(path: Sequence[Any]) -> str:
    """A pytree key path as a dotted name: (SequenceKey(0),) -> "0", (DictKey("memory"),) -> "memory"."""
    parts = []
    for key in path:
        for attr in ("key", "idx", "name"):
            if hasattr(key, attr):
                parts.append(str(getattr(key, attr)))
                break
        else:
            parts.append(str(key))
    return ".".join(parts) if parts else "0"


def make_policy_step(policy: Any) -> PolicyStep:
    """The deterministic batch-1 step of a `train.LoadedPolicy` (config, params, normaliser, nets).

    Uses `policy.act` (the trainer's own normalisation and estimator/actor call), then the env's
    action clip and joint-target map: targets = default_pose + action_scale * clip(mean).
    """
    from envs import constants as C
    from envs.lite3 import PROPRIO_SIZE

    cfg = policy.config
    env_cfg = cfg.env
    ctl, cam = env_cfg.control, env_cfg.camera
    h_d, w_d = cam.height, cam.width
    map_shape = tuple(cfg.estimator.map_shape)
    q0 = np.asarray(ctl.default_pose, np.float32)
    scale = np.asarray(ctl.joint_action_scale, np.float32)

    init1 = policy.estimator.initial_state(1)
    leaves_with_path, treedef = jax.tree_util.tree_flatten_with_path(init1)
    names = [_path_name(p) for p, _ in leaves_with_path]
    leaves = [np.asarray(x) for _, x in leaves_with_path]
    if len(set(names)) != len(names):
        raise ExportError(f"state leaves do not have unique names: {names}")
    for n, x in zip(names, leaves, strict=True):
        if x.ndim == 0 or x.shape[0] != 1:
            raise ExportError(f"state leaf {n!r} has no batch axis 0 (shape {x.shape})")

    norm_mean = policy.normaliser.mean
    priv_params = (
        {"params": jnp.zeros((1, *np.shape(norm_mean["params"])), jnp.float32)}
        if isinstance(norm_mean, Mapping) and "params" in norm_mean
        else {"params": jnp.zeros((1, 0), jnp.float32)}
    )

    def step(proprio: Array, depth: Array, depth_age: Array, *state: Array) -> tuple[Array, ...]:
        est_state = jax.tree.unflatten(treedef, [x[None] for x in state])
        obs = {
            "proprio": proprio[None],
            "depth": depth[None],
            "depth_age": depth_age[None],
            "privileged": priv_params,
        }
        est_state, mean, out = policy.act(est_state, obs, jnp.zeros((1,), bool))
        action = jnp.clip(mean[0], -ctl.action_clip, ctl.action_clip)
        targets = q0 + scale * action
        new = [y[0].astype(x.dtype) for y, x in zip(jax.tree.leaves(est_state), state, strict=True)]
        return (targets, action, out.map[0], out.base_vel[0], *new)

    f32 = "float32"
    inputs = (
        TensorSpec("proprio", (PROPRIO_SIZE,), f32, "raw proprioception, see proprio_layout"),
        TensorSpec("depth", (h_d, w_d), f32, "latest depth frame, metres, row 0 = top"),
        TensorSpec("depth_age", (), f32, "seconds since that frame was captured"),
        *(
            TensorSpec(STATE_PREFIX + n, x.shape[1:], str(x.dtype), "recurrent state")
            for n, x in zip(names, leaves, strict=True)
        ),
    )
    outputs = (
        TensorSpec("joint_targets", (C.NUM_JOINTS,), f32, "PD position targets, rad"),
        TensorSpec("action", (C.NUM_JOINTS,), f32, "clipped mean action (next last_action)"),
        TensorSpec("map", map_shape, f32, "elevation estimate, terrain z - base z, m"),
        TensorSpec("base_vel", (3,), f32, "base velocity estimate, torso frame, m/s"),
        *(
            TensorSpec(NEXT_STATE_PREFIX + n, x.shape[1:], str(x.dtype), "recurrent state")
            for n, x in zip(names, leaves, strict=True)
        ),
    )
    initial = {STATE_PREFIX + n: x[0] for n, x in zip(names, leaves, strict=True)}
    metadata = _metadata(policy, inputs, outputs, initial, q0, scale)
    return PolicyStep(step, inputs, outputs, initial, metadata)


def _metadata(
    policy: Any,
    inputs: Sequence[TensorSpec],
    outputs: Sequence[TensorSpec],
    initial: Mapping[str, np.ndarray],
    q0: np.ndarray,
    scale: np.ndarray,
) -> dict[str, Any]:
    """The JSON description of the step (everything a robot-side runner needs besides weights)."""
    from envs import constants as C
    from lf2wb_jax import __version__

    cfg = policy.config
    ctl, cam = cfg.env.control, cfg.env.camera
    state_bytes = sum(s.nbytes for s in inputs if s.name.startswith(STATE_PREFIX))
    return {
        "format": METADATA_FORMAT,
        "version": METADATA_VERSION,
        "source": {
            "checkpoint": str(getattr(policy, "path", "")),
            "step": int(getattr(policy, "step", -1)),
            "backbone": cfg.estimator.backbone.kind,
            "lf2wb_jax": __version__,
        },
        "inputs": [s.to_json() for s in inputs],
        "outputs": [s.to_json() for s in outputs],
        "state": {
            "inputs": [s.name for s in inputs if s.name.startswith(STATE_PREFIX)],
            "outputs": [s.name for s in outputs if s.name.startswith(NEXT_STATE_PREFIX)],
            "bytes": state_bytes,
            "initial": STATE_FILE,
            "initial_is_zero": all(not np.any(x) for x in initial.values()),
            "reset": "feed the initial state when an episode (re)starts",
        },
        "observation": {
            "proprio_layout": [
                {"name": n, "size": k, "description": d} for n, k, d in PROPRIO_LAYOUT
            ],
            "normalisation": "folded into the graph: feed raw SI values as the env produces them",
            "camera": {
                "height": cam.height,
                "width": cam.width,
                "hfov_deg": cam.hfov_deg,
                "max_range_m": cam.max_range,
                "pos_m": list(cam.pos),
                "pitch_deg_down": cam.pitch_deg,
                "no_return": "max_range_m (dropped pixels read 0)",
            },
        },
        "robot": {
            "joint_names": list(C.JOINT_NAMES),
            "default_pose_rad": q0.tolist(),
            "action_scale_rad": scale.tolist(),
            "action_clip": ctl.action_clip,
            "joint_targets": "default_pose_rad + action_scale_rad * action",
            "kp_nm_per_rad": ctl.kp,
            "kd_nm_s_per_rad": ctl.kd,
            "torque_limits_nm": list(C.TORQUE_LIMITS),
        },
        "timing": {
            "control_dt_s": ctl.dt,
            "physics_dt_s": ctl.physics_dt,
            "depth_update_every": cam.update_every,
            "depth_refresh_s": cam.update_every * ctl.dt,
        },
    }


# ----------------------------------------------------------------------------------------------
# Lowering for jax2onnx: trace once, then rewrite the few forms jax2onnx 0.17.1 gets wrong
# ----------------------------------------------------------------------------------------------

# Call-like primitives whose body is inlined: (param holding the body jaxpr).
_INLINE = {
    "jit": "jaxpr",
    "pjit": "jaxpr",
    "closed_call": "call_jaxpr",
    "core_call": "call_jaxpr",
    "custom_jvp_call": "call_jaxpr",
    "custom_vjp_call": "call_jaxpr",
    "checkpoint": "jaxpr",
    "remat": "jaxpr",
}


def _body(j: Any) -> tuple[Any, Sequence[Any]]:
    return (j.jaxpr, j.consts) if isinstance(j, jex.ClosedJaxpr) else (j, ())


def _eval_jaxpr(jaxpr: Any, consts: Sequence[Any], args: Sequence[Any]) -> list[Any]:
    env: dict[Any, Any] = {}

    def read(v: Any) -> Any:
        return v.val if isinstance(v, jex.Literal) else env[v]

    env.update(zip(jaxpr.constvars, consts, strict=True))
    env.update(zip(jaxpr.invars, args, strict=True))
    for eqn in jaxpr.eqns:
        outs = _eval_eqn(eqn, [read(v) for v in eqn.invars])
        for v, out in zip(eqn.outvars, outs, strict=True):
            if not isinstance(v, jex.DropVar):
                env[v] = out
    return [read(v) for v in jaxpr.outvars]


def _eval_eqn(eqn: Any, args: list[Any]) -> list[Any]:
    name, p = eqn.primitive.name, eqn.params
    if name in _INLINE and _INLINE[name] in p:
        return _eval_jaxpr(*_body(p[_INLINE[name]]), args)
    if name == "scan":
        return _unrolled_scan(p, args)
    if name == "dot_general" and not p["dimension_numbers"][0][0]:
        return [_outer_product(*args, p["dimension_numbers"], eqn.outvars[0].aval.dtype)]
    if name in ("reduce_window_max", "reduce_window_sum") and set(p["base_dilation"]) | set(
        p["window_dilation"]
    ) == {1}:
        return [_pool_by_slices(args[0], p, name == "reduce_window_max")]
    if name == "select_n" and args[1].dtype == jnp.bool_:
        # onnxruntime's CPU Where has no bool kernel: select on uint8 (exact for bools).
        cases = [x.astype(jnp.uint8) for x in args[1:]]
        return [jax.lax.select_n(args[0], *cases).astype(jnp.bool_)]
    if name == "scatter" and _is_single_slice_scatter(args[0].shape, args[1].shape, p):
        return [_scatter_as_update_slice(*args, p)]
    out = eqn.primitive.bind(*args, **p)
    return list(out) if eqn.primitive.multiple_results else [out]


def _unrolled_scan(p: Mapping[str, Any], args: list[Any]) -> list[Any]:
    """A scan as straight-line code. jax2onnx's Loop lowering mis-shapes the body's inputs, and a
    control step's scans are length 1 (time) or a few layers, where a Loop is pure overhead."""
    body, consts = _body(p["jaxpr"])
    nc, ncar, length = p["num_consts"], p["num_carry"], p["length"]
    fixed, carry, xs = args[:nc], list(args[nc : nc + ncar]), args[nc + ncar :]
    order = range(length - 1, -1, -1) if p["reverse"] else range(length)
    ys: dict[int, list[Any]] = {}
    for i in order:
        x_i = [jax.lax.index_in_dim(x, i, 0, keepdims=False) for x in xs]
        out = _eval_jaxpr(body, consts, [*fixed, *carry, *x_i])
        carry, ys[i] = out[:ncar], out[ncar:]
    y_avals = [v.aval for v in body.outvars[ncar:]]
    stacked = [
        jnp.stack([ys[i][j] for i in range(length)])
        if length
        else jnp.zeros((0, *a.shape), a.dtype)
        for j, a in enumerate(y_avals)
    ]
    return [*carry, *stacked]


def _outer_product(lhs: Array, rhs: Array, dims: Any, dtype: Any) -> Array:
    """dot_general without contraction (batch dims only) as a broadcast multiply: jax2onnx 0.17.1
    writes such an Einsum with the batch labels twice (`z,za->zza`)."""
    (_, _), (lb, rb) = dims
    lf = [a for a in range(lhs.ndim) if a not in lb]
    rf = [a for a in range(rhs.ndim) if a not in rb]
    lhs = jax.lax.transpose(lhs, (*lb, *lf)).astype(dtype)
    rhs = jax.lax.transpose(rhs, (*rb, *rf)).astype(dtype)
    nb = len(lb)
    lhs = lhs.reshape(lhs.shape + (1,) * len(rf))
    rhs = rhs.reshape(rhs.shape[:nb] + (1,) * len(lf) + rhs.shape[nb:])
    return lhs * rhs


def _pool_by_slices(x: Array, p: Mapping[str, Any], is_max: bool) -> Array:
    """reduce_window max/sum as the max/sum of strided slices: jax2onnx lowers an NHWC window to
    a 4-D MaxPool, which onnxruntime's CPU kernels do not implement."""
    init = jnp.asarray(-jnp.inf if is_max else 0, x.dtype)
    x = jax.lax.pad(x, init, [(lo, hi, 0) for lo, hi in p["padding"]])
    window, strides = p["window_dimensions"], p["window_strides"]
    out_shape = [(n - w) // s + 1 for n, w, s in zip(x.shape, window, strides, strict=True)]
    acc = None
    for offset in itertools.product(*(range(w) for w in window)):
        limit = [o + (m - 1) * s + 1 for o, m, s in zip(offset, out_shape, strides, strict=True)]
        part = jax.lax.slice(x, offset, limit, strides)
        acc = part if acc is None else (jnp.maximum(acc, part) if is_max else acc + part)
    return acc


def _is_single_slice_scatter(
    operand_shape: tuple[int, ...], indices_shape: tuple[int, ...], p: Mapping[str, Any]
) -> bool:
    """One index vector (a batch-1 `x.at[..., i].set(u)`) and size-1 batching dims."""
    dn = p["dimension_numbers"]
    return int(np.prod(indices_shape[:-1], dtype=np.int64)) == 1 and all(
        operand_shape[d] == 1 for d in dn.operand_batching_dims
    )


def _scatter_as_update_slice(operand: Array, indices: Array, updates: Array, p: Any) -> Array:
    """A single-slice scatter as dynamic_update_slice: jax2onnx 0.17.1 rejects the vmapped
    (batching-dims) scatter that `x.at[:, i].set(u)` under vmap produces, even at batch 1."""
    dn = p["dimension_numbers"]
    idx = indices.reshape(-1)
    unit = set(dn.inserted_window_dims) | set(dn.operand_batching_dims)
    window_dims = iter(dn.update_window_dims)
    sizes = [1 if d in unit else updates.shape[next(window_dims)] for d in range(operand.ndim)]
    starts = [jnp.zeros((), idx.dtype)] * operand.ndim
    for k, d in enumerate(dn.scatter_dims_to_operand_dims):
        starts[d] = idx[k]
    out = jax.lax.dynamic_update_slice(
        operand, updates.reshape(sizes).astype(operand.dtype), starts
    )
    if p["mode"] == jax.lax.GatherScatterMode.FILL_OR_DROP:
        # dynamic_update_slice clamps a start that is out of range; scatter drops the update.
        ok = [
            (idx[k] >= 0) & (idx[k] <= operand.shape[d] - sizes[d])
            for k, d in enumerate(dn.scatter_dims_to_operand_dims)
        ]
        out = _select(functools.reduce(jnp.logical_and, ok, jnp.asarray(True)), out, operand)
    return out


def _select(pred: Array, on_true: Array, on_false: Array) -> Array:
    """jnp.where that onnxruntime can run: its CPU Where has no bool kernel, so bools go via uint8."""
    if on_true.dtype != jnp.bool_:
        return jnp.where(pred, on_true, on_false)
    as_u8 = lambda x: x.astype(jnp.uint8)
    return jnp.where(pred, as_u8(on_true), as_u8(on_false)).astype(jnp.bool_)


def _simplify_for_onnx(fn: Callable[..., Any], specs: Sequence[jax.ShapeDtypeStruct]) -> Callable:
    """`fn` as a flat function of lax primitives only (calls inlined, scans unrolled, the forms
    above rewritten), weights as constants. Same values as `fn` (test_export checks it)."""
    closed = jax.make_jaxpr(fn)(*specs)
    return lambda *args: tuple(_eval_jaxpr(closed.jaxpr, closed.consts, args))


# ----------------------------------------------------------------------------------------------
# The two formats
# ----------------------------------------------------------------------------------------------


def missing_modules(names: Sequence[str]) -> list[str]:
    """The modules among `names` that cannot be imported here."""
    missing = []
    for name in names:
        try:
            importlib.import_module(name)
        except ImportError:
            missing.append(name)
    return missing


def check_dependencies(config: ExportConfig) -> None:
    """Raise ExportError (one line: what is missing and how to install it) if a format of
    `config` cannot be written with the modules installed here."""
    for fmt in config.formats:
        missing = missing_modules(FORMAT_MODULES[fmt])
        if missing:
            what = "ONNX export" if fmt == "onnx" else "jax.export serialization"
            raise ExportError(
                f"{what} needs {', '.join(missing)}, not installed: {INSTALL_HINT[fmt]}"
            )


def export_onnx(step: PolicyStep, opset: int = 23) -> bytes:
    """The step as a serialized ONNX model (weights inside, one file), metadata in its props."""
    import onnx
    from jax2onnx import to_onnx

    specs = [s.as_struct() for s in step.inputs]
    flat = _simplify_for_onnx(step.fn, specs)
    # onnx_ir warns about every untyped scalar it skips while serialising: noise for users.
    serde_log = logging.getLogger("onnx_ir.serde")
    level = serde_log.level
    serde_log.setLevel(logging.ERROR)
    try:
        model = to_onnx(
            flat,
            specs,
            model_name="lf2wb_policy_step",
            opset=opset,
            input_names=[s.name for s in step.inputs],
            output_names=[s.name for s in step.outputs],
        )
    finally:
        serde_log.setLevel(level)
    _drop_unused_initializers(model)
    onnx.helper.set_model_props(model, {METADATA_FORMAT: json.dumps(step.metadata)})
    onnx.checker.check_model(model)
    return model.SerializeToString()


def _drop_unused_initializers(model: Any) -> None:
    """Remove weights no node reads (jax2onnx leaves a few behind; onnxruntime warns at load)."""
    import onnx

    nodes = list(model.graph.node)
    if any(
        a.type in (onnx.AttributeProto.GRAPH, onnx.AttributeProto.GRAPHS)
        for n in nodes
        for a in n.attribute
    ):
        return  # a subgraph may read outer initializers by name: leave the model as it is
    used = {name for n in nodes for name in n.input} | {o.name for o in model.graph.output}
    keep = [init for init in model.graph.initializer if init.name in used]
    del model.graph.initializer[:]
    model.graph.initializer.extend(keep)


def export_jax(step: PolicyStep, platforms: Sequence[str] = ("cpu", "cuda")) -> bytes:
    """The step as a serialized `jax.export.Exported` for `platforms` (load: jax.export.deserialize)."""
    specs = [s.as_struct() for s in step.inputs]
    exported = jax.export.export(jax.jit(step.fn), platforms=tuple(platforms))(*specs)
    return bytes(exported.serialize())


def load_jax_export(path: str | Path) -> Callable[..., tuple[Array, ...]]:
    """The exported step from a `policy.jax_export` file: call it with the inputs in order."""
    exported = jax.export.deserialize(bytearray(Path(path).read_bytes()))
    return exported.call


def onnx_session(path: str | Path, threads: int = 1) -> Any:
    """An onnxruntime CPU session on `path` with `threads` intra-op threads and 1 inter-op thread."""
    import onnxruntime as ort

    options = ort.SessionOptions()
    options.intra_op_num_threads = threads
    options.inter_op_num_threads = 1
    options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    return ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])


def read_metadata(out_dir: str | Path) -> dict[str, Any]:
    """The `policy.json` of an export directory."""
    return json.loads((Path(out_dir) / META_FILE).read_text())


def read_initial_state(out_dir: str | Path) -> dict[str, np.ndarray]:
    """The initial recurrent state ("state.<path>" -> array) of an export directory."""
    with np.load(Path(out_dir) / STATE_FILE) as data:
        return {k: data[k] for k in data.files}


# ----------------------------------------------------------------------------------------------
# Rolling a step over an episode (verification and the benchmark)
# ----------------------------------------------------------------------------------------------


def rollout_jax(
    step: PolicyStep, proprio: np.ndarray, depth: np.ndarray, depth_age: np.ndarray
) -> dict[str, np.ndarray]:
    """The JAX step over an episode (proprio [T, D_o], depth [T, H, W], depth_age [T]), from the
    initial state, as one jitted scan: every output stacked [T, ...] by name."""
    init = tuple(jnp.asarray(step.initial_state[n]) for n in step.state_names)
    n_out = len(step.outputs) - len(init)

    def body(state: tuple[Array, ...], obs: tuple[Array, Array, Array]) -> tuple[Any, Any]:
        outs = step.fn(*obs, *state)
        return tuple(outs[n_out:]), outs

    _, outs = jax.jit(lambda s, xs: jax.lax.scan(body, s, xs))(
        init, (jnp.asarray(proprio), jnp.asarray(depth), jnp.asarray(depth_age))
    )
    return {s.name: np.asarray(o) for s, o in zip(step.outputs, outs, strict=True)}


def rollout_onnx(
    session: Any,
    initial_state: Mapping[str, np.ndarray],
    proprio: np.ndarray,
    depth: np.ndarray,
    depth_age: np.ndarray,
    timer: Callable[[], float] | None = None,
) -> tuple[dict[str, np.ndarray], np.ndarray | None]:
    """An onnxruntime session over an episode, state fed back each step: (outputs [T, ...] by
    name, per-step wall seconds [T] of `session.run` alone if `timer` is given, else None)."""
    names = [o.name for o in session.get_outputs()]
    state = {k: np.asarray(v) for k, v in initial_state.items()}
    out_of = {k: names.index(NEXT_STATE_PREFIX + k[len(STATE_PREFIX) :]) for k in state}
    steps = proprio.shape[0]
    rows: list[list[np.ndarray]] = []
    times = np.zeros(steps) if timer is not None else None
    for t in range(steps):
        feed = {
            "proprio": proprio[t],
            "depth": depth[t],
            "depth_age": np.asarray(depth_age[t]),
            **state,
        }
        if timer is not None:
            t0 = timer()
            outs = session.run(names, feed)
            times[t] = timer() - t0
        else:
            outs = session.run(names, feed)
        state = {k: outs[i] for k, i in out_of.items()}
        rows.append(outs)
    return {n: np.stack([r[i] for r in rows]) for i, n in enumerate(names)}, times


def scripted_episode(
    steps: int,
    proprio_dim: int,
    depth_shape: tuple[int, int],
    update_every: int = 5,
    dt: float = 0.02,
    max_range: float = 2.0,
    seed: int = 0,
) -> dict[str, np.ndarray]:
    """A deterministic stand-in for a recorded episode: a trotting-like proprio signal with noise,
    a depth frame of a ground plane with a moving step edge refreshed every `update_every` steps,
    and the frame's age. Returns {"proprio" [T, D_o], "depth" [T, H, W], "depth_age" [T]}."""
    rng = np.random.default_rng(seed)
    t = np.arange(steps)[:, None] * dt
    freq = rng.uniform(0.5, 3.0, (1, proprio_dim))
    phase = rng.uniform(0, 2 * np.pi, (1, proprio_dim))
    proprio = np.sin(2 * np.pi * freq * t + phase) + 0.05 * rng.standard_normal(
        (steps, proprio_dim)
    )
    h, w = depth_shape
    rows = np.linspace(0.3, 1.0, h)[:, None]  # lower rows see the ground closer
    frames = []
    for k in range(-(-steps // update_every)):
        edge = (k * 3) % h
        base = np.broadcast_to(0.4 / rows, (h, w)).copy()
        base[:edge] *= 0.6  # a step edge rising up the image as the robot walks
        frames.append(np.clip(base + 0.01 * rng.standard_normal((h, w)), 0, max_range))
    depth = np.stack([frames[i // update_every] for i in range(steps)])
    age = (np.arange(steps) % update_every) * dt
    return {
        "proprio": proprio.astype(np.float32),
        "depth": depth.astype(np.float32),
        "depth_age": age.astype(np.float32),
    }


# ----------------------------------------------------------------------------------------------
# The command line
# ----------------------------------------------------------------------------------------------


def _checkpoint_dir(run_dir: Path) -> Path:
    """The directory `train.load_policy` reads for `run_dir`; ExportError if it holds no checkpoint."""
    from lf2wb_jax import checkpoint as ckpt
    from lf2wb_jax.train import CHECKPOINT_DIR, COMPACT_DIR

    if not run_dir.is_dir():
        raise ExportError(f"run directory {run_dir} does not exist")
    candidates = [run_dir / CHECKPOINT_DIR, run_dir / COMPACT_DIR, run_dir]
    if run_dir.name.isdigit():
        candidates.append(run_dir.parent)
    for d in candidates:
        if d.is_dir() and ckpt.latest_step(d) is not None:
            return d
    raise ExportError(
        f"{run_dir} holds no complete checkpoint (looked in {run_dir / CHECKPOINT_DIR}, "
        f"{run_dir / COMPACT_DIR} and {run_dir}); train first, or pass a run directory written by train.py"
    )


def _prepare_out_dir(out: Path, force: bool) -> None:
    if out.exists() and not out.is_dir():
        raise ExportError(f"--out {out} exists and is not a directory")
    if out.is_dir() and any(out.iterdir()) and not force:
        raise ExportError(f"--out {out} exists and is not empty (pass --force to overwrite)")


def export_policy(
    run_dir: str | Path, out: str | Path, config: ExportConfig | None = None, force: bool = False
) -> dict[str, Path]:
    """Load the latest checkpoint of `run_dir`, export it into `out`; returns {file kind: path}.

    Everything is built in memory before the first file is written, so a failure leaves `out`
    as it was; with `force` the artifacts of an earlier export there are replaced.
    """
    config = config or ExportConfig()
    run_dir, out = Path(run_dir), Path(out)
    _prepare_out_dir(out, force)
    _checkpoint_dir(run_dir)
    check_dependencies(config)
    from lf2wb_jax.train import load_policy

    step = make_policy_step(load_policy(run_dir))
    return write_export(step, out, config)


def write_export(step: PolicyStep, out: str | Path, config: ExportConfig) -> dict[str, Path]:
    """Serialize `step` in `config.formats` and write the artifacts + JSON + initial state to `out`."""
    check_dependencies(config)
    out = Path(out)
    blobs: dict[str, bytes] = {}
    meta = dict(step.metadata)
    files: dict[str, str] = {"metadata": META_FILE, "initial_state": STATE_FILE}
    if "onnx" in config.formats:
        blobs[ONNX_FILE] = export_onnx(step, config.opset)
        files["onnx"] = ONNX_FILE
        meta["onnx"] = {"opset": config.opset, "exporter": _version("jax2onnx")}
    if "jax" in config.formats:
        blobs[JAX_FILE] = export_jax(step, config.jax_platforms)
        files["jax"] = JAX_FILE
        meta["jax_export"] = {"platforms": list(config.jax_platforms), "jax": jax.__version__}
    meta["files"] = files
    buf = io.BytesIO()
    np.savez(buf, **step.initial_state)
    blobs[STATE_FILE] = buf.getvalue()
    blobs[META_FILE] = (json.dumps(meta, indent=2) + "\n").encode()

    out.mkdir(parents=True, exist_ok=True)
    for stale in ARTIFACT_FILES:
        if stale not in blobs and (out / stale).exists():
            (out / stale).unlink()
    for name, blob in blobs.items():
        (out / name).write_bytes(blob)
    paths = {kind: out / name for kind, name in files.items()}
    return paths


def _version(package: str) -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version(package)
    except PackageNotFoundError:
        return "unknown"


def main(argv: Sequence[str] | None = None) -> None:
    """`python -m lf2wb_jax.export RUN_DIR --out DIR [--format onnx|jax|all] [--force]`."""
    parser = argparse.ArgumentParser(
        prog="python -m lf2wb_jax.export",
        description="Export a trained policy's per-step function (with its memory state) for "
        "deployment: ONNX and/or a serialized jax.export, plus policy.json.",
    )
    parser.add_argument("run_dir", type=Path, help="run directory written by train.py")
    parser.add_argument("--out", type=Path, required=True, help="output directory")
    parser.add_argument(
        "--format", choices=FORMATS, default="all", help="what to write (default %(default)s)"
    )
    parser.add_argument("--force", action="store_true", help="overwrite a non-empty --out")
    parser.add_argument(
        "--opset", type=int, default=23, help="ONNX opset, 17-23 (default %(default)s)"
    )
    parser.add_argument(
        "--jax-platforms",
        default="cpu,cuda",
        help="jax.export platforms, comma separated (default %(default)s)",
    )
    args = parser.parse_args(argv)
    try:
        config = ExportConfig(
            format=args.format,
            opset=args.opset,
            jax_platforms=tuple(p for p in args.jax_platforms.split(",") if p),
        )
        # The cheap checks first, so a missing extra is reported before a checkpoint is read.
        _prepare_out_dir(args.out, args.force)
        _checkpoint_dir(args.run_dir)
        check_dependencies(config)
    except (ExportError, FileNotFoundError) as err:
        cli.fail("export", str(err))
    policy = cli.load_policy_or_exit("export", args.run_dir)
    try:
        paths = write_export(make_policy_step(policy), args.out, config)
    except ExportError as err:
        cli.fail("export", str(err))
    meta = read_metadata(args.out)
    print(
        f"exported {meta['source']['backbone']} policy (checkpoint step {meta['source']['step']}, "
        f"state {meta['state']['bytes']} bytes) to {args.out}:"
    )
    for kind, path in paths.items():
        print(f"  {kind:14s} {path}")


if __name__ == "__main__":
    main()
