"""The viser web viewer of rollouts: terrain, robot, depth camera, elevation-map memory, timeline.

    python -m lf2wb_jax.viewer RUN_DIR [--protocol P1 --delta 0.4]   # roll out a checkpoint's policy
    python -m lf2wb_jax.viewer --replay rollout.npz                  # serve a saved recording
    python -m lf2wb_jax.viewer                                       # scripted walk, no checkpoint
    ... --host 0.0.0.0           serve to the network, not only this machine (the default)
    ... --record rollout.npz     save the rollout (replay later without an accelerator)
    ... --export rollout.html    standalone HTML (or rollout.viser) of the whole timeline
    ... --screenshot DIR --frames 200 700 --no-serve   PNGs of the 3D view (headless Chromium)

The scene is built once from a `Recording` (handles created once); a frame is shown by updating
poses, point clouds and images inside `server.atomic()`, so a browser never draws half a frame.
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
import ipaddress
import socket
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Annotated, Any, NamedTuple

import matplotlib
import mujoco
import numpy as np
import tyro
import viser

from lf2wb_jax import cli
from lf2wb_jax.recording import Recording, RecordingError, load_recording

# The env's camera looks along its +x with y left and z up; viser's frustums follow OpenCV
# (z forward, x right, y down). Columns: the OpenCV axes written in the env camera's frame.
_CAM_FROM_OPENCV = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
MAP_ERROR_SCALE = 0.3  # metres of |prediction - truth| drawn as full red
_TERRAIN_RGB = (196, 178, 150)
LIGHTING = ("environment", "simple")
_TRUTH_RGB = (235, 235, 235)
PROG = "python -m lf2wb_jax.viewer"


# ---------------------------------------------------------------------------------------------
# Geometry: primitive meshes and the terrain surface (pure NumPy).


def primitive_mesh(
    geom_type: int, size: np.ndarray, segments: int = 16
) -> tuple[np.ndarray, np.ndarray]:
    """Triangle mesh of a MuJoCo primitive in its geom frame: vertices [V, 3] metres, faces [F, 3].

    `size` is MuJoCo's geom_size (sphere r; capsule/cylinder r, half-length along z; ellipsoid
    and box half-extents). Faces wind counter-clockwise seen from outside.
    """
    size = np.asarray(size, np.float64)
    t = mujoco.mjtGeom
    if geom_type == t.mjGEOM_BOX:
        signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)])
        verts = signs * size
        faces = np.array(
            [[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
             [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]]
        )  # fmt: skip
        return _orient_outward(verts, faces)
    rings = max(segments // 2, 4)
    polar = np.linspace(-np.pi / 2, np.pi / 2, rings + 1)
    if geom_type in (t.mjGEOM_SPHERE, t.mjGEOM_ELLIPSOID):
        radii = size[:3] if geom_type == t.mjGEOM_ELLIPSOID else np.full(3, size[0])
        verts, faces = _lathe(np.cos(polar), np.sin(polar), segments)
        return _orient_outward(verts * radii, faces)
    r, h = size[0], size[1]
    if geom_type == t.mjGEOM_CAPSULE:
        # Two hemispheres whose equators are joined by the lathe's band: the cylinder part.
        lower, upper = polar[: rings // 2 + 1], polar[rings // 2 :]
        prof_r = np.concatenate([np.cos(lower), np.cos(upper)]) * r
        prof_z = np.concatenate([np.sin(lower) * r - h, np.sin(upper) * r + h])
        return _orient_outward(*_lathe(prof_r, prof_z, segments))
    if geom_type == t.mjGEOM_CYLINDER:
        return _orient_outward(*_lathe(np.array([0, r, r, 0]), np.array([-h, -h, h, h]), segments))
    raise ValueError(f"geom_type {geom_type} is not a drawable primitive")


def _lathe(prof_r: np.ndarray, prof_z: np.ndarray, segments: int) -> tuple[np.ndarray, np.ndarray]:
    """Surface of revolution about z of the profile (r_i, z_i), listed from bottom to top."""
    theta = np.linspace(0, 2 * np.pi, segments, endpoint=False)
    verts = np.stack(
        [
            prof_r[:, None] * np.cos(theta),
            prof_r[:, None] * np.sin(theta),
            np.broadcast_to(prof_z[:, None], (len(prof_z), segments)),
        ],
        axis=-1,
    ).reshape(-1, 3)
    i, j = np.meshgrid(np.arange(len(prof_r) - 1), np.arange(segments), indexing="ij")
    a, b = i * segments + j, i * segments + (j + 1) % segments
    c, d = a + segments, b + segments
    faces = np.concatenate([np.stack([a, b, d], -1), np.stack([a, d, c], -1)]).reshape(-1, 3)
    return verts, faces


def _orient_outward(verts: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Drop degenerate triangles and wind the rest outward (the shapes are convex about 0)."""
    v = verts[faces]
    normal = np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])
    area = np.linalg.norm(normal, axis=-1)
    faces = faces[area > 1e-12 * max(1.0, float(area.max()))]
    normal = normal[area > 1e-12 * max(1.0, float(area.max()))]
    inward = np.einsum("fi,fi->f", normal, verts[faces].mean(1)) < 0
    faces = np.where(inward[:, None], faces[:, ::-1], faces)
    return verts.astype(np.float32), faces.astype(np.int32)


def terrain_mesh(
    heights: np.ndarray, origin: np.ndarray, resolution: float
) -> tuple[np.ndarray, np.ndarray]:
    """Triangle mesh through the height samples [R, C] (row along y, column along x): the surface
    MuJoCo's heightfield collides with. Returns vertices [R*C, 3] world metres, faces [F, 3]."""
    rows, cols = heights.shape
    y, x = np.meshgrid(np.arange(rows), np.arange(cols), indexing="ij")
    verts = np.stack(
        [origin[0] + x * resolution, origin[1] + y * resolution, heights], axis=-1
    ).reshape(-1, 3)
    r, c = np.meshgrid(np.arange(rows - 1), np.arange(cols - 1), indexing="ij")
    v00 = r * cols + c
    v01, v10, v11 = v00 + 1, v00 + cols, v00 + cols + 1
    faces = np.concatenate([np.stack([v00, v01, v11], -1), np.stack([v00, v11, v10], -1)])
    return verts.astype(np.float32), faces.reshape(-1, 3).astype(np.int32)


# ---------------------------------------------------------------------------------------------
# One frame of the recording in the viewer's terms (pure NumPy, tested without a server).


class FrameView(NamedTuple):
    """What the scene shows at one frame (world frame, metres; colours uint8 RGB)."""

    body_pos: np.ndarray  # [B, 3]
    body_quat: np.ndarray  # [B, 4] wxyz
    camera_pos: np.ndarray  # [3]
    camera_wxyz: np.ndarray  # [4] OpenCV-convention camera->world, as viser's frustum wants
    depth_rgb: np.ndarray  # [H, W, 3]
    map_pos: np.ndarray  # [3] base position: the map's frame
    map_wxyz: np.ndarray  # [4] yaw-only rotation of the map's frame
    map_true_points: np.ndarray  # [HM*WM, 3] in the map frame
    map_pred_points: np.ndarray | None  # [HM*WM, 3] in the map frame
    map_pred_colors: np.ndarray | None  # [HM*WM, 3] coloured by |pred - true|
    map_rmse: float | None  # metres
    text: str  # Markdown: time, phase, rewards, termination


def frame_view(rec: Recording, t: int) -> FrameView:
    """The scene's content at frame t of the recording."""
    if not 0 <= t < rec.num_frames:
        raise IndexError(f"frame {t} is outside the recording's {rec.num_frames} frames")
    cam_rot = _quat_to_mat(rec.camera_quat[t]) @ _CAM_FROM_OPENCV
    yaw = float(rec.base_yaw[t])
    offsets = rec.map_offsets.reshape(-1, 2)
    true_pts = np.concatenate([offsets, rec.map_true[t].reshape(-1, 1)], axis=1)
    pred_pts = pred_colors = rmse = None
    if rec.map_pred is not None:
        pred_pts = np.concatenate([offsets, rec.map_pred[t].reshape(-1, 1)], axis=1)
        err = np.abs(rec.map_pred[t] - rec.map_true[t]).reshape(-1)
        pred_colors = colorize(err / MAP_ERROR_SCALE, "RdYlGn_r")
        rmse = float(np.sqrt(np.mean(err**2)))
    return FrameView(
        body_pos=rec.body_pos[t],
        body_quat=rec.body_quat[t],
        camera_pos=rec.camera_pos[t],
        camera_wxyz=_mat_to_quat(cam_rot),
        depth_rgb=colorize(1.0 - rec.depth[t] / rec.depth_max_range, "magma"),
        map_pos=rec.base_pos[t],
        map_wxyz=np.array([np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)]),
        map_true_points=true_pts.astype(np.float32),
        map_pred_points=None if pred_pts is None else pred_pts.astype(np.float32),
        map_pred_colors=pred_colors,
        map_rmse=rmse,
        text=frame_text(rec, t, rmse),
    )


def frame_text(rec: Recording, t: int, map_rmse: float | None = None) -> str:
    """Markdown status of frame t: time, command phase, reward terms, termination."""
    phase = "backward" if rec.phase[t] == 1 else "forward"
    lines = [
        f"**t = {t * rec.dt:.2f} s** (frame {t + 1}/{rec.num_frames}), command: **{phase}**",
        "",
    ]
    if map_rmse is not None:
        lines += [f"map RMSE: {map_rmse:.3f} m", ""]
    if rec.reward_names:
        lines += ["| reward term | value |", "|---|---:|"]
        lines += [
            f"| {name} | {rec.rewards[t, k]:+.4f} |" for k, name in enumerate(rec.reward_names)
        ]
        lines += [f"| **total** | **{rec.rewards[t].sum():+.4f}** |", ""]
    if rec.done_step < 0:
        lines.append("episode: did not end in this recording")
    elif t < rec.done_step:
        lines.append(f"episode: ends at t = {rec.done_step * rec.dt:.2f} s ({rec.termination})")
    else:
        lines.append(f"episode: **ended: {rec.termination}**")
    return "\n".join(lines)


def colorize(values: np.ndarray, cmap: str) -> np.ndarray:
    """uint8 RGB [..., 3] of values [...] in [0, 1] (clipped) through a matplotlib colormap."""
    lut = (matplotlib.colormaps[cmap](np.linspace(0, 1, 256))[:, :3] * 255).astype(np.uint8)
    return lut[np.clip(np.round(np.asarray(values) * 255), 0, 255).astype(np.int32)]


def _quat_to_mat(q: np.ndarray) -> np.ndarray:
    m = np.empty(9)
    mujoco.mju_quat2Mat(m, np.asarray(q, np.float64))
    return m.reshape(3, 3)


def _mat_to_quat(m: np.ndarray) -> np.ndarray:
    q = np.empty(4)
    mujoco.mju_mat2Quat(q, np.asarray(m, np.float64).reshape(-1))
    return q


# ---------------------------------------------------------------------------------------------
# The scene: handles created once, a frame shown by updating them atomically.


class RolloutScene:
    """A recording drawn in a viser server, with a timeline (play/pause, frame slider, speed)."""

    def __init__(
        self, server: viser.ViserServer, rec: Recording, lighting: str = "environment"
    ) -> None:
        if lighting not in LIGHTING:
            raise ValueError(f"lighting must be one of {LIGHTING}, got {lighting!r}")
        self.server, self.rec = server, rec
        self._lock = threading.Lock()
        self._frame = -1
        scene = server.scene
        scene.set_up_direction("+z")
        if lighting == "simple":
            # A software-rendered browser (no GPU) spends ~30 s prefiltering viser's HDR
            # environment map; two plain lights draw the first frame at once.
            scene.configure_environment_map(hdri=None)
            scene.add_light_ambient("/lights/ambient", intensity=1.2)
            scene.add_light_directional("/lights/sun", intensity=2.5, wxyz=(0.92, 0.2, -0.33, 0.0))
        verts, faces = terrain_mesh(rec.terrain_heights, rec.terrain_origin, rec.terrain_resolution)
        self.terrain = scene.add_mesh_simple(
            "/terrain", verts, faces, color=_TERRAIN_RGB, flat_shading=True, side="double"
        )
        self.bodies = [
            scene.add_frame(f"/robot/{_node(name)}", show_axes=False) for name in rec.body_names
        ]
        self.geoms = []
        for g in range(len(rec.geom_type)):
            gv, gf = primitive_mesh(int(rec.geom_type[g]), rec.geom_size[g])
            rgba = rec.geom_rgba[g]
            body = _node(rec.body_names[int(rec.geom_body[g])])
            self.geoms.append(
                scene.add_mesh_simple(
                    f"/robot/{body}/geom_{g}",
                    gv,
                    gf,
                    color=tuple(int(c) for c in np.round(rgba[:3] * 255)),
                    opacity=None if rgba[3] >= 1 else float(rgba[3]),
                    flat_shading=int(rec.geom_type[g]) == mujoco.mjtGeom.mjGEOM_BOX,
                    position=rec.geom_pos[g],
                    wxyz=rec.geom_quat[g],
                )
            )
        h, w = rec.depth.shape[1:]
        vfov = 2 * np.arctan(np.tan(rec.camera_hfov / 2) * h / w)
        view0 = frame_view(rec, 0)
        self.frustum = scene.add_camera_frustum(
            "/depth_camera", fov=float(vfov), aspect=w / h, scale=0.12, thickness=0.004,
            color=(40, 120, 255), image=view0.depth_rgb, format="png",
        )  # fmt: skip
        self.map_frame = scene.add_frame("/elevation_map", show_axes=False)
        self.map_true = scene.add_point_cloud(
            "/elevation_map/true", view0.map_true_points, colors=_TRUTH_RGB,
            point_size=0.025, point_shape="square",
        )  # fmt: skip
        self.map_pred = None
        if view0.map_pred_points is not None:
            self.map_pred = scene.add_point_cloud(
                "/elevation_map/predicted", view0.map_pred_points, colors=view0.map_pred_colors,
                point_size=0.045, point_shape="circle",
            )  # fmt: skip
        self._build_gui(view0)
        base0 = rec.base_pos[0].astype(np.float64)
        server.initial_camera.position = tuple(base0 + np.array([-1.5, -3.0, 1.6]))
        server.initial_camera.look_at = tuple(base0)
        self.show(0)

    def _build_gui(self, view0: FrameView) -> None:
        gui, rec = self.server.gui, self.rec
        with gui.add_folder("Timeline"):
            self.play_button = gui.add_button("Play", icon=viser.Icon.PLAYER_PLAY)
            self.frame_slider = gui.add_slider(
                "Frame", min=0, max=max(rec.num_frames - 1, 1), step=1, initial_value=0,
                disabled=rec.num_frames == 1,
            )  # fmt: skip
            self.speed = gui.add_slider("Speed", min=0.1, max=4.0, step=0.1, initial_value=1.0)
            self.follow = gui.add_checkbox("Follow robot", initial_value=True)
        with gui.add_folder("Step"):
            self.status = gui.add_markdown(view0.text)
        with gui.add_folder("Depth camera"):
            self.depth_image = gui.add_image(_upscale(view0.depth_rgb), label="depth", format="png")
        with gui.add_folder("Elevation map"):
            gui.add_markdown(
                "white squares: true map; circles: the estimator's prediction, green = accurate, "
                f"red = off by {MAP_ERROR_SCALE:.1f} m or more"
                if rec.map_pred is not None
                else "white squares: true map (this recording has no prediction)"
            )
        self.playing = False

        @self.play_button.on_click
        def _(_: viser.GuiEvent) -> None:
            self.playing = not self.playing
            self.play_button.label = "Pause" if self.playing else "Play"
            self.play_button.icon = (
                viser.Icon.PLAYER_PAUSE if self.playing else viser.Icon.PLAYER_PLAY
            )

        @self.frame_slider.on_update
        def _(_: viser.GuiEvent) -> None:
            self._apply(int(self.frame_slider.value))

    @property
    def num_frames(self) -> int:
        """Frames in the timeline."""
        return self.rec.num_frames

    @property
    def frame(self) -> int:
        """The frame shown now."""
        return self._frame

    def show(self, t: int) -> None:
        """Show frame t (and move the slider there)."""
        if int(self.frame_slider.value) != t:
            self.frame_slider.value = t  # its callback applies the frame
        else:
            self._apply(t)

    def _apply(self, t: int) -> None:
        """Update every handle to frame t inside one `server.atomic()` block."""
        view = frame_view(self.rec, t)
        with self._lock, self.server.atomic():
            for handle, pos, quat in zip(self.bodies, view.body_pos, view.body_quat, strict=True):
                handle.position, handle.wxyz = pos, quat
            self.frustum.position, self.frustum.wxyz = view.camera_pos, view.camera_wxyz
            self.frustum.image = view.depth_rgb
            self.map_frame.position, self.map_frame.wxyz = view.map_pos, view.map_wxyz
            self.map_true.points = view.map_true_points
            if self.map_pred is not None:
                self.map_pred.points = view.map_pred_points
                self.map_pred.colors = view.map_pred_colors
            self.depth_image.image = _upscale(view.depth_rgb)
            self.status.content = view.text
            if self.follow.value:
                for client in self.server.get_clients().values():
                    # Keep each user's view offset but centre it on the robot (viser moves
                    # look_at together with the position, so this also sets look_at = base).
                    cam = client.camera
                    cam.position = view.map_pos + (cam.position - cam.look_at)
            self._frame = t

    def run(self, stop: threading.Event | None = None, max_fps: float = 30.0) -> None:
        """Drive playback until `stop` is set (or forever): advance frames while playing."""
        stop = stop or threading.Event()
        carry, last = 0.0, time.monotonic()
        while not stop.wait(1.0 / max_fps):
            now = time.monotonic()
            if self.playing and self.num_frames > 1:
                carry += (now - last) * float(self.speed.value) / self.rec.dt
                step, carry = int(carry), carry - int(carry)
                if step:
                    self.show((self.frame + step) % self.num_frames)
            else:
                carry = 0.0
            last = now


def _upscale(image: np.ndarray, min_width: int = 256) -> np.ndarray:
    """Nearest-neighbour enlargement so a 64-pixel depth image is not blurred by the browser."""
    k = max(1, -(-min_width // image.shape[1]))
    return np.repeat(np.repeat(image, k, axis=0), k, axis=1)


def _node(name: str) -> str:
    return name.replace("/", "_") or "unnamed"


# ---------------------------------------------------------------------------------------------
# Serving and exporting.


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port on `host` that nothing listens on now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


DEFAULT_HOST = "127.0.0.1"  # loopback: only this machine can connect unless --host says otherwise


def is_loopback(host: str) -> bool:
    """Whether binding `host` (an IP address or name) accepts connections from this machine only."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def address_lines(host: str, port: int) -> list[str]:
    """What `serve` prints: the URL to open, and how to reach it from elsewhere (or that it can)."""
    if is_loopback(host):
        return [
            f"lf2wb_jax viewer: http://{host}:{port}",
            f"  bound to {host}: only this machine can open it. From another machine: "
            f"ssh -L {port}:localhost:{port} THIS_HOST, or restart with --host 0.0.0.0 to expose "
            "it to every network this machine is on (anyone who can reach the port can watch).",
        ]
    shown = socket.gethostname() if host in ("0.0.0.0", "::") else host
    return [
        f"lf2wb_jax viewer: http://{shown}:{port}",
        f"  bound to {host}: exposed to the network, anyone who can reach port {port} can watch "
        f"(--host {DEFAULT_HOST}, the default, keeps it to this machine).",
    ]


def serve(
    rec: Recording, host: str = DEFAULT_HOST, port: int = 8080, lighting: str = "environment"
) -> tuple[viser.ViserServer, RolloutScene]:
    """Start a viser server on host:port showing `rec`; returns (server, scene). Prints the address."""
    server = viser.ViserServer(host=host, port=port, label="lf2wb_jax rollout", verbose=False)
    scene = RolloutScene(server, rec, lighting)
    lines = address_lines(host, server.get_port())
    lines[0] += f"  ({rec.num_frames} frames; Ctrl-C stops it)"
    print("\n".join(lines), flush=True)
    return server, scene


def export(rec: Recording, path: str | Path, stride: int = 1) -> Path:
    """Write the whole timeline as a `.viser` recording or a standalone `.html` page.

    The export holds the 3D scene only (viser serialises no GUI): the depth image stays visible
    on the camera frustum, the text panel does not. Playback time follows `rec.dt`.
    """
    path = Path(path)
    if path.suffix not in (".viser", ".html"):
        raise ValueError(f"export path must end in .viser or .html, got {path}")
    if stride < 1:
        raise ValueError(f"stride must be >= 1, got {stride}")
    # A private server that nobody connects to: viser prints its address banner (and a stop
    # line) whatever `verbose` says, which would read as a live server after `--no-serve`.
    with contextlib.redirect_stdout(io.StringIO()):
        server = viser.ViserServer(host="127.0.0.1", port=free_port(), verbose=False)
    try:
        scene = RolloutScene(server, rec)
        serializer = server.get_scene_serializer()
        for t in range(0, rec.num_frames, stride):
            scene.show(t)
            serializer.insert_sleep(stride * rec.dt)
        path.parent.mkdir(parents=True, exist_ok=True)
        if path.suffix == ".html":
            path.write_text(serializer.as_html())
        else:
            path.write_bytes(serializer.serialize())
    finally:
        with contextlib.redirect_stdout(io.StringIO()):
            server.stop()
    return path


# Headless Chromium with software WebGL (no GPU needed), as the viewer's browser test runs it.
CHROMIUM_ARGS = (
    "--headless", "--no-sandbox", "--disable-gpu", "--use-angle=swiftshader",
    "--enable-unsafe-swiftshader", "--disable-background-networking",
    "--disable-component-update", "--no-first-run",
)  # fmt: skip


def find_chromium() -> str:
    """The path of a Chromium executable (Debian's `chromium`), or a RuntimeError naming the fix
    (also when playwright, which drives it, is not installed)."""
    import importlib.util
    import shutil

    path = shutil.which("chromium") or shutil.which("chromium-browser")
    if path is None or importlib.util.find_spec("playwright") is None:
        raise RuntimeError(
            "screenshots need Chromium: apt-get install chromium (and playwright, in the test "
            'extra: pip install -e ".[test]")'
        )
    return path


@contextlib.contextmanager
def browser_page(
    rec: Recording, size: tuple[int, int] = (1280, 720), timeout_s: float = 120.0
) -> Iterator[tuple[Any, RolloutScene, dict[str, int]]]:
    """A headless Chromium page of `size` = (width, height) pixels showing `rec` from a private
    server, loaded and connected: yields (playwright page, scene, view), view the 3D view's box
    {x, y, width, height} in page pixels (left of the GUI panel, below the software-WebGL toast)."""
    chromium = find_chromium()
    from playwright.sync_api import sync_playwright

    with contextlib.redirect_stdout(io.StringIO()):  # no address banner for a private server
        server, scene = serve(rec, "127.0.0.1", free_port(), lighting="simple")
    try:
        with sync_playwright() as pw:
            browser = pw.chromium.launch(executable_path=chromium, args=list(CHROMIUM_ARGS))
            try:
                page = browser.new_page(viewport={"width": size[0], "height": size[1]})
                page.set_default_timeout(timeout_s * 1000)
                page.goto(f"http://127.0.0.1:{server.get_port()}")
                page.locator("canvas").first.wait_for()
                # Loaded: the GUI was built from the server's messages and the client is known.
                page.get_by_text("Frame", exact=True).wait_for()
                deadline = time.monotonic() + timeout_s
                while not server.get_clients() and time.monotonic() < deadline:
                    time.sleep(0.1)
                panel = page.get_by_text("Timeline", exact=True).bounding_box()
                if not server.get_clients() or panel is None:
                    raise RuntimeError(
                        f"screenshots: the browser did not connect to the viewer within "
                        f"{timeout_s:g} s (timeout_s)"
                    )
                top = 160  # below the "software WebGL" toast
                yield page, scene, {"x": 0, "y": top, "width": int(panel["x"]) - 20,
                                    "height": size[1] - top}  # fmt: skip
            finally:
                browser.close()
    finally:
        with contextlib.redirect_stdout(io.StringIO()):
            server.stop()


def screenshots(
    rec: Recording,
    frames: tuple[int, ...],
    out_dir: str | Path,
    size: tuple[int, int] = (1280, 720),
    timeout_s: float = 120.0,
) -> list[Path]:
    """PNGs of the 3D view at `frames` (out_dir/frame_NNNN.png, `size` = (width, height) pixels),
    drawn by headless Chromium from a private server, the camera following the robot."""
    bad = [t for t in frames if not 0 <= t < rec.num_frames]
    if not frames or bad:
        raise ValueError(f"frames must be in [0, {rec.num_frames}) and not empty, got {frames}")
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = []
    with browser_page(rec, size, timeout_s) as (page, scene, view):
        for t in frames:
            scene.show(t)
            time.sleep(2.0)  # the frame's messages reach the browser and are drawn
            paths.append(out_dir / f"frame_{t:04d}.png")
            page.screenshot(path=str(paths[-1]), clip=view)
    return paths


# ---------------------------------------------------------------------------------------------
# Command line.


@dataclasses.dataclass(frozen=True)
class ViewerArgs:
    """Serve a rollout in the browser: a checkpoint's policy, a saved recording or a scripted walk."""

    run_dir: Annotated[Path | None, tyro.conf.Positional, tyro.conf.arg(metavar="[RUN_DIR]")] = None
    """Training run directory whose latest checkpoint's policy is rolled out (none: a scripted walk)."""
    replay: Path | None = None
    """Serve this saved recording (.npz) instead of rolling anything out."""
    record: Path | None = None
    """Save the rollout to this .npz file (replay it later with --replay)."""
    export: Path | None = None
    """Also write the timeline as a .viser recording or a standalone .html page."""
    protocol: str = "P1"
    """Evaluation protocol (P1..P5: forward/backward durations)."""
    delta: float = 0.4
    """Terrain difficulty in [0, 1]."""
    terrain_type: str = "mixed"
    """Lane type (envs.terrain.TERRAIN_TYPES: flat, steps, stairs, gaps, mixed, offset_gaps)."""
    seed: int = 0
    """Seed of the lane and of the episode (randomised physics, start pose)."""
    host: str = DEFAULT_HOST
    """Interface to bind: 127.0.0.1 lets only this machine connect; 0.0.0.0 exposes it to the network."""
    port: int = 8080
    """TCP port to serve on (viser's default 8080)."""
    lighting: str = "environment"
    """'environment' (viser's HDR map) or 'simple' (two lights: fast in a browser without GPU)."""
    screenshot: Path | None = None
    """Write PNGs of the 3D view at --frames into this directory (headless Chromium)."""
    frames: tuple[int, ...] = (0,)
    """Frames (control steps) that --screenshot draws."""
    no_serve: Annotated[bool, tyro.conf.FlagCreatePairsOff] = False
    """Write --record/--export/--screenshot and exit without serving."""

    def __post_init__(self) -> None:
        if self.replay is not None and self.run_dir is not None:
            raise ValueError(f"replay={self.replay} and run_dir={self.run_dir}: give one, not both")
        if not 0.0 <= self.delta <= 1.0:
            raise ValueError(f"delta must be in [0, 1], got {self.delta}")
        if not self.host:
            raise ValueError("host must be an interface address such as 127.0.0.1, got ''")
        if not 0 < self.port < 65536:
            raise ValueError(f"port must be in 1..65535, got {self.port}")
        if self.lighting not in LIGHTING:
            raise ValueError(f"lighting must be one of {LIGHTING}, got {self.lighting!r}")
        if self.export is not None and self.export.suffix not in (".viser", ".html"):
            raise ValueError(f"export must end in .viser or .html, got {self.export}")
        if self.no_serve and self.record is None and self.export is None and not self.screenshot:
            raise ValueError(
                "no_serve=True needs --record, --export or --screenshot, or there is nothing to do"
            )
        if any(t < 0 for t in self.frames) or not self.frames:
            raise ValueError(f"frames must be control steps >= 0, got {self.frames}")
        if self.screenshot is None and self.frames != (0,):
            raise ValueError(f"frames={self.frames} without --screenshot: nothing draws them")
        if self.screenshot is not None:  # before a minute of compiling the rollout
            try:
                find_chromium()
            except RuntimeError as err:
                raise ValueError(f"screenshot={self.screenshot}: {err}") from None
        if self.replay is None:  # checked here, not after a minute of compiling the rollout
            from envs.terrain import TERRAIN_TYPES  # needs JAX, which a replay does not
            from lf2wb_jax.protocols import get_protocols

            get_protocols([self.protocol])
            if self.terrain_type not in TERRAIN_TYPES:
                raise ValueError(
                    f"terrain_type must be one of {TERRAIN_TYPES}, got {self.terrain_type!r}"
                )


def make_recording(args: ViewerArgs) -> Recording:
    """The recording the arguments ask for: loaded, rolled out from a checkpoint, or scripted."""
    if args.replay is not None:
        return load_recording(args.replay)
    from lf2wb_jax import recording  # rolling out needs JAX and the env; replaying does not

    if args.run_dir is not None:
        return recording.record_policy(
            args.run_dir, args.protocol, args.delta, args.seed, args.terrain_type
        )
    return recording.record_scripted(args.protocol, args.delta, args.seed, args.terrain_type)


def _cli_recording(args: ViewerArgs) -> Recording:
    """`make_recording` at the command line's edge: a recording or checkpoint that cannot be
    loaded is one line on stderr and exit code 2."""
    if args.replay is not None:
        try:
            return load_recording(args.replay)
        except RecordingError as err:
            cli.fail("viewer", str(err))
    from lf2wb_jax.jax_setup import enable_compilation_cache

    enable_compilation_cache()  # a second look at the same run compiles nothing
    if args.run_dir is None:
        return make_recording(args)
    from lf2wb_jax import recording

    policy = cli.load_policy_or_exit("viewer", args.run_dir)
    return recording.record_loaded_policy(
        policy, args.protocol, args.delta, args.seed, args.terrain_type, run_dir=args.run_dir
    )


def main(args: ViewerArgs) -> None:
    """Build or load the recording, save/export it if asked, and serve it until Ctrl-C."""
    if args.replay is None:
        where = args.run_dir or "the scripted walk"
        print(
            f"viewer: rolling out {args.protocol} at delta {args.delta} on {args.terrain_type} "
            f"lanes ({where}); the first rollout compiles (about a minute on a CPU; cached after)",
            flush=True,
        )
    rec = _cli_recording(args)
    if args.record is not None:
        print(f"recording saved to {rec.save(args.record)}")
    if args.export is not None:
        print(f"exported to {export(rec, args.export)}")
    if args.screenshot is not None:
        try:
            paths = screenshots(rec, args.frames, args.screenshot)
        except ValueError as err:  # a frame past the rollout's end, known only now
            cli.fail("viewer", f"--frames: {err}")
        for path in paths:
            print(f"screenshot: {path}")
    if args.no_serve:
        return
    server, scene = serve(rec, args.host, args.port, args.lighting)
    try:
        scene.run()
    except KeyboardInterrupt:
        pass
    finally:
        server.stop()


if __name__ == "__main__":
    main(tyro.cli(ViewerArgs, prog=PROG))
