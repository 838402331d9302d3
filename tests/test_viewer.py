"""The viser viewer: geometry against references, the scene built from a recording, exports, and
a real headless Chromium that loads the page, moves the frame slider and sees the canvas change."""

from __future__ import annotations

import io
import shutil
import time

import msgspec
import mujoco
import numpy as np
import pytest
import zstandard

from lf2wb_jax import viewer
from lf2wb_jax.recording import DRAWABLE_GEOM_TYPES, load_recording
from tests.test_recording import _quat_to_mat, synthetic_recording

G = mujoco.mjtGeom
CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")


@pytest.fixture(scope="module")
def rec():
    return synthetic_recording(num_frames=12)


@pytest.fixture
def server():
    srv = viser_server()
    yield srv
    srv.stop()


def viser_server():
    import viser

    return viser.ViserServer(host="127.0.0.1", port=viewer.free_port(), verbose=False)


def _volume(verts: np.ndarray, faces: np.ndarray) -> float:
    """Signed volume by the divergence theorem: positive only for a closed, outward-wound mesh."""
    v = verts[faces].astype(np.float64)
    return float(np.einsum("fi,fi->f", v[:, 0], np.cross(v[:, 1], v[:, 2])).sum() / 6)


@pytest.mark.parametrize(
    ("geom_type", "size", "volume", "on_surface"),
    [
        (G.mjGEOM_BOX, (0.1, 0.2, 0.3), 8 * 0.1 * 0.2 * 0.3,
         lambda v: np.isclose(np.abs(v / [0.1, 0.2, 0.3]).max(1), 1)),
        (G.mjGEOM_SPHERE, (0.2, 0, 0), 4 / 3 * np.pi * 0.2**3,
         lambda v: np.isclose(np.linalg.norm(v, axis=1), 0.2)),
        (G.mjGEOM_ELLIPSOID, (0.1, 0.2, 0.3), 4 / 3 * np.pi * 0.1 * 0.2 * 0.3,
         lambda v: np.isclose(((v / [0.1, 0.2, 0.3]) ** 2).sum(1), 1)),
        (G.mjGEOM_CAPSULE, (0.05, 0.2, 0), np.pi * 0.05**2 * 0.4 + 4 / 3 * np.pi * 0.05**3,
         lambda v: np.isclose(np.linalg.norm(v - np.clip(v * [0, 0, 1], -0.2, 0.2), axis=1), 0.05)),
        (G.mjGEOM_CYLINDER, (0.05, 0.1, 0), np.pi * 0.05**2 * 0.2,
         lambda v: np.isclose(np.linalg.norm(v[:, :2], axis=1), 0.05) | np.isclose(np.abs(v[:, 2]), 0.1)),
    ],
)  # fmt: skip
def test_primitive_meshes_are_closed_outward_and_on_the_surface(
    geom_type, size, volume, on_surface
):
    verts, faces = viewer.primitive_mesh(int(geom_type), np.array(size), segments=48)
    assert verts.dtype == np.float32 and faces.dtype == np.int32 and faces.max() < len(verts)
    # Polygonal approximations of curved surfaces are inscribed: a little less volume, never more.
    assert 0.97 * volume <= _volume(verts, faces) <= volume * (1 + 1e-5)
    used = np.unique(faces)
    assert np.all(on_surface(verts[used].astype(np.float64)))


def test_every_drawable_type_has_a_mesh_and_others_are_refused():
    for t in DRAWABLE_GEOM_TYPES:
        verts, faces = viewer.primitive_mesh(t, np.array([0.1, 0.1, 0.1]))
        assert _volume(verts, faces) > 0
    with pytest.raises(ValueError, match="not a drawable primitive"):
        viewer.primitive_mesh(int(G.mjGEOM_PLANE), np.ones(3))


def test_terrain_mesh_is_the_surface_height_at_collides_with():
    from envs import terrain as terrain_lib

    rng = np.random.default_rng(3)
    heights = rng.uniform(0, 0.5, size=(6, 9)).astype(np.float32)
    origin, res = np.array([1.0, -2.0]), 0.1
    verts, faces = viewer.terrain_mesh(heights, origin, res)
    assert faces.shape == (2 * 5 * 8, 3)
    np.testing.assert_allclose(verts[2 * 9 + 7], [1.0 + 0.7, -2.0 + 0.2, heights[2, 7]], atol=1e-6)
    tri = verts[faces].astype(np.float64)
    normals = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    assert np.all(normals[:, 2] > 0)  # the top side faces up
    # A vertical ray through random points hits the mesh at envs.terrain.height_at's height.
    xy = origin + rng.uniform(0, [8 * res, 5 * res], size=(200, 2))
    hits = np.full(len(xy), np.nan)
    for t in tri:
        a, b, c = t[:, :2]
        m = np.stack([b - a, c - a], -1)
        uv = np.linalg.solve(m, (xy - a).T).T
        inside = (uv >= -1e-9).all(1) & (uv.sum(1) <= 1 + 1e-9)
        hits[inside] = t[0, 2] + uv[inside] @ np.array([t[1, 2] - t[0, 2], t[2, 2] - t[0, 2]])
    terrain = terrain_lib.Terrain(heights=heights, origin=tuple(origin), resolution=res)
    expected = np.asarray(terrain_lib.height_at(terrain, xy.astype(np.float32)))
    np.testing.assert_allclose(hits, expected, atol=1e-5)


def test_frame_view_puts_camera_map_and_text_where_the_recording_says(rec):
    t = 9  # a backward frame
    view = viewer.frame_view(rec, t)
    r_cam = _quat_to_mat(rec.camera_quat[t])  # env camera: looks along +x, y left, z up
    r_cv = _quat_to_mat(view.camera_wxyz)  # viser/OpenCV: z forward, x right, y down
    np.testing.assert_allclose(r_cv[:, 2], r_cam[:, 0], atol=1e-6)
    np.testing.assert_allclose(r_cv[:, 0], -r_cam[:, 1], atol=1e-6)
    np.testing.assert_allclose(r_cv[:, 1], -r_cam[:, 2], atol=1e-6)
    # Map points: the map frame's pose applied to the local points gives the world positions.
    yaw = rec.base_yaw[t]
    world = rec.base_pos[t] + view.map_true_points @ _quat_to_mat(view.map_wxyz).T
    offsets = rec.map_offsets.reshape(-1, 2)
    np.testing.assert_allclose(
        world[:, 0],
        rec.base_pos[t, 0] + np.cos(yaw) * offsets[:, 0] - np.sin(yaw) * offsets[:, 1],
        atol=1e-5,
    )
    np.testing.assert_allclose(
        world[:, 2], rec.base_pos[t, 2] + rec.map_true[t].reshape(-1), atol=1e-5
    )
    err = np.abs(rec.map_pred[t] - rec.map_true[t])
    assert view.map_rmse == pytest.approx(float(np.sqrt((err**2).mean())), rel=1e-5)
    worst, best = np.argmax(err), np.argmin(err)  # red-ish for the worst cell, greener for the best
    assert view.map_pred_colors[worst, 0] >= view.map_pred_colors[best, 0]
    assert view.depth_rgb.shape == (*rec.depth.shape[1:], 3) and view.depth_rgb.dtype == np.uint8
    assert "backward" in view.text and "ends at t = 0.22 s (timeout)" in view.text
    assert "ended: timeout" in viewer.frame_text(rec, 11) and "forward" in viewer.frame_text(rec, 0)
    with pytest.raises(IndexError, match="outside the recording's 12 frames"):
        viewer.frame_view(rec, 12)


def test_scene_has_a_handle_per_body_and_geom_and_shows_every_frame(rec, server):
    scene = viewer.RolloutScene(server, rec)
    assert scene.num_frames == rec.num_frames == 12
    assert len(scene.bodies) == rec.num_bodies == 17
    assert len(scene.geoms) == len(rec.geom_type)
    assert scene.frame == 0 and scene.frame_slider.max == 11
    for t in (5, 11, 0):
        scene.show(t)
        assert scene.frame == t and scene.frame_slider.value == t
        for k, body in enumerate(scene.bodies):
            np.testing.assert_allclose(body.position, rec.body_pos[t, k], atol=1e-6)
            np.testing.assert_allclose(body.wxyz, rec.body_quat[t, k], atol=1e-6)
        np.testing.assert_allclose(scene.map_frame.position, rec.base_pos[t], atol=1e-6)
        np.testing.assert_allclose(
            scene.map_pred.points[:, 2], rec.map_pred[t].reshape(-1), atol=2e-3
        )
    scene.frame_slider.value = 7  # what a browser's slider does: the callback applies the frame
    assert scene.frame == 7
    scene.playing = True  # playback advances by speed * elapsed / dt frames
    # 12.5 frames/s, under 1 per tick at 30 ticks/s: only a tick stalled by 0.96 s moves a whole
    # loop of 12 and shows the same frame again (at 1x speed a 0.24 s stall did, once, on a
    # loaded 2-core machine in session 34: shown [9, 9])
    scene.speed.value = 0.25
    import threading

    # Record every frame playback shows: the frame at the end alone cannot tell "did not play"
    # from "played a whole number of loops" (at 4x speed, 0.3 s was 60 frames = 5 loops of 12).
    shown: list[int] = []
    show = scene.show
    scene.show = lambda t: (shown.append(t), show(t))[1]
    stop = threading.Event()
    runner = threading.Thread(target=scene.run, args=(stop,), daemon=True)
    runner.start()
    time.sleep(0.5)
    stop.set()
    runner.join(5)
    assert shown, "playback showed no frame"
    # Each tick moves on by int(speed * elapsed / dt) >= 1 frames, modulo 12: a new frame each time.
    assert all(t != prev for prev, t in zip([7, *shown[:-1]], shown, strict=True)), shown
    assert scene.frame == shown[-1]


def test_scene_without_prediction_draws_only_the_truth(server):
    scene = viewer.RolloutScene(server, synthetic_recording(num_frames=3, with_pred=False))
    assert scene.map_pred is None
    scene.show(2)
    assert scene.frame == 2


def test_export_writes_a_viser_recording_and_a_standalone_html(rec, tmp_path):
    path = viewer.export(rec, tmp_path / "ep.viser", stride=2)
    raw = path.read_bytes()
    inner = zstandard.ZstdDecompressor().stream_reader(io.BytesIO(raw[8:])).read()
    assert len(inner) == int.from_bytes(raw[:8], "little")
    n = int.from_bytes(inner[:8], "little")
    payload = msgspec.msgpack.decode(inner[8 : 8 + n])
    assert payload["durationSeconds"] == pytest.approx(6 * 2 * rec.dt)
    names = {m[1].get("name") for m in payload["messages"]}
    assert {"/terrain", "/depth_camera", "/elevation_map/predicted"} <= names
    html = viewer.export(rec, tmp_path / "ep.html").read_text()
    assert "window.__VISER_EMBED_DATA__=" in html and html.rstrip().endswith("</html>")
    with pytest.raises(ValueError, match=r"\.viser or \.html"):
        viewer.export(rec, tmp_path / "ep.mp4")


def test_viewer_args_are_validated(tmp_path):
    with pytest.raises(ValueError, match="give one, not both"):
        viewer.ViewerArgs(run_dir=tmp_path, replay=tmp_path / "a.npz")
    with pytest.raises(ValueError, match="delta must be in"):
        viewer.ViewerArgs(delta=1.5)
    with pytest.raises(ValueError, match="port must be"):
        viewer.ViewerArgs(port=0)
    with pytest.raises(ValueError, match="export must end in"):
        viewer.ViewerArgs(export=tmp_path / "a.gif")
    with pytest.raises(ValueError, match="nothing to do"):
        viewer.ViewerArgs(no_serve=True)
    with pytest.raises(ValueError, match="without --screenshot"):
        viewer.ViewerArgs(frames=(3, 5))


def test_cli_replays_a_saved_recording_and_exports(rec, tmp_path):
    saved = rec.save(tmp_path / "ep.npz")
    args = viewer.ViewerArgs(
        replay=saved, export=tmp_path / "ep.html", record=tmp_path / "copy.npz", no_serve=True
    )
    viewer.main(args)
    assert (tmp_path / "ep.html").stat().st_size > 0 and (tmp_path / "copy.npz").is_file()


def _png_to_array(png: bytes) -> np.ndarray:
    import matplotlib.image

    return (matplotlib.image.imread(io.BytesIO(png), format="png")[..., :3] * 255).astype(np.int16)


@pytest.mark.browser
@pytest.mark.skipif(
    CHROMIUM is None, reason="Debian's chromium is not installed (apt-get install chromium)"
)
def test_headless_chromium_loads_the_scene_and_the_slider_changes_it(rec):
    # "simple" lighting (browser_page's): software WebGL would spend ~30 s prefiltering the HDR
    # environment map.
    with viewer.browser_page(rec, size=(960, 540), timeout_s=60) as (page, scene, view):
        deadline = time.monotonic() + 60
        canvas = page.locator("canvas").first
        # Compare only the 3D view: left of the GUI panel, which shows frame text too.
        crop = (slice(view["y"], None), slice(0, view["width"]))
        first = _wait_for_drawn(canvas, crop, deadline)
        assert first.std() > 5 and len(np.unique(first.reshape(-1, 3), axis=0)) > 20
        slider = page.get_by_role("slider").first  # the frame slider comes first
        slider.focus()
        page.keyboard.press("End")  # the slider's own keyboard handling: to the last frame
        while scene.frame != rec.num_frames - 1 and time.monotonic() < deadline:
            time.sleep(0.1)
        assert scene.frame == rec.num_frames - 1
        page.get_by_text("ended: timeout").wait_for()
        second = _wait_for_change(canvas, crop, first, deadline)
        changed = np.abs(second - first).max(-1) > 30
        assert changed.mean() > 0.002  # the robot moved (and the camera followed it)


def test_screenshot_frames_are_checked_before_a_browser_starts(rec, tmp_path):
    with pytest.raises(ValueError, match=f"frames must be in \\[0, {rec.num_frames}\\)"):
        viewer.screenshots(rec, (0, rec.num_frames), tmp_path)
    with pytest.raises(ValueError, match="not empty"):
        viewer.screenshots(rec, (), tmp_path)
    assert not list(tmp_path.iterdir())


@pytest.mark.browser
@pytest.mark.skipif(
    CHROMIUM is None, reason="Debian's chromium is not installed (apt-get install chromium)"
)
def test_screenshots_draw_the_scene_at_each_frame(rec, tmp_path):
    """`--screenshot`: one PNG per frame, each a drawn 3D view, the robot moved between them."""
    last = rec.num_frames - 1
    paths = viewer.screenshots(rec, (0, last), tmp_path, size=(960, 540))
    assert [p.name for p in paths] == ["frame_0000.png", f"frame_{last:04d}.png"]
    first, second = (_png_to_array(p.read_bytes()) for p in paths)
    assert first.shape[1] < 960 and first.shape[0] == 540 - 160  # the 3D view, no GUI panel
    assert first.std() > 5 and len(np.unique(first.reshape(-1, 3), axis=0)) > 20
    assert (np.abs(second - first).max(-1) > 30).mean() > 0.002


def _shot(canvas, crop) -> np.ndarray:
    return _png_to_array(canvas.screenshot())[crop]


def _wait_for_drawn(canvas, crop, deadline: float) -> np.ndarray:
    """Screenshots of the canvas until it shows more than one colour (WebGL has drawn)."""
    while True:
        shot = _shot(canvas, crop)
        if shot.std() > 5 or time.monotonic() > deadline:
            time.sleep(1.0)  # let the remaining meshes and point clouds arrive
            return _shot(canvas, crop)
        time.sleep(0.5)


def _wait_for_change(canvas, crop, before: np.ndarray, deadline: float) -> np.ndarray:
    while True:
        time.sleep(0.5)
        shot = _shot(canvas, crop)
        if (np.abs(shot - before).max(-1) > 30).mean() > 0.002 or time.monotonic() > deadline:
            return shot


@pytest.mark.slow
def test_cli_records_a_protocol_episode_of_a_tiny_preset_run(tiny_run_dir, tmp_path, capsys):
    """The Quickstart's own run in the viewer: P1 on a tiny-preset checkpoint (whose 8 m training
    lanes cannot hold P1's 10 s forward phase) is rolled out, recorded and replayable."""
    out = tmp_path / "p1.npz"
    args = viewer.ViewerArgs(
        run_dir=tiny_run_dir, protocol="P1", delta=0.4, record=out, no_serve=True
    )
    viewer.main(args)
    assert f"recording saved to {out}" in capsys.readouterr().out
    rec = load_recording(out)
    assert rec.metadata["source"] == "policy" and rec.metadata["protocol"] == "P1 (F10s->B10s)"
    assert rec.metadata["run_dir"] == str(tiny_run_dir) and rec.metadata["checkpoint_step"] == 1
    assert rec.map_pred is not None and rec.map_pred.shape == rec.map_true.shape
    # Frame t is the state after step t: the whole 20 s protocol unless the episode ended early.
    assert rec.num_frames == (1000 if rec.done_step < 0 else rec.done_step + 1)
    assert rec.phase[0] == 0 and (rec.num_frames <= 500 or rec.phase[-1] == 1)
    # The robot starts on the lengthened lane's pad: the recorded terrain holds it.
    x0 = rec.base_pos[0, 0]
    assert (
        rec.terrain_origin[0] <= x0 <= rec.terrain_origin[0] + rec.terrain_heights.shape[1] * 0.05
    )
    # The commanded speeds it keeps are those the env's own reset draws on the recording's key
    # (how benchmarks/backward_speed.py found them before recordings kept them).
    import jax
    import jax.numpy as jnp

    from lf2wb_jax import protocols, train
    from lf2wb_jax.recording import protocol_env

    env_cfg = train.load_policy(tiny_run_dir).config.env
    env = protocol_env(env_cfg, protocols.get_protocols(["P1"])[0], 0.4, "mixed", 0)
    zero = jnp.int32(0)
    ref = env.reset_on_lane(jax.random.key(0), zero, zero, zero, render=False).info["speeds"]
    np.testing.assert_allclose(rec.metadata["commanded_speeds_mps"], np.asarray(ref), rtol=1e-6)


def test_no_serve_is_a_single_flag(tmp_path, capsys):
    import tyro

    with pytest.raises(SystemExit):
        tyro.cli(viewer.ViewerArgs, args=["--help"])
    help_text = capsys.readouterr().out
    assert "--no-serve" in help_text and "--no-no-serve" not in help_text
    args = tyro.cli(viewer.ViewerArgs, args=["--no-serve", "--record", str(tmp_path / "a.npz")])
    assert args.no_serve and args.host == "127.0.0.1"
    with pytest.raises(SystemExit) as err:
        tyro.cli(viewer.ViewerArgs, args=["--no-no-serve"])
    assert err.value.code == 2


def test_the_viewer_binds_loopback_by_default_and_says_how_to_expose_it(rec, capsys):
    import inspect

    assert viewer.ViewerArgs().host == viewer.DEFAULT_HOST == "127.0.0.1"
    assert inspect.signature(viewer.serve).parameters["host"].default == "127.0.0.1"
    port = viewer.free_port()
    server, _ = viewer.serve(rec, port=port)
    try:
        assert server.get_host() == "127.0.0.1"
    finally:
        server.stop()
    out = capsys.readouterr().out
    assert f"http://127.0.0.1:{port}" in out and "--host 0.0.0.0" in out
    assert "only this machine" in out and f"ssh -L {port}:localhost:{port}" in out
    exposed = "\n".join(viewer.address_lines("0.0.0.0", 8080))
    assert "exposed to the network" in exposed and "--host 127.0.0.1" in exposed
    assert viewer.is_loopback("localhost") and viewer.is_loopback("::1")
    assert not viewer.is_loopback("0.0.0.0") and not viewer.is_loopback("192.168.1.4")


def test_an_unreadable_replay_file_is_one_line(tmp_path, capsys):
    bad = tmp_path / "notes.npz"
    bad.write_text("not a recording")
    with pytest.raises(SystemExit) as err:
        viewer.main(viewer.ViewerArgs(replay=bad))
    lines = capsys.readouterr().err.strip().splitlines()
    assert err.value.code == 2 and len(lines) == 1
    assert lines[0].startswith(f"viewer: error: {bad}: not a readable .npz recording")
