"""The rollout recording format: round trip, CPU kinematics against NumPy, clear errors for bad files."""

from __future__ import annotations

import dataclasses
import json
import xml.etree.ElementTree as ET
import zipfile

import mujoco
import numpy as np
import pytest

from envs.constants import XML_PATH
from lf2wb_jax import recording as rec_lib
from lf2wb_jax.recording import Recording, RecordingError, load_recording, recording_from_arrays


def _rot_z(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


def _rot_y(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def _quat_to_mat(q: np.ndarray) -> np.ndarray:
    w, x, y, z = q / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def synthetic_recording(num_frames: int = 12, with_pred: bool = True, seed: int = 0) -> Recording:
    """A small recording with the real Lite3 bodies: the torso walks +x then back over a step."""
    model = mujoco.MjModel.from_xml_path(str(XML_PATH))
    rng = np.random.default_rng(seed)
    t = np.arange(num_frames)
    half = num_frames // 2
    x = np.where(t < half, 0.05 * t, 0.05 * (2 * half - t))
    qpos = np.tile(model.qpos0, (num_frames, 1))
    qpos[:, 0], qpos[:, 1], qpos[:, 2] = x, 0.0, 0.35
    yaw = 0.1 * np.sin(t / 3.0)
    qpos[:, 3], qpos[:, 6] = np.cos(yaw / 2), np.sin(yaw / 2)
    qpos[:, 7:] = np.array([0.0, -0.65, 1.3] * 4) + 0.3 * np.sin(t[:, None] / 2.0 + np.arange(12))
    pos, quat = rec_lib.body_poses(model, qpos)
    res = 0.05
    heights = np.zeros((30, 60), np.float32)
    heights[:, 35:] = 0.15  # a step 1.75 m - 0.5 m = 1.25 m ahead of the start
    origin = np.array([-0.5, -0.75], np.float32)
    hm, wm = 5, 3
    gx, gy = np.meshgrid(np.linspace(-0.4, 0.4, hm), np.linspace(-0.2, 0.2, wm), indexing="ij")
    offsets = np.stack([gx, gy], -1).astype(np.float32)
    map_true = np.zeros((num_frames, hm, wm), np.float32) - 0.35
    phase = (t >= half).astype(np.int32)
    noise = (
        rng.normal(size=map_true.shape).astype(np.float32) * 0.02 * (1 + 3 * phase[:, None, None])
    )
    cam_quat = quat[:, 0]
    depth = rng.uniform(0.3, 2.0, size=(num_frames, 6, 8)).astype(np.float32)
    depth[:, :, :4] = 2.0 * (t[:, None, None] % 2)  # left half flips near/far frame to frame
    return Recording(
        dt=0.02,
        terrain_heights=heights,
        terrain_origin=origin,
        terrain_resolution=res,
        body_names=rec_lib.body_names(model),
        body_pos=pos,
        body_quat=quat,
        **rec_lib.geom_table(model),
        base_pos=pos[:, 0],
        base_yaw=yaw.astype(np.float32),
        camera_pos=pos[:, 0] + np.array([0.27, 0, 0.03], np.float32),
        camera_quat=cam_quat,
        camera_hfov=np.deg2rad(87.0),
        depth=depth,
        depth_max_range=2.0,
        map_offsets=offsets,
        map_true=map_true,
        map_pred=map_true + noise if with_pred else None,
        phase=phase,
        reward_names=("tracking", "torque"),
        rewards=np.stack([np.cos(t), -0.01 * t], -1).astype(np.float32),
        done_step=num_frames - 1,
        termination="timeout",
        metadata={"source": "synthetic", "delta": 0.4},
    )


@pytest.fixture(scope="module")
def rec() -> Recording:
    return synthetic_recording()


def test_round_trip_keeps_every_field(rec, tmp_path):
    path = rec.save(tmp_path / "ep")  # the .npz suffix is added
    assert path.name == "ep.npz" and path.is_file()
    back = load_recording(path)
    for name, a in rec.to_arrays().items():
        np.testing.assert_array_equal(back.to_arrays()[name], a, err_msg=name)
    assert back.body_names == rec.body_names and back.metadata == {
        "source": "synthetic",
        "delta": 0.4,
    }
    assert back.num_frames == 12 and back.num_bodies == 17 and back.termination == "timeout"
    no_pred = synthetic_recording(with_pred=False)
    assert load_recording(no_pred.save(tmp_path / "np.npz")).map_pred is None


def test_body_poses_match_numpy_forward_kinematics():
    xml = """<mujoco><worldbody>
      <body name="a" pos="0 0 1"><joint name="j0" type="hinge" axis="0 0 1"/>
        <geom type="sphere" size="0.1"/>
        <body name="b" pos="0.5 0 0"><joint name="j1" type="hinge" axis="0 1 0"/>
          <geom type="box" size="0.1 0.1 0.1" pos="0.2 0 0"/></body></body>
    </worldbody></mujoco>"""
    model = mujoco.MjModel.from_xml_string(xml)
    qpos = np.array([[0.0, 0.0], [0.7, -0.4], [-2.0, 1.1]])
    pos, quat = rec_lib.body_poses(model, qpos)
    assert rec_lib.body_names(model) == ("a", "b")
    for t, (q0, q1) in enumerate(qpos):
        r_a, r_b = _rot_z(q0), _rot_z(q0) @ _rot_y(q1)
        np.testing.assert_allclose(pos[t, 0], [0, 0, 1], atol=1e-6)
        np.testing.assert_allclose(pos[t, 1], np.array([0, 0, 1]) + r_a @ [0.5, 0, 0], atol=1e-6)
        np.testing.assert_allclose(_quat_to_mat(quat[t, 0]), r_a, atol=1e-6)
        np.testing.assert_allclose(_quat_to_mat(quat[t, 1]), r_b, atol=1e-6)
    with pytest.raises(ValueError, match="nq=2"):
        rec_lib.body_poses(model, np.zeros((3, 5)))


def test_lite3_torso_pose_is_its_free_joint(rec):
    model = mujoco.MjModel.from_xml_path(str(XML_PATH))
    qpos = np.tile(model.qpos0, (2, 1))
    qpos[1, :7] = [1.0, -2.0, 0.4, np.cos(0.3), 0.0, 0.0, np.sin(0.3)]
    pos, quat = rec_lib.body_poses(model, qpos)
    np.testing.assert_allclose(pos[1, 0], qpos[1, :3], atol=1e-6)
    np.testing.assert_allclose(quat[1, 0], qpos[1, 3:7], atol=1e-6)
    np.testing.assert_allclose(rec_lib.yaw_from_quat(quat[1, 0]), 0.6, atol=1e-6)


def test_geom_table_keeps_the_opaque_primitives_of_the_mjcf():
    model = mujoco.MjModel.from_xml_path(str(XML_PATH))
    table = rec_lib.geom_table(model)
    # Independent count from the XML text: the visual geoms and the (opaque) foot spheres.
    root = ET.parse(XML_PATH).getroot()
    expected = sum(
        g.get("class") in ("visual", "foot") for g in root.find("worldbody").iter("geom")
    )
    assert len(table["geom_type"]) == expected > 0
    assert set(table["geom_type"].tolist()) <= set(rec_lib.DRAWABLE_GEOM_TYPES)
    assert np.all(table["geom_rgba"][:, 3] >= 0.99)
    torso = [i for i, b in enumerate(table["geom_body"]) if b == 0]
    np.testing.assert_allclose(table["geom_size"][torso[0]], [0.25, 0.05, 0.06])  # torso_vis
    every = rec_lib.geom_table(model, min_alpha=0.0)
    assert len(every["geom_type"]) > expected  # the translucent collision proxies
    only_feet = rec_lib.geom_table(model, groups=(3,))
    assert len(only_feet["geom_type"]) == 4


def test_crop_terrain_keeps_world_positions():
    rng = np.random.default_rng(1)
    heights = rng.normal(size=(40, 100)).astype(np.float32)
    origin, res = np.array([-3.0, -1.0], np.float32), 0.1
    xy = np.array([[1.0, 0.5], [2.0, 0.8]])
    h, o = rec_lib.crop_terrain(heights, origin, res, xy, margin=0.5)
    assert o[0] <= 0.5 and o[0] + (h.shape[1] - 1) * res >= 2.5
    r, c = 7, 9  # a cropped sample sits where the same world point sits in the full grid
    world = o + res * np.array([c, r])
    full_c, full_r = np.round((world - origin) / res).astype(int)
    assert h[r, c] == heights[full_r, full_c]
    with pytest.raises(ValueError, match="does not overlap"):
        rec_lib.crop_terrain(heights, origin, res, np.array([[100.0, 100.0]]), margin=0.5)


def _arrays(rec: Recording) -> dict[str, np.ndarray]:
    return rec.to_arrays()


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (lambda a: a.pop("body_quat"), r"missing fields \['body_quat'\]"),
        (lambda a: a.update(format_version=np.asarray(99)), "format_version 99 is not supported"),
        (
            lambda a: a.update(format=np.asarray("something.else")),
            "not an lf2wb_jax.recording file",
        ),
        (
            lambda a: a.update(body_pos=a["body_pos"][:-1]),
            r"'body_quat' has shape \(12, 17, 4\), expected \(T=11, B=17, 4\); T=11 comes from 'body_pos'",
        ),
        (lambda a: a.update(depth=a["depth"][..., 0]), "'depth' has shape"),
        (lambda a: a["map_true"].__setitem__((0, 0, 0), np.nan), "'map_true' holds non-finite"),
        (
            lambda a: a.update(body_quat=a["body_quat"] * 2),
            "'body_quat' holds non-unit quaternions",
        ),
        (lambda a: a.update(phase=a["phase"] + 1), "phase must be 0"),
        (lambda a: a.update(geom_body=a["geom_body"] + 100), "geom_body indices"),
        (lambda a: a.update(termination=np.asarray("")), "termination must be given"),
        (lambda a: a.update(metadata=np.asarray("[1, 2]")), "metadata must be a JSON object"),
        (lambda a: a.update(body_names=np.arange(17)), "'body_names' must hold strings"),
        (lambda a: a.update(extra=np.zeros(3)), r"unknown fields \['extra'\]"),
        (lambda a: a.update(dt=np.asarray(0.0)), "'dt' must be > 0"),
    ],
)
def test_bad_arrays_give_a_clear_error(rec, tmp_path, edit, message):
    arrays = _arrays(rec)
    edit(arrays)
    path = tmp_path / "bad.npz"
    np.savez(path, **arrays)
    with pytest.raises(RecordingError, match=message) as info:
        load_recording(path)
    assert str(path) in str(info.value)  # the error names the file


def test_unreadable_files_give_a_clear_error(tmp_path):
    with pytest.raises(RecordingError, match="no such recording file"):
        load_recording(tmp_path / "missing.npz")
    text = tmp_path / "notes.npz"
    text.write_text("not a zip")
    with pytest.raises(RecordingError, match="not a readable .npz"):
        load_recording(text)
    truncated = tmp_path / "cut.npz"
    synthetic_recording().save(truncated)
    truncated.write_bytes(truncated.read_bytes()[:200])
    with pytest.raises(RecordingError, match="not a readable .npz"):
        load_recording(truncated)
    pickled = tmp_path / "pickled.npz"
    np.savez(pickled, format=np.array([{"a": 1}], dtype=object))  # needs pickle to read
    with pytest.raises(RecordingError, match="not a readable .npz"):
        load_recording(pickled)
    assert zipfile.is_zipfile(pickled)


def test_constructor_validates_and_metadata_must_be_json(rec):
    arrays = _arrays(rec)
    arrays.pop("format"), arrays.pop("format_version")
    kwargs = {k: rec_lib._from_array(k, v) for k, v in arrays.items()}
    with pytest.raises(RecordingError, match="done_step must be -1"):
        Recording(**{**kwargs, "done_step": 12})
    with pytest.raises(TypeError, match="not JSON-serialisable"):
        Recording(**{**kwargs, "metadata": {"f": object()}})
    assert json.loads(str(rec.to_arrays()["metadata"]))["source"] == "synthetic"
    with pytest.raises(RecordingError, match="not an lf2wb_jax.recording"):
        recording_from_arrays(arrays)


def test_protocol_env_is_built_as_evaluation_builds_it(tiny_run_dir):
    """The viewer's protocol env for a tiny-preset run: its 8 m training lanes are too short for
    any of P1-P5, so the lane is lengthened exactly as evaluation does (one shared function)."""
    from envs.terrain import check_lane_fits
    from lf2wb_jax import evaluate, protocols, train

    env_cfg = train.load_policy(tiny_run_dir).config.env
    assert env_cfg.terrain.lane_length == 8.0
    for proto in protocols.get_protocols(None):
        env = rec_lib.protocol_env(env_cfg, proto, 0.4, "mixed", 3)
        terrain = env.cfg.terrain
        check_lane_fits(terrain, proto.forward_s, env_cfg.command.forward_speed[1])
        assert (terrain.num_levels, terrain.terrain_types, terrain.level_deltas) == (
            1,
            ("mixed",),
            (0.4,),
        )
        assert (env.cfg.command.t_forward, env.cfg.command.t_backward) == (
            proto.forward_s,
            proto.backward_s,
        )
        cfg = evaluate.EvalConfig(deltas=(0.4,), lanes_per_delta=1, terrain_types=("mixed",))
        ev = evaluate.eval_env_config(env_cfg, proto, dataclasses.replace(cfg, seed=3))
        assert ev == env.cfg


def test_scripted_recording_follows_the_protocol_schedule():
    """The viewer's scripted walk: forward for the protocol's forward time, then back."""
    from lf2wb_jax.protocols import Protocol

    proto = Protocol("T", 1.0, 0.6)
    sched = proto.schedule()
    rec = rec_lib.record_scripted(proto, delta=0.2, terrain_type="flat")
    x = np.asarray(rec.base_pos)[:, 0]
    assert x.shape[0] == sched.total_steps  # 50 + 30 steps, not forward_steps long
    v = np.diff(x)
    assert np.all(v[: sched.forward_steps - 1] > 0)  # forward during the forward phase...
    # ...accelerating until the switch (the scripted speed follows its command with a lag)...
    assert abs(int(np.argmax(v)) - sched.forward_steps) <= 2
    assert v[-1] < 0 and x[-1] < x.max() - 0.02  # ...then backward
