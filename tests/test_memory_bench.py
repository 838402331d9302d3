"""The scripted walk against independent references (CPU MuJoCo rays, NumPy loops) and the
terrain-memory benchmark end to end at tiny size."""

from __future__ import annotations

import csv
import math

import jax.numpy as jnp
import numpy as np
import pytest

from envs.constants import DEFAULT_POSE
from lf2wb_jax import protocols as P
from lf2wb_jax import scripted
from tests.fixtures_memory import FORWARD_STEPS
from tests.fixtures_terrain import hfield_model, mj_ray_distances

# ----------------------------------------------------------------------------- the scripted walk


def _env_depth_clock(num_steps: int, every: int, delivered: np.ndarray) -> tuple[list, list]:
    """The env's depth bookkeeping step by step (reset renders; a late refresh keeps the old frame)."""
    frame, age, frames, ages = 0, 0, [], []
    for t in range(num_steps):
        if t == 0:
            frame, age = 0, 0
        elif t % every == 0 and delivered[t // every]:
            frame, age = t // every, 0
        else:
            age += 1
        frames.append(frame)
        ages.append(age)
    return frames, ages


@pytest.mark.parametrize("prob", [0.0, 0.4, 1.0])
def test_frame_schedule_matches_the_env_clock(prob):
    rng = np.random.default_rng(1)
    n, every = 53, 5
    delivered = rng.random(math.ceil(n / every)) >= prob
    idx, age = scripted.frame_schedule(n, every, jnp.asarray(delivered))
    ref_idx, ref_age = _env_depth_clock(n, every, delivered)
    np.testing.assert_array_equal(np.asarray(idx), ref_idx)
    np.testing.assert_array_equal(np.asarray(age), ref_age)


def test_path_follows_the_protocol(scripted_steps):
    ep, cfg = scripted_steps.episode, scripted_steps.cfg
    pose, T = ep.pose, ep.proprio.shape[0]
    np.testing.assert_array_equal(pose.phase, (np.arange(T) >= FORWARD_STEPS).astype(np.int32))
    assert np.all(pose.command[:FORWARD_STEPS, 0] > 0) and np.all(
        pose.command[FORWARD_STEPS:, 0] < 0
    )
    # Rotations are orthonormal; the world velocity from the body-frame one matches the path.
    rot = pose.rot.astype(np.float64)
    np.testing.assert_allclose(
        np.einsum("tji,tjk->tik", rot, rot), np.broadcast_to(np.eye(3), rot.shape), atol=1e-5
    )
    v_world = np.einsum("tij,tj->ti", rot, pose.vel_body)
    v_path = np.diff(pose.pos, axis=0) / cfg.dt
    mid = 0.5 * (v_world[1:] + v_world[:-1])
    # (away from the ends and from the command switch, where central differences round a kink)
    keep = np.abs(np.arange(T - 1) - FORWARD_STEPS) > 3
    keep[:2] = keep[-2:] = False
    np.testing.assert_allclose(mid[keep, :2], v_path[keep, :2], atol=0.01)
    # It walks forward then comes back: net backward travel over the backward phase.
    x = pose.pos[:, 0]
    assert x[FORWARD_STEPS - 1] > x[0] + 0.3
    assert P.backward_travel(x, FORWARD_STEPS) > 0.0 and np.all(np.diff(x[-15:]) < 0)
    # The base rides over the terrain it walks on, never through it: between the lowest and the
    # highest ground within reach of the legs (+-0.8 m), at the body height (+- bob).
    tcase = scripted_steps.terrain
    res, (x0, y0) = tcase.resolution, tcase.origin
    heights = np.asarray(tcase.heights)
    row = int(round((pose.pos[0, 1] - y0) / res))
    for t in range(T):
        cols = slice(int((x[t] - 0.8 - x0) / res), int((x[t] + 0.8 - x0) / res) + 2)
        ground = heights[row, cols]
        above = pose.pos[t, 2] - cfg.body_height
        assert (
            ground.min() - cfg.bob_amplitude - 1e-3
            <= above
            <= ground.max() + cfg.bob_amplitude + 1e-3
        )


def test_support_surface_bridges_gaps_and_climbs_steps():
    from envs import terrain as tr

    # A crafted lane along x (5 cm grid): flat 0, a 0.3 m step up at x = 2, a gap [3, 3.5] of
    # depth 1 m, and a 1.5 m wide pit from x = 4.5 (too wide to bridge at bridge = 0.6 m).
    xs = np.arange(0, 8.0001, 0.05)
    prof = np.where(xs >= 2.0, 0.3, 0.0)
    prof = np.where((xs > 3.0) & (xs < 3.5), -0.7, prof)
    prof = np.where((xs > 4.5) & (xs < 6.0), -0.7, prof)
    heights = np.repeat(prof[None, :].astype(np.float32), 5, axis=0)
    terrain = tr.Terrain(jnp.asarray(heights), origin=(0.0, 0.0), resolution=0.05)
    probe = np.array([1.0, 2.5, 3.25, 5.25])
    s = np.asarray(
        scripted.support_heights(terrain, jnp.asarray(probe), jnp.full(4, 0.1), (0.0,), 0.6)
    )[:, 0]
    np.testing.assert_allclose(s, [0.0, 0.3, 0.3, -0.7], atol=1e-6)


def _reference_depth(model, data, cam_pos, cam_rot, cam) -> np.ndarray:
    """Pinhole depth from CPU MuJoCo rays (the camera looks along its +x; row 0 at the top)."""
    f = 1.0 / math.tan(math.radians(cam.hfov_deg) / 2)
    half = cam.width / 2
    c, r = np.meshgrid(np.arange(cam.width), np.arange(cam.height))
    d = np.stack(
        [np.full(c.shape, f), -(c + 0.5 - half) / half, -(r + 0.5 - cam.height / 2) / half], -1
    )
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    world = d.reshape(-1, 3) @ cam_rot.T
    dist = mj_ray_distances(model, data, np.broadcast_to(cam_pos, world.shape), world, 10.0)
    depth = dist * d.reshape(-1, 3)[:, 0]
    return np.where(depth > cam.max_range, cam.max_range, depth).reshape(cam.height, cam.width)


def test_depth_frames_are_the_camera_view_at_the_refresh_step(scripted_steps):
    ep, cfg = scripted_steps.episode, scripted_steps.cfg
    cam = cfg.camera
    model, data = hfield_model(scripted_steps.terrain)
    p = math.radians(cam.pitch_deg)  # pitch > 0 looks down: rotation about body y
    mount = np.array([[math.cos(p), 0, math.sin(p)], [0, 1, 0], [-math.sin(p), 0, math.cos(p)]])
    for k in (0, 7, 12, 19):
        t = k * cam.update_every
        rot = ep.pose.rot[t].astype(np.float64)
        cam_pos = ep.pose.pos[t] + rot @ np.asarray(cam.pos)
        ref = _reference_depth(model, data, cam_pos, rot @ mount, cam)
        close = np.abs(ep.frames[k] - ref) < 2e-3
        assert close.mean() > 0.98, (k, np.abs(ep.frames[k] - ref).max())
    # The frame shown at each step is the latest delivered one; its age counts from its step.
    t = np.arange(ep.proprio.shape[0])
    np.testing.assert_allclose(
        ep.depth_age, (t - cam.update_every * ep.frame_index) * cfg.dt, atol=1e-6
    )
    assert np.all(np.diff(ep.frame_index) >= 0) and np.all(ep.frame_index <= t // cam.update_every)
    assert (ep.depth_age > cam.update_every * cfg.dt).any()  # some refreshes were dropped


def test_elevation_target_is_terrain_minus_base_height(scripted_steps):
    ep, cfg = scripted_steps.episode, scripted_steps.cfg
    model, data = hfield_model(scripted_steps.terrain)
    h_m, w_m = ep.map.shape[1:]
    res = cfg.map.resolution
    xs = (np.arange(h_m) + 0.5 - h_m / 2) * res + cfg.map.center_x
    ys = (np.arange(w_m) + 0.5 - w_m / 2) * res
    for t in (0, 33, FORWARD_STEPS + 17):
        base, yaw = ep.pose.pos[t].astype(np.float64), float(ep.pose.yaw[t])
        gx, gy = np.meshgrid(xs, ys, indexing="ij")
        wx = base[0] + math.cos(yaw) * gx - math.sin(yaw) * gy
        wy = base[1] + math.sin(yaw) * gx + math.cos(yaw) * gy
        origins = np.stack([wx.ravel(), wy.ravel(), np.full(wx.size, 5.0)], -1)
        down = np.broadcast_to([0.0, 0.0, -1.0], origins.shape)
        ground = 5.0 - mj_ray_distances(model, data, origins, down, 20.0)
        np.testing.assert_allclose(ep.map[t], (ground - base[2]).reshape(h_m, w_m), atol=2e-4)


def test_proprio_has_the_env_layout(scripted_steps):
    ep = scripted_steps.episode
    assert ep.proprio.shape == (ep.map.shape[0], scripted.PROPRIO_SIZE) == (ep.map.shape[0], 45)
    rot = ep.pose.rot
    np.testing.assert_allclose(ep.proprio[:, 0:3], -rot[:, 2, :], atol=1e-6)  # R^T (0, 0, -1)
    np.testing.assert_allclose(ep.proprio[:, 3:6], ep.pose.ang_vel_body, atol=1e-6)
    q = ep.proprio[:, 6:18]
    np.testing.assert_allclose(ep.proprio[:, 30:42], q / 0.25, atol=1e-5)
    np.testing.assert_allclose(ep.proprio[:, 42:45], ep.pose.command, atol=1e-6)
    # Stride follows the body velocity: HipY of the front-left leg swings with |vx|.
    assert len(DEFAULT_POSE) == q.shape[1]
    fast = np.abs(ep.pose.vel_body[:, 0]) > 0.25
    assert np.abs(q[fast, 1]).max() > np.abs(q[~fast, 1]).max() or not (~fast).any()


def test_scripted_config_is_validated():
    with pytest.raises(ValueError, match="gait_frequency"):
        scripted.ScriptedConfig(gait_frequency=0.0)
    with pytest.raises(ValueError, match="speed_wobble"):
        scripted.ScriptedConfig(speed_wobble=-0.1)


# ----------------------------------------------------------------------------- the benchmark


def test_windows_follow_the_trainer_stream_layout():
    from lf2wb_jax import memory_bench as mb

    rng = np.random.default_rng(0)
    rows, per_row, length, window = 3, 6, 7, 5
    ids = rng.integers(0, 9, (rows, per_row))
    offsets = rng.integers(0, length, rows)
    for u in range(4):
        e, s, r = (
            np.asarray(a)
            for a in mb.window_index(
                jnp.asarray(ids), jnp.asarray(offsets), jnp.int32(u), window, length
            )
        )
        for row in range(rows):
            stream = [(ep, t) for ep in ids[row] for t in range(length)]  # episodes back to back
            for j in range(window):
                ref_ep, ref_t = stream[offsets[row] + u * window + j]
                assert (e[row, j], s[row, j], r[row, j]) == (ref_ep, ref_t, ref_t == 0)


def test_windowed_evaluation_equals_one_long_window(scripted_steps):
    import jax

    from lf2wb_jax import memory_bench as mb
    from networks import estimator as est_lib

    ep = jax.tree.map(lambda x: jnp.asarray(x)[None], scripted_steps.episode)
    est = est_lib.Estimator(mb.estimator_config(est_lib.tiny_config(), "deltanet"))
    norm = mb.proprio_normaliser(ep)
    obs = mb.window_obs(ep, jnp.zeros((1, 1), jnp.int32), jnp.zeros((1, 1), jnp.int32))
    params = est.init(jax.random.PRNGKey(0), jax.tree.map(lambda x: x[:, 0], obs))
    trained = mb.Trained("deltanet", est, params, norm, 0, 0, 0.0, 0.0)
    T = ep.proprio.shape[1]
    short = mb.make_evaluator(trained, 7)(ep, T)  # 15 windows, the last one padded
    whole = mb.make_evaluator(trained, T)(ep, T)
    assert short.shape == whole.shape == (1, T)
    np.testing.assert_allclose(short, whole, rtol=1e-4, atol=1e-5)


def test_memory_bench_tiny_end_to_end_writes_its_files(tmp_path):
    from lf2wb_jax import memory_bench as mb

    out = tmp_path / "mb"
    args = ["--size", "tiny", "--backbones", "deltanet", "--protocols", "P1,P2", "--deltas", "0.2,0.8",
            "--train-lanes", "4", "--updates", "3", "--out-dir", str(out)]  # fmt: skip
    paths = mb.main(args)
    for key in ("markdown", "csv", "traces", "figure", "config"):
        assert paths[key].parent == out and paths[key].stat().st_size > 0
    rows = list(csv.DictReader(paths["csv"].open()))
    assert [(r["backbone"], r["protocol"], float(r["delta"])) for r in rows] == [
        ("deltanet", p, d) for p in ("P1", "P2") for d in (0.2, 0.8)
    ]
    assert all(
        np.isfinite(float(r["backward_rmse_m"])) and float(r["backward_rmse_m"]) > 0 for r in rows
    )
    # P2 has twice P1's forward phase (tiny preset: 0.1 x the paper's seconds).
    assert [float(r["forward_s"]) for r in rows] == pytest.approx([1.0, 1.0, 2.0, 2.0])
    md = paths["markdown"].read_text()
    assert "| deltanet |" in md and "P2 δ=0.8" in md
    traces = np.load(paths["traces"])
    assert traces["deltanet/P2/0.8"].shape == (150,)


def test_memory_bench_bad_input_is_a_clear_error():
    from lf2wb_jax import memory_bench as mb

    with pytest.raises(ValueError, match="unknown protocol 'P9'"):
        mb.tiny_config(protocols=("P1", "P9"))
    with pytest.raises(ValueError, match="unknown backbone 'gru'"):
        mb.tiny_config(backbones=("gru",))
    with pytest.raises(ValueError, match="window"):
        mb.tiny_config(window=0)
