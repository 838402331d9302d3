"""The scripted walk against independent references (CPU MuJoCo rays, NumPy loops) and the
terrain-memory benchmark end to end at tiny size."""

from __future__ import annotations

import csv
import dataclasses
import json
import math
import re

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
    with pytest.raises(ValueError, match="ScriptedConfig.command: t_forward_max"):
        scripted.ScriptedConfig(command=scripted.CommandConfig(t_backward_max=30.0))


def test_estimators_saved_before_the_drawn_phase_fields_keep_their_key():
    """The training key leaves out the command's drawn-phase bounds (a scripted walk never reads
    them), so estimators trained before they existed still load."""
    from lf2wb_jax import memory_bench as mb

    cfg = mb.tiny_config()
    key = json.loads(mb.training_key(cfg, "deltanet"))
    assert set(key["walk"]["command"]) == {
        "forward_speed", "backward_speed", "t_forward", "t_backward", "heading_gain",
        "max_yaw_rate", "init_yaw", "backward_within_forward",
    }  # fmt: skip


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


def _untrained(ep, kind="deltanet", seeds=(0,)):
    """A Trained holding freshly initialised tiny estimators (one per seed) for episodes `ep`."""
    import jax

    from lf2wb_jax import memory_bench as mb
    from networks import estimator as est_lib

    est = est_lib.Estimator(mb.estimator_config(est_lib.tiny_config(), kind))
    norm = mb.proprio_normaliser(ep)
    obs = mb.window_obs(ep, jnp.zeros((1, 1), jnp.int32), jnp.zeros((1, 1), jnp.int32))
    one = jax.tree.map(lambda x: x[:, 0], obs)
    params = [est.init(jax.random.PRNGKey(s), one) for s in seeds]
    params = jax.tree.map(lambda *x: jnp.stack(x), *params)
    return mb.Trained(kind, est, params, norm, 0, 0, (0.0,) * len(seeds), 0.0, tuple(seeds))


def test_windowed_evaluation_equals_one_long_window(scripted_steps):
    import jax

    from lf2wb_jax import memory_bench as mb

    ep = jax.tree.map(lambda x: jnp.asarray(x)[None], scripted_steps.episode)
    trained = _untrained(ep, seeds=(0, 1))
    T = ep.proprio.shape[1]
    every = scripted_steps.cfg.camera.update_every
    short = mb.make_evaluator(trained, 7, every)(ep, T)  # 15 windows, the last one padded
    whole = mb.make_evaluator(trained, T, every)(ep, T)
    h_m = ep.map.shape[2]
    assert short.shape == whole.shape == (2, 1, T, h_m)
    np.testing.assert_allclose(short, whole, rtol=1e-4, atol=1e-6)
    # Row MSE is the map error by rows: check one step against the estimator run directly.
    obs = mb._normalised(trained.normaliser, mb.window_obs(
        ep, jnp.zeros((1, T), jnp.int32), jnp.arange(T)[None]
    ))  # fmt: skip
    p1 = jax.tree.map(lambda x: x[1], trained.params)
    resets = jnp.zeros((1, T), bool).at[:, 0].set(True)
    _, out = trained.estimator.sequence(p1, trained.estimator.initial_state(1), obs, resets)
    ref = np.mean((np.asarray(out.map) - np.asarray(ep.map)) ** 2, axis=-1)
    np.testing.assert_allclose(whole[1], ref, rtol=1e-4, atol=1e-6)
    np.testing.assert_allclose(
        mb.step_rmse(whole[1]), np.sqrt(np.mean((out.map - ep.map) ** 2, axis=(-2, -1))), rtol=1e-4
    )


def test_zeroed_evaluation_forgets_exactly_at_the_switch(scripted_steps):
    """`zero_at` (the memory-zeroed reference): before the step, the normal evaluation; from it
    on, the estimator run on the remaining steps alone from a fresh state; and not vacuous (the
    state carried across the switch changes the outputs)."""
    import jax

    from lf2wb_jax import memory_bench as mb

    ep = jax.tree.map(lambda x: jnp.asarray(x)[None], scripted_steps.episode)
    trained = _untrained(ep, seeds=(0, 1))
    T = ep.proprio.shape[1]
    at = 40  # inside a 7-step window (35-41), so the reset is mid-window
    evaluate = mb.make_evaluator(trained, 7, scripted_steps.cfg.camera.update_every)
    normal, zeroed = evaluate(ep, T), evaluate(ep, T, at)
    np.testing.assert_array_equal(zeroed[:, :, :at], normal[:, :, :at])
    assert float(np.max(np.abs(zeroed[:, :, at:] - normal[:, :, at:]))) > 1e-6
    p1 = jax.tree.map(lambda x: x[1], trained.params)
    steps = jnp.arange(at, T)[None]
    obs = mb._normalised(trained.normaliser, mb.window_obs(ep, jnp.zeros_like(steps), steps))
    resets = jnp.zeros(steps.shape, bool).at[:, 0].set(True)
    _, out = trained.estimator.sequence(p1, trained.estimator.initial_state(1), obs, resets)
    ref = np.mean((np.asarray(out.map) - np.asarray(ep.map[:, at:])) ** 2, axis=-1)
    np.testing.assert_allclose(zeroed[1, :, at:], ref, rtol=1e-4, atol=1e-6)
    # The benchmark's form forks the zeroed run at the window holding `at` (35): the same numbers
    # as the two full replays above, for a switch inside a window and on a window's first step.
    for switch in (at, 35):
        both = evaluate.with_zeroed(ep, T, switch)
        np.testing.assert_array_equal(both[0], normal)
        np.testing.assert_array_equal(both[1], evaluate(ep, T, switch))
    with pytest.raises(ValueError, match="zero_at"):
        evaluate(ep, T, T)
    with pytest.raises(ValueError, match="zero_at"):
        evaluate.with_zeroed(ep, T, T)


def _episodes_pair(scripted_steps):
    """The fixture's episode and a second one (reversed in time), stacked [2, T, ...]."""
    import jax

    e = scripted_steps.episode
    return jax.tree.map(lambda x: jnp.asarray(np.stack([x, x[::-1]])), e)


def test_deduplicated_window_obs_show_every_step_its_own_frame(scripted_steps):
    from lf2wb_jax import memory_bench as mb
    from networks import estimator as est_lib

    ep = _episodes_pair(scripted_steps)
    every = scripted_steps.cfg.camera.update_every
    T = ep.proprio.shape[1]
    k = 23
    # Windows that start anywhere and cross from one episode into the other (trainer layout).
    ids = np.array([[0] * 10 + [1] * 13, [1] * 23, [0] * 23])
    steps = np.array([list(range(T - 10, T)) + list(range(13)), list(range(3, 26)),
                      list(range(51, 74))])  # fmt: skip
    plain = mb.window_obs(ep, jnp.asarray(ids), jnp.asarray(steps))
    dedup = mb.window_obs(ep, jnp.asarray(ids), jnp.asarray(steps), mb.max_window_frames(k, every))
    slot = np.asarray(dedup[est_lib.FRAME_INDEX])
    frames = np.asarray(dedup["depth"])
    seen = np.take_along_axis(frames, slot[..., None, None], axis=1)
    np.testing.assert_array_equal(seen, np.asarray(plain["depth"]))
    # Each distinct frame is stored once per row: as many slots used as frame changes.
    fi = np.asarray(ep.frame_index)[ids, steps]
    changes = 1 + ((ids[:, 1:] != ids[:, :-1]) | (fi[:, 1:] != fi[:, :-1])).sum(axis=1)
    np.testing.assert_array_equal(slot.max(axis=1) + 1, changes)
    assert frames.shape[1] == mb.max_window_frames(k, every) >= changes.max()
    # The estimator gives the same outputs from either form.
    trained = _untrained(ep)
    import jax

    params = jax.tree.map(lambda x: x[0], trained.params)
    resets = jnp.asarray(steps == 0)
    state = trained.estimator.initial_state(3)
    _, a = trained.estimator.sequence(params, state, plain, resets)
    _, b = trained.estimator.sequence(params, state, dedup, resets)
    np.testing.assert_allclose(np.asarray(a.map), np.asarray(b.map), rtol=1e-5, atol=1e-6)


def test_memory_bench_tiny_end_to_end_writes_its_files(tmp_path):
    from lf2wb_jax import memory_bench as mb

    out = tmp_path / "mb"
    args = ["--size", "tiny", "--backbones", "deltanet", "--protocols", "P1,P2", "--deltas", "0.2,0.8",
            "--train-lanes", "4", "--updates", "3", "--pauses", "0,5", "--out-dir", str(out)]  # fmt: skip
    paths = mb.main(args)
    for key in ("markdown", "csv", "pause_csv", "recall_csv", "traces", "figure", "pause_figure",
                "recall_figure", "config"):  # fmt: skip
        assert paths[key].parent == out and paths[key].stat().st_size > 0
    rows = list(csv.DictReader(paths["csv"].open()))
    assert [(r["backbone"], r["protocol"], float(r["delta"])) for r in rows] == [
        ("deltanet", p, d) for p in ("P1", "P2") for d in (0.2, 0.8)
    ]
    for r in rows:  # two seeds by default at tiny size: the mean and std are of their values
        seeds = [float(v) for v in r["backward_rmse_seeds_m"].split(";")]
        assert r["seeds"] == "2" and len(seeds) == 2 and all(np.isfinite(seeds))
        assert float(r["backward_rmse_m"]) == pytest.approx(np.mean(seeds), abs=2e-6)
        assert float(r["backward_rmse_std_m"]) == pytest.approx(np.std(seeds, ddof=1), abs=2e-6)
    # P2 has twice P1's forward phase (tiny preset: 0.1 x the paper's seconds).
    assert [float(r["forward_s"]) for r in rows] == pytest.approx([1.0, 1.0, 2.0, 2.0])
    pause = list(csv.DictReader(paths["pause_csv"].open()))
    assert [(r["protocol"], float(r["pause_s"])) for r in pause] == [
        ("P1", 0.0), ("P1", 0.0), ("P1_pause5", 0.5), ("P1_pause5", 0.5)
    ]  # fmt: skip
    # A pause of 0 is P1 itself: the same lanes, walks and estimators give the same numbers.
    assert [r["backward_rmse_seeds_m"] for r in pause[:2]] == [
        r["backward_rmse_seeds_m"] for r in rows[:2]
    ]
    for r in rows:  # the memory-zeroed reference of every P1-P5 cell, one value per seed
        zeroed = [float(v) for v in r["backward_rmse_zeroed_seeds_m"].split(";")]
        assert len(zeroed) == 2 and all(np.isfinite(zeroed))
    assert all(r["backward_rmse_zeroed_seeds_m"] == "" for r in pause)
    md = paths["markdown"].read_text()
    assert "| deltanet |" in md and "P2 δ=0.8" in md and "pause 0.5 s" in md
    assert "## What the memory is worth" in md
    traces = np.load(paths["traces"])
    assert traces["deltanet/P2/0.8"].shape == (150,)
    assert traces["deltanet/P1_pause5/0.2/seeds"].shape == (2, 125)
    recall = list(csv.DictReader(paths["recall_csv"].open()))
    assert recall and {r["delta"] for r in recall} == {"0.2", "0.8"}
    # Every backward map row of every lane lands in one bin, unless it was never seen.
    for d in ("0.2", "0.8"):
        n = sum(int(traces[f"recall/deltanet/{p}/{d}/counts"].sum()) for p in ("P1", "P2"))
        assert n == sum(int(r["samples"]) for r in recall if r["delta"] == d)
        assert n <= 2 * (50 + 50) * 25  # lanes x backward steps (P1 + P2) x map rows
    # The memory-zeroed recall curve: the same rows binned (same counts), other errors.
    for p in ("P1", "P2"):
        for d in ("0.2", "0.8"):
            kept, zeroed = (traces[f"recall/deltanet/{p}/{d}/{k}"] for k in ("sums", "zeroed_sums"))
            assert zeroed.shape == kept.shape and not np.allclose(zeroed, kept)
    for r in recall:
        z = [float(v) for v in r["rmse_zeroed_m_seeds"].split(";")]
        assert len(z) == 2 and all(np.isfinite(z))
    assert "| deltanet, zeroed |" in md
    # A second run finds the estimators it saved and does not train again.
    logs = []
    mb.run_benchmark(mb.tiny_config(backbones=("deltanet",), protocols=("P1",), deltas=(0.2,),
                                    train_lanes=4, updates=3, pauses=()), logs.append,
                     out / "trained")  # fmt: skip
    assert any(line.startswith("loaded deltanet") for line in logs)
    assert not any(line.startswith("trained deltanet") for line in logs)


def test_memory_bench_bad_input_is_a_clear_error(capsys):
    from lf2wb_jax import memory_bench as mb

    # On the command line: one line naming what was wrong and exit code 2, before any compile.
    for args, message in (
        (["--protocols", "P9"], "unknown protocol 'P9'"),
        (["--backbones", "bogus"], "unknown backbone 'bogus'"),
        (["--deltas", "abc"], "deltas must be numbers"),
        (["--seeds", "0"], "BenchConfig.seeds"),
        (["--pauses", "0,five"], "--pauses"),
        (["--train-protocol", "P8"], "--train-protocol: unknown protocol 'P8'"),
    ):
        with pytest.raises(SystemExit) as exit_:
            mb.main(["--size", "tiny", *args])
        err = capsys.readouterr().err
        assert exit_.value.code == 2 and err.startswith("memory_bench: error: ") and message in err
        assert err.count("\n") == 1

    with pytest.raises(ValueError, match="unknown protocol 'P9'"):
        mb.tiny_config(protocols=("P1", "P9"))
    with pytest.raises(ValueError, match="unknown backbone 'gru'"):
        mb.tiny_config(backbones=("gru",))
    with pytest.raises(ValueError, match="window"):
        mb.tiny_config(window=0)
    with pytest.raises(ValueError, match="BenchConfig.seeds"):
        mb.tiny_config(seeds=0)
    with pytest.raises(ValueError, match="BenchConfig.pauses"):
        mb.tiny_config(pauses=(0.0, -5.0))
    with pytest.raises(ValueError, match="unknown protocol 'P7'"):
        mb.tiny_config(pause_protocol="P7")
    with pytest.raises(ValueError, match="BenchConfig.train_walk_protocol: unknown protocol 'P0'"):
        mb.tiny_config(train_walk_protocol="P0")
    with pytest.raises(ValueError, match="pause_s"):
        P.Protocol("P1", 10.0, 10.0, pause_s=-1.0)


# ----------------------------------------------------------------------------- a robot that waits


@pytest.fixture(scope="module")
def paused_walks():
    """The same tiny walk (same key, lane and length) without and with a 17-step pause."""
    import jax

    from envs import terrain as tr

    tcfg = tr.tiny_config()
    lane = tr.generate_lane(tcfg, 0.6, "steps", 3)
    start = np.asarray(tr.lane_start(tr.single_lane_config(tcfg, 0.6, "steps", 3), 0, 0))
    cfg = scripted.tiny_config()
    fn = jax.jit(lambda pause: scripted.scripted_episode(
        jax.random.PRNGKey(5), tr.Terrain(lane.heights, lane.origin, lane.resolution), start,
        FORWARD_STEPS + 17 + 40, FORWARD_STEPS, cfg, pause,
    ))  # fmt: skip
    plain, paused = (jax.tree.map(np.asarray, fn(jnp.int32(p))) for p in (0, 17))
    return plain, paused, 17, cfg


def test_pause_schedules_a_standing_phase_of_the_requested_length(paused_walks):
    plain, paused, pause, cfg = paused_walks
    F, T = FORWARD_STEPS, paused.proprio.shape[0]
    stand = slice(F, F + pause)
    # Phases: forward, exactly `pause` standing steps, then backward to the end.
    want = np.r_[np.zeros(F), np.full(pause, P.STANDING), np.ones(T - F - pause)].astype(np.int32)
    np.testing.assert_array_equal(paused.pose.phase, want)
    sched = P.Protocol("P", F * cfg.dt, 40 * cfg.dt, pause * cfg.dt).schedule(cfg.dt)
    assert (sched.pause_steps, sched.backward_start) == (pause, F + pause)
    np.testing.assert_array_equal(sched.phases(), want[: sched.total_steps])
    np.testing.assert_array_equal(sched.commanded_vx(0.6, 0.4)[stand], 0.0)
    # Standing: every command is zero (pose.command and the proprio's command channels) and the
    # pose is the one the robot stopped in, unchanged.
    np.testing.assert_array_equal(paused.pose.command[stand], 0.0)
    np.testing.assert_array_equal(paused.proprio[stand, -3:], 0.0)
    for field in ("pos", "rot", "yaw", "gait_phase"):
        held = getattr(paused.pose, field)[F - 1]
        np.testing.assert_array_equal(getattr(paused.pose, field)[stand], np.broadcast_to(
            held, getattr(paused.pose, field)[stand].shape))  # fmt: skip
    # ... so it sees and maps the same ground: body velocities, joint motion and map constant.
    inner = slice(F + 1, F + pause - 1)  # (central differences straddle the ends)
    np.testing.assert_allclose(paused.pose.vel_body[inner], 0.0, atol=1e-6)
    np.testing.assert_allclose(paused.pose.ang_vel_body[inner], 0.0, atol=1e-5)
    np.testing.assert_allclose(paused.proprio[inner, 6:18], 0.0, atol=1e-6)  # q - q0
    # (dq differentiates q, which differentiates the path: two steps from either end)
    np.testing.assert_allclose(paused.proprio[F + 2 : F + pause - 2, 18:30], 0.0, atol=1e-6)
    np.testing.assert_allclose(paused.map[stand], np.broadcast_to(paused.map[F - 1],
                                                                  paused.map[stand].shape))  # fmt: skip
    # Before the pause the walk is the plain one; after it the robot starts back from rest and
    # walks backward: every commanded vx is negative and x falls from the standing position.
    np.testing.assert_allclose(paused.pose.pos[:F], plain.pose.pos[:F], atol=1e-6)
    np.testing.assert_allclose(paused.proprio[: F - 2], plain.proprio[: F - 2], atol=1e-6)
    back = slice(F + pause, T)
    assert np.all(paused.pose.command[back, 0] < 0)
    x = paused.pose.pos[:, 0]
    assert np.all(np.diff(x[F + pause - 1 :]) < 0)
    assert abs(paused.pose.vel_body[F + pause, 0]) < abs(plain.pose.vel_body[F, 0])  # from rest


def test_rendered_pause_follows_the_schedule():
    from lf2wb_jax import memory_bench as mb

    cfg = mb.tiny_config(eval_lanes=2)
    (p0, p5) = cfg.pause_list()[:2]  # P1 with 0 and 5 s (0.5 s at tiny size) of standing
    assert (p0.name, p5.name, p5.pause_s) == ("P1", "P1_pause5", pytest.approx(0.5))
    lanes = mb.eval_lanes_for(cfg, 0.4)
    longest = cfg.protocol_list()[-1].schedule(cfg.walk.dt).total_steps
    for p in (p0, p5):
        sched = p.schedule(cfg.walk.dt)
        ep = mb.render_episodes(lanes, sched, cfg.walk, mb.cell_key(cfg, p.name, 0.4), 2, longest)
        phase = np.asarray(ep.pose.phase)[:, : sched.total_steps]
        np.testing.assert_array_equal(phase, np.broadcast_to(sched.phases(), phase.shape))
        if p is p0:
            x0 = np.asarray(ep.pose.pos[:, : sched.forward_steps])
        else:  # the same walk up to the pause (a paused protocol walks its base's key)
            np.testing.assert_allclose(np.asarray(ep.pose.pos[:, : sched.forward_steps - 1]),
                                       x0[:, :-1], atol=1e-6)  # fmt: skip


# ----------------------------------------------------------------------------- the recall curve


def _crafted_walk() -> np.ndarray:
    """Base x [2, T]: forward with a wobble, a stop, backward past the start (and the same walk
    shifted 3 m along the lane)."""
    v = np.r_[np.full(40, 0.05) + 0.01 * np.sin(np.arange(40)), np.zeros(12), np.full(60, -0.06)]
    x = 1.0 + np.cumsum(v)
    return np.stack([x, x + 3.0])


def _recall_loop(x, offsets, near, far):
    """Metres walked since lane point x_t + offset was in view, by brute force over s <= t."""
    n, t_len = x.shape
    out = np.full((n, t_len, len(offsets)), np.inf)
    for i in range(n):
        for t in range(t_len):
            for r, q in enumerate(offsets):
                for s in range(t, -1, -1):  # the latest s first
                    if near <= x[i, t] + q - x[i, s] <= far:
                        out[i, t, r] = np.abs(np.diff(x[i, s : t + 1])).sum()
                        break
    return out


def test_recall_distance_matches_a_direct_loop():
    from lf2wb_jax import memory_bench as mb

    x = _crafted_walk()
    offsets = np.linspace(-1.2, 1.2, 25)
    near, far = 0.43, 1.87
    got = np.asarray(mb.recall_distance(jnp.asarray(x), jnp.asarray(offsets), near, far, chunk=16))
    ref = _recall_loop(x, offsets, near, far)
    np.testing.assert_array_equal(np.isinf(got), np.isinf(ref))
    np.testing.assert_allclose(got[np.isfinite(ref)], ref[np.isfinite(ref)], atol=1e-4)
    np.testing.assert_allclose(got[0], got[1], atol=1e-4)  # a shift along the lane changes nothing
    # Rows in the footprint are in view now; rows behind the robot at the start were never seen.
    in_view = (offsets >= near) & (offsets <= far)
    assert np.all(got[:, :, in_view] == 0.0)
    assert np.isinf(got[0, 0, offsets < near]).all()
    # While standing nothing is walked: the distance of every row holds still.
    np.testing.assert_array_equal(
        got[:, 41:52], np.broadcast_to(got[:, 40:41], got[:, 41:52].shape)
    )
    # Walking back, the ground under the base (offset 0) was last seen `near` m before the
    # turn... plus the way to the turn and back: 2 (x_turn - x_t) + near, up to one step's slack.
    # Once the base is back within `near` of where it started, that ground was never in view.
    t = np.arange(52, 112)
    seen = x[0, t] >= x[0, 0] + near
    turn = x[0, :52].max()
    want = 2 * (turn - x[0, t]) + near
    under = got[0, t, 12]
    assert seen.sum() > 20 and np.all(np.abs(under - want)[seen] < 0.07)
    assert np.isinf(under[~seen]).all()


def test_recall_bins_pool_squared_errors_like_numpy():
    from lf2wb_jax import memory_bench as mb

    rng = np.random.default_rng(0)
    dist = rng.uniform(-0.5, 6.5, (3, 40, 5))
    dist[0, :3] = np.inf  # never seen
    sq = rng.uniform(0, 1, (2, *dist.shape))
    sq[1, 2, 7, 1] = np.nan
    edges = np.arange(0, 6.01, 0.5)
    sums, counts = mb.recall_bins(dist, sq, edges)
    finite = np.isfinite(sq).all(axis=0)
    for i in range(len(edges) - 1):
        sel = (dist >= edges[i]) & (dist < edges[i + 1]) & finite
        assert counts[i] == sel.sum()
        np.testing.assert_allclose(sums[:, i], [sq[s][sel].sum() for s in range(2)], rtol=1e-12)
    rmse = mb.pooled_bins(sums, counts)
    np.testing.assert_allclose(rmse[0], [math.sqrt(sums[0, i] / counts[i]) for i in range(12)])
    assert np.isnan(mb.pooled_bins(np.zeros((1, 1)), np.zeros(1, int))).all()


def test_recall_curve_of_a_crafted_walk_recovers_the_error_it_was_given():
    """Errors that grow with the distance since seen come back out of the bins by distance."""
    from lf2wb_jax import memory_bench as mb

    x = _crafted_walk()
    offsets = np.linspace(-1.2, 1.2, 25)
    dist = np.asarray(mb.recall_distance(jnp.asarray(x), jnp.asarray(offsets), 0.43, 1.87))
    back = dist[:, 52:]
    sq = np.where(np.isfinite(back), (0.1 + 0.2 * np.nan_to_num(back, posinf=0)) ** 2, 1.0)
    recall = mb.Recall(np.arange(0, 64.01, 0.25), {}, 0.43, 1.87)  # the table's ranges reach 64 m
    recall.bins[("deltanet", "P", 0.2)] = mb.recall_bins(back, sq[None], recall.edges)
    rmse, counts = recall.pooled("deltanet")
    ok = counts > 0
    centres = 0.5 * (recall.edges[:-1] + recall.edges[1:])
    np.testing.assert_allclose(rmse[0, ok], 0.1 + 0.2 * centres[ok], atol=0.2 * 0.125 + 1e-9)
    # Coarser bins are sums of the fine ones.
    coarse, c_counts = recall.pooled("deltanet", edges=np.array([0.0, 1.0, 4.0, 8.0]))
    for lo, hi, i in ((0, 4, 0), (4, 16, 1), (16, 32, 2)):
        assert c_counts[i] == counts[lo:hi].sum()
    with pytest.raises(ValueError, match="not fine-bin edges"):
        recall.pooled("deltanet", edges=np.array([0.0, 0.3]))
    # The memory-zeroed curve comes back from its own bins; the table shows both rows.
    with pytest.raises(ValueError, match="no memory-zeroed curve for 'deltanet'"):
        recall.pooled("deltanet", zeroed=True)
    recall = recall._replace(
        zeroed={("deltanet", "P", 0.2): mb.recall_bins(back, 4 * sq[None], recall.edges)}
    )
    z, z_counts = recall.pooled("deltanet", zeroed=True)
    np.testing.assert_array_equal(z_counts, counts)
    np.testing.assert_allclose(z[0, ok], 2 * rmse[0, ok], rtol=1e-12)
    cfg = mb.tiny_config(backbones=("deltanet",), recall_bin_m=0.25)
    table = mb.recall_table(recall, cfg).splitlines()
    assert table[2].startswith("| deltanet |") and table[3].startswith("| deltanet, zeroed |")


def test_camera_footprint_is_where_the_centre_rays_meet_flat_ground():
    from envs import depth as depth_lib
    from lf2wb_jax import memory_bench as mb

    for cam in (depth_lib.CameraConfig(), depth_lib.tiny_config()):
        near, far = mb.camera_footprint(cam, 0.35)
        # Independent trigonometry in the camera's vertical plane: row r's ray leaves the axis at
        # atan(v_r / f) below it; it meets the ground at h / tan(depression); depth = slant x cos.
        f = 1.0 / math.tan(math.radians(cam.hfov_deg) / 2)
        v = ((np.arange(cam.height) + 0.5) - cam.height / 2) / (cam.width / 2)
        below = np.arctan(v / f)
        dep = math.radians(cam.pitch_deg) + below
        h = 0.35 + cam.pos[2]
        hits = dep > 0
        ground = h / np.tan(dep[hits])
        depth = h / np.sin(dep[hits]) * np.cos(below[hits])
        xs = cam.pos[0] + ground[depth <= cam.max_range]
        assert near == pytest.approx(xs.min(), abs=0.01)
        assert far == pytest.approx(xs.max(), abs=0.03)
        assert 0.2 < near < far < cam.pos[0] + cam.max_range


# ----------------------------------------------------------------------------- seeds, saving


@pytest.fixture(scope="module")
def split_seeds():
    """A tiny config, deltanet trained with seeds 0-1 together, and seeds 0 and 1 trained alone
    (train_seed moves the training seed alone: the data and walks stay the run's, seed=0)."""
    from lf2wb_jax import memory_bench as mb

    cfg = mb.tiny_config(train_lanes=3, updates=2, rows=2, window=10)
    data = mb.render_training_data(cfg)
    both = mb.train_backbone(
        "deltanet",
        dataclasses.replace(cfg, seeds=2, seed_batching="vmap"),
        data,
        log=lambda s: None,
    )
    alone = [
        mb.train_backbone(
            "deltanet", dataclasses.replace(cfg, seeds=1, train_seed=seed), data, log=lambda s: None
        )
        for seed in (0, 1)
    ]
    mapped = mb.train_backbone(
        "deltanet", dataclasses.replace(cfg, seeds=2), data, log=lambda s: None
    )  # the default layout: one after another
    return cfg, both, alone, mapped, data


def test_seeds_trained_together_equal_seeds_trained_alone(tmp_path, split_seeds):
    """Seeds trained in one step, vmapped or mapped, are the estimators that separate single-seed
    runs train; only the vmapped step's convolutions are grouped (a seed axis on the weights)."""
    import jax

    from lf2wb_jax import memory_bench as mb

    cfg, both, alones, mapped, data = split_seeds
    for i, alone in enumerate(alones):
        for a, b in zip(jax.tree.leaves(both.params), jax.tree.leaves(alone.params), strict=True):
            np.testing.assert_allclose(np.asarray(a)[i], np.asarray(b)[0], rtol=2e-4, atol=2e-6)
        assert both.final_loss[i] == pytest.approx(alone.final_loss[0], rel=1e-4)
    # Seeds run one after another inside the step (seed_batching="map"): the same estimators.
    for a, b in zip(jax.tree.leaves(both.params), jax.tree.leaves(mapped.params), strict=True):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=2e-4, atol=2e-6)
    assert mapped.final_loss == pytest.approx(both.final_loss, rel=1e-4)
    assert (both.seed_batching, mapped.seed_batching) == ("vmap", "map")
    saved = mb.save_trained(tmp_path / "mapped.msgpack", dataclasses.replace(cfg, seeds=2), mapped)
    again = mb.load_trained(saved, dataclasses.replace(cfg, seeds=2), "deltanet")
    assert again is not None and again.seed_batching == "map"  # its seconds are map's
    assert mb.training_key(cfg, "deltanet") == mb.training_key(
        dataclasses.replace(cfg, seed_batching="vmap"), "deltanet"
    )  # either way the saved estimators load
    with pytest.raises(ValueError, match="seed_batching"):
        dataclasses.replace(cfg, seed_batching="pmap")
    # What "map" is for: the lowered step has no grouped convolution (vmap gives one per seed).
    from networks import estimator as est_lib

    est = est_lib.Estimator(mb.estimator_config(cfg.estimator, "deltanet"))
    norm = mb.proprio_normaliser(data)
    groups = {}
    for mode in mb.SEED_BATCHING:
        run = dataclasses.replace(cfg, seeds=2, seed_batching=mode)
        args = mb.init_training(est, run, data, norm)
        text = (
            mb.make_train_step(est, run, data.proprio.shape[1])
            .lower(*args, data, norm, jnp.int32(0))
            .as_text()
        )
        groups[mode] = set(re.findall(r"feature_group_count = (\d+)", text))
    assert "2" in groups["vmap"] and groups["map"] == {"1"}, groups
    # Saved and loaded back: the same estimators; another training setting does not match.
    path = mb.save_trained(tmp_path / "deltanet.msgpack", dataclasses.replace(cfg, seeds=2), both)
    back = mb.load_trained(path, dataclasses.replace(cfg, seeds=2, deltas=(0.8,)), "deltanet")
    assert back is not None and back.seeds == (0, 1) and back.final_loss == both.final_loss
    for a, b in zip(jax.tree.leaves(both.params), jax.tree.leaves(back.params), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    np.testing.assert_array_equal(back.normaliser.mean["proprio"], both.normaliser.mean["proprio"])
    assert mb.load_trained(path, dataclasses.replace(cfg, seeds=2, updates=3), "deltanet") is None
    assert mb.load_trained(path, dataclasses.replace(cfg, seeds=2), "lstm") is None
    # Split seeds are other estimators than the run's, and seed=1 (other data) is not train_seed=1.
    assert (
        mb.load_trained(path, dataclasses.replace(cfg, seeds=2, train_seed=1), "deltanet") is None
    )
    assert mb.load_trained(path, dataclasses.replace(cfg, seeds=2, train_seed=0), "deltanet")

    def key_of(**kw):
        return mb.training_key(dataclasses.replace(cfg, **kw), "deltanet")

    assert key_of(seed=1) == key_of(seed=1, train_seed=1) != key_of(train_seed=1)
    args = mb.make_parser().parse_args(["--train-seed", "1", "--seeds", "2"])
    split = mb._config_from_args(args, "tiny")
    assert (split.seed, split.training_seeds()) == (0, (1, 2))
    with pytest.raises(ValueError, match="train_seed"):
        dataclasses.replace(cfg, train_seed=-1)


def test_split_runs_gather_into_one_run(tmp_path, split_seeds, capsys):
    """--trained-from stacks the seeds that split runs saved, as one run of all of them would
    hold them, and refuses sources that cannot be that run's (a seed missing, twice or not asked
    for, other settings or inputs, no file, one run twice, the run's own folder)."""
    import jax

    from lf2wb_jax import memory_bench as mb

    cfg, both, alones, _, _ = split_seeds
    two = dataclasses.replace(cfg, seeds=2)
    runs = [tmp_path / "seed0", tmp_path / "seed1"]
    for run, seed, alone in zip(runs, (0, 1), alones, strict=True):
        mb.save_trained(run / "trained" / "deltanet.msgpack",
                        dataclasses.replace(cfg, seeds=1, train_seed=seed), alone)  # fmt: skip
    for order in (runs, runs[::-1]):  # seeds take their place by number, not by source order
        got = mb.gather_trained(two, "deltanet", order)
        assert got.seeds == (0, 1) and got.final_loss == (alones[0].final_loss[0],
                                                           alones[1].final_loss[0])  # fmt: skip
        assert got.seconds == pytest.approx(alones[0].seconds + alones[1].seconds)
        for g, a0, a1 in zip(*(jax.tree.leaves(t.params) for t in (got, *alones)), strict=True):
            np.testing.assert_array_equal(np.asarray(g), np.concatenate([a0, a1]))
        for g, w in zip(*(jax.tree.leaves(t.params) for t in (got, both)), strict=True):
            np.testing.assert_allclose(np.asarray(g), np.asarray(w), rtol=2e-4, atol=2e-6)
    # A file of several seeds: each seed is taken from its own place in it.
    mb.save_trained(tmp_path / "both" / "trained" / "deltanet.msgpack", two, both)
    got = mb.gather_trained(two, "deltanet", [tmp_path / "both"])
    for g, w in zip(*(jax.tree.leaves(t.params) for t in (got, both)), strict=True):
        np.testing.assert_array_equal(np.asarray(g), np.asarray(w))
    assert got.final_loss == both.final_loss and got.seconds == pytest.approx(both.seconds)
    # Inputs normalised otherwise (other training data) cannot share one evaluation.
    from flax import serialization

    blob = serialization.msgpack_restore((runs[1] / "trained" / "deltanet.msgpack").read_bytes())
    blob["normaliser"] = jax.tree.map(lambda x: np.asarray(x) + 1, blob["normaliser"])
    (tmp_path / "othernorm").mkdir()
    (tmp_path / "othernorm" / "deltanet.msgpack").write_bytes(serialization.msgpack_serialize(blob))
    # get_trained gathers instead of training and saves the run under its own key.
    logs: list[str] = []
    out = mb.get_trained(two, ["deltanet"], tmp_path / "merged", logs.append, sources=runs)
    assert logs == [f"gathered deltanet training seeds [0, 1] from {runs[0]}, {runs[1]}"]
    back = mb.load_trained(tmp_path / "merged" / "deltanet.msgpack", two, "deltanet")
    assert back is not None and back.seeds == (0, 1) and back.final_loss == out[0].final_loss
    # Given sources again, they are read again (one may have been retrained), not that file.
    mb.get_trained(two, ["deltanet"], tmp_path / "merged", logs.append, sources=runs)
    assert len(logs) == 2 and logs[1] == logs[0]
    # A source that cannot hold this run's seeds: each is named.
    for sources, want, message in (
        (runs[:1], two, "training seed(s) 1"),
        ([tmp_path / "both", runs[0]], two, "training seed 0 of deltanet is in both"),
        ([runs[0], runs[0] / "trained"], two, "are one run"),
        ([tmp_path / "both"], dataclasses.replace(cfg, seeds=1, train_seed=1), "seed(s) 0, which"),
        ([runs[0], tmp_path / "othernorm"], two, "normalised its inputs otherwise"),
        (runs, dataclasses.replace(two, updates=3), "updates: 3 here, 2 there"),
        (runs, dataclasses.replace(two, seed=1), "seed: 1 here, 0 there"),
        ([tmp_path / "nowhere"], two, "holds no saved deltanet estimators"),
    ):
        with pytest.raises(ValueError, match=re.escape(message)):
            mb.gather_trained(want, "deltanet", sources)
    # On the command line: one line and exit code 2, before anything is rendered or compiled.
    for args, message in (
        (["--trained-from", str(runs[0])], "other settings than this run's"),
        (["--out-dir", str(runs[0]), "--trained-from", str(runs[0])], "own --out-dir"),
        (["--out-dir", str(runs[0]), "--trained-from", str(runs[0] / "trained")], "own --out-dir"),
    ):
        with pytest.raises(SystemExit) as exit_:
            mb.main(["--size", "tiny", "--backbones", "deltanet", *args])
        err = capsys.readouterr().err
        assert exit_.value.code == 2 and message in err and err.count("\n") == 1


def test_training_walks_follow_the_chosen_protocol():
    """--train-protocol P3 trains on P3's walks (twice P1's forward and backward phases, scaled):
    the switch and the length move, the lanes and the walk's first steps stay, the key changes."""
    from lf2wb_jax import memory_bench as mb

    p1 = mb.tiny_config(train_lanes=2)
    args = mb.make_parser().parse_args(["--train-protocol", "p3", "--train-lanes", "2"])
    p3 = mb._config_from_args(args, "tiny")
    assert p3 == dataclasses.replace(p1, train_walk_protocol="P3")
    dt = p1.walk.dt
    s1, s3 = (c.train_protocol().schedule(dt) for c in (p1, p3))
    assert (s3.forward_steps, s3.backward_steps) == (2 * s1.forward_steps, 2 * s1.backward_steps)
    e1, e3 = mb.render_training_data(p1), mb.render_training_data(p3)
    assert e1.proprio.shape[1] == s1.total_steps and e3.proprio.shape[1] == s3.total_steps
    for ep, s in ((e1, s1), (e3, s3)):
        want = np.arange(s.total_steps) >= s.forward_steps
        np.testing.assert_array_equal(
            np.asarray(ep.pose.phase), np.broadcast_to(want, (2, want.size))
        )
    # The same lanes and walk key: until P1 turns back the two walks are one walk.
    n = s1.forward_steps
    np.testing.assert_allclose(
        np.asarray(e3.pose.pos[:, :n]), np.asarray(e1.pose.pos[:, :n]), atol=1e-5
    )
    # Going forward twice as long reaches further: ground P3 must recall lies further back.
    x1, x3 = (np.asarray(ep.pose.pos[:, :, 0]) for ep in (e1, e3))
    assert np.all(x3[:, s3.forward_steps - 1] > x1[:, s1.forward_steps - 1] + 0.2)
    assert mb.training_key(p1, "deltanet") != mb.training_key(p3, "deltanet")
    # One spelling in the config itself, so a library caller's 'p3' reuses the CLI's estimators.
    assert mb.tiny_config(train_lanes=2, train_walk_protocol="p3") == p3
    # P5's backward time is an evaluation setting unless P5 is the training walk.
    p5 = dataclasses.replace(p1, train_walk_protocol="P5")
    assert mb.training_key(p1, "deltanet") == mb.training_key(
        dataclasses.replace(p1, p5_backward_s=20.0), "deltanet"
    )
    assert mb.training_key(p5, "deltanet") != mb.training_key(
        dataclasses.replace(p5, p5_backward_s=20.0), "deltanet"
    )
    # A lane too short for the training walk fails before anything renders, whatever is evaluated.
    short = dataclasses.replace(p1.terrain, lane_length=4.5, protocol_forward_s=1.0)  # P1 fits
    dataclasses.replace(p1, terrain=short, protocols=("P1",), pauses=()).check_lanes()
    with pytest.raises(ValueError, match="lane_length"):
        mb.run_benchmark(
            dataclasses.replace(p5, terrain=short, protocols=("P1",), pauses=()), lambda s: None
        )


def test_training_loss_is_the_trainers_squared_norms_on_a_clipped_map():
    from lf2wb_jax import memory_bench as mb
    from networks import estimator as est_lib

    rng = np.random.default_rng(2)
    pred_map, true_map = rng.normal(0, 0.8, (2, 3, 4, 25, 11)).astype(np.float32)
    pred_vel, true_vel = rng.normal(0, 0.5, (2, 3, 4, 3)).astype(np.float32)
    cfg = mb.tiny_config(map_coef=0.7, vel_coef=0.2, map_target_clip=1.0)
    target = np.asarray(mb.map_target(jnp.asarray(true_map), cfg.map_target_clip))
    np.testing.assert_array_equal(target, np.clip(true_map, -1.0, 1.0))
    out = est_lib.EstimatorOutput(jnp.asarray(pred_map), jnp.asarray(pred_vel))
    loss, map_mse = mb.estimator_loss(out, jnp.asarray(target), jnp.asarray(true_vel), cfg)
    # |m_hat - m|^2 summed over the 275 cells, |v_hat - v|^2 over 3 components, mean over steps.
    ref_map = np.mean(
        [np.sum((pred_map[i, j] - target[i, j]) ** 2) for i in range(3) for j in range(4)]
    )
    ref_vel = np.mean(
        [np.sum((pred_vel[i, j] - true_vel[i, j]) ** 2) for i in range(3) for j in range(4)]
    )
    assert float(loss) == pytest.approx(0.7 * ref_map + 0.2 * ref_vel, rel=1e-5)
    assert float(map_mse) == pytest.approx(np.mean((pred_map - target) ** 2), rel=1e-5)
    np.testing.assert_array_equal(np.asarray(mb.map_target(jnp.asarray(true_map), None)), true_map)
    with pytest.raises(ValueError, match="map_target_clip"):
        mb.tiny_config(map_target_clip=0.0)
