"""The rollout recording format: one episode of one robot, saved as a versioned `.npz`.

A recording holds everything the viewer draws, already in the world frame, so replaying needs no
accelerator, no checkpoint and no env code: the terrain lane, the robot's bodies (their primitive
geoms from the MJCF and their poses per frame, from CPU `mujoco.mj_kinematics`), the depth camera
pose and image, the true and predicted elevation maps, the command phase, the per-step reward terms
and the termination cause.

Frame `t` is the state after control step `t` (frame 0 is the reset state, whose rewards are 0).
Shapes below use T frames, B bodies, G geoms, (R, C) terrain grid, (H, W) depth image, (HM, WM)
elevation map and K reward terms. Quaternions are (w, x, y, z), world frame z up.
"""

from __future__ import annotations

import dataclasses
import json
import zipfile
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import mujoco
import numpy as np

FORMAT_NAME = "lf2wb_jax.recording"
FORMAT_VERSION = 1

# Geom types the viewer can draw as primitive meshes (planes and heightfields are the terrain,
# which the recording carries as its own height grid; meshes are not used by the Lite3 model).
DRAWABLE_GEOM_TYPES = (
    int(mujoco.mjtGeom.mjGEOM_SPHERE),
    int(mujoco.mjtGeom.mjGEOM_CAPSULE),
    int(mujoco.mjtGeom.mjGEOM_ELLIPSOID),
    int(mujoco.mjtGeom.mjGEOM_CYLINDER),
    int(mujoco.mjtGeom.mjGEOM_BOX),
)

# name -> (dtype kind, shape). Letters are dimensions that must agree across fields; "f" float32,
# "i" int32 (int8 for phase is widened on load), "U" unicode string.
_SPEC: dict[str, tuple[str, tuple[str | int, ...]]] = {
    "dt": ("f", ()),  # seconds between frames
    "terrain_heights": ("f", ("R", "C")),  # metres; row along world y, column along world x
    "terrain_origin": ("f", (2,)),  # world (x, y) of sample (0, 0), metres
    "terrain_resolution": ("f", ()),  # metres between samples
    "body_names": ("U", ("B",)),  # MJCF body names (world body excluded)
    "body_pos": ("f", ("T", "B", 3)),  # world position of each body frame, metres
    "body_quat": ("f", ("T", "B", 4)),  # world orientation of each body frame
    "geom_body": ("i", ("G",)),  # index into body_names
    "geom_type": ("i", ("G",)),  # mujoco.mjtGeom value, one of DRAWABLE_GEOM_TYPES
    "geom_size": ("f", ("G", 3)),  # MuJoCo geom_size (half-sizes / radius, half-length)
    "geom_pos": ("f", ("G", 3)),  # geom position in its body frame
    "geom_quat": ("f", ("G", 4)),  # geom orientation in its body frame
    "geom_rgba": ("f", ("G", 4)),  # colour in [0, 1]
    "base_pos": ("f", ("T", 3)),  # torso position (the elevation map's centre), metres
    "base_yaw": ("f", ("T",)),  # torso yaw (the elevation map's heading), radians
    "camera_pos": ("f", ("T", 3)),  # depth camera position, world, metres
    "camera_quat": ("f", ("T", 4)),  # camera->world; the camera looks along its +x, y left, z up
    "camera_hfov": ("f", ()),  # horizontal field of view, radians
    "depth": ("f", ("T", "H", "W")),  # depth image the policy saw at this frame, metres
    "depth_max_range": ("f", ()),  # metres (depth == max range where nothing was hit)
    "map_offsets": ("f", ("HM", "WM", 2)),  # cell centres in the yaw-aligned body frame, metres
    "map_true": ("f", ("T", "HM", "WM")),  # terrain z minus base z, metres
    "map_pred": ("f", ("T", "HM", "WM")),  # the estimator's prediction of map_true (optional)
    "phase": ("i", ("T",)),  # 0 forward, 1 backward
    "reward_names": ("U", ("K",)),  # reward term names (without the "reward/" prefix)
    "rewards": ("f", ("T", "K")),  # per-step reward terms
    "done_step": ("i", ()),  # frame at which the episode ended, -1 if it did not end
    "termination": ("U", ()),  # cause of the end ("" if it did not end)
    "metadata": ("U", ()),  # JSON object: protocol, delta, seed, checkpoint, source, ...
}
_OPTIONAL = frozenset({"map_pred"})
_DTYPES = {"f": np.float32, "i": np.int32, "U": np.str_}


class RecordingError(ValueError):
    """A recording file or array set that does not follow the recording format."""


@dataclasses.dataclass(frozen=True, eq=False)
class Recording:
    """One recorded episode (see the module docstring for every field's units and shape)."""

    dt: float
    terrain_heights: np.ndarray
    terrain_origin: np.ndarray
    terrain_resolution: float
    body_names: tuple[str, ...]
    body_pos: np.ndarray
    body_quat: np.ndarray
    geom_body: np.ndarray
    geom_type: np.ndarray
    geom_size: np.ndarray
    geom_pos: np.ndarray
    geom_quat: np.ndarray
    geom_rgba: np.ndarray
    base_pos: np.ndarray
    base_yaw: np.ndarray
    camera_pos: np.ndarray
    camera_quat: np.ndarray
    camera_hfov: float
    depth: np.ndarray
    depth_max_range: float
    map_offsets: np.ndarray
    map_true: np.ndarray
    phase: np.ndarray
    reward_names: tuple[str, ...]
    rewards: np.ndarray
    done_step: int = -1
    termination: str = ""
    metadata: Mapping[str, Any] = dataclasses.field(default_factory=dict)
    map_pred: np.ndarray | None = None

    def __post_init__(self) -> None:
        arrays = _validate(self._raw_arrays())
        for name, value in arrays.items():
            object.__setattr__(self, name, _from_array(name, value))

    def _raw_arrays(self) -> dict[str, Any]:
        raw = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        raw["metadata"] = json.dumps(dict(raw["metadata"]), sort_keys=True, default=_json_default)
        if raw["map_pred"] is None:
            del raw["map_pred"]
        return raw

    @property
    def num_frames(self) -> int:
        """Number of frames T."""
        return int(self.body_pos.shape[0])

    @property
    def num_bodies(self) -> int:
        """Number of bodies B (the MJCF's bodies without the world body)."""
        return len(self.body_names)

    def to_arrays(self) -> dict[str, np.ndarray]:
        """The format's named arrays (with `format` and `format_version`), as written to disk."""
        arrays = {k: np.asarray(v) for k, v in _validate(self._raw_arrays()).items()}
        arrays["format"] = np.asarray(FORMAT_NAME)
        arrays["format_version"] = np.asarray(FORMAT_VERSION, np.int32)
        return arrays

    def save(self, path: str | Path) -> Path:
        """Write the recording to `path` (a compressed .npz; the suffix is added if missing)."""
        path = Path(path)
        if path.suffix != ".npz":
            path = path.with_name(path.name + ".npz")
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.name + ".tmp.npz")
        np.savez_compressed(tmp, **self.to_arrays())
        tmp.replace(path)  # atomic: a reader never sees half a file
        return path


def load_recording(path: str | Path) -> Recording:
    """Read and validate a recording; raises `RecordingError` naming the file and the problem."""
    path = Path(path)
    if not path.is_file():
        raise RecordingError(f"{path}: no such recording file")
    try:
        with np.load(path, allow_pickle=False) as npz:
            arrays = {k: npz[k] for k in npz.files}
    except (zipfile.BadZipFile, OSError, EOFError, ValueError) as e:
        raise RecordingError(f"{path}: not a readable .npz recording ({e})") from e
    try:
        return recording_from_arrays(arrays)
    except RecordingError as e:
        raise RecordingError(f"{path}: {e}") from e


def recording_from_arrays(arrays: Mapping[str, np.ndarray]) -> Recording:
    """Build a `Recording` from the format's named arrays (checks the format name and version)."""
    arrays = dict(arrays)
    fmt = str(arrays.pop("format", ""))
    if fmt != FORMAT_NAME:
        raise RecordingError(f"not an {FORMAT_NAME} file (format field is {fmt!r})")
    version = arrays.pop("format_version", None)
    if version is None or np.asarray(version).shape != () or int(version) != FORMAT_VERSION:
        raise RecordingError(
            f"format_version {None if version is None else version.tolist()!r} is not supported "
            f"(this code reads version {FORMAT_VERSION})"
        )
    unknown = sorted(set(arrays) - set(_SPEC))
    if unknown:
        raise RecordingError(f"unknown fields {unknown}")
    checked = _validate(arrays)
    return Recording(**{k: _from_array(k, v) for k, v in checked.items()})


def _validate(raw: Mapping[str, Any]) -> dict[str, np.ndarray]:
    """Coerce to the format's dtypes and check presence, shapes, agreement and value ranges."""
    missing = sorted(set(_SPEC) - _OPTIONAL - set(raw))
    if missing:
        raise RecordingError(f"missing fields {missing}")
    dims: dict[str, tuple[int, str]] = {}
    out: dict[str, np.ndarray] = {}
    for name, (kind, shape) in _SPEC.items():
        if name not in raw:
            continue
        out[name] = _coerce(name, raw[name], kind)
        _check_shape(name, out[name].shape, shape, dims)
    _check_values(out, {d: size for d, (size, _) in dims.items()})
    return out


def _coerce(name: str, value: Any, kind: str) -> np.ndarray:
    arr = np.asarray(value)
    if kind == "U":
        if arr.size == 0:  # an empty tuple of names arrives as float64
            arr = arr.astype(np.str_)
        if arr.dtype.kind != "U":
            raise RecordingError(f"field {name!r} must hold strings, got dtype {arr.dtype}")
        return arr
    if arr.dtype.kind not in ("f", "i", "u", "b") or (kind == "i" and arr.dtype.kind == "f"):
        raise RecordingError(f"field {name!r} must be numeric ({kind}), got dtype {arr.dtype}")
    arr = arr.astype(_DTYPES[kind])
    if kind == "f" and not np.all(np.isfinite(arr)):
        raise RecordingError(f"field {name!r} holds non-finite values (NaN or inf)")
    return arr


def _check_shape(
    name: str, got: tuple[int, ...], spec: tuple[str | int, ...], dims: dict[str, tuple[int, str]]
) -> None:
    """Check `got` against `spec`; a letter takes its size from the first field that has it."""
    want = ", ".join(f"{d}={dims[d][0]}" if d in dims else str(d) for d in spec)
    where = "; ".join(f"{d}={dims[d][0]} comes from {dims[d][1]!r}" for d in spec if d in dims)
    ok = len(got) == len(spec) and all(
        size == (dims.setdefault(d, (size, name))[0] if isinstance(d, str) else d)
        for size, d in zip(got, spec, strict=False)
    )
    if not ok:
        raise RecordingError(
            f"field {name!r} has shape {got}, expected ({want})" + (f"; {where}" if where else "")
        )


def _check_values(a: dict[str, np.ndarray], dims: dict[str, int]) -> None:
    def need(ok: bool, message: str) -> None:
        if not ok:
            raise RecordingError(message)

    need(dims["T"] >= 1, "a recording needs at least one frame (T=0)")
    need(
        dims["R"] >= 2 and dims["C"] >= 2,
        f"terrain grid must be at least 2x2, got {dims['R']}x{dims['C']}",
    )
    for name in ("dt", "terrain_resolution", "depth_max_range"):
        need(float(a[name]) > 0, f"field {name!r} must be > 0, got {float(a[name])}")
    need(
        0 < float(a["camera_hfov"]) < np.pi,
        f"camera_hfov must be in (0, pi) radians, got {float(a['camera_hfov'])}",
    )
    for name in ("body_quat", "geom_quat", "camera_quat"):
        norm = np.linalg.norm(a[name], axis=-1)
        need(
            bool(np.all(np.abs(norm - 1) < 1e-3)),
            f"field {name!r} holds non-unit quaternions (norm range [{norm.min():.4f}, {norm.max():.4f}])",
        )
    names = a["body_names"].tolist()
    need(len(set(names)) == len(names), f"body_names are not unique: {names}")
    gb = a["geom_body"]
    need(
        bool(np.all((gb >= 0) & (gb < dims["B"]))),
        f"geom_body indices must be in [0, {dims['B']}), got {gb.tolist()}",
    )
    bad_types = sorted(set(a["geom_type"].tolist()) - set(DRAWABLE_GEOM_TYPES))
    need(
        not bad_types,
        f"geom_type holds types {bad_types} that are not drawable primitives {DRAWABLE_GEOM_TYPES}",
    )
    need(bool(np.all(a["geom_size"] >= 0)), "geom_size must be >= 0")
    need(bool(np.all((a["geom_rgba"] >= 0) & (a["geom_rgba"] <= 1))), "geom_rgba must be in [0, 1]")
    need(
        bool(np.all(np.isin(a["phase"], (0, 1)))),
        f"phase must be 0 (forward) or 1 (backward), got values {np.unique(a['phase']).tolist()}",
    )
    depth, max_range = a["depth"], float(a["depth_max_range"])
    need(
        bool(np.all((depth >= 0) & (depth <= max_range * (1 + 1e-5)))),
        f"depth must be in [0, depth_max_range={max_range}], got [{depth.min()}, {depth.max()}]",
    )
    done = int(a["done_step"])
    need(-1 <= done < dims["T"], f"done_step must be -1 or a frame in [0, {dims['T']}), got {done}")
    need(
        (done >= 0) == bool(str(a["termination"])),
        f"termination must be given exactly when done_step >= 0 (done_step={done}, termination={str(a['termination'])!r})",
    )
    try:
        meta = json.loads(str(a["metadata"]))
    except json.JSONDecodeError as e:
        raise RecordingError(f"metadata is not JSON ({e})") from e
    need(isinstance(meta, dict), f"metadata must be a JSON object, got {type(meta).__name__}")


def _from_array(name: str, value: np.ndarray) -> Any:
    """The dataclass attribute for a checked array: Python scalars, tuples of str, dict metadata."""
    kind, shape = _SPEC[name]
    if name == "metadata":
        return json.loads(str(value))
    if kind == "U":
        return str(value) if shape == () else tuple(str(s) for s in value.tolist())
    if shape == ():
        return float(value) if kind == "f" else int(value)
    return value


def _json_default(x: Any) -> Any:
    if isinstance(x, np.generic | np.ndarray):
        return x.tolist()
    if isinstance(x, Path):
        return str(x)
    raise TypeError(f"metadata value {x!r} of type {type(x).__name__} is not JSON-serialisable")


# ---------------------------------------------------------------------------------------------
# CPU MuJoCo at record time: the robot's geometry and its body poses.


def body_names(model: mujoco.MjModel) -> tuple[str, ...]:
    """The MJCF's body names without the world body (body ids 1..nbody-1)."""
    return tuple(model.body(i).name or f"body{i}" for i in range(1, model.nbody))


def body_poses(model: mujoco.MjModel, qpos: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World poses of bodies 1..nbody-1 for each row of qpos [T, nq]: pos [T, B, 3], quat [T, B, 4]."""
    qpos = np.asarray(qpos, np.float64)
    if qpos.ndim != 2 or qpos.shape[1] != model.nq:
        raise ValueError(f"qpos must have shape [T, nq={model.nq}], got {qpos.shape}")
    data = mujoco.MjData(model)
    pos = np.empty((qpos.shape[0], model.nbody - 1, 3), np.float32)
    quat = np.empty((qpos.shape[0], model.nbody - 1, 4), np.float32)
    for t, q in enumerate(qpos):
        data.qpos[:] = q
        mujoco.mj_kinematics(model, data)  # positions only: no dynamics needed to draw a pose
        pos[t] = data.xpos[1:]
        quat[t] = data.xquat[1:]
    return pos, quat


def geom_table(
    model: mujoco.MjModel, groups: tuple[int, ...] | None = None, min_alpha: float = 0.99
) -> dict[str, np.ndarray]:
    """The drawable geoms of bodies 1..nbody-1 as the format's `geom_*` arrays (body index 0-based).

    Keeps primitive geoms at least `min_alpha` opaque (the default leaves out translucent
    collision proxies drawn over the visual geoms), optionally only the MJCF geom `groups`.
    A geom with a material takes the material's colour, as MuJoCo's renderer does.
    """
    rgba = np.where(
        (model.geom_matid >= 0)[:, None], model.mat_rgba[model.geom_matid], model.geom_rgba
    )
    keep = (
        np.isin(model.geom_type, DRAWABLE_GEOM_TYPES)
        & (model.geom_bodyid > 0)
        & (rgba[:, 3] >= min_alpha)
    )
    if groups is not None:
        keep &= np.isin(model.geom_group, groups)
    idx = np.flatnonzero(keep)
    return {
        "geom_body": (model.geom_bodyid[idx] - 1).astype(np.int32),
        "geom_type": model.geom_type[idx].astype(np.int32),
        "geom_size": model.geom_size[idx].astype(np.float32),
        "geom_pos": model.geom_pos[idx].astype(np.float32),
        "geom_quat": model.geom_quat[idx].astype(np.float32),
        "geom_rgba": np.clip(rgba[idx], 0, 1).astype(np.float32),
    }


def yaw_from_quat(quat: np.ndarray) -> np.ndarray:
    """Heading (rotation about world z) of wxyz quaternions [..., 4], radians."""
    w, x, y, z = np.moveaxis(np.asarray(quat, np.float64), -1, 0)
    return np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z)).astype(np.float32)


def quat_from_matrix(rot: np.ndarray) -> np.ndarray:
    """wxyz unit quaternions [..., 4] of rotation matrices [..., 3, 3] (MuJoCo's conversion)."""
    rot = np.asarray(rot, np.float64)
    flat = rot.reshape(-1, 9)
    out = np.empty((flat.shape[0], 4))
    for i, m in enumerate(flat):
        mujoco.mju_mat2Quat(out[i], m)
    return out.reshape(*rot.shape[:-2], 4).astype(np.float32)


def crop_terrain(
    heights: np.ndarray,
    origin: np.ndarray,
    resolution: float,
    xy: np.ndarray,
    margin: float = 1.5,
) -> tuple[np.ndarray, np.ndarray]:
    """The part of a height grid [R, C] within `margin` metres of the path xy [T, 2]: (heights, origin)."""
    heights = np.asarray(heights, np.float32)
    origin = np.asarray(origin, np.float32)
    lo = np.floor((xy.min(0) - margin - origin) / resolution).astype(int)
    hi = np.ceil((xy.max(0) + margin - origin) / resolution).astype(int) + 1
    c0, r0 = np.maximum(lo, 0)
    c1, r1 = np.minimum(hi, (heights.shape[1], heights.shape[0]))
    if r1 - r0 < 2 or c1 - c0 < 2:
        raise ValueError(f"the path {xy.min(0)}..{xy.max(0)} does not overlap the terrain grid")
    return heights[r0:r1, c0:c1], origin + resolution * np.array([c0, r0], np.float32)


# ---------------------------------------------------------------------------------------------
# Producing recordings: the scripted walk (no checkpoint) and the assembly shared by rollouts.


def assemble(
    model: mujoco.MjModel,
    qpos: np.ndarray,
    *,
    dt: float,
    terrain: Any,
    cam_pos: np.ndarray,
    cam_rot: np.ndarray,
    camera_hfov: float,
    depth: np.ndarray,
    depth_max_range: float,
    map_offsets: np.ndarray,
    map_true: np.ndarray,
    phase: np.ndarray,
    map_pred: np.ndarray | None = None,
    rewards: Mapping[str, np.ndarray] | None = None,
    done_step: int = -1,
    termination: str = "",
    metadata: Mapping[str, Any] | None = None,
    terrain_margin: float = 1.5,
) -> Recording:
    """A `Recording` from one rollout's per-step arrays [T, ...] (poses from CPU kinematics).

    `terrain` is an `envs.terrain.Terrain` (heights, origin, resolution); it is cropped to the
    path. `cam_rot` [T, 3, 3] is camera->world in the env's convention (looks along +x).
    `rewards` maps term names to [T] values.
    """
    pos, quat = body_poses(model, qpos)
    heights, origin = crop_terrain(
        np.asarray(terrain.heights), np.asarray(terrain.origin), float(terrain.resolution),
        pos[:, 0, :2], margin=terrain_margin,
    )  # fmt: skip
    rewards = dict(rewards or {})
    num_frames = pos.shape[0]
    reward_values = (
        np.stack([np.asarray(v, np.float32).reshape(num_frames) for v in rewards.values()], -1)
        if rewards
        else np.zeros((num_frames, 0), np.float32)
    )
    return Recording(
        dt=dt,
        terrain_heights=heights,
        terrain_origin=origin,
        terrain_resolution=float(terrain.resolution),
        body_names=body_names(model),
        body_pos=pos,
        body_quat=quat,
        **geom_table(model),
        base_pos=pos[:, 0],
        base_yaw=yaw_from_quat(quat[:, 0]),
        camera_pos=np.asarray(cam_pos, np.float32),
        camera_quat=quat_from_matrix(cam_rot),
        camera_hfov=camera_hfov,
        depth=np.clip(np.asarray(depth, np.float32), 0.0, depth_max_range),
        depth_max_range=depth_max_range,
        map_offsets=np.asarray(map_offsets, np.float32),
        map_true=np.asarray(map_true, np.float32),
        map_pred=None if map_pred is None else np.asarray(map_pred, np.float32),
        phase=np.asarray(phase, np.int32),
        reward_names=tuple(rewards),
        rewards=reward_values,
        done_step=done_step,
        termination=termination,
        metadata=dict(metadata or {}),
    )


def record_scripted(
    protocol: str | Any = "P1",
    delta: float = 0.4,
    seed: int = 0,
    terrain_type: str = "mixed",
    cfg: Any = None,
    terrain_cfg: Any = None,
) -> Recording:
    """A scripted forward-then-backward walk (the memory benchmark's path) as a recording.

    `protocol` is a name ("P1".."P5") or a `lf2wb_jax.protocols.Protocol`; `cfg` a
    `ScriptedConfig` and `terrain_cfg` a `TerrainConfig` (defaults: the paper's). The joints
    follow the scripted trot; there is no estimator, so the recording has no `map_pred`.
    """
    import jax  # deferred: replaying a recording needs neither JAX nor the env

    from envs import depth as depth_lib
    from envs import elevation as elevation_lib
    from envs import terrain as terrain_lib
    from envs.constants import DEFAULT_POSE, XML_PATH
    from lf2wb_jax import protocols, scripted

    cfg = cfg if cfg is not None else scripted.ScriptedConfig()
    terrain_cfg = terrain_cfg if terrain_cfg is not None else terrain_lib.TerrainConfig()
    proto = protocols.get_protocols([protocol])[0] if isinstance(protocol, str) else protocol
    schedule = proto.schedule(cfg.dt)
    terrain = terrain_lib.generate_lane(terrain_cfg, delta, terrain_type, seed)
    lane_cfg = terrain_lib.single_lane_config(terrain_cfg, delta, terrain_type, seed)
    start = terrain_lib.lane_start(lane_cfg, 0, 0)
    episode_fn = jax.jit(scripted.scripted_episode, static_argnums=(3, 4, 5, 6))
    ep = episode_fn(
        jax.random.key(seed),
        terrain,
        start,
        schedule.total_steps,
        schedule.forward_steps,
        cfg,
        schedule.pause_steps,
    )
    q, _ = scripted.synthetic_joints(ep.pose, cfg)
    cam_pos, cam_rot = jax.vmap(lambda p, r: depth_lib.camera_pose(p, r, cfg.camera))(
        ep.pose.pos, ep.pose.rot
    )
    ep, q, cam_pos, cam_rot = jax.device_get((ep, q, cam_pos, cam_rot))
    model = mujoco.MjModel.from_xml_path(str(XML_PATH))
    qpos = np.concatenate(
        [ep.pose.pos, quat_from_matrix(ep.pose.rot), np.asarray(DEFAULT_POSE) + q], axis=-1
    )
    return assemble(
        model,
        qpos,
        dt=cfg.dt,
        terrain=terrain,
        cam_pos=cam_pos,
        cam_rot=cam_rot,
        camera_hfov=np.deg2rad(cfg.camera.hfov_deg),
        depth=ep.frames[ep.frame_index],
        depth_max_range=cfg.camera.max_range,
        map_offsets=elevation_lib.map_points(cfg.map),
        map_true=ep.map,
        phase=ep.pose.phase,
        metadata={
            "source": "scripted",
            "protocol": proto.label,
            "delta": delta,
            "seed": seed,
            "terrain_type": terrain_type,
        },
    )


def make_env_rollout(
    env: Any, act: Any, num_steps: int, level: int = 0, terrain_type: int = 0
) -> Any:
    """A jitted `rollout(key, act_state) -> frames` of one `envs.lite3.Lite3Env` episode on lane
    (level, terrain_type): per-frame arrays [num_steps, ...] (qpos, depth, maps, phase, done,
    termination cause, reward terms, the commanded (forward, backward) speeds).

    `act(act_state, obs, reset) -> (act_state, action [12], map_pred [H_m, W_m] or None)` is
    called on the unbatched obs of each frame before its step, so frame t holds the state after
    step t and the prediction made from that state's obs.
    """
    import jax
    import jax.numpy as jnp

    def body(carry: Any, _: Any) -> tuple[Any, Any]:
        state, a_state, first = carry
        a_state, action, pred = act(a_state, state.obs, first)
        true_map = state.obs["privileged"]["map"]
        frame = {
            "qpos": state.pipeline_state.qpos,
            "depth": state.obs["depth"],
            "map_true": true_map,
            "map_pred": jnp.full_like(true_map, jnp.nan) if pred is None else pred,
            "phase": state.info["phase"],
            "speeds": state.info["speeds"],  # (forward, backward) commanded, m/s
            "done": state.done,
            "cause": state.info["termination_cause"],
            "rewards": {
                k[len("reward/") :]: v for k, v in state.metrics.items() if k.startswith("reward/")
            },
        }
        return (env.step(state, action), a_state, jnp.bool_(False)), frame

    @jax.jit
    def rollout(key: Any, a_state: Any) -> Any:
        state = env.reset_on_lane(key, jnp.int32(level), jnp.int32(terrain_type), jnp.int32(0))
        return jax.lax.scan(body, (state, a_state, jnp.bool_(True)), None, length=num_steps)[1]

    return rollout


def recording_from_frames(
    env: Any, frames: Mapping[str, Any], metadata: Mapping[str, Any] | None = None
) -> Recording:
    """The recording of `make_env_rollout`'s frames, cut after the first `done` (the env does
    not auto-reset here, so later frames belong to no episode)."""
    import jax
    import jax.numpy as jnp

    from envs import depth as depth_lib
    from envs import elevation as elevation_lib
    from envs import lite3

    cfg = env.cfg
    frames = jax.device_get(frames)
    done = np.flatnonzero(np.asarray(frames["done"]) > 0)
    length = int(done[0]) + 1 if len(done) else int(np.asarray(frames["done"]).shape[0])
    frames = jax.tree.map(lambda x: np.asarray(x)[:length], frames)
    qpos = frames["qpos"].astype(np.float64)
    rot = np.stack([_quat_mat(q) for q in qpos[:, 3:7]])
    cam_pos, cam_rot = jax.vmap(lambda p, r: depth_lib.camera_pose(p, r, cfg.camera))(
        jnp.asarray(qpos[:, :3], jnp.float32), jnp.asarray(rot, jnp.float32)
    )
    pred = frames["map_pred"]
    # The episode's commanded speeds (drawn at its reset) beside what the caller says of it.
    metadata = {"commanded_speeds_mps": [float(v) for v in frames["speeds"][0]], **(metadata or {})}
    return assemble(
        env.mj_model,
        qpos,
        dt=float(env.dt),
        terrain=env.terrain,
        cam_pos=np.asarray(cam_pos),
        cam_rot=np.asarray(cam_rot),
        camera_hfov=np.deg2rad(cfg.camera.hfov_deg),
        depth=frames["depth"],
        depth_max_range=cfg.camera.max_range,
        map_offsets=elevation_lib.map_points(cfg.map),
        map_true=frames["map_true"],
        map_pred=None if np.isnan(pred).any() else pred,
        phase=frames["phase"],
        rewards=frames["rewards"],
        done_step=length - 1 if len(done) else -1,
        termination=lite3.CAUSES[int(frames["cause"][length - 1])] if len(done) else "",
        metadata=metadata,
    )


def record_env_rollout(
    env: Any,
    act: Any,
    act_state: Any,
    key: Any,
    num_steps: int,
    level: int = 0,
    terrain_type: int = 0,
    metadata: Mapping[str, Any] | None = None,
) -> Recording:
    """Roll out and record one env episode (see `make_env_rollout` for `act`'s signature)."""
    frames = make_env_rollout(env, act, num_steps, level, terrain_type)(key, act_state)
    return recording_from_frames(env, frames, metadata)


def protocol_env(env_cfg: Any, protocol: Any, delta: float, terrain_type: str, seed: int) -> Any:
    """A Lite3 env on one lane of difficulty `delta` whose episode is the protocol's schedule
    (`protocols.protocol_env_config`, as evaluation builds it: lanes lengthened to fit)."""
    from envs import lite3
    from lf2wb_jax import protocols

    env_cfg = protocols.protocol_env_config(env_cfg, protocol, (delta,), (terrain_type,), seed)
    return lite3.Lite3Env(env_cfg)


def record_policy(
    run_dir: str | Path,
    protocol: str | Any = "P1",
    delta: float = 0.4,
    seed: int = 0,
    terrain_type: str = "mixed",
    step: int | None = None,
) -> Recording:
    """Roll out a checkpoint's deterministic policy on one lane under a protocol and record it
    (the estimator's map prediction included)."""
    from lf2wb_jax import train

    policy = train.load_policy(run_dir, step)
    return record_loaded_policy(policy, protocol, delta, seed, terrain_type, run_dir=run_dir)


def record_loaded_policy(
    policy: Any,
    protocol: str | Any = "P1",
    delta: float = 0.4,
    seed: int = 0,
    terrain_type: str = "mixed",
    run_dir: str | Path | None = None,
) -> Recording:
    """`record_policy` for a `train.LoadedPolicy` already in memory (`run_dir` only labels it)."""
    import jax

    from lf2wb_jax import protocols

    proto = protocols.get_protocols([protocol])[0] if isinstance(protocol, str) else protocol
    env = protocol_env(policy.config.env, proto, delta, terrain_type, seed)

    def act(est_state: Any, obs: Any, reset: Any) -> tuple[Any, Any, Any]:
        batched = jax.tree.map(lambda x: x[None], obs)
        est_state, action, out = policy.act(est_state, batched, reset[None])
        return est_state, action[0], out.map[0]

    return record_env_rollout(
        env,
        act,
        policy.estimator.initial_state(1),
        jax.random.key(seed),
        proto.schedule(env.dt).total_steps,
        metadata={
            "source": "policy",
            "run_dir": str(run_dir if run_dir is not None else policy.path),
            "checkpoint_step": int(policy.step),
            "protocol": proto.label,
            "delta": delta,
            "seed": seed,
            "terrain_type": terrain_type,
        },
    )


def _quat_mat(q: np.ndarray) -> np.ndarray:
    m = np.empty(9)
    mujoco.mju_quat2Mat(m, np.asarray(q, np.float64))
    return m.reshape(3, 3)
