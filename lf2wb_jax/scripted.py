"""A scripted walk along a lane: the env's sensors without its physics (the memory benchmark's data).

The base walks forward for `forward_steps` control steps and then backward for `backward_steps`
along the lane's +x axis, never turning, at sampled speeds (optionally standing still for
`pause_steps` in between: the pose frozen, the commands zero), riding at the nominal body height
over a support surface of the terrain (gaps up to ~1.2 m are bridged, as a jumping robot does),
pitching with the slope under its feet, with gait bobbing, roll, sway and a little yaw wander.
Everything the estimator sees is produced by the env's own sensor code on the same height grid:
- depth: `envs.depth.render_depth` + `apply_sensor_model`, refreshed every `update_every` steps
  (10 Hz), with the frame's age in seconds; a refresh is dropped with `latency_prob` (the frame
  then stays one more period, and its age keeps growing);
- the elevation-map target: `envs.elevation.sample_elevation_map` at every step;
- proprio in the env's layout (45 = gravity 3, ang_vel 3, q-q0 12, dq 12, last_action 12,
  command 3). Without a physical robot the 36 joint channels are a synthetic trot: each leg swings
  at the gait frequency with a stride proportional to the true body velocity, so the gait phase and
  the true velocity reach the estimator through the joints, as they do on the robot.
All functions are pure JAX (jit/vmap over keys and over a batch of same-shaped lanes).
"""

from __future__ import annotations

import dataclasses
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp

from envs import depth as depth_lib
from envs import elevation as elevation_lib
from envs import terrain as terrain_lib
from envs.constants import NOMINAL_BASE_HEIGHT, NUM_JOINTS
from envs.lite3 import CommandConfig
from lf2wb_jax.protocols import BACKWARD, FORWARD, STANDING

PROPRIO_SIZE = 3 + 3 + 3 * NUM_JOINTS + 3
# Trot: the diagonal pairs FL+HR and FR+HL swing in antiphase (legs in envs.constants.LEGS order).
_LEG_PHASE_OFFSETS = (0.0, math.pi, math.pi, 0.0)
_THIGH_LENGTH = 0.20  # m, Lite3 hip-to-knee; converts a foot stride into a hip angle
_ACTION_SCALE = 0.25  # rad per unit action (the env's default), for the last_action channels


@dataclasses.dataclass(frozen=True)
class ScriptedConfig:
    """The scripted walk (m, s, rad unless named _deg) and the sensors it feeds."""

    dt: float = 0.02
    # The env's command schedule: speeds drawn per episode, initial yaw, heading-hold gains.
    command: CommandConfig = dataclasses.field(default_factory=CommandConfig)
    speed_wobble: float = 0.1  # relative, slow sinusoidal speed variation
    velocity_tau: float = 0.3  # s, first-order lag of the true velocity behind the command
    height_tau: float = 0.12  # s, lag of the base height/pitch behind the support surface
    body_height: float = NOMINAL_BASE_HEIGHT  # m above the support surface
    half_body: float = 0.2  # m, front/hind foot offsets from the base for the pitch
    bridge: float = 0.6  # m, a gap narrower than 2*bridge is walked over as if bridged
    max_pitch_deg: float = 30.0
    gait_frequency: float = 2.0  # Hz
    bob_amplitude: float = 0.006  # m, twice per gait cycle
    pitch_wobble_deg: float = 1.0
    roll_wobble_deg: float = 1.5
    sway: float = 0.008  # m, lateral, once per gait cycle
    yaw_wander_deg: float = 2.0  # slow heading wander on top of the decaying initial yaw
    lateral_offset: float = 0.15  # m, start offset from the lane centre, uniform in +-
    proprio_noise: float = 0.0  # std of noise on measured proprio (the env adds none)
    camera: depth_lib.CameraConfig = dataclasses.field(default_factory=depth_lib.CameraConfig)
    map: elevation_lib.MapConfig = dataclasses.field(default_factory=elevation_lib.MapConfig)

    def __post_init__(self) -> None:
        for name in (
            "dt",
            "velocity_tau",
            "height_tau",
            "body_height",
            "half_body",
            "gait_frequency",
        ):
            if not getattr(self, name) > 0:
                raise ValueError(f"ScriptedConfig.{name} must be > 0, got {getattr(self, name)!r}")
        for name in (
            "speed_wobble", "bridge", "bob_amplitude", "pitch_wobble_deg", "roll_wobble_deg",
            "sway", "yaw_wander_deg", "lateral_offset", "proprio_noise",
        ):  # fmt: skip
            if getattr(self, name) < 0:
                raise ValueError(f"ScriptedConfig.{name} must be >= 0, got {getattr(self, name)!r}")
        if not 0 < self.max_pitch_deg < 90:
            raise ValueError(
                f"ScriptedConfig.max_pitch_deg must be in (0, 90), got {self.max_pitch_deg!r}"
            )
        if self.speed_wobble >= 1:
            raise ValueError(f"ScriptedConfig.speed_wobble must be < 1, got {self.speed_wobble!r}")
        if self.command.varied:
            raise ValueError(
                "ScriptedConfig.command: t_forward_max / t_backward_max draw the env's phase "
                "lengths; a scripted walk's phases are its protocol's (leave them None)"
            )


def tiny_config() -> ScriptedConfig:
    """A CPU-sized walk: the sensors' own tiny configs where they offer one."""
    camera = getattr(depth_lib, "tiny_config", depth_lib.CameraConfig)()
    map_cfg = getattr(elevation_lib, "tiny_config", elevation_lib.MapConfig)()
    return ScriptedConfig(camera=camera, map=map_cfg)


class Pose(NamedTuple):
    """The base trajectory, per control step [T, ...] (state after the step's motion)."""

    pos: jax.Array  # [T, 3] world, m
    rot: jax.Array  # [T, 3, 3] body -> world
    yaw: jax.Array  # [T] rad
    vel_body: jax.Array  # [T, 3] m/s, true base velocity in the body frame
    ang_vel_body: jax.Array  # [T, 3] rad/s
    command: jax.Array  # [T, 3] (vx, vy, yaw rate) command, body frame
    gait_phase: jax.Array  # [T] rad
    phase: jax.Array  # [T] int32, protocols.FORWARD (0), BACKWARD (1) or STANDING (2)


class Episode(NamedTuple):
    """One scripted episode: the estimator's inputs, its targets and the path [T, ...]."""

    proprio: jax.Array  # [T, PROPRIO_SIZE]
    frames: jax.Array  # [F, H_d, W_d] depth images, metres, after the sensor model
    frame_index: jax.Array  # [T] int32, which frame is the latest at step t
    depth_age: jax.Array  # [T] s since that frame was taken
    map: jax.Array  # [T, H_m, W_m] true elevation map (terrain z minus base z)
    base_vel: jax.Array  # [T, 3] true body-frame velocity
    pose: Pose


def _rot_zyx(yaw: jax.Array, pitch: jax.Array, roll: jax.Array) -> jax.Array:
    """Body -> world rotation Rz(yaw) Ry(pitch) Rx(roll), [..., 3, 3] (pitch > 0 is nose down)."""
    cy, sy = jnp.cos(yaw), jnp.sin(yaw)
    cp, sp = jnp.cos(pitch), jnp.sin(pitch)
    cr, sr = jnp.cos(roll), jnp.sin(roll)
    row0 = jnp.stack([cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr], -1)
    row1 = jnp.stack([sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr], -1)
    row2 = jnp.stack([-sp, cp * sr, cp * cr], -1)
    return jnp.stack([row0, row1, row2], -2)


def support_heights(
    terrain: terrain_lib.Terrain,
    x: jax.Array,
    y: jax.Array,
    offsets: tuple[float, ...],
    bridge: float,
) -> jax.Array:
    """Height a walking body rests on at x + offsets, [T, len(offsets)] metres.

    The larger of the highest ground within 5 cm (a foot finds the top of a step) and the lower
    of the highest ground within `bridge` behind and ahead: a gap narrower than 2 * bridge is
    crossed at the lower edge's level instead of dropping into it (a morphological closing).
    """
    res = 0.05
    n = max(1, int(round(bridge / res)))
    grid = jnp.arange(-n, n + 1, dtype=jnp.float32) * res  # [G]
    out = []
    for off in offsets:
        xs = x[:, None] + off + grid[None, :]
        h = terrain_lib.height_at(
            terrain, jnp.stack([xs, jnp.broadcast_to(y[:, None], xs.shape)], -1)
        )
        near = jnp.max(h[:, n - 1 : n + 2], axis=-1)
        bridged = jnp.minimum(jnp.max(h[:, : n + 1], axis=-1), jnp.max(h[:, n:], axis=-1))
        out.append(jnp.maximum(near, bridged))
    return jnp.stack(out, axis=-1)


def _lowpass(
    x: jax.Array, x0: jax.Array, alpha: float, reset: jax.Array | None = None
) -> jax.Array:
    """First-order filter along axis 0: y_t = y_{t-1} + alpha (x_t - y_{t-1}), y_{-1} = x0;
    where `reset` [T] is True, y_{t-1} is taken as 0 (a start from rest)."""
    reset = jnp.zeros(x.shape[:1], bool) if reset is None else reset

    def f(y: jax.Array, xr: tuple[jax.Array, jax.Array]) -> tuple[jax.Array, jax.Array]:
        xt, rt = xr
        y = jnp.where(rt, jnp.zeros_like(y), y)
        y = y + alpha * (xt - y)
        return y, y

    return jax.lax.scan(f, x0, (x, reset))[1]


def walk_clock(
    num_steps: int, forward_steps: int | jax.Array, pause_steps: int | jax.Array = 0
) -> tuple[jax.Array, jax.Array]:
    """(walk step [T] int32, standing [T] bool) of each control step: the walk's own clock runs
    t for t < F, stays at F - 1 during the pause [F, F + P), then runs t - P."""
    t = jnp.arange(num_steps, dtype=jnp.int32)
    fwd = jnp.asarray(forward_steps, jnp.int32)
    pause = jnp.asarray(pause_steps, jnp.int32)
    standing = (t >= fwd) & (t < fwd + pause)
    walk = jnp.where(t < fwd, t, jnp.where(standing, fwd - 1, t - pause))
    return walk, standing


def scripted_pose(
    key: jax.Array,
    terrain: terrain_lib.Terrain,
    start: jax.Array,
    num_steps: int,
    forward_steps: int | jax.Array,
    cfg: ScriptedConfig,
    pause_steps: int | jax.Array = 0,
) -> Pose:
    """Sample one forward-then-backward walk over `terrain` from `start` (x, y[, z]) facing +x.

    Returns [T = num_steps] poses, backward from step `forward_steps + pause_steps` on (both may
    be traced, so one compilation serves every protocol of the same length); `start` is
    `envs.terrain.lane_start`. During the pause [F, F + P) the robot stands: the pose of step F - 1
    is held (it stops at once; velocities and commands are zero), and the walk then resumes where
    it stopped, starting the backward phase from rest. With P = 0 the walk is the plain one.
    """
    T, dt = num_steps, cfg.dt
    ks = jax.random.split(key, 8)
    # The walk is computed on its own clock (which stops while standing) and then read out at
    # every control step: the path before and after the pause is the walk without the pause.
    walk, standing = walk_clock(T, forward_steps, pause_steps)
    t = jnp.arange(T, dtype=jnp.float32) * dt
    cmd = cfg.command
    v_f = jax.random.uniform(ks[0], (), minval=cmd.forward_speed[0], maxval=cmd.forward_speed[1])
    v_b = jax.random.uniform(ks[1], (), minval=cmd.backward_speed[0], maxval=cmd.backward_speed[1])
    walk_phase = jnp.where(jnp.arange(T) >= forward_steps, BACKWARD, FORWARD).astype(jnp.int32)
    cmd_vx = jnp.where(walk_phase == FORWARD, v_f, -v_b)
    wob_phase = jax.random.uniform(ks[2], (4,), maxval=2 * math.pi)
    # The robot tracks its command with a lag and a slow wobble; x integrates the true velocity.
    wobble = 1.0 + cfg.speed_wobble * jnp.sin(2 * math.pi * 0.13 * t + wob_phase[0])
    # After a pause the backward phase starts from rest, not from the forward speed.
    from_rest = (jnp.arange(T) == forward_steps) & (jnp.asarray(pause_steps) > 0)
    vx = _lowpass(cmd_vx * wobble, jnp.zeros(()), dt / (cfg.velocity_tau + dt), from_rest)
    start = jnp.asarray(start, jnp.float32)
    y0 = start[1] + jax.random.uniform(ks[3], (), minval=-1.0, maxval=1.0) * cfg.lateral_offset
    x = start[0] + jnp.cumsum(vx) * dt
    gait = 2 * math.pi * cfg.gait_frequency * t + wob_phase[1]
    y = y0 + cfg.sway * jnp.sin(gait)
    # The initial yaw (as the env draws it) decays under the heading hold; a small wander stays.
    yaw0 = jax.random.uniform(ks[4], (), minval=-cmd.init_yaw, maxval=cmd.init_yaw)
    yaw = yaw0 * jnp.exp(-cmd.heading_gain * t) + jnp.deg2rad(cfg.yaw_wander_deg) * jnp.sin(
        2 * math.pi * 0.07 * t + wob_phase[2]
    )

    # Support under the base and under the front/hind feet (yaw is small: sampled along x).
    hb = cfg.half_body
    s = support_heights(terrain, x, y, (-hb, 0.0, hb), cfg.bridge)
    alpha = dt / (cfg.height_tau + dt)
    z = _lowpass(s[:, 1], s[0, 1], alpha) + cfg.body_height + cfg.bob_amplitude * jnp.sin(2 * gait)
    max_pitch = jnp.deg2rad(cfg.max_pitch_deg)
    pitch_target = -jnp.arctan((s[:, 2] - s[:, 0]) / (2 * hb))  # nose up when climbing
    pitch = jnp.clip(_lowpass(pitch_target, pitch_target[0], alpha), -max_pitch, max_pitch)
    pitch = pitch + jnp.deg2rad(cfg.pitch_wobble_deg) * jnp.sin(2 * gait + wob_phase[3])
    roll = jnp.deg2rad(cfg.roll_wobble_deg) * jnp.sin(gait)
    # Read the walk out at every control step (the identity without a pause).
    rot = _rot_zyx(yaw, pitch, roll)[walk]
    pos = jnp.stack([x, y, z], axis=-1)[walk]
    yaw, gait = yaw[walk], gait[walk]
    phase = jnp.where(standing, STANDING, walk_phase[walk]).astype(jnp.int32)

    # Velocities: central differences of the path (one-sided at the ends), in the body frame.
    vel_world = jnp.gradient(pos, dt, axis=0)
    vel_body = jnp.einsum("tji,tj->ti", rot, vel_world)
    rel = jnp.einsum("tji,tjk->tik", rot[:-1], rot[1:])  # R_t^T R_{t+1}
    w = (
        0.5
        * jnp.stack(
            [rel[:, 2, 1] - rel[:, 1, 2], rel[:, 0, 2] - rel[:, 2, 0], rel[:, 1, 0] - rel[:, 0, 1]],
            -1,
        )
        / dt
    )
    ang_vel = jnp.concatenate([w, w[-1:]], axis=0)
    # The env's heading hold: yaw-rate command = gain * (0 - yaw), clipped.
    wz = jnp.clip(-cmd.heading_gain * yaw, -cmd.max_yaw_rate, cmd.max_yaw_rate)
    command = jnp.stack([cmd_vx[walk], jnp.zeros_like(wz), wz], axis=-1)
    command = jnp.where(standing[:, None], 0.0, command)  # standing: every command is zero
    return Pose(pos, rot, yaw, vel_body, ang_vel, command, gait, phase)


def synthetic_joints(pose: Pose, cfg: ScriptedConfig) -> tuple[jax.Array, jax.Array]:
    """A trot whose stride follows the true velocity: (q - q0 [T, 12], dq [T, 12]) in rad, rad/s.

    HipY swings by vx / (omega * thigh) (the foot sweeps back at the body speed in stance), HipX by
    the lateral velocity likewise, and the knee lifts in swing; a standing robot (phase STANDING)
    has all four feet down (q = q0).
    """
    omega = 2 * math.pi * cfg.gait_frequency
    walking = (pose.phase != STANDING).astype(pose.gait_phase.dtype)
    legs = []
    for off in _LEG_PHASE_OFFSETS:
        ph = pose.gait_phase + off
        hip_x = -pose.vel_body[:, 1] / (omega * _THIGH_LENGTH) * jnp.sin(ph)
        hip_y = -pose.vel_body[:, 0] / (omega * _THIGH_LENGTH) * jnp.sin(ph)
        knee = 0.3 * jnp.maximum(jnp.cos(ph), 0.0) * walking
        legs += [hip_x, hip_y, knee]
    q = jnp.stack(legs, axis=-1)
    return q, jnp.gradient(q, cfg.dt, axis=0)


def proprio_signals(key: jax.Array, pose: Pose, cfg: ScriptedConfig) -> jax.Array:
    """Proprio in the env's layout [T, 45]: gravity, ang_vel, q-q0, dq, last_action, command."""
    gravity = -pose.rot[:, 2, :]  # world -z in the body frame: R^T (0, 0, -1)
    q, dq = synthetic_joints(pose, cfg)
    # The action that produced step t is the joint target reached at t, in action units.
    last_action = q / _ACTION_SCALE
    clean = jnp.concatenate([gravity, pose.ang_vel_body, q, dq, last_action, pose.command], -1)
    noise = cfg.proprio_noise * jax.random.normal(key, clean.shape)
    # The command is known exactly; every measured channel is noisy.
    return clean + noise.at[:, -3:].set(0.0)


def depth_stream(
    key: jax.Array, terrain: terrain_lib.Terrain, pose: Pose, cfg: ScriptedConfig
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Depth frames at every refresh [F, H, W], the latest frame per step [T] and its age [T] s.

    A frame is taken at every `update_every`-th step (the first at step 0) from that step's pose;
    with `latency_prob` a refresh is lost, as in `envs.lite3.Lite3Env.depth_refresh`: the previous
    frame stays the latest and keeps ageing until the next refresh.
    """
    T = pose.pos.shape[0]
    every = cfg.camera.update_every
    refresh = jnp.arange(0, T, every)  # [F] steps at which a frame is taken
    cam_pos, cam_rot = jax.vmap(lambda p, r: depth_lib.camera_pose(p, r, cfg.camera))(
        pose.pos[refresh], pose.rot[refresh]
    )
    k_noise, k_lat = jax.random.split(key)
    frames = jax.vmap(lambda p, r: depth_lib.render_depth(terrain, p, r, cfg.camera))(
        cam_pos, cam_rot
    )
    noise_keys = jax.random.split(k_noise, frames.shape[0])
    frames = jax.vmap(lambda d, k: depth_lib.apply_sensor_model(d, k, cfg.camera))(
        frames, noise_keys
    )
    delivered = jax.random.uniform(k_lat, refresh.shape) >= cfg.camera.latency_prob
    frame_index, age_steps = frame_schedule(T, every, delivered)
    return frames, frame_index, age_steps.astype(jnp.float32) * cfg.dt


def frame_schedule(num_steps: int, every: int, delivered: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Latest frame [T] int32 and its age in steps [T] int32, given which refreshes arrived [F].

    Refresh k is taken at step k * every; the first (the reset frame) always arrives.
    """
    delivered = delivered.at[0].set(True)
    latest = jax.lax.cummax(jnp.where(delivered, jnp.arange(delivered.shape[0]), 0))
    t = jnp.arange(num_steps)
    frame_index = latest[t // every].astype(jnp.int32)
    return frame_index, (t - every * frame_index).astype(jnp.int32)


def elevation_targets(terrain: terrain_lib.Terrain, pose: Pose, cfg: ScriptedConfig) -> jax.Array:
    """The true body-centric elevation map at every step, [T, H_m, W_m] metres."""
    return jax.vmap(lambda p, y: elevation_lib.sample_elevation_map(terrain, p, y, cfg.map))(
        pose.pos, pose.yaw
    )


def scripted_episode(
    key: jax.Array,
    terrain: terrain_lib.Terrain,
    start: jax.Array,
    num_steps: int,
    forward_steps: int | jax.Array,
    cfg: ScriptedConfig,
    pause_steps: int | jax.Array = 0,
) -> Episode:
    """One episode of `num_steps` (static) on one lane from `start`: pose, sensors, targets
    (standing still for `pause_steps` between the phases, see `scripted_pose`)."""
    k_pose, k_prop, k_depth = jax.random.split(key, 3)
    pose = scripted_pose(k_pose, terrain, start, num_steps, forward_steps, cfg, pause_steps)
    frames, frame_index, age = depth_stream(k_depth, terrain, pose, cfg)
    return Episode(
        proprio=proprio_signals(k_prop, pose, cfg),
        frames=frames,
        frame_index=frame_index,
        depth_age=age,
        map=elevation_targets(terrain, pose, cfg),
        base_vel=pose.vel_body,
        pose=pose,
    )


def step_obs(episode: Episode, t: jax.Array) -> dict[str, jax.Array]:
    """The env-style estimator obs at steps `t` (any int shape) of one episode."""
    return {
        "proprio": episode.proprio[t],
        "depth": episode.frames[episode.frame_index[t]],
        "depth_age": episode.depth_age[t],
    }
