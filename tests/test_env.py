"""The Lite3 MJX env: physics sanity, commands, flags, randomisation, observation split, errors.

Every physics test runs on the one compiled training stack of tests/fixtures_env.py (TINY_BATCH
envs, auto-reset included): MJX compiles slowly on CPU, so states are crafted rather than new
functions traced.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

import envs
from envs import constants as C
from envs import lite3, randomize, rewards
from envs.depth import camera_pose, render_depth
from envs.wrappers import VmapWrapper
from lf2wb_jax import protocols

pytestmark = pytest.mark.slow


# ------------------------------------------------------------------------------------ helpers
def _nominal(state, batch):
    """`state` with unrandomised physics in every env (no added mass, gains x1, no delay)."""
    nom = jax.tree.map(
        lambda x: jnp.broadcast_to(x, (batch,) + x.shape), randomize.nominal_params()
    )
    return state.replace(info=dict(state.info, params=nom))


def _set_qpos(state, qpos):
    """`state` with base/joint positions replaced (qvel zeroed); the next step recomputes physics."""
    data = state.pipeline_state
    data = data.replace(qpos=jnp.asarray(qpos, jnp.float32), qvel=jnp.zeros_like(data.qvel))
    return state.replace(pipeline_state=data)


def _run(fns, state, n, action_fn=None):
    """n steps; returns the final state and the per-step base positions [n, B, 3] and dones [n, B]."""
    pos, done = [], []
    for i in range(n):
        a = jnp.zeros((fns.batch, 12)) if action_fn is None else action_fn(i, state)
        state = fns.step(state, a)
        pos.append(np.asarray(state.pipeline_state.qpos[:, :3]))
        done.append(np.asarray(state.done))
    return state, np.stack(pos), np.stack(done)


def _quat_rotate_inv(q, v):
    """NumPy: rotate world vector v into the frame of unit quaternion q (w, x, y, z)."""
    m = np.zeros(9)
    mujoco.mju_quat2Mat(m, np.asarray(q, np.float64))
    return m.reshape(3, 3).T @ v


@pytest.fixture(scope="module")
def fresh(tiny_env_batch):
    """A reset batch with nominal physics (the common starting point)."""
    s = tiny_env_batch.reset(jax.random.PRNGKey(0))
    return _nominal(s, tiny_env_batch.batch)


# ------------------------------------------------------------------------------------ MJCF
def test_mjcf_matches_spec():
    m = mujoco.MjModel.from_xml_path(str(C.XML_PATH))
    assert m.nu == 12 and m.nv == 18
    np.testing.assert_allclose(m.body_mass.sum(), 11.9376, atol=1e-3)  # spec: about 11.94 kg
    np.testing.assert_allclose(m.actuator_ctrlrange[:, 1], C.TORQUE_LIMITS)
    for name in C.JOINT_NAMES:
        lo, hi = m.jnt_range[m.joint(name).id]
        expect = {"HipX": (-0.523, 0.523), "HipY": (-2.67, 0.314), "Knee": (0.524, 2.792)}
        assert (lo, hi) == pytest.approx(expect[name.split("_")[1]])
    # No robot geom can collide with another robot geom (contype 0 or conaffinity 0 on each).
    robot = [g for g in range(m.ngeom) if m.geom_bodyid[g] != 0]
    for g1 in robot:
        for g2 in robot:
            assert not (m.geom_contype[g1] & m.geom_conaffinity[g2])
    # No cylinders (MJX does not collide them with heightfields).
    assert mujoco.mjtGeom.mjGEOM_CYLINDER not in set(m.geom_type)
    # The geometric contact probes use the MJCF's own box sizes.
    for (half, centre), name in zip(C.TORSO_BOXES, C.TORSO_GEOMS, strict=True):
        np.testing.assert_allclose(m.geom_size[m.geom(name).id], half)
        np.testing.assert_allclose(m.geom_pos[m.geom(name).id], centre)
    np.testing.assert_allclose(m.geom_size[m.geom(C.THIGH_GEOMS[0]).id], C.THIGH_BOX[0])
    # NOMINAL_BASE_HEIGHT is the kinematic height of the default pose with feet on the ground.
    d = mujoco.MjData(m)
    d.qpos[:3], d.qpos[3:7], d.qpos[7:] = (0, 0, 1.0), (1, 0, 0, 0), C.DEFAULT_POSE
    mujoco.mj_kinematics(m, d)
    foot_z = d.site_xpos[[m.site(s).id for s in C.FOOT_SITES], 2]
    np.testing.assert_allclose(1.0 - foot_z + C.FOOT_RADIUS, C.NOMINAL_BASE_HEIGHT, atol=5e-4)


def test_collision_modes_switch_terrain_contacts(tiny_env):
    for mode, expect in [("feet", 4), ("feet_shanks", 8), ("legs", 8 + 4), ("all", 8 + 2 + 4)]:
        m = lite3.build_model(tiny_env.terrain, mode)
        terrain = m.geom(C.TERRAIN_GEOM).id
        pairs = [
            g
            for g in range(m.ngeom)
            if g != terrain and m.geom_contype[g] & m.geom_conaffinity[terrain]
        ]
        assert len(pairs) == expect, mode


def test_legs_mode_stops_a_hind_knee_at_a_riser_that_feet_shanks_lets_through():
    """Backing into a step, the hind knees lead (they sit behind the hind feet): with the knees
    3 cm into a riser, MuJoCo's collision finds the thigh capsules in it in mode "legs" and
    nothing of the thighs in "feet_shanks", where a thigh passes through terrain."""
    from envs.terrain import Terrain

    flat = Terrain(heights=jnp.zeros((41, 41)), origin=(-1.0, -1.0), resolution=0.05)
    m0 = lite3.build_model(flat, "feet")
    d0 = mujoco.MjData(m0)
    d0.qpos[:3], d0.qpos[3:7], d0.qpos[7:] = (
        (0, 0, C.NOMINAL_BASE_HEIGHT),
        (1, 0, 0, 0),
        C.DEFAULT_POSE,
    )
    mujoco.mj_kinematics(m0, d0)
    knees = d0.xpos[[m0.body(f"{leg}_SHANK").id for leg in ("HL", "HR")]]
    feet = d0.site_xpos[[m0.site(f"{leg}_foot").id for leg in ("HL", "HR")]]
    assert (knees[:, 0] < feet[:, 0] - 0.1).all()  # the knees are behind the feet
    # Ground raised behind x = knee + 3 cm, to 5 cm above the knees; the feet stay on the flat.
    x = -1.0 + 0.05 * np.arange(41)
    riser = np.where(x < knees[0, 0] + 0.03, knees[0, 2] + 0.05, 0.0)
    step = Terrain(heights=jnp.asarray(np.tile(riser, (41, 1)), jnp.float32), origin=(-1.0, -1.0),
                   resolution=0.05)  # fmt: skip
    touching = {}
    for mode in ("feet_shanks", "legs"):
        m = lite3.build_model(step, mode)
        d = mujoco.MjData(m)
        d.qpos[:] = d0.qpos
        mujoco.mj_forward(m, d)
        terrain = m.geom(C.TERRAIN_GEOM).id
        touching[mode] = {
            m.geom(c.geom2 if c.geom1 == terrain else c.geom1).name
            for c in d.contact[: d.ncon]
            if terrain in (c.geom1, c.geom2) and c.dist < 0
        }
    assert {"HL_thigh_cap", "HR_thigh_cap"} <= touching["legs"]
    assert not any("thigh" in g for g in touching["feet_shanks"])
    assert not any(g.startswith("F") for g in touching["legs"])  # the front legs stand clear


def test_hfield_matches_terrain(tiny_env):
    """The compiled hfield surface is the terrain's (CPU MuJoCo ray vs height_at)."""
    from envs.terrain import height_at

    m = tiny_env.mj_model
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    rng = np.random.default_rng(0)
    x0, x1, y0, y1 = tiny_env.terrain.extent
    xy = np.stack([rng.uniform(x0 + 0.1, x1 - 0.1, 64), rng.uniform(y0 + 0.1, y1 - 0.1, 64)], -1)
    ref = np.asarray(height_at(tiny_env.terrain, jnp.asarray(xy)))
    geom = np.zeros(1, np.int32)
    for (x, y), h in zip(xy, ref, strict=True):
        dist = mujoco.mj_ray(m, d, np.array([x, y, 5.0]), np.array([0, 0, -1.0]), None, 1, -1, geom)
        assert geom[0] == m.geom(C.TERRAIN_GEOM).id
        assert 5.0 - dist == pytest.approx(h, abs=1e-4)


# ------------------------------------------------------------------------------------ smoke
def test_smoke_shapes_no_nan(tiny_env_batch, fresh):
    env, b = tiny_env_batch.env, tiny_env_batch.batch
    s = tiny_env_batch.reset(jax.random.PRNGKey(1))
    rng = np.random.default_rng(0)
    clipped_steps = 0
    for _ in range(50):
        s = tiny_env_batch.step(s, jnp.asarray(rng.uniform(-0.3, 0.3, (b, 12)), jnp.float32))
        # `reward_clipped` flags exactly the steps whose reward lost its alive part to the clip.
        m = {k: np.asarray(v, np.float64) for k, v in s.metrics.items()}
        total = sum(m[f"reward/{t}"] for t in rewards.TERMS)
        clipped = m["reward_clipped"] > 0.5
        np.testing.assert_allclose(
            np.asarray(s.reward), np.where(clipped, m["reward/termination"], total), atol=1e-6
        )
        assert np.all(clipped == (total - m["reward/termination"] < 0))
        clipped_steps += int(clipped.sum())
    assert 0 < clipped_steps < 50 * b  # both kinds occur under this noise
    cam, hm = env.cfg.camera, (25, 11)
    shapes = jax.tree.map(lambda x: x.shape, s.obs)
    assert shapes == {
        "proprio": (b, lite3.PROPRIO_SIZE),
        "depth": (b, cam.height, cam.width),
        "depth_age": (b,),
        "privileged": {
            "map": (b, *hm),
            "base_vel": (b, 3),
            "foot_contact": (b, 4),
            "params": (b, randomize.NUM_PARAMS),
            "episode_clock": (b, 3),
        },
    }
    assert env.action_size == 12 and env.dt == pytest.approx(0.02)
    assert env.observation_size["proprio"] == (lite3.PROPRIO_SIZE,)
    # The critic's episode clock: phase, time to the switch, time left, from each env's step.
    step = np.asarray(s.info["step"], np.float64)
    fwd, total = env.cfg.forward_steps, env.cfg.episode_steps
    clock = np.stack(
        [step >= fwd, np.maximum(fwd - step, 0) / fwd, np.maximum(total - step, 0) / total], -1
    )
    np.testing.assert_allclose(s.obs["privileged"]["episode_clock"], clock, atol=1e-6)
    for leaf in jax.tree.leaves((s.obs, s.reward, s.metrics, s.info["final_obs"])):
        assert np.all(np.isfinite(np.asarray(leaf)))
    assert s.reward.shape == (b,) and s.done.shape == (b,)
    assert {f"reward/{t}" for t in rewards.TERMS} <= set(s.metrics)


def test_proprio_is_exactly_the_deployable_layout(tiny_env_batch, fresh):
    """proprio = gravity, ang vel, q - q0, dq, last action, command: rebuilt here in NumPy."""
    env = tiny_env_batch.env
    a = jnp.asarray(
        np.random.default_rng(1).uniform(-0.5, 0.5, (tiny_env_batch.batch, 12)), jnp.float32
    )
    s = tiny_env_batch.step(fresh, a)
    for i in range(tiny_env_batch.batch):
        qpos, qvel = np.asarray(s.pipeline_state.qpos[i]), np.asarray(s.pipeline_state.qvel[i])
        ref = np.concatenate(
            [
                _quat_rotate_inv(qpos[3:7], np.array([0, 0, -1.0])),
                qvel[3:6],
                qpos[7:] - np.asarray(env.cfg.control.default_pose),
                qvel[6:],
                np.asarray(a[i]),
                np.asarray(s.info["command"][i]),
            ]
        )
        np.testing.assert_allclose(np.asarray(s.obs["proprio"][i]), ref, atol=2e-5)
        # The privileged base velocity is the body-frame linear velocity, absent from proprio.
        np.testing.assert_allclose(
            np.asarray(s.obs["privileged"]["base_vel"][i]),
            _quat_rotate_inv(qpos[3:7], qvel[:3]),
            atol=2e-5,
        )
    assert set(s.obs) == {"proprio", "depth", "depth_age", "privileged"}
    assert set(s.obs["privileged"]) == {
        "map",
        "base_vel",
        "foot_contact",
        "params",
        "episode_clock",
    }
    assert set(s.info["final_obs"]) == {"proprio", "depth_age", "privileged"}
    del env


def test_depth_at_10hz_from_the_camera_pose(tiny_env_batch, fresh):
    env = tiny_env_batch.env
    s, ages, frames = fresh, [], []
    for _ in range(10):
        s = tiny_env_batch.step(s, jnp.zeros((tiny_env_batch.batch, 12)))
        ages.append(np.asarray(s.obs["depth_age"][0]))
        frames.append(np.asarray(s.obs["depth"][0]))
    ages = np.array(ages)
    clock = np.asarray(s.info["clock"][0]) - 10 + 1 + np.arange(10)
    tick = clock % env.cfg.camera.update_every == 0
    np.testing.assert_allclose(ages[tick], 0.0)
    np.testing.assert_allclose(np.diff(ages)[~tick[1:]], env.dt, atol=1e-6)
    for i in range(1, 10):
        if not tick[i]:
            np.testing.assert_array_equal(frames[i], frames[i - 1])
    # The latest frame (step 10 is a tick) is the render from that step's pose (tiny camera: no
    # noise, no latency).
    assert tick[-1]
    data = s.pipeline_state
    rot = np.zeros(9)
    mujoco.mju_quat2Mat(rot, np.asarray(data.qpos[0, 3:7], np.float64))
    pos, cam_rot = camera_pose(
        data.qpos[0, :3], jnp.asarray(rot.reshape(3, 3), jnp.float32), env.cfg.camera
    )
    ref = render_depth(env.terrain, pos, cam_rot, env.cfg.camera)
    np.testing.assert_allclose(frames[-1], np.asarray(ref), atol=1e-4)


# ------------------------------------------------------------------------------------ physics
def test_stands_for_two_seconds(tiny_env_batch, fresh):
    s, pos, done = _run(tiny_env_batch, fresh, 100)
    assert not done.any()
    height = pos[50:, :, 2] - np.asarray(fresh.info["start"][:, 2])
    assert np.abs(height - C.STANDING_BASE_HEIGHT).max() < 0.02
    g = np.asarray(s.obs["proprio"][:, :3])
    assert (g[:, 2] < -0.99).all()  # upright
    assert np.asarray(s.obs["privileged"]["foot_contact"]).all()


def test_drop_from_30cm_lands_on_its_feet(tiny_env_batch, fresh):
    qpos = np.asarray(fresh.pipeline_state.qpos).copy()
    qpos[:, 2] += 0.3
    qpos[:, 7:] = C.DEFAULT_POSE
    s, pos, done = _run(tiny_env_batch, _set_qpos(fresh, qpos), 50)
    assert not done.any()  # no torso/thigh contact, no tip-over
    height = pos[-1, :, 2] - np.asarray(fresh.info["start"][:, 2])
    assert np.abs(height - C.STANDING_BASE_HEIGHT).max() < 0.03
    g = np.asarray(s.obs["proprio"][:, :3])
    # On its feet 1 s after the drop. The stance under fixed targets rears a little nose-up after
    # the impact (the com sits behind the feet's centre), hence the 20 deg pitch bound.
    assert (np.abs(g[:, 1]) < 0.1).all() and (np.abs(g[:, 0]) < np.sin(np.radians(20))).all()
    assert np.abs(np.asarray(s.pipeline_state.qvel[:, 2])).max() < 0.2  # not bouncing
    assert (np.asarray(s.obs["privileged"]["foot_contact"])[:, 2:] == 1).all()  # hind feet down


def test_push_changes_velocity_in_its_direction(tiny_env_batch, fresh):
    s, _, _ = _run(tiny_env_batch, fresh, 25)  # settle
    push = np.array([[0.8, 0.0], [-0.8, 0.0], [0.0, 0.8], [0.0, -0.8]], np.float32)
    data = s.pipeline_state
    s = s.replace(pipeline_state=data.replace(qvel=data.qvel.at[:, :2].add(push)))
    x0 = np.asarray(s.pipeline_state.qpos[:, :2])
    s, pos, done = _run(tiny_env_batch, s, 5)
    assert not done.any()
    moved = pos[-1, :, :2] - x0
    for i in range(4):
        axis = np.argmax(np.abs(push[i]))
        assert np.sign(moved[i, axis]) == np.sign(push[i, axis]) and abs(moved[i, axis]) > 0.02
        assert abs(moved[i, 1 - axis]) < abs(moved[i, axis])


# ------------------------------------------------------------------------------------ commands
def _trot(i: int, state, env) -> jax.Array:
    """Open-loop trot, 2.5 Hz: diagonal pairs swing (knee lifted) while their thighs sweep in the
    commanded direction, and push back in stance. Only reads the command in the observation."""
    t = i * env.dt
    sign = np.sign(np.asarray(state.obs["proprio"][:, -3]))  # commanded vx per env
    phase = 2 * np.pi * 2.5 * t + np.array([0.0, np.pi, np.pi, 0.0])  # FL, FR, HL, HR
    sweep = 0.3 * np.sin(phase)  # rad: HipY up = foot forward
    # Lift (knee flexed) while the foot sweeps the commanded way, so stance pushes the other way.
    lift = 0.6 * np.clip(sign[:, None] * np.cos(phase)[None], 0.0, None)
    a = np.zeros((len(sign), 4, 3))
    a[:, :, 1] = sweep[None]
    a[:, :, 2] = lift
    return jnp.asarray(a.reshape(len(sign), 12) / env.cfg.control.action_scale, jnp.float32)


def test_command_switches_and_open_loop_trot_follows_it(tiny_env_batch, fresh):
    env = tiny_env_batch.env
    n_fwd = env.cfg.forward_steps
    s, pos, cmds, lags = fresh, [], [], []
    for i in range(env.cfg.episode_steps - 1):  # the whole episode but its time-out step
        s = tiny_env_batch.step(s, _trot(i, s, env))
        pos.append(np.asarray(s.pipeline_state.qpos[:, 0]))
        cmds.append(np.asarray(s.info["command"][:, 0]))
        lags.append(np.asarray(s.metrics["backward_lag"]))
        assert not np.asarray(s.done).any()
    cmds, pos, lags = np.array(cmds), np.array(pos), np.array(lags)
    # The backward lag (rewards.backward_position) is the protocols' commanded backward distance
    # minus their backward travel, at every step so far (the command a step ran under is the one
    # set after the step before it), and 0 going forward.
    ran_under = np.concatenate([np.asarray(fresh.info["command"][None, :, 0]), cmds[:-1]])
    for j in range(n_fwd - 1, len(pos), 7):
        commanded = protocols.commanded_backward_distance(ran_under[: j + 1].T, n_fwd)
        walked = protocols.backward_travel(pos[: j + 1].T, n_fwd)
        np.testing.assert_allclose(lags[j], commanded - walked, atol=1e-5, err_msg=str(j))
    np.testing.assert_array_equal(lags[: n_fwd - 1], 0.0)
    speeds = np.asarray(fresh.info["speeds"])
    # Steps 1..n_fwd-1 are forward, n_fwd on backward (the phase is read after the step).
    np.testing.assert_allclose(
        cmds[: n_fwd - 1], np.broadcast_to(speeds[:, 0], cmds[: n_fwd - 1].shape)
    )
    np.testing.assert_allclose(
        cmds[n_fwd - 1 :], -np.broadcast_to(speeds[:, 1], cmds[n_fwd - 1 :].shape)
    )
    x0 = np.asarray(fresh.pipeline_state.qpos[:, 0])
    fwd = pos[n_fwd - 1] - x0
    bwd = pos[-1] - pos[n_fwd - 1]
    assert (fwd > 0.05).all(), fwd
    # Open loop, so an env's randomised friction, mass and lane can defeat the gait walking back;
    # which one does depends on the CPU's float rounding over the episode's chaotic steps (on session 32's
    # machine env 2 drifted +0.11 m, on earlier ones none did). Reading the command's sign is
    # what is tested: most envs, and their median, walk back.
    assert np.sum(bwd < -0.05) >= len(bwd) - 1 and np.median(bwd) < -0.05, bwd
    np.testing.assert_allclose(
        np.asarray(s.info["forward_progress"]),
        np.maximum((pos[: n_fwd - 1] - x0).max(axis=0), 0.0),
        atol=1e-5,
    )
    np.testing.assert_allclose(
        np.asarray(s.info["backward_progress"]),
        np.maximum((pos[n_fwd - 1] - pos[n_fwd - 1 :]).max(axis=0), 0.0),
        atol=1e-5,
    )


def test_each_episode_switches_and_ends_on_its_own_schedule(tiny_env_batch, fresh):
    """The phase switch, the time-out and the critic's clock follow info["schedule"] per env, so
    drawn phase lengths need no recompile: crafted schedules on the fixed-phase stack."""
    env = tiny_env_batch.env
    fwd, total = env.cfg.forward_steps, env.cfg.episode_steps
    np.testing.assert_array_equal(np.asarray(fresh.info["schedule"]), [[fwd, total]] * 4)
    # env 0 switches early, env 1 late, env 2 times out early, env 3 keeps the config's schedule.
    sched = jnp.array([[20, total], [fwd + 10, total - 10], [20, 40], [fwd, total]], jnp.int32)
    step = jnp.array([19, 19, 39, fwd - 1], jnp.int32)
    s = fresh.replace(info=dict(fresh.info, schedule=sched, step=step))
    out = tiny_env_batch.step(s, jnp.zeros((4, 12)))
    np.testing.assert_array_equal(np.asarray(out.info["phase"])[[0, 1, 3]], [1, 0, 1])
    speeds = np.asarray(fresh.info["speeds"])
    np.testing.assert_allclose(
        np.asarray(out.info["command"][[0, 1, 3], 0]), [-speeds[0, 1], speeds[1, 0], -speeds[3, 1]]
    )
    np.testing.assert_array_equal(np.asarray(out.done), [0, 0, 1, 0])
    assert float(out.info["truncation"][2]) == 1.0
    # The reset env starts over on the config's schedule, step 0.
    np.testing.assert_array_equal(np.asarray(out.info["schedule"][2]), [fwd, total])
    assert int(out.info["step"][2]) == 0
    # Clock: time to this episode's switch and end, over the longest forward phase / episode.
    n, f, t = (
        np.array([20, 20, fwd]),
        np.array([20, fwd + 10, fwd]),
        np.array([total, total - 10, total]),
    )
    clock = np.stack([n >= f, np.maximum(f - n, 0) / fwd, np.maximum(t - n, 0) / total], -1)
    np.testing.assert_allclose(
        np.asarray(out.obs["privileged"]["episode_clock"])[[0, 1, 3]], clock, atol=1e-6
    )


def test_staggered_schedules_cut_both_phases_by_one_share():
    """A first episode's phases are one draw u of the full ones (forward ceil(u n_f) >= 1,
    backward floor(u n_b)): episode ends spread over the whole episode, and the commanded
    backward distance stays within the forward one at every draw."""
    full = jnp.array([500, 1000], jnp.int32)
    keys = jax.random.split(jax.random.PRNGKey(3), 4000)
    sched = np.asarray(jax.vmap(lambda k: lite3.stagger_schedule(k, full))(keys))
    fwd, bwd = sched[:, 0], sched[:, 1] - sched[:, 0]
    assert sched.dtype == np.int32 and fwd.min() >= 1 and fwd.max() <= 500 and bwd.max() <= 500
    assert np.all(bwd <= fwd) and np.all(fwd - bwd <= 1)  # one share: ceil and floor of u n
    # The end step is about uniform over [1, 1000]: deciles of 400 +- 5 sigma.
    counts = np.histogram(sched[:, 1], bins=10, range=(0, 1000))[0]
    assert np.all(np.abs(counts - 400) < 5 * np.sqrt(400 * 0.9)), counts
    # Unequal phases keep their ratio: 300 forward and 100 back.
    other = np.asarray(jax.vmap(lambda k: lite3.stagger_schedule(k, jnp.array([300, 400])))(keys))
    f, b = other[:, 0], other[:, 1] - other[:, 0]
    assert np.all(3 * b <= f) and np.all(f - 3 * b <= 3)


def test_staggered_first_episodes_keep_their_clock_and_speeds_and_leave_the_curriculum(
    tiny_env_batch, fresh
):
    """The trainer's start (`stagger_first_episodes`): shortened schedules, the critic's clock
    and the commanded distances read from them, and a shortened episode that times out having
    covered all it was asked keeps its level where a full one is promoted."""
    env, train_env = tiny_env_batch.env, tiny_env_batch.train_env
    fwd, total = env.cfg.forward_steps, env.cfg.episode_steps
    assert env.cfg.episode.stagger_first  # on by default
    s = jax.jit(train_env.stagger_first_episodes)(jax.random.PRNGKey(4), fresh)
    sched = np.asarray(s.info["schedule"])
    assert np.all(sched[:, 1] < total) and len(set(sched[:, 1])) == 4, sched
    # Everything but the schedule and the clock is the reset's.
    for k in ("speeds", "start", "curriculum", "step"):
        for a, b in zip(jax.tree.leaves(s.info[k]), jax.tree.leaves(fresh.info[k]), strict=True):
            np.testing.assert_array_equal(a, b)
    clock = np.stack([0 * sched[:, 0], sched[:, 0] / fwd, sched[:, 1] / total], -1)
    np.testing.assert_allclose(np.asarray(s.obs["privileged"]["episode_clock"]), clock, atol=1e-6)
    # The commanded distances (what progress is a share of) are this episode's: within the
    # forward one walking back, and the config's exact seconds for a full schedule.
    secs = np.asarray(lite3.episode_durations(s.info["schedule"], env.cfg))
    np.testing.assert_allclose(secs, lite3.phase_steps(sched) * env.cfg.control.dt, rtol=1e-6)
    dist = np.asarray(fresh.info["speeds"]) * secs
    assert np.all(dist[:, 1] <= dist[:, 0] + 1e-6), dist
    np.testing.assert_array_equal(
        lite3.episode_durations(jnp.array([fwd, total]), env.cfg),
        [env.cfg.command.t_forward, env.cfg.command.t_backward],
    )
    off = dataclasses.replace(env.cfg.episode, stagger_first=False)
    off_env = VmapWrapper(
        lite3.Lite3Env(dataclasses.replace(env.cfg, episode=off)), tiny_env_batch.batch
    )
    assert off_env.stagger_first_episodes(jax.random.PRNGKey(4), fresh) is fresh
    # Envs 0-1 staggered, 2-3 full; each at its last step having covered every commanded metre.
    sched = np.where(np.arange(4)[:, None] < 2, sched, [[fwd, total]])
    level = np.asarray(fresh.info["curriculum"]["level"])
    level = np.minimum(level, env.cfg.terrain.num_levels - 2)  # room to be promoted
    info = dict(
        fresh.info,
        schedule=jnp.asarray(sched, jnp.int32),
        step=jnp.asarray(sched[:, 1] - 1, jnp.int32),
        phase=jnp.ones(4, jnp.int32),
        forward_progress=jnp.full(4, 100.0, jnp.float32),
        backward_progress=jnp.full(4, 100.0, jnp.float32),
        curriculum=dict(fresh.info["curriculum"], level=jnp.asarray(level, jnp.int32)),
    )
    out = tiny_env_batch.step(fresh.replace(info=info), jnp.zeros((4, 12)))
    np.testing.assert_array_equal(np.asarray(out.done), [1, 1, 1, 1])
    np.testing.assert_array_equal(np.asarray(out.info["truncation"]), [1, 1, 1, 1])
    new_level = np.asarray(out.info["curriculum"]["level"])
    np.testing.assert_array_equal(new_level, level + [0, 0, 1, 1])
    # Their next episodes are full ones.
    np.testing.assert_array_equal(np.asarray(out.info["schedule"]), [[fwd, total]] * 4)


# ------------------------------------------------------------------------------------ flags
def _pit_point(env):
    """World (x, y, floor z) at the middle of the first pit on the centre row of a gaps lane."""
    terrain, tcfg = env.terrain, env.cfg.terrain
    h = np.asarray(terrain.heights)
    y = tcfg.border + (tcfg.terrain_types.index("gaps") + 0.5) * tcfg.lane_width
    r = int(round((y - terrain.origin[1]) / terrain.resolution))
    cols = np.nonzero(h[r] < -0.5)[0]
    runs = np.split(cols, np.nonzero(np.diff(cols) > 1)[0] + 1)
    run = max(runs, key=len)  # the widest pit: the whole robot fits inside it
    c_mid = run[len(run) // 2]
    return (
        terrain.origin[0] + c_mid * terrain.resolution,
        terrain.origin[1] + r * terrain.resolution,
        h[r, c_mid],
    )


def test_termination_and_truncation_on_crafted_states(tiny_env_batch, fresh):
    env = tiny_env_batch.env
    qpos = np.asarray(fresh.pipeline_state.qpos).copy()
    ground = np.asarray(fresh.info["start"][:, 2])
    # env 0: upside down, torso on the ground.
    qpos[0, 2], qpos[0, 3:7] = ground[0] + 0.05, (0.0, 1.0, 0.0, 0.0)
    # env 1: standing on the floor of a pit (fallen into a gap).
    px, py, pz = _pit_point(env)
    qpos[1, :3] = (px, py, pz + C.STANDING_BASE_HEIGHT)
    # env 2: rolled 1.3 rad, high in the air.
    qpos[2, 2], qpos[2, 3:7] = ground[2] + 1.0, (np.cos(0.65), np.sin(0.65), 0.0, 0.0)
    s = _set_qpos(fresh, qpos)
    # env 3: the last step of the episode (time-out).
    s = s.replace(info=dict(s.info, step=s.info["step"].at[3].set(env.cfg.episode_steps - 1)))
    out = tiny_env_batch.step(s, jnp.zeros((4, 12)))
    np.testing.assert_array_equal(np.asarray(out.done), [1, 1, 1, 1])
    np.testing.assert_array_equal(np.asarray(out.info["truncation"]), [0, 0, 0, 1])
    causes = np.asarray(out.info["termination_cause"])
    np.testing.assert_array_equal(
        causes,
        [lite3.CAUSE_TORSO_CONTACT, lite3.CAUSE_FALL, lite3.CAUSE_ORIENTATION, lite3.CAUSE_TIMEOUT],
    )
    np.testing.assert_array_equal(np.asarray(out.metrics["termination_cause"]), causes)
    term = np.asarray(out.metrics["reward/termination"])
    assert (term[:3] < 0).all() and term[3] == 0
    # Auto-reset: a fresh episode on the lane, first obs already the new one's.
    np.testing.assert_array_equal(np.asarray(out.info["step"]), [0, 0, 0, 0])
    np.testing.assert_allclose(
        np.asarray(out.pipeline_state.qpos[:, :2]), np.asarray(out.info["start"][:, :2]), atol=1e-6
    )
    np.testing.assert_allclose(np.asarray(out.obs["depth_age"]), env.cfg.episode.blank_depth_age)
    # final_obs is the pre-reset observation: env 2's gravity shows its 1.3 rad roll.
    g = np.asarray(out.info["final_obs"]["proprio"][2, :3])
    assert g[1] == pytest.approx(-np.sin(1.3), abs=0.05)
    assert np.asarray(out.obs["proprio"][2, 2]) < -0.99


def test_thigh_contacts_are_counted_without_ending_the_episode(tiny_env_batch, fresh):
    # Envs 1 and 2 start with the base 10 and 13 cm above the ground: their thighs are in it, the
    # torso is not. Training goes on (a thigh only costs reward); the episode's count is what
    # the curriculum's thigh_contact_blocks_promotion reads.
    qpos = np.asarray(fresh.pipeline_state.qpos).copy()
    ground = np.asarray(fresh.info["start"][:, 2])
    qpos[1:3, 2] = ground[1:3] + np.array([0.10, 0.13])
    out = tiny_env_batch.step(_set_qpos(fresh, qpos), jnp.zeros((4, 12)))
    np.testing.assert_array_equal(np.asarray(out.done), [0, 0, 0, 0])
    np.testing.assert_array_equal(np.asarray(out.info["thigh_contact_steps"]), [0, 1, 1, 0])
    assert (np.asarray(out.metrics["body_collisions"])[1:3] >= 4).all()  # both thighs of a side


def test_physics_blow_up_terminates_with_a_finite_reward(tiny_env_batch, fresh):
    qvel = fresh.pipeline_state.qvel.at[1, 0].set(jnp.nan)
    s = fresh.replace(pipeline_state=fresh.pipeline_state.replace(qvel=qvel))
    out = tiny_env_batch.step(s, jnp.zeros((4, 12)))
    assert np.asarray(out.done)[1] == 1 and np.asarray(out.info["truncation"])[1] == 0
    assert np.asarray(out.info["termination_cause"])[1] == lite3.CAUSE_NONFINITE
    reward = np.asarray(out.reward)
    assert np.isfinite(reward).all()
    assert reward[1] == pytest.approx(float(np.asarray(out.metrics["reward/termination"])[1]))
    assert reward[1] < 0
    for key, value in out.metrics.items():
        if key.startswith("reward/"):
            assert np.isfinite(np.asarray(value)).all(), key


def test_standing_robot_is_not_terminated_next_to_a_pit(tiny_env_batch, fresh):
    """The fall rule must not fire on a robot standing on a rim with the pit beside it."""
    env = tiny_env_batch.env
    px, py, pz = _pit_point(env)
    h = np.asarray(env.terrain.heights)
    c = int(round((px - env.terrain.origin[0]) / env.terrain.resolution))
    r = int(round((py - env.terrain.origin[1]) / env.terrain.resolution))
    c_rim = c
    while h[r, c_rim] < -0.5:
        c_rim -= 1
    rim_x = env.terrain.origin[0] + (c_rim - 6) * env.terrain.resolution  # 0.3 m before the rim
    qpos = np.asarray(fresh.pipeline_state.qpos).copy()
    qpos[:, :3] = (rim_x, py, h[r, c_rim] + C.NOMINAL_BASE_HEIGHT + 0.01)
    s, _, done = _run(tiny_env_batch, _set_qpos(fresh, qpos), 5)
    assert not done.any()


# ------------------------------------------------------------------------------------ randomisation
def test_randomisation_draws_within_ranges(tiny_env):
    cfg = tiny_env.cfg.randomization
    n_sub = tiny_env.cfg.control.n_substeps
    p = jax.vmap(lambda k: randomize.sample_params(k, cfg, n_sub))(
        jax.random.split(jax.random.PRNGKey(0), 2000)
    )
    for name in ("friction", "added_mass", "motor_strength", "kp_scale", "kd_scale"):
        lo, hi = getattr(cfg, name)
        v = np.asarray(getattr(p, name))
        assert lo <= v.min() and v.max() <= hi, name
        assert v.min() < lo + 0.05 * (hi - lo) and v.max() > hi - 0.05 * (hi - lo), name  # spans it
    com = np.asarray(p.com_shift)
    assert cfg.com_shift[0] <= com.min() and com.max() <= cfg.com_shift[1]
    assert set(np.unique(np.asarray(p.delay_substeps))) == set(range(n_sub + 1))
    vec = np.asarray(jax.vmap(lambda q: randomize.params_vector(q, n_sub))(p))
    np.testing.assert_allclose(vec[:, 0], np.asarray(p.friction))
    np.testing.assert_allclose(vec[:, 8], np.asarray(p.delay_substeps) / n_sub)
    push = np.asarray(
        jax.vmap(lambda k: randomize.push_velocity(k, cfg))(
            jax.random.split(jax.random.PRNGKey(1), 500)
        )
    )
    assert np.abs(push).max() <= cfg.push_vel
    # Applied to the MJX model: only the torso's mass/com and the terrain's friction change.
    one = jax.tree.map(lambda x: x[0], p)
    m = randomize.apply_to_model(tiny_env.mjx_model, one, tiny_env._torso, tiny_env._terrain_geom)
    base = tiny_env.mj_model
    mass = np.asarray(m.body_mass)
    assert mass[tiny_env._torso] == pytest.approx(
        base.body_mass[tiny_env._torso] + float(one.added_mass), abs=1e-5
    )
    np.testing.assert_allclose(
        np.delete(mass, tiny_env._torso), np.delete(base.body_mass, tiny_env._torso), rtol=1e-6
    )
    assert float(m.geom_friction[tiny_env._terrain_geom, 0]) == pytest.approx(float(one.friction))
    disabled = dataclasses.replace(cfg, enabled=False)
    q = randomize.sample_params(jax.random.PRNGKey(3), disabled, n_sub)
    assert float(q.friction) == 1.0 and float(q.added_mass) == 0.0 and int(q.delay_substeps) == 0


def test_reset_params_in_ranges_and_in_privileged_obs(tiny_env_batch):
    s = tiny_env_batch.reset(jax.random.PRNGKey(5))
    cfg = tiny_env_batch.env.cfg.randomization
    vec = np.asarray(s.obs["privileged"]["params"])
    lo = (
        [cfg.friction[0], cfg.added_mass[0]]
        + [cfg.com_shift[0]] * 3
        + [cfg.motor_strength[0], cfg.kp_scale[0], cfg.kd_scale[0], 0.0]
    )
    hi = (
        [cfg.friction[1], cfg.added_mass[1]]
        + [cfg.com_shift[1]] * 3
        + [cfg.motor_strength[1], cfg.kp_scale[1], cfg.kd_scale[1], cfg.max_delay]
    )
    assert (vec >= np.array(lo) - 1e-6).all() and (vec <= np.array(hi) + 1e-6).all()
    assert len(np.unique(vec[:, 0])) == tiny_env_batch.batch  # each env its own draw


def test_same_seed_same_episode(tiny_env_batch):
    def roll(seed):
        s = tiny_env_batch.reset(jax.random.PRNGKey(seed))
        rng = np.random.default_rng(7)
        out = []
        for _ in range(8):
            s = tiny_env_batch.step(s, jnp.asarray(rng.uniform(-0.5, 0.5, (4, 12)), jnp.float32))
            out.append(np.asarray(s.obs["proprio"]))
        return np.stack(out), np.asarray(s.obs["depth"])

    a, da = roll(11)
    b, db = roll(11)
    c, _ = roll(12)
    np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(da, db)
    assert not np.allclose(a, c)


# ------------------------------------------------------------------------------------ errors
def test_bad_inputs_raise_clear_errors(tiny_env_batch, fresh):
    with pytest.raises(ValueError, match="unknown env name 'lite3_nope'"):
        envs.make("lite3_nope")
    with pytest.raises(ValueError, match=r"action must have shape \(4, 12\)"):
        tiny_env_batch.step(fresh, jnp.zeros((4, 11)))
    with pytest.raises(ValueError, match=r"action must have shape \(12,\)"):
        tiny_env_batch.env.physics_step(jax.tree.map(lambda x: x[0], fresh), jnp.zeros(13))
    with pytest.raises(ValueError, match="ControlConfig.kp"):
        envs.make(config=envs.tiny_config(), control={"kp": -1.0})
    with pytest.raises(ValueError, match="CommandConfig.t_forward"):
        envs.make(config=envs.tiny_config(), **{"command.t_forward": -1.0})
    with pytest.raises(ValueError, match="ControlConfig.collision"):
        lite3.ControlConfig(collision="everything")
    with pytest.raises(ValueError, match="RandomizationConfig.friction"):
        randomize.RandomizationConfig(friction=(1.0, 0.5))
    with pytest.raises(ValueError, match="has no field 'kpp'"):
        envs.make(config=envs.tiny_config(), control={"kpp": 1.0})
    with pytest.raises(ValueError, match="lane_length"):
        envs.make(config=envs.tiny_config(), command={"t_forward": 30.0})


def test_default_pose_fields_order_and_errors():
    """Front/hind triples -> 12 targets in JOINT_NAMES order, HipX mirrored on the right legs."""
    assert lite3.ControlConfig().default_pose == C.DEFAULT_POSE
    pose = lite3.ControlConfig(
        default_pose_front=(0.1, -0.6, 1.2), default_pose_hind=(0.2, -0.7, 1.4)
    ).default_pose
    expected = {"FL": (0.1, -0.6, 1.2), "FR": (-0.1, -0.6, 1.2)}
    expected |= {"HL": (0.2, -0.7, 1.4), "HR": (-0.2, -0.7, 1.4)}
    for name, value in zip(C.JOINT_NAMES, pose, strict=True):
        leg, joint = name.split("_")
        assert value == expected[leg][("HipX", "HipY", "Knee").index(joint)], name
    with pytest.raises(ValueError, match="ControlConfig.default_pose_hind must be 3 finite"):
        lite3.ControlConfig(default_pose_hind=(0.0, -0.75))
    with pytest.raises(ValueError, match="ControlConfig.default_pose_front must be 3 finite"):
        lite3.ControlConfig(default_pose_front=(0.0, float("nan"), 1.3))
    with pytest.raises(ValueError, match=r"HL_Knee=9\.000 not in"):
        envs.make(config=envs.tiny_config(), control={"default_pose_hind": (0.0, -0.75, 9.0)})


def test_start_height_puts_the_lowest_feet_on_the_ground(tiny_env):
    """A longer hind pose: MuJoCo's own collision finds exactly the hind feet touching."""
    assert lite3.pose_base_height(tiny_env.mj_model, np.asarray(C.DEFAULT_POSE)) == pytest.approx(
        C.NOMINAL_BASE_HEIGHT, abs=1e-4
    )
    ctl = lite3.ControlConfig(default_pose_hind=(0.0, -0.55, 1.1))  # hind legs 2.3 cm longer
    model = tiny_env.mj_model
    height = lite3.pose_base_height(model, np.asarray(ctl.default_pose))
    assert C.NOMINAL_BASE_HEIGHT + 0.02 < height < C.NOMINAL_BASE_HEIGHT + 0.025
    data = mujoco.MjData(model)
    start = np.asarray(lite3.lane_start(tiny_env.cfg.terrain, 0, 0))  # a flat pad at z = 0
    data.qpos[:3] = start + np.array([0.0, 0.0, height - 1e-3])  # 1 mm into the ground
    data.qpos[3:7] = (1.0, 0.0, 0.0, 0.0)
    data.qpos[7:] = ctl.default_pose
    mujoco.mj_forward(model, data)
    terrain = model.geom(C.TERRAIN_GEOM).id
    touching = {}
    for c in data.contact[: data.ncon]:
        if terrain in (c.geom1, c.geom2):
            touching[model.geom(c.geom2 if c.geom1 == terrain else c.geom1).name] = c.dist
    assert set(touching) == {"HL_foot", "HR_foot"}
    np.testing.assert_allclose(list(touching.values()), -1e-3, atol=2e-4)


def test_registry_overrides_reach_the_config():
    from envs.registry import apply_overrides

    cfg = apply_overrides(envs.tiny_config(), {"command.t_forward": 2.0, "control": {"kd": 0.5}})
    assert cfg.command.t_forward == 2.0 and cfg.control.kd == 0.5
    assert cfg.command.t_backward == envs.tiny_config().command.t_backward
    assert (
        envs.default_config().command.t_forward == 10.0 == envs.default_config().command.t_backward
    )


@pytest.mark.slow
def test_resets_draw_the_lane_variant_and_start_on_its_pad():
    """With terrain.variants = 3, reset_on_lane starts each episode on one of its (level, type)'s
    three lanes, drawn per reset, on that lane's pad (variants = 1 draws no key: the other
    tests' resets are those of grids before variants)."""
    env = envs.make(config=envs.tiny_config(), **{"terrain.variants": 3})
    terrain = env.cfg.terrain
    reset = jax.jit(
        jax.vmap(lambda k: env.reset_on_lane(k, jnp.int32(1), jnp.int32(2), jnp.int32(0), False))
    )
    qpos = np.asarray(reset(jax.random.split(jax.random.PRNGKey(3), 24)).pipeline_state.qpos)
    rows = (qpos[:, 1] - terrain.border) / terrain.lane_width - 0.5
    np.testing.assert_allclose(rows, np.round(rows), atol=1e-5)
    assert set(np.round(rows).astype(int)) == {6, 7, 8}  # type 2's three lanes
    from envs.terrain import lane_start

    np.testing.assert_allclose(qpos[:, 0], np.asarray(lane_start(terrain, 1, 2))[0], atol=1e-5)
