"""Viewer pipeline timings: recording a rollout (scripted walk and the MJX env), saving/loading the
.npz, showing frames in a viser server (no browser) and exporting a .viser file.

    python benchmarks/viewer_bench.py --size tiny --out viewer_tiny.md   # CPU check, < 1 min
    python benchmarks/viewer_bench.py --size full --out viewer_full.md   # P1 on the paper env
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import jax
import jax.numpy as jnp

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from benchmarks._report import emit  # noqa: E402


def _timed(fn):
    t0 = time.perf_counter()
    out = fn()
    return out, time.perf_counter() - t0


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--size", choices=("tiny", "full"), default="tiny")
    parser.add_argument("--out", type=Path, default=None, help="also write the table here")
    parser.add_argument(
        "--env",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="also roll out the MJX env (default: on for full; on CPU its compile takes minutes)",
    )
    args = parser.parse_args()

    import viser

    from lf2wb_jax.jax_setup import enable_compilation_cache

    enable_compilation_cache()

    from envs import registry
    from envs import terrain as terrain_lib
    from lf2wb_jax import recording, scripted, viewer
    from lf2wb_jax.protocols import PROTOCOLS, Protocol

    tiny = args.size == "tiny"
    proto = Protocol("T", 1.0, 1.0) if tiny else PROTOCOLS["P1"]
    rows = []

    s_cfg = scripted.tiny_config() if tiny else scripted.ScriptedConfig()
    t_cfg = terrain_lib.tiny_config() if tiny else terrain_lib.TerrainConfig()
    rec, dt = _timed(lambda: recording.record_scripted(proto, 0.4, 0, "mixed", s_cfg, t_cfg))
    rows.append(
        (
            "record_scripted (compile + run + CPU kinematics)",
            f"{dt:.2f} s",
            f"{rec.num_frames} frames",
        )
    )

    if args.env if args.env is not None else not tiny:
        env_cfg = registry.tiny_config() if tiny else registry.default_config()
        env = recording.protocol_env(env_cfg, proto, 0.4, "mixed", 0)
        zero = lambda s, obs, reset: (s, jnp.zeros(env.action_size), None)  # noqa: E731
        steps = proto.schedule(env.dt).total_steps
        rollout = recording.make_env_rollout(env, zero, steps)
        key = jax.random.key(0)
        frames, dt_first = _timed(lambda: jax.block_until_ready(rollout(key, ())))
        _, dt_run = _timed(lambda: jax.block_until_ready(rollout(key, ())))
        env_rec, dt_rec = _timed(lambda: recording.recording_from_frames(env, frames))
        rows.append(
            ("env rollout, zero actions: compile + run", f"{dt_first:.2f} s", f"{steps} steps")
        )
        rows.append(
            ("env rollout, zero actions: run", f"{dt_run:.2f} s", f"{steps / dt_run:.0f} steps/s")
        )
        rows.append(
            (
                "recording_from_frames (CPU kinematics)",
                f"{dt_rec:.2f} s",
                f"{env_rec.num_frames} frames ({env_rec.termination or 'no end'})",
            )
        )

    with tempfile.TemporaryDirectory() as tmp:
        path, dt_save = _timed(lambda: rec.save(Path(tmp) / "rec.npz"))
        _, dt_load = _timed(lambda: recording.load_recording(path))
        rows.append(
            (
                "save / load .npz",
                f"{dt_save:.2f} / {dt_load:.2f} s",
                f"{path.stat().st_size / 1e6:.1f} MB",
            )
        )
        server = viser.ViserServer(host="127.0.0.1", port=viewer.free_port(), verbose=False)
        try:
            scene, dt_build = _timed(lambda: viewer.RolloutScene(server, rec))
            n = min(rec.num_frames, 200)
            _, dt_show = _timed(lambda: [scene.show(t) for t in range(n)])
        finally:
            server.stop()
        rows.append(
            (
                "build scene",
                f"{dt_build:.2f} s",
                f"{len(scene.bodies)} bodies, {len(scene.geoms)} geoms",
            )
        )
        rows.append(
            (
                "show frame (server side, no browser)",
                f"{1e3 * dt_show / n:.1f} ms",
                f"{n / dt_show:.0f} frames/s",
            )
        )
        out, dt_exp = _timed(lambda: viewer.export(rec, Path(tmp) / "rec.viser"))
        rows.append(("export .viser", f"{dt_exp:.2f} s", f"{out.stat().st_size / 1e6:.1f} MB"))

    device = jax.devices()[0].device_kind
    lines = [
        f"Viewer pipeline, size={args.size}, protocol {proto.label}, device: {device}",
        "",
        "| stage | time | notes |",
        "|---|---:|---|",
        *[f"| {a} | {b} | {c} |" for a, b, c in rows],
    ]
    table = "\n".join(lines)
    emit(table, args.out)


if __name__ == "__main__":
    main()
