"""The Lite3 forward-then-backward locomotion env on MJX (Brax `Env` protocol, single env).

One episode: the robot starts on the pad of its curriculum lane facing +x, is commanded forward
at a sampled speed for `t_forward` seconds, then backward along the same lane for `t_backward`
seconds (or phase lengths drawn per episode up to `t_forward_max` / `t_backward_max`), heading
held at the lane direction. Physics 5 ms x 4 substeps with explicit PD control,
50 Hz actions. See docs/env.md for the observation layout, rewards, termination and randomisation.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

# MJX before Brax (whose env base imports it), through the one module that silences its banner.
from envs._mjx import mjx

# isort: split
import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from brax.envs.base import Env, State

from envs import constants as C
from envs import randomize, rewards
from envs.curriculum import CurriculumConfig, init_curriculum
from envs.depth import CameraConfig, apply_sensor_model, camera_pose, render_depth
from envs.elevation import MapConfig, sample_elevation_map
from envs.terrain import (
    Terrain,
    TerrainConfig,
    check_lane_fits,
    generate_terrain,
    height_at,
    hfield_asset,
    lane_start,
)

COLLISION_MODES: tuple[str, ...] = ("feet", "feet_shanks", "legs", "all")
# Termination causes recorded in info["termination_cause"] (0 while the episode runs). A torso
# and a thigh on the ground are told apart (thigh_contact, appended so that the older codes keep
# their numbers), so an evaluation says which of the two ends the walk back.
(
    CAUSE_NONE,
    CAUSE_TORSO_CONTACT,
    CAUSE_ORIENTATION,
    CAUSE_FALL,
    CAUSE_TIMEOUT,
    CAUSE_NONFINITE,
    CAUSE_THIGH_CONTACT,
) = range(7)
CAUSES: tuple[str, ...] = (
    "none",
    "torso_contact",
    "orientation",
    "fall",
    "timeout",
    "nonfinite",
    "thigh_contact",
)


def _range(cls: str, name: str, lo_hi: tuple[float, float], lo_bound: float = 0.0) -> None:
    lo, hi = lo_hi
    if not lo_bound <= lo <= hi:
        raise ValueError(f"{cls}.{name} must satisfy {lo_bound} <= low <= high, got {lo_hi!r}")


@dataclass(frozen=True)
class CommandConfig:
    """The forward-then-backward command schedule (m/s, s, rad)."""

    forward_speed: tuple[float, float] = (0.3, 1.0)  # m/s, drawn per episode
    backward_speed: tuple[float, float] = (0.3, 0.8)  # m/s, drawn per episode
    t_forward: float = 10.0  # s
    t_backward: float = 10.0  # s
    heading_gain: float = 0.5  # yaw-rate command = gain * (held heading - yaw), rad/s per rad
    max_yaw_rate: float = 1.0  # rad/s, clip of the heading controller
    init_yaw: float = 0.1  # rad, initial yaw ~ U(-init_yaw, init_yaw); the held heading is 0
    # Cap the backward speed at v_f * t_forward / t_backward, so the commanded backward distance
    # never exceeds the forward one and the robot walks back only over terrain it saw (drawn
    # independently, a third of the episodes sent it further back than it came, some onto the
    # neighbouring lane's end that no camera ever saw).
    backward_within_forward: bool = True
    # Per-episode phase lengths: when set, each episode's forward phase lasts U(t_forward,
    # t_forward_max) s and its backward phase U(t_backward, t_backward_max) s, in whole control
    # steps. The paper trains on 10 s -> 10 s only and tests 20-30 s phases (P2-P5); an estimator
    # trained on P3's 20 s walks did better on P5 with its memory zeroed as well as kept (session
    # 17, docs/memory.md), so phases as long as the tests' are the option to train with.
    t_forward_max: float | None = None  # s, None: every forward phase lasts t_forward
    t_backward_max: float | None = None  # s, None: every backward phase lasts t_backward

    def __post_init__(self) -> None:
        _range("CommandConfig", "forward_speed", self.forward_speed)
        _range("CommandConfig", "backward_speed", self.backward_speed)
        for name in ("t_forward", "t_backward"):
            if getattr(self, name) < 0.0:
                raise ValueError(f"CommandConfig.{name} must be >= 0, got {getattr(self, name)}")
        if self.t_forward + self.t_backward <= 0.0:
            raise ValueError("CommandConfig.t_forward + t_backward must be > 0")
        for name, low in (("t_forward_max", self.t_forward), ("t_backward_max", self.t_backward)):
            top = getattr(self, name)
            if top is not None and not (math.isfinite(top) and top >= low):
                raise ValueError(
                    f"CommandConfig.{name} must be None or >= {name[:-4]} ({low} s), got {top!r}"
                )
        if self.max_yaw_rate < 0.0 or self.heading_gain < 0.0:
            raise ValueError(
                f"CommandConfig.heading_gain / max_yaw_rate must be >= 0, got "
                f"{self.heading_gain}, {self.max_yaw_rate}"
            )

    @property
    def longest(self) -> tuple[float, float]:
        """The longest (forward, backward) phase an episode can draw, s."""
        f = self.t_forward if self.t_forward_max is None else self.t_forward_max
        b = self.t_backward if self.t_backward_max is None else self.t_backward_max
        return f, b

    def describe(self) -> str:
        """The schedule in words, e.g. '10 s forward → 10 s back' or '10-30 s forward → ...'."""

        def span(low: float, high: float) -> str:
            return f"{low:g} s" if high == low else f"{low:g}-{high:g} s"

        (f, b), lows = self.longest, (self.t_forward, self.t_backward)
        return f"{span(lows[0], f)} forward → {span(lows[1], b)} back"

    @property
    def varied(self) -> bool:
        """Whether phase lengths are drawn per episode (either `*_max` wider than its base)."""
        return self.longest != (self.t_forward, self.t_backward)


@dataclass(frozen=True)
class ControlConfig:
    """PD joint control: target = default pose + scale * action; torque clipped to the limits."""

    # Stiffer than DEEP Robotics' Isaac setups (20-30 / 0.7-1): with this model's com 1.5 cm
    # behind the feet, Kp 30-50 sags nose-up and a 0.3 m drop folds the hind legs (docs/env.md).
    kp: float = 60.0  # N m / rad
    kd: float = 2.0  # N m s / rad
    action_scale: float = 0.25  # rad per unit action
    hipx_scale: float = 0.5  # extra factor on HipX actions (Isaac Lab: 0.125 rad)
    action_clip: float = 5.0  # |action| clip before scaling
    physics_dt: float = 0.005  # s
    n_substeps: int = 4  # physics steps per control step
    # Which robot geoms collide with the terrain in the physics (the rest are detected
    # geometrically for rewards/termination only): "feet", "feet_shanks", "legs" (feet, shanks
    # and thigh capsules reaching the knee) or "all" (feet, shanks, thigh and torso boxes).
    # Training does not end an episode on a thigh (episode.thigh_contact_terminates), so in
    # "feet_shanks" a thigh passes through a step edge it meets, which walking back the hind
    # knees lead into; "legs" makes the thighs and knees meet the terrain (docs/env.md).
    collision: str = "feet_shanks"
    # The PD targets at zero action. The Isaac Lab pose on all four legs puts the com 1.5 cm
    # behind the feet's centre; a hind pose of (0, -0.75, 1.3) centres it at the same height
    # (docs/env.md, "The default pose"). HipX is mirrored on the right legs.
    default_pose_front: tuple[float, float, float] = C.DEFAULT_POSE[:3]
    """Front legs' (HipX, HipY, Knee) at zero action, rad (HipX > 0 spreads the feet)."""
    default_pose_hind: tuple[float, float, float] = C.DEFAULT_POSE[6:9]
    """Hind legs' (HipX, HipY, Knee) at zero action, rad (HipX > 0 spreads the feet)."""

    def __post_init__(self) -> None:
        for name in ("default_pose_front", "default_pose_hind"):
            pose = getattr(self, name)
            if len(pose) != 3 or not all(math.isfinite(float(v)) for v in pose):
                raise ValueError(
                    f"ControlConfig.{name} must be 3 finite angles (HipX, HipY, Knee) in rad, "
                    f"got {pose!r}"
                )
        for name in ("kp", "physics_dt", "action_scale", "hipx_scale", "action_clip"):
            if getattr(self, name) <= 0.0:
                raise ValueError(f"ControlConfig.{name} must be > 0, got {getattr(self, name)}")
        if self.kd < 0.0:
            raise ValueError(f"ControlConfig.kd must be >= 0, got {self.kd}")
        if self.n_substeps < 1:
            raise ValueError(f"ControlConfig.n_substeps must be >= 1, got {self.n_substeps}")
        if self.collision not in COLLISION_MODES:
            raise ValueError(
                f"ControlConfig.collision must be one of {COLLISION_MODES}, got {self.collision!r}"
            )

    @property
    def dt(self) -> float:
        """Control step (s)."""
        return self.physics_dt * self.n_substeps

    @property
    def joint_action_scale(self) -> tuple[float, ...]:
        """Rad per unit action for the 12 joints (`C.JOINT_NAMES` order; HipX x hipx_scale)."""
        s = float(self.action_scale)
        return (s * float(self.hipx_scale), s, s) * 4

    @property
    def default_pose(self) -> tuple[float, ...]:
        """The 12 joint targets at zero action (rad, `C.JOINT_NAMES` order: FL, FR, HL, HR)."""
        (fx, fy, fk), (hx, hy, hk) = self.default_pose_front, self.default_pose_hind
        return tuple(float(v) for v in (fx, fy, fk, -fx, fy, fk, hx, hy, hk, -hx, hy, hk))


@dataclass(frozen=True)
class EpisodeConfig:
    """Start state and termination thresholds (rad, m)."""

    max_roll: float = 1.0  # rad
    max_pitch: float = 1.0  # rad
    # Fallen into a gap: the base is more than fall_depth below the highest terrain within
    # +-fall_window along the lane. fall_depth must exceed (highest step - standing height) so a
    # robot beside a high platform is not "fallen", and stay below (pit depth + standing height).
    fall_depth: float = 0.55  # m
    fall_window: float = 0.6  # m, > half the widest gap so both rims are seen from inside a pit
    body_margin: float = 0.0  # m, a body point closer than this to the surface counts as contact
    init_height: float = 0.01  # m above the nominal standing height at reset
    joint_noise: float = 0.05  # rad, initial joint positions ~ default + U(-noise, noise)
    blank_depth_age: float = 0.5  # s, age reported before an auto-reset episode's first frame
    # A thigh on the ground ends the episode only if set: legged_gym ends on base contact alone
    # and penalises thighs (rewards.collision counts them). Ending on thighs cut most noisy early
    # episodes short as the robot sat back, before it tipped over (docs/training.md, session 6).
    # Evaluation protocols set it (protocols.protocol_env_config): success means no thigh contact.
    thigh_contact_terminates: bool = False
    # A training batch's first episodes (a run's start and a resumed run's:
    # `VmapWrapper.stagger_first_episodes`, which ppo.init_state calls) each last a random share
    # u ~ U(0, 1) of their phases (forward ceil(u n_f), backward floor(u n_b) control steps), as
    # rsl_rl's runner draws legged_gym's first episode lengths (init_at_random_ep_len). Without
    # it every env started at step 0 and, most episodes timing out, the batch switched and reset
    # together from then on: rollout windows alternated between forward- and backward-heavy
    # (session 32's review). A shortened episode does not move its env's curriculum level.
    # Evaluation builds its own trials from step 0 and never staggers.
    stagger_first: bool = True

    def __post_init__(self) -> None:
        for name in ("max_roll", "max_pitch", "fall_depth", "fall_window"):
            if getattr(self, name) <= 0.0:
                raise ValueError(f"EpisodeConfig.{name} must be > 0, got {getattr(self, name)}")
        for name in ("body_margin", "init_height", "joint_noise", "blank_depth_age"):
            if getattr(self, name) < 0.0:
                raise ValueError(f"EpisodeConfig.{name} must be >= 0, got {getattr(self, name)}")


@dataclass(frozen=True)
class EnvConfig:
    """Everything the Lite3 env is built from (defaults: the paper preset)."""

    terrain: TerrainConfig = field(default_factory=TerrainConfig)
    camera: CameraConfig = field(default_factory=CameraConfig)
    map: MapConfig = field(default_factory=MapConfig)
    curriculum: CurriculumConfig = field(default_factory=CurriculumConfig)
    command: CommandConfig = field(default_factory=CommandConfig)
    rewards: rewards.RewardConfig = field(default_factory=rewards.RewardConfig)
    randomization: randomize.RandomizationConfig = field(
        default_factory=randomize.RandomizationConfig
    )
    control: ControlConfig = field(default_factory=ControlConfig)
    episode: EpisodeConfig = field(default_factory=EpisodeConfig)

    def __post_init__(self) -> None:
        check_lane_fits(self.terrain, self.command.longest[0], self.command.forward_speed[1])
        if self.camera.update_every < 1:
            raise ValueError(
                f"CameraConfig.update_every must be >= 1, got {self.camera.update_every}"
            )
        climb = self.terrain.max_step - C.NOMINAL_BASE_HEIGHT
        if self.episode.fall_depth <= max(
            climb, self.terrain.max_edge_offset - C.NOMINAL_BASE_HEIGHT
        ):
            raise ValueError(
                f"EpisodeConfig.fall_depth={self.episode.fall_depth} must exceed the highest step "
                f"minus the standing height ({climb:.3f} m), or standing beside a step reads as fallen"
            )

    @property
    def episode_steps(self) -> int:
        """Control steps per episode (forward + backward; the longest one with drawn phases)."""
        return sum(self._steps(self.command.longest))

    @property
    def forward_steps(self) -> int:
        """Control steps of the forward phase (the longest one with drawn phases)."""
        return self._steps(self.command.longest)[0]

    def _steps(self, seconds: tuple[float, float]) -> tuple[int, int]:
        return tuple(int(round(t / self.control.dt)) for t in seconds)  # type: ignore[return-value]


def sample_schedule(key: jax.Array, cfg: EnvConfig) -> jax.Array:
    """One episode's (forward steps, episode steps) [2] int32, in control steps.

    Fixed phases (no `t_*_max`) need no draw; otherwise each phase is U(low, high) s rounded to
    whole control steps (so both ends are reachable), forward and backward drawn independently.
    """
    c = cfg.command
    low, high = cfg._steps((c.t_forward, c.t_backward)), cfg._steps(c.longest)
    if not c.varied:
        return jnp.array([low[0], low[0] + low[1]], jnp.int32)
    n = jax.random.randint(key, (2,), jnp.array(low), jnp.array(high) + 1, jnp.int32)
    return jnp.stack([n[0], n[0] + n[1]]).astype(jnp.int32)


def sample_episode_command(
    k_forward: jax.Array, k_backward: jax.Array, cfg: EnvConfig
) -> tuple[jax.Array, jax.Array]:
    """One episode's (schedule [2] int32 control steps, speeds [2] m/s), as a reset draws them.

    Drawn phase lengths take a key folded from the forward speed's (not a new split), so with
    fixed phases every draw of a reset is what it was before phases could be drawn; the
    backward-speed cap then uses this episode's own durations.
    """
    schedule = sample_schedule(jax.random.fold_in(k_forward, 1), cfg)
    durations = episode_durations(schedule, cfg)
    return schedule, sample_speeds(k_forward, k_backward, cfg.command, tuple(durations))


def episode_durations(schedule: jax.Array, cfg: EnvConfig) -> jax.Array:
    """(forward, backward) phase lengths [..., 2] in s from schedules [..., 2] (control steps).

    With fixed phases, the config's seconds exactly for a full schedule (as before phases could
    be drawn: a t_forward that is not a whole number of steps keeps its value), the steps' for
    a staggered first episode (EpisodeConfig.stagger_first), which is shorter.
    """
    steps = phase_steps(schedule)
    seconds = steps.astype(jnp.float32) * jnp.float32(cfg.control.dt)
    if not cfg.command.varied:
        c = cfg.command
        exact = jnp.array([c.t_forward, c.t_backward], jnp.float32)
        return jnp.where(steps == _shortest_steps(cfg), exact, seconds)
    return seconds


def _shortest_steps(cfg: EnvConfig) -> jax.Array:
    """The config's shortest (forward, backward) phases [2] int32, in control steps."""
    c = cfg.command
    return jnp.array(cfg._steps((c.t_forward, c.t_backward)), jnp.int32)


def phase_steps(schedule: jax.Array) -> jax.Array:
    """(forward, backward) phase lengths [..., 2] in control steps from schedules [..., 2]."""
    schedule = jnp.asarray(schedule)
    return jnp.stack([schedule[..., 0], schedule[..., 1] - schedule[..., 0]], -1)


def stagger_schedule(key: jax.Array, schedule: jax.Array) -> jax.Array:
    """A first episode's schedule [2] int32: both phases of `schedule` [2] cut to a share u ~
    U(0, 1) (forward ceil(u n_f) >= 1 steps, backward floor(u n_b)), so the commanded backward
    distance stays within the forward one (`CommandConfig.backward_within_forward`)."""
    n = phase_steps(schedule).astype(jnp.float32)
    u = jax.random.uniform(key, ())
    fwd = jnp.clip(jnp.ceil(u * n[0]), 1.0, n[0]).astype(jnp.int32)
    bwd = jnp.floor(u * n[1]).astype(jnp.int32)
    return jnp.stack([fwd, fwd + bwd])


def full_length(schedule: jax.Array, cfg: EnvConfig) -> jax.Array:
    """Whether episodes of schedules [..., 2] have phases at least the config's shortest (bool
    [...]): False only for a staggered first episode, which does not move the curriculum."""
    return jnp.all(phase_steps(schedule) >= _shortest_steps(cfg), axis=-1)


def sample_speeds(
    k_forward: jax.Array,
    k_backward: jax.Array,
    c: CommandConfig,
    durations: tuple[jax.Array, jax.Array] | None = None,
) -> jax.Array:
    """(forward, backward) speed magnitudes [2] in m/s for one episode.

    v_f ~ U(forward_speed); v_b ~ U(backward_speed) restricted to v_b * t_b <= v_f * t_f when
    `backward_within_forward` (v_b = that cap if it is below the range). `durations` is this
    episode's (t_f, t_b) in s (default: the config's t_forward, t_backward).
    """
    v_f = jax.random.uniform(k_forward, (), minval=c.forward_speed[0], maxval=c.forward_speed[1])
    lo, hi = jnp.float32(c.backward_speed[0]), jnp.float32(c.backward_speed[1])
    if c.backward_within_forward:
        if durations is None:
            durations = (c.t_forward, c.t_backward)
        t_f, t_b = (jnp.asarray(t, jnp.float32) for t in durations)
        # No backward phase, no cap (and no division by zero).
        hi = jnp.where(t_b > 0.0, jnp.minimum(hi, v_f * t_f / jnp.maximum(t_b, 1e-9)), hi)
        lo = jnp.minimum(lo, hi)
    v_b = jax.random.uniform(k_backward, (), minval=lo, maxval=hi)
    return jnp.stack([v_f, v_b]).astype(jnp.float32)


def touchdowns(
    contact: jax.Array, last_contact: jax.Array, air_time: jax.Array, dt: float
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """(first_contact bool [4], swing s [4], next air_time s [4]) for one control step of dt s.

    legged_gym's filter: a foot counts as down when in contact now or at the last step, so a
    one-step contact flicker neither ends a swing nor counts as a new one; a touchdown is the
    first filtered-down step after time in the air, and `swing` (air time + dt) is what the
    air-time reward scores there.
    """
    down = contact | last_contact
    swing = air_time + dt
    return (air_time > 0.0) & down, swing, swing * ~down


def foot_contacts(
    geom: jax.Array,
    dist: jax.Array,
    normal_z: jax.Array,
    foot_geoms: jax.Array,
    stumble_normal_z: float,
) -> tuple[jax.Array, jax.Array]:
    """Each foot touching [F] and stumbling [F] (touching with |n_z| < stumble_normal_z), from
    the contacts' geom pairs [C, 2], distances [C] (m; < 1e-3 counts) and normals' z [C]."""
    is_foot = (geom[None, :, 0] == foot_geoms[:, None]) | (geom[None, :, 1] == foot_geoms[:, None])
    touching = is_foot & (dist < 1e-3)[None, :]
    steep = (jnp.abs(normal_z) < stumble_normal_z)[None, :]
    return jnp.any(touching, axis=1), jnp.any(touching & steep, axis=1)


def episode_end(
    torso_hit: jax.Array,
    thigh_hit: jax.Array,
    tilted: jax.Array,
    fallen: jax.Array,
    finite: jax.Array,
    timeout: jax.Array,
    thigh_terminates: bool,
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """(terminated, truncated, cause) [] from one step's checks (bool [], thigh_hit [4]).

    A thigh ends it only when `thigh_terminates`; a termination outranks the time-out it
    coincides with (truncated only for a pure time-out, which PPO bootstraps); cause is the first
    of non-finite, torso contact, thigh contact, orientation, fall, time-out (CAUSE_*).
    """
    thigh = thigh_terminates & jnp.any(thigh_hit)
    terminated = torso_hit | thigh | tilted | fallen | ~finite
    cause = jnp.select(
        [~finite, torso_hit, thigh, tilted, fallen, timeout],
        [
            CAUSE_NONFINITE,
            CAUSE_TORSO_CONTACT,
            CAUSE_THIGH_CONTACT,
            CAUSE_ORIENTATION,
            CAUSE_FALL,
            CAUSE_TIMEOUT,
        ],
        CAUSE_NONE,
    ).astype(jnp.int32)
    return terminated, timeout & ~terminated, cause


def _box_lattice(
    half: tuple[float, float, float], centre: tuple[float, float, float]
) -> np.ndarray:
    """3 x 3 x 3 points [27, 3] on a box (corners, edge and face centres): contact probes."""
    g = np.stack(np.meshgrid(*[np.array([-1.0, 0.0, 1.0])] * 3, indexing="ij"), -1).reshape(-1, 3)
    return (g * np.asarray(half) + np.asarray(centre)).astype(np.float32)


def build_model(
    terrain: Terrain, collision: str = "feet_shanks", physics_dt: float = 0.005
) -> mujoco.MjModel:
    """The Lite3 MjModel on `terrain`'s heightfield with the chosen geoms colliding with it."""
    if collision not in COLLISION_MODES:
        raise ValueError(f"collision must be one of {COLLISION_MODES}, got {collision!r}")
    spec = mujoco.MjSpec.from_file(str(C.XML_PATH))
    asset = hfield_asset(terrain)
    hf = spec.hfield(C.TERRAIN_HFIELD)
    hf.nrow, hf.ncol, hf.size = asset["nrow"], asset["ncol"], list(asset["size"])
    hf.userdata = asset["data"]
    spec.geom(C.TERRAIN_GEOM).pos = list(asset["pos"])
    colliding = list(C.FOOT_GEOMS)
    if collision in ("feet_shanks", "legs", "all"):
        colliding += list(C.SHANK_GEOMS)
    if collision == "legs":
        colliding += list(C.THIGH_CAPSULE_GEOMS)
    if collision == "all":
        colliding += list(C.TORSO_GEOMS) + list(C.THIGH_GEOMS)
    for name in colliding:
        spec.geom(name).contype = 1
    spec.option.timestep = physics_dt
    model = spec.compile()
    # Written after compiling: MuJoCo would renormalise data given through the spec.
    adr = model.hfield_adr[0]
    model.hfield_data[adr : adr + asset["nrow"] * asset["ncol"]] = asset["data"]
    return model


def _quat_to_mat(q: jax.Array) -> jax.Array:
    w, x, y, z = q[0], q[1], q[2], q[3]
    return jnp.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def _roll_pitch_yaw(rot: jax.Array) -> jax.Array:
    roll = jnp.arctan2(rot[2, 1], rot[2, 2])
    pitch = jnp.arcsin(jnp.clip(-rot[2, 0], -1.0, 1.0))
    yaw = jnp.arctan2(rot[1, 0], rot[0, 0])
    return jnp.stack([roll, pitch, yaw])


def _wrap(a: jax.Array) -> jax.Array:
    return (a + jnp.pi) % (2 * jnp.pi) - jnp.pi


def pose_base_height(model: mujoco.MjModel, q: np.ndarray) -> float:
    """Base height (m) over flat ground at which the lowest foot of joint pose q [12] touches it."""
    data = mujoco.MjData(model)
    data.qpos[:] = 0.0
    data.qpos[3] = 1.0  # upright, base at the origin
    data.qpos[7:] = q
    mujoco.mj_kinematics(model, data)
    feet_z = [data.site(name).xpos[2] for name in C.FOOT_SITES]
    return float(C.FOOT_RADIUS - min(feet_z))


def _check_pose_in_range(q: np.ndarray, joint_range: np.ndarray) -> None:
    """Raise naming the joint when the default pose lies outside the model's joint range."""
    bad = [
        f"{name}={v:.3f} not in [{lo:.3f}, {hi:.3f}]"
        for name, v, (lo, hi) in zip(C.JOINT_NAMES, q, joint_range, strict=True)
        if not lo <= v <= hi
    ]
    if bad:
        raise ValueError(
            "ControlConfig.default_pose_front/default_pose_hind put joints outside their range: "
            + ", ".join(bad)
        )


class Lite3Env(Env):
    """Single-env Lite3 forward-then-backward task; jit and vmap it (see envs.wrappers)."""

    def __init__(self, cfg: EnvConfig, terrain: Terrain | None = None) -> None:
        self.cfg = cfg
        self.terrain = generate_terrain(cfg.terrain) if terrain is None else terrain
        self.mj_model = build_model(self.terrain, cfg.control.collision, cfg.control.physics_dt)
        self.mjx_model = mjx.put_model(self.mj_model)
        m = self.mj_model
        self._torso = m.body(C.ROOT_BODY).id
        self._terrain_geom = m.geom(C.TERRAIN_GEOM).id
        self._foot_geoms = jnp.array([m.geom(n).id for n in C.FOOT_GEOMS])
        self._foot_sites = np.array([m.site(n).id for n in C.FOOT_SITES])
        self._thigh_bodies = np.array([m.body(n).id for n in C.THIGH_BODIES])
        self._shank_bodies = np.array([m.body(n).id for n in C.SHANK_BODIES])
        self._limits = jnp.array(C.TORQUE_LIMITS, jnp.float32)
        jnt = np.array([m.joint(n).id for n in C.JOINT_NAMES])
        self._q_low = jnp.asarray(m.jnt_range[jnt, 0], jnp.float32)
        self._q_high = jnp.asarray(m.jnt_range[jnt, 1], jnp.float32)
        q0 = np.asarray(cfg.control.default_pose)
        _check_pose_in_range(q0, m.jnt_range[jnt])
        self._q0 = jnp.asarray(q0, jnp.float32)
        # Episodes start with the lowest foot just touching the start cell (+ init_height).
        self._start_height = pose_base_height(m, q0)
        ctl = cfg.control
        self._action_scale = jnp.array(ctl.joint_action_scale)
        self._torso_probes = jnp.asarray(np.concatenate([_box_lattice(*b) for b in C.TORSO_BOXES]))
        self._thigh_probes = jnp.asarray(_box_lattice(*C.THIGH_BOX))
        # Shank capsule axis points (shank frame), checked with the capsule radius.
        sid = m.geom(C.SHANK_GEOMS[0]).id
        self._shank_radius = float(m.geom_size[sid, 0])
        p, half = m.geom_pos[sid], m.geom_size[sid, 1]
        rot = np.zeros(9)
        mujoco.mju_quat2Mat(rot, m.geom_quat[sid])
        ax = rot.reshape(3, 3)[:, 2]
        self._shank_probes = jnp.asarray(
            np.stack([p + s * half * ax for s in (-1.0, 0.0, 1.0)]), jnp.float32
        )

    # ---------------------------------------------------------------- Brax Env protocol
    @property
    def dt(self) -> float:
        """Control step (s)."""
        return self.cfg.control.dt

    @property
    def action_size(self) -> int:
        """Joint targets per step (12)."""
        return C.NUM_JOINTS

    @property
    def observation_size(self) -> dict[str, Any]:
        """Shapes of the observation dict's leaves."""
        probe = jax.eval_shape(self.reset, jax.random.PRNGKey(0)).obs
        return jax.tree.map(lambda x: x.shape, probe)

    @property
    def backend(self) -> str:
        """Physics backend name."""
        return "mjx"

    def reset(self, rng: jax.Array) -> State:
        """A fresh episode on a lane drawn from the curriculum's initial distribution."""
        k_lane, k_type, k_ep = jax.random.split(rng, 3)
        level = init_curriculum(k_lane, 1, self.cfg.curriculum, self.cfg.terrain).level[0]
        # init_curriculum spreads types over a batch by index; a lone env draws its type.
        terrain_type = jax.random.randint(k_type, (), 0, self.cfg.terrain.num_types, jnp.int32)
        return self.reset_on_lane(k_ep, level, terrain_type, jnp.int32(0), render=True)

    def step(self, state: State, action: jax.Array) -> State:
        """One 50 Hz control step: physics, sensing (depth on its 10 Hz clock), reward, flags."""
        state = self.physics_step(state, action)
        tick = state.info["clock"] % self.cfg.camera.update_every == 0
        return jax.lax.cond(tick, self.depth_refresh, self.depth_age_step, state)

    # ---------------------------------------------------------------- pieces (used by wrappers)
    def reset_on_lane(
        self,
        rng: jax.Array,
        level: jax.Array,
        terrain_type: jax.Array,
        clock: jax.Array,
        render: bool = True,
    ) -> State:
        """A fresh episode on lane (level, terrain_type); `clock` is the shared depth clock.

        With render=False (the auto-reset path, where a render per step for every env would cost
        more than the physics) the depth frame is blank (zeros) with age blank_depth_age until the
        next 10 Hz tick renders one.
        """
        cfg = self.cfg
        keys = jax.random.split(rng, 6)
        variant = 0
        if cfg.terrain.variants > 1:  # a key of its own: one variant draws what it drew before
            k_variant = jax.random.fold_in(rng, 0x5A17)
            variant = jax.random.randint(k_variant, (), 0, cfg.terrain.variants, jnp.int32)
        start = lane_start(cfg.terrain, level, terrain_type, variant)
        yaw = jax.random.uniform(
            keys[0], (), minval=-cfg.command.init_yaw, maxval=cfg.command.init_yaw
        )
        quat = jnp.array([jnp.cos(yaw / 2), 0.0, 0.0, jnp.sin(yaw / 2)])
        base = start + jnp.array([0.0, 0.0, self._start_height + cfg.episode.init_height])
        noise = cfg.episode.joint_noise
        q = self._q0 + jax.random.uniform(keys[1], (12,), minval=-noise, maxval=noise)
        q = jnp.clip(q, self._q_low, self._q_high)
        qpos = jnp.concatenate([base, quat, q])
        params = randomize.sample_params(keys[2], cfg.randomization, cfg.control.n_substeps)
        model = self._model(params)
        data = mjx.make_data(model).replace(qpos=qpos, qvel=jnp.zeros(self.mj_model.nv))
        data = mjx.kinematics(model, data)
        schedule, speeds = sample_episode_command(keys[3], keys[4], cfg)
        zero4 = jnp.zeros(4)
        feet = data.site_xpos[self._foot_sites]
        foot_contact = feet[:, 2] - C.FOOT_RADIUS - height_at(self.terrain, feet[:, :2]) < 0.01
        info = {
            "rng": keys[5],
            "step": jnp.int32(0),
            "clock": jnp.asarray(clock, jnp.int32),
            "phase": jnp.int32(0),
            "speeds": speeds,
            "schedule": schedule,
            "command": jnp.zeros(3),
            "heading": jnp.float32(0.0),
            "params": params,
            "last_action": jnp.zeros(12),
            "last_targets": self._q0,
            "last_dq": jnp.zeros(12),
            "feet_air_time": zero4,
            "last_contact": foot_contact,
            "foot_contact": foot_contact,
            "depth": jnp.zeros((cfg.camera.height, cfg.camera.width)),
            "depth_age": jnp.float32(cfg.episode.blank_depth_age),
            "curriculum": {
                "level": jnp.asarray(level, jnp.int32),
                "terrain_type": jnp.asarray(terrain_type, jnp.int32),
            },
            "start": start,
            "x_switch": start[0],
            "forward_progress": jnp.float32(0.0),
            "backward_progress": jnp.float32(0.0),
            "backward_collisions": jnp.int32(0),
            "thigh_contact_steps": jnp.int32(0),
            "termination_cause": jnp.int32(CAUSE_NONE),
            "truncation": jnp.float32(0.0),
        }
        info["command"] = self._command(info, yaw)
        obs = self._observe(data, info)
        info["final_obs"] = _without_depth(obs)
        metrics = self._zero_metrics()
        state = State(data, obs, jnp.float32(0.0), jnp.float32(0.0), metrics, info)
        if render:
            state = self.depth_refresh(state)
        return state

    def stagger(self, key: jax.Array, state: State) -> State:
        """A fresh episode's `state` with its phases cut to a random share (`stagger_schedule`):
        a batch's first episode under EpisodeConfig.stagger_first; the critic's clock follows."""
        info = dict(state.info)
        info["schedule"] = stagger_schedule(key, info["schedule"])
        clock = self._episode_clock(info["step"], info["schedule"])

        def with_clock(obs: dict) -> dict:
            return {**obs, "privileged": {**obs["privileged"], "episode_clock": clock}}

        info["final_obs"] = with_clock(info["final_obs"])
        return state.replace(obs=with_clock(state.obs), info=info)

    def physics_step(self, state: State, action: jax.Array) -> State:
        """Everything of `step` except the depth frame (which keeps its old value)."""
        if action.shape != (C.NUM_JOINTS,):
            raise ValueError(
                f"action must have shape ({C.NUM_JOINTS},) for one env, got {tuple(action.shape)}"
                " (batch with envs.wrappers.VmapWrapper)"
            )
        cfg, info = self.cfg, dict(state.info)
        rng, k_push = jax.random.split(info["rng"])
        params: randomize.DomainParams = info["params"]
        model = self._model(params)
        action = jnp.clip(action, -cfg.control.action_clip, cfg.control.action_clip)
        targets = self._q0 + self._action_scale * action
        data, torque_rms = self._pd_substeps(
            model, state.pipeline_state, targets, info["last_targets"], params
        )

        step = info["step"] + 1
        # Random pushes (legged_gym): set after the physics, felt from the next step on.
        every = (
            int(round(cfg.randomization.push_interval_s / self.dt))
            if cfg.randomization.push_interval_s > 0
            else 0
        )
        if every > 0 and cfg.randomization.enabled:
            push = randomize.push_velocity(k_push, cfg.randomization) * (step % every == 0)
            data = data.replace(qvel=data.qvel.at[:2].add(push))

        rot = _quat_to_mat(data.qpos[3:7])
        rpy = _roll_pitch_yaw(rot)
        base = data.qpos[:3]
        q, dq = data.qpos[7:], data.qvel[6:]
        lin_vel = rot.T @ data.qvel[:3]  # free joint: world linear velocity, body angular velocity
        ang_vel = data.qvel[3:6]
        gravity = rot.T @ jnp.array([0.0, 0.0, -1.0])

        foot_contact, stumble = self._foot_contacts(data)
        first_contact, air, air_next = touchdowns(
            foot_contact, info["last_contact"], info["feet_air_time"], self.dt
        )
        torso_hit, thigh_hit, shank_hit = self._body_contacts(data)
        body_collisions = torso_hit.astype(jnp.float32) + thigh_hit.sum() + shank_hit.sum()

        # Termination (not time-out): body contact, attitude, a fall into a gap, NaNs.
        fallen = base[2] < self._rim_height(base) - cfg.episode.fall_depth
        tilted = (jnp.abs(rpy[0]) > cfg.episode.max_roll) | (
            jnp.abs(rpy[1]) > cfg.episode.max_pitch
        )
        finite = jnp.all(jnp.isfinite(data.qpos)) & jnp.all(jnp.isfinite(data.qvel))
        terminated, truncated, cause = episode_end(
            torso_hit,
            thigh_hit,
            tilted,
            fallen,
            finite,
            step >= info["schedule"][1],
            cfg.episode.thigh_contact_terminates,
        )
        done = terminated | truncated

        # The phase is read after the step: the switching step's x is where walking back starts,
        # and from the next step on the robot is commanded back (protocols.backward_travel).
        phase = (step >= info["schedule"][0]).astype(jnp.int32)
        x = base[0]
        switching = (phase == 1) & (info["phase"] == 0)
        x_switch = jnp.where(switching, x, info["x_switch"])
        back_steps = (step - info["schedule"][0]).astype(jnp.float32)  # >= 0 in phase 1
        lag = info["speeds"][1] * back_steps * self.dt - (x_switch - x)
        lag = jnp.where(phase == 1, lag, 0.0).astype(jnp.float32)

        feet = data.site_xpos[self._foot_sites]
        base_height = base[2] - jnp.mean(feet[:, 2]) + C.FOOT_RADIUS
        reward_in = rewards.RewardInputs(
            command=info["command"],
            base_lin_vel=lin_vel,
            base_ang_vel=ang_vel,
            gravity=gravity,
            base_height=base_height,
            body_collisions=body_collisions,
            foot_stumble=stumble,
            first_contact=first_contact,
            feet_air_time=air,
            action=action,
            last_action=info["last_action"],
            torques=torque_rms,
            dq=dq,
            last_dq=info["last_dq"],
            q=q,
            q_low=self._q_low,
            q_high=self._q_high,
            terminated=terminated,
            dt=self.dt,
            backward_lag=lag,
            backward_phase=phase == 1,
        )
        reward, terms = rewards.compute_reward(reward_in, cfg.rewards)
        # A physics blow-up ends the episode (CAUSE_NONFINITE); its NaN terms must not reach GAE,
        # where advantage normalisation would spread them to every env: score a bare termination.
        terms = {
            k: v if k == "termination" else jnp.where(finite, v, 0.0) for k, v in terms.items()
        }
        reward = jnp.where(finite, reward, terms["termination"])

        # Episode bookkeeping for the curriculum and the evaluation protocols.
        fwd = jnp.where(
            phase == 0,
            jnp.maximum(info["forward_progress"], x - info["start"][0]),
            info["forward_progress"],
        )
        bwd = jnp.where(
            phase == 1,
            jnp.maximum(info["backward_progress"], x_switch - x),
            info["backward_progress"],
        )
        bwd_coll = info["backward_collisions"] + ((phase == 1) & (body_collisions > 0)).astype(
            jnp.int32
        )
        # Steps with a thigh on the ground, both phases: what the curriculum's
        # thigh_contact_blocks_promotion reads (an evaluation trial would have ended there).
        thigh_steps = info["thigh_contact_steps"] + jnp.any(thigh_hit).astype(jnp.int32)

        info.update(
            rng=rng,
            step=step,
            clock=info["clock"] + 1,
            phase=phase,
            last_action=action,
            last_targets=targets,
            last_dq=dq,
            feet_air_time=air_next,
            last_contact=foot_contact,
            foot_contact=foot_contact,
            x_switch=x_switch,
            forward_progress=fwd,
            backward_progress=bwd,
            backward_collisions=bwd_coll,
            thigh_contact_steps=thigh_steps,
            termination_cause=cause,
            truncation=truncated.astype(jnp.float32),
        )
        info["command"] = self._command(info, rpy[2])
        obs = self._observe(data, info)
        info["final_obs"] = _without_depth(obs)
        metrics = {f"reward/{k}": v for k, v in terms.items()}
        metrics.update(
            reward_clipped=rewards.clipped_to_zero(terms, cfg.rewards),
            forward_progress=fwd,
            backward_progress=bwd,
            backward_collisions=bwd_coll.astype(jnp.float32),
            thigh_contact_steps=thigh_steps.astype(jnp.float32),
            backward_lag=lag,
            termination_cause=cause.astype(jnp.float32),
            body_collisions=body_collisions,
        )
        return state.replace(
            pipeline_state=data,
            obs=obs,
            reward=reward,
            done=done.astype(jnp.float32),
            metrics=metrics,
            info=info,
        )

    def depth_refresh(self, state: State) -> State:
        """Render a new depth frame from the current pose (unless the frame is late: latency_prob)."""
        cam = self.cfg.camera
        info = dict(state.info)
        rng, k_noise, k_late = jax.random.split(info["rng"], 3)
        data = state.pipeline_state
        cam_pos, cam_rot = camera_pose(data.qpos[:3], _quat_to_mat(data.qpos[3:7]), cam)
        frame = apply_sensor_model(render_depth(self.terrain, cam_pos, cam_rot, cam), k_noise, cam)
        late = jax.random.uniform(k_late) < cam.latency_prob
        info["depth"] = jnp.where(late, info["depth"], frame)
        info["depth_age"] = jnp.where(late, info["depth_age"] + self.dt, 0.0).astype(jnp.float32)
        info["rng"] = rng
        obs = dict(state.obs, depth=info["depth"], depth_age=info["depth_age"])
        return state.replace(obs=obs, info=info)

    def depth_age_step(self, state: State) -> State:
        """No new frame this step: the old one ages by one control step."""
        info = dict(state.info)
        info["depth_age"] = (info["depth_age"] + self.dt).astype(jnp.float32)
        obs = dict(state.obs, depth_age=info["depth_age"])
        return state.replace(obs=obs, info=info)

    # ---------------------------------------------------------------- helpers
    def _model(self, params: randomize.DomainParams) -> mjx.Model:
        return randomize.apply_to_model(self.mjx_model, params, self._torso, self._terrain_geom)

    def _pd_substeps(
        self,
        model: mjx.Model,
        data: mjx.Data,
        targets: jax.Array,
        last_targets: jax.Array,
        p: randomize.DomainParams,
    ) -> tuple[mjx.Data, jax.Array]:
        """n_substeps physics steps under PD torques; returns data and the rms torque [12]."""
        ctl = self.cfg.control
        kp, kd = ctl.kp * p.kp_scale, ctl.kd * p.kd_scale

        def substep(
            carry: tuple[mjx.Data, jax.Array], i: jax.Array
        ) -> tuple[tuple[mjx.Data, jax.Array], None]:
            d, sq = carry
            # The action delay: the previous targets hold for the first delay_substeps substeps.
            tgt = jnp.where(i < p.delay_substeps, last_targets, targets)
            tau = p.motor_strength * (kp * (tgt - d.qpos[7:]) - kd * d.qvel[6:])
            tau = jnp.clip(tau, -self._limits, self._limits)
            d = mjx.step(model, d.replace(ctrl=tau))
            return (d, sq + jnp.square(tau)), None

        (data, sq), _ = jax.lax.scan(substep, (data, jnp.zeros(12)), jnp.arange(ctl.n_substeps))
        return data, jnp.sqrt(sq / ctl.n_substeps)

    def _command(self, info: dict[str, Any], yaw: jax.Array) -> jax.Array:
        """(vx, vy, yaw rate): +forward speed in phase 0, -backward speed in phase 1; heading hold."""
        c = self.cfg.command
        vx = jnp.where(info["phase"] == 0, info["speeds"][0], -info["speeds"][1])
        wz = jnp.clip(
            c.heading_gain * _wrap(info["heading"] - yaw), -c.max_yaw_rate, c.max_yaw_rate
        )
        return jnp.stack([vx, jnp.float32(0.0), wz]).astype(jnp.float32)

    def _foot_contacts(self, data: mjx.Data) -> tuple[jax.Array, jax.Array]:
        """Foot touching the terrain [4] and foot pressing a near-vertical face [4] (stumble)."""
        con = data._impl.contact
        return foot_contacts(
            con.geom,
            con.dist,
            con.frame[:, 0, 2],
            self._foot_geoms,
            self.cfg.rewards.stumble_normal_z,
        )

    def _body_contacts(self, data: mjx.Data) -> tuple[jax.Array, jax.Array, jax.Array]:
        """Torso [], thigh [4] and shank [4] touching the terrain, from probe points on their geoms."""
        margin = self.cfg.episode.body_margin

        def below(body: np.ndarray | int, probes: jax.Array, radius: float) -> jax.Array:
            pts = data.xpos[body][..., None, :] + jnp.einsum(
                "...ij,pj->...pi", data.xmat[body], probes
            )
            gap = pts[..., 2] - radius - height_at(self.terrain, pts[..., :2])
            return jnp.any(gap < margin, axis=-1)

        torso = below(self._torso, self._torso_probes, 0.0)
        thigh = below(self._thigh_bodies, self._thigh_probes, 0.0)
        shank = below(self._shank_bodies, self._shank_probes, self._shank_radius)
        return torso, thigh, shank

    def _rim_height(self, base: jax.Array) -> jax.Array:
        """Highest terrain within +-fall_window of the base along the lane (x)."""
        w = self.cfg.episode.fall_window
        offs = jnp.linspace(-w, w, 5)
        pts = jnp.stack([base[0] + offs, jnp.full_like(offs, base[1])], axis=-1)
        return jnp.max(height_at(self.terrain, pts))

    def _observe(self, data: mjx.Data, info: dict[str, Any]) -> dict[str, Any]:
        rot = _quat_to_mat(data.qpos[3:7])
        gravity = rot.T @ jnp.array([0.0, 0.0, -1.0])
        proprio = jnp.concatenate(
            [
                gravity,
                data.qvel[3:6],
                data.qpos[7:] - self._q0,
                data.qvel[6:],
                info["last_action"],
                info["command"],
            ]
        ).astype(jnp.float32)
        yaw = _roll_pitch_yaw(rot)[2]
        privileged = {
            "map": sample_elevation_map(self.terrain, data.qpos[:3], yaw, self.cfg.map),
            "base_vel": (rot.T @ data.qvel[:3]).astype(jnp.float32),
            "foot_contact": info["foot_contact"].astype(jnp.float32),
            "params": randomize.params_vector(info["params"], self.cfg.control.n_substeps),
            "episode_clock": self._episode_clock(info["step"], info["schedule"]),
        }
        return {
            "proprio": proprio,
            "depth": info["depth"],
            "depth_age": info["depth_age"],
            "privileged": privileged,
        }

    def _episode_clock(self, step: jax.Array, schedule: jax.Array) -> jax.Array:
        """[phase, time to the switch, time left] [3]: 0/1, then steps to this episode's switch
        and end as fractions of the longest forward phase and episode (with fixed phases, of this
        one's), so drawn phases keep one time scale for the critic."""
        fwd, total = schedule[0], schedule[1]
        to_switch = jnp.clip(fwd - step, 0, None) / max(self.cfg.forward_steps, 1)
        left = jnp.clip(total - step, 0, None) / max(self.cfg.episode_steps, 1)
        return jnp.stack([(step >= fwd).astype(jnp.float32), to_switch, left]).astype(jnp.float32)

    def _zero_metrics(self) -> dict[str, jax.Array]:
        m = {f"reward/{k}": jnp.float32(0.0) for k in rewards.TERMS}
        for k in (
            "forward_progress",
            "backward_progress",
            "backward_collisions",
            "thigh_contact_steps",
            "backward_lag",
            "termination_cause",
            "body_collisions",
            "reward_clipped",
        ):
            m[k] = jnp.float32(0.0)
        return m


def _without_depth(obs: dict[str, Any]) -> dict[str, Any]:
    return {k: v for k, v in obs.items() if k != "depth"}


# gravity(3) ang_vel(3) q-q0(12) dq(12) last_action(12) command(3)
PROPRIO_SIZE: int = 3 + 3 + 12 + 12 + 12 + 3
PROPRIO_JOINT_POS = slice(6, 18)  # q - q0, rad
PROPRIO_LAST_ACTION = slice(30, 42)  # the last clipped action, action units
