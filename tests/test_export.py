"""Deployment export: the artifact agrees with the JAX policy step by step, its JSON describes it,
and bad requests fail clearly.

The policy is a real tiny checkpoint (orbax, written through `lf2wb_jax.checkpoint.save` with the
tiny preset's config, loaded back by `train.load_policy`), with random weights of unit-scale
gain and a non-trivial observation normaliser, so every layer and the folded normalisation matter.
The 3000-step episode is scripted (`export.scripted_episode`: proprio signal, depth frames
refreshed every 5 steps, frame age), not recorded from the MJX env, to keep the test inside its
time budget; the reference is `LoadedPolicy.act` (the trainer's own code path) in a `lax.scan`.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs import constants as C
from lf2wb_jax import checkpoint as ckpt
from lf2wb_jax import config as config_lib
from lf2wb_jax import export, train
from lf2wb_jax.normalizer import NormaliserState
from networks.backbones import make_backbone
from networks.estimator import example_obs

# ONNX comes with the `export` extra; without it the ONNX tests skip and the rest still run.
ONNX_MISSING = export.missing_modules(("onnx", "jax2onnx", "onnxruntime"))
needs_onnx = pytest.mark.skipif(
    bool(ONNX_MISSING),
    reason=f'{", ".join(ONNX_MISSING)} not installed: pip install -e ".[export]"',
)

STEPS = 3000
# float32 after 3000 free-running steps through perturbed random weights: the largest errors
# seen are ~6e-5 on actions of magnitude ~5, and they do not grow along the episode.
ATOL = RTOL = 1e-4


def _policy(kind: str, seed: int = 0) -> train.LoadedPolicy:
    """A tiny-preset policy with random weights (all layers active) and a non-trivial normaliser."""
    cfg = config_lib.make_config("tiny", backbone=kind)
    nets = train.build_networks(cfg, C.NUM_JOINTS)
    cam = cfg.env.camera
    obs = example_obs(1, (cam.height, cam.width), 45, cfg.estimator.map_shape, 9)
    # Shapes from tracing the real inits (no compile), values drawn here: every layer matters
    # (the actor's 0.01 output gain would otherwise make actions ~0) and no init is compiled.
    key = jax.random.key(seed)
    shapes = {
        "estimator": jax.eval_shape(nets.estimator.init, key, obs),
        "actor_critic": jax.eval_shape(nets.actor_critic.init, key, obs),
    }
    rng = np.random.default_rng(seed)
    params = jax.tree_util.tree_map_with_path(lambda p, s: _random_leaf(p, s, rng), shapes)
    normaliser = NormaliserState(
        count=jnp.asarray(1000.0),
        mean={"proprio": jnp.asarray(rng.normal(0, 0.5, 45), jnp.float32), "params": jnp.zeros(9)},
        var={"proprio": jnp.asarray(rng.uniform(0.2, 3, 45), jnp.float32), "params": jnp.ones(9)},
    )
    return train.LoadedPolicy(cfg, params, normaliser, nets.estimator, nets.actor_critic, 7, Path())


def _random_leaf(path, spec: jax.ShapeDtypeStruct, rng: np.random.Generator) -> jax.Array:
    """Kernels ~ N(0, 1/fan_in); norm scales ~ 1 + N(0, 0.1^2); other vectors ~ N(0, 0.3^2)."""
    name = str(getattr(path[-1], "key", path[-1]))
    if len(spec.shape) >= 2:
        x = rng.standard_normal(spec.shape) / np.sqrt(np.prod(spec.shape[:-1]))
    elif name == "scale":
        x = 1.0 + 0.1 * rng.standard_normal(spec.shape)
    else:
        x = 0.3 * rng.standard_normal(spec.shape)
    return jnp.asarray(x, spec.dtype)


def _episode(cfg, steps: int = STEPS) -> dict[str, np.ndarray]:
    cam = cfg.env.camera
    return export.scripted_episode(
        steps, 45, (cam.height, cam.width), cam.update_every, cfg.env.control.dt, cam.max_range
    )


def _reference(policy: train.LoadedPolicy, episode: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """LoadedPolicy.act over the episode (batch 1) + the env's clip and joint-target map."""
    ctl = policy.config.env.control
    q0 = np.asarray(ctl.default_pose, np.float32)
    scale = np.tile([ctl.action_scale * ctl.hipx_scale, ctl.action_scale, ctl.action_scale], 4)
    priv = {"params": jnp.zeros((1, 9))}

    def body(state, obs):
        proprio, depth, age = obs
        o = {"proprio": proprio[None], "depth": depth[None], "depth_age": age[None]}
        state, mean, out = policy.act(state, {**o, "privileged": priv}, jnp.zeros((1,), bool))
        action = jnp.clip(mean[0], -ctl.action_clip, ctl.action_clip)
        return state, (q0 + scale * action, action, out.map[0], out.base_vel[0], state)

    xs = tuple(jnp.asarray(episode[k]) for k in ("proprio", "depth", "depth_age"))
    _, (targets, action, m, v, states) = jax.jit(lambda s, x: jax.lax.scan(body, s, x))(
        policy.estimator.initial_state(1), xs
    )
    flat = jax.tree_util.tree_flatten_with_path(states)[0]
    ref = {"joint_targets": targets, "action": action, "map": m, "base_vel": v}
    for path, leaf in flat:
        ref[export.NEXT_STATE_PREFIX + export._path_name(path)] = leaf[:, 0]
    return {k: np.asarray(x) for k, x in ref.items()}


def _assert_close(got: dict, ref: dict, what: str) -> None:
    assert set(got) == set(ref), (what, sorted(got), sorted(ref))
    for name, r in ref.items():
        g = got[name]
        assert g.shape == r.shape and g.dtype == r.dtype, (what, name, g.shape, r.shape)
        if r.dtype == np.bool_ or np.issubdtype(r.dtype, np.integer):
            np.testing.assert_array_equal(g, r, err_msg=f"{what}: {name}")
        else:
            np.testing.assert_allclose(g, r, rtol=RTOL, atol=ATOL, err_msg=f"{what}: {name}")


@pytest.fixture(scope="module")
def deltanet_policy() -> train.LoadedPolicy:
    return _policy("deltanet")


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory, deltanet_policy) -> Path:
    """A run directory holding one complete orbax checkpoint of the tiny DeltaNet policy."""
    run = tmp_path_factory.mktemp("run")
    policy_tree = {
        "params": deltanet_policy.params,
        "normaliser": {
            "count": deltanet_policy.normaliser.count,
            "mean": deltanet_policy.normaliser.mean,
            "var": deltanet_policy.normaliser.var,
        },
    }
    manager = ckpt.open_manager(run / train.CHECKPOINT_DIR)
    # Only "policy" and "config" are read by load_policy; the small tree stands in for "state".
    ckpt.save(manager, 7, policy_tree, config_lib.to_dict(deltanet_policy.config), policy_tree)
    manager.wait_until_finished()
    manager.close()
    return run


@pytest.fixture(scope="module")
def exported(tmp_path_factory, run_dir) -> Path:
    out = tmp_path_factory.mktemp("export") / "policy"
    export.main([str(run_dir), "--out", str(out), "--format", "all"])
    return out


@needs_onnx
def test_artifact_layout_and_metadata(exported, deltanet_policy):
    import onnx

    names = sorted(p.name for p in exported.iterdir())
    assert names == sorted(export.ARTIFACT_FILES)
    meta = export.read_metadata(exported)
    session = export.onnx_session(exported / export.ONNX_FILE)
    # The JSON describes exactly the graph's interface (names, shapes, dtypes, order).
    as_onnx_type = {"float32": "tensor(float)", "int32": "tensor(int32)", "bool": "tensor(bool)"}
    for specs, actual in (
        (meta["inputs"], session.get_inputs()),
        (meta["outputs"], session.get_outputs()),
    ):
        assert [s["name"] for s in specs] == [a.name for a in actual]
        assert [s["shape"] for s in specs] == [list(a.shape) for a in actual]
        assert [as_onnx_type[s["dtype"]] for s in specs] == [a.type for a in actual]
    cfg = deltanet_policy.config
    cam, ctl = cfg.env.camera, cfg.env.control
    assert meta["inputs"][:3] == [
        {
            "name": "proprio",
            "shape": [45],
            "dtype": "float32",
            "description": meta["inputs"][0]["description"],
        },
        {
            "name": "depth",
            "shape": [cam.height, cam.width],
            "dtype": "float32",
            "description": meta["inputs"][1]["description"],
        },
        {
            "name": "depth_age",
            "shape": [],
            "dtype": "float32",
            "description": meta["inputs"][2]["description"],
        },
    ]
    assert sum(e["size"] for e in meta["observation"]["proprio_layout"]) == 45
    assert [o["name"] for o in meta["outputs"][:4]] == [
        "joint_targets",
        "action",
        "map",
        "base_vel",
    ]
    assert meta["outputs"][2]["shape"] == list(cfg.estimator.map_shape)
    # State size from the backbone itself (independent of the exporter's bookkeeping).
    assert meta["state"]["bytes"] == make_backbone(cfg.estimator.backbone).state_bytes(1) > 0
    robot = meta["robot"]
    assert robot["joint_names"] == [
        f"{leg}_{j}" for leg in ("FL", "FR", "HL", "HR") for j in ("HipX", "HipY", "Knee")
    ]
    assert robot["default_pose_rad"] == pytest.approx([0.0, -0.65, 1.3] * 4)
    assert robot["action_scale_rad"] == pytest.approx([0.125, 0.25, 0.25] * 4)
    assert (robot["kp_nm_per_rad"], robot["kd_nm_s_per_rad"]) == (ctl.kp, ctl.kd)
    assert meta["timing"]["control_dt_s"] == pytest.approx(0.02)
    assert meta["timing"]["depth_refresh_s"] == pytest.approx(0.1)
    assert meta["source"]["step"] == 7 and meta["source"]["backbone"] == "deltanet"
    assert meta["jax_export"]["platforms"] == ["cpu", "cuda"]
    # The ONNX file carries the same JSON (for C++ runners that read model metadata).
    props = {p.key: p.value for p in onnx.load(exported / export.ONNX_FILE).metadata_props}
    assert json.loads(props[export.METADATA_FORMAT])["inputs"] == meta["inputs"]
    initial = export.read_initial_state(exported)
    assert sorted(initial) == sorted(meta["state"]["inputs"])
    assert meta["state"]["initial_is_zero"] and not any(np.any(x) for x in initial.values())


@needs_onnx
def test_onnx_and_jax_export_agree_with_the_policy_over_3000_steps(exported, deltanet_policy):
    episode = _episode(deltanet_policy.config)
    ref = _reference(deltanet_policy, episode)
    initial = export.read_initial_state(exported)
    session = export.onnx_session(exported / export.ONNX_FILE)
    got, _ = export.rollout_onnx(session, initial, **episode)
    _assert_close(got, ref, "onnxruntime")

    call = export.load_jax_export(exported / export.JAX_FILE)
    meta = export.read_metadata(exported)
    names = [o["name"] for o in meta["outputs"]]
    n_state = len(initial)

    def body(state, obs):
        outs = call(*obs, *state)
        return tuple(outs[-n_state:]), outs

    init = tuple(jnp.asarray(initial[n]) for n in meta["state"]["inputs"])
    xs = tuple(jnp.asarray(episode[k]) for k in ("proprio", "depth", "depth_age"))
    _, outs = jax.jit(lambda s, x: jax.lax.scan(body, s, x))(init, xs)
    _assert_close({n: np.asarray(o) for n, o in zip(names, outs, strict=True)}, ref, "jax.export")

    # The memory is really carried: restarting from the initial state late in the episode
    # changes the estimates (so a graph that ignored its state input could not pass above).
    late = {k: v[2000:2010] for k, v in episode.items()}
    fresh, _ = export.rollout_onnx(session, initial, **late)
    assert np.abs(fresh["map"] - got["map"][2000:2010]).max() > 1e-3


@needs_onnx
def test_transformer_xl_ring_buffer_state_exports(tmp_path):
    """Transformer-XL's state (float memory, bool validity, int32 write index) round-trips; the
    ring buffer wraps many times within the 300 steps (tiny window 6)."""
    policy = _policy("transformer_xl", seed=1)
    step = export.make_policy_step(policy)
    assert {s.dtype for s in step.inputs if s.name.startswith(export.STATE_PREFIX)} == {
        "float32",
        "bool",
        "int32",
    }
    export.write_export(step, tmp_path, export.ExportConfig(format="onnx"))
    assert not (tmp_path / export.JAX_FILE).exists()
    episode = _episode(policy.config, steps=300)
    session = export.onnx_session(tmp_path / export.ONNX_FILE)
    got, _ = export.rollout_onnx(session, export.read_initial_state(tmp_path), **episode)
    _assert_close(got, _reference(policy, episode), "onnxruntime transformer_xl")
    np.testing.assert_array_equal(got["next_state.index"], (np.arange(300) + 1) % 6)


@needs_onnx
def test_lowering_rewrites_keep_values():
    """The forms rewritten for jax2onnx (scans incl. reverse, contraction-free dot_general, NHWC
    max/sum pooling, vmapped single-slice scatter, bool select) equal the original lax ops,
    and the rewritten graph runs in onnxruntime with the same values."""

    def fn(x, img, mem, idx, flags):
        cell = lambda c, a: (jnp.tanh(c + a), c * a)
        c1, y1 = jax.lax.scan(cell, x, x[None])
        c3, y3 = jax.lax.scan(cell, x, jnp.stack([x, 2 * x, 3 * x]), reverse=True)
        outer = jnp.einsum("h,hk->hk", x[:2], jnp.outer(x[:2], x))  # batch dim, no contraction
        pooled = jax.lax.reduce_window(
            img, -jnp.inf, jax.lax.max, (1, 2, 2, 1), (1, 2, 2, 1), "VALID"
        )
        avg = jax.lax.reduce_window(img, 0.0, jax.lax.add, (1, 3, 3, 1), (1, 2, 2, 1), "SAME")
        write = jax.vmap(lambda m, v, i: m.at[:, i].set(v))(mem, mem[:, :, 0] + 1.0, idx)
        flags = jax.vmap(lambda f, i: f.at[i].set(True))(flags, idx)
        chosen = jnp.where(x[0] > 0, flags, ~flags)
        return c1, y1, c3, y3, outer, pooled, avg, write, flags, chosen

    rng = np.random.default_rng(0)
    args = (
        rng.normal(size=4).astype(np.float32),
        rng.normal(size=(1, 6, 8, 3)).astype(np.float32),
        rng.normal(size=(1, 2, 5, 3)).astype(np.float32),
        np.array([3], np.int32),
        np.array([[True, False, False, True, False]]),
    )
    specs = [jax.ShapeDtypeStruct(a.shape, a.dtype) for a in args]
    want = [np.asarray(y) for y in jax.jit(fn)(*args)]
    simplified = export._simplify_for_onnx(fn, specs)
    prims = {e.primitive.name for e in jax.make_jaxpr(simplified)(*specs).jaxpr.eqns}
    assert not prims & {"scan", "reduce_window_max", "reduce_window_sum", "scatter"}, prims
    for got, ref in zip(jax.jit(simplified)(*args), want, strict=True):
        np.testing.assert_allclose(np.asarray(got), ref, rtol=1e-6, atol=1e-6)
    # The write landed where `.at[:, 3].set` puts it (NumPy), the rest untouched.
    expect = args[2].copy()
    expect[:, :, 3] = args[2][:, :, 0] + 1.0
    np.testing.assert_array_equal(want[7], expect)

    from jax2onnx import to_onnx

    names = ["x", "img", "mem", "idx", "flags"]
    model = to_onnx(simplified, specs, input_names=names)
    import onnxruntime as ort

    session = ort.InferenceSession(model.SerializeToString(), providers=["CPUExecutionProvider"])
    for got, ref in zip(session.run(None, dict(zip(names, args, strict=True))), want, strict=True):
        np.testing.assert_allclose(got, ref, rtol=1e-6, atol=1e-6)


def test_bad_requests_fail_clearly(tmp_path, run_dir, capsys):
    empty = tmp_path / "empty_run"
    empty.mkdir()
    with pytest.raises(SystemExit) as err:
        export.main([str(empty), "--out", str(tmp_path / "o1")])
    assert err.value.code == 2
    assert "no complete checkpoint" in capsys.readouterr().err
    assert list(empty.iterdir()) == []  # looking did not create anything

    missing = tmp_path / "does_not_exist"
    with pytest.raises(SystemExit):
        export.main([str(missing), "--out", str(tmp_path / "o2")])
    assert "does not exist" in capsys.readouterr().err and not missing.exists()

    with pytest.raises(SystemExit) as err:
        export.main([str(run_dir), "--out", str(tmp_path / "o3"), "--format", "tflite"])
    assert err.value.code == 2 and "invalid choice: 'tflite'" in capsys.readouterr().err
    with pytest.raises(ValueError, match="ExportConfig.format .* 'tflite'"):
        export.ExportConfig(format="tflite")

    busy = tmp_path / "busy"
    busy.mkdir()
    (busy / export.ONNX_FILE).write_text("an earlier export")
    with pytest.raises(SystemExit) as err:
        export.main([str(run_dir), "--out", str(busy), "--format", "jax"])
    assert err.value.code == 2 and "--force" in capsys.readouterr().err
    assert (busy / export.ONNX_FILE).read_text() == "an earlier export"

    # --force replaces it; the stale ONNX file of the other format does not survive.
    export.main([str(run_dir), "--out", str(busy), "--format", "jax", "--force"])
    assert sorted(p.name for p in busy.iterdir()) == sorted(
        [export.JAX_FILE, export.META_FILE, export.STATE_FILE]
    )
    assert export.read_metadata(busy)["files"]["jax"] == export.JAX_FILE


def test_without_the_export_extra_onnx_is_one_line_and_jax_still_exports(
    run_dir, tmp_path, monkeypatch, capsys
):
    for name in ("onnx", "jax2onnx"):
        monkeypatch.setitem(sys.modules, name, None)  # what `import onnx` meets without the extra
    out = tmp_path / "o"
    with pytest.raises(SystemExit) as err:
        export.main([str(run_dir), "--out", str(out)])  # the default format: all
    lines = capsys.readouterr().err.strip().splitlines()
    assert err.value.code == 2 and len(lines) == 1, lines
    assert "ONNX export needs onnx, jax2onnx, not installed" in lines[0]
    assert 'pip install -e ".[export]"' in lines[0] and "--format jax" in lines[0]
    assert not out.exists()  # nothing was loaded or written
    with pytest.raises(export.ExportError, match=r"pip install -e \"\.\[export\]\""):
        export.export_policy(run_dir, out, export.ExportConfig(format="onnx"))
    export.main([str(run_dir), "--out", str(out), "--format", "jax"])
    assert sorted(p.name for p in out.iterdir()) == sorted(
        [export.JAX_FILE, export.META_FILE, export.STATE_FILE]
    )


def test_without_flatbuffers_the_jax_format_is_one_line(run_dir, tmp_path, monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "flatbuffers", None)
    with pytest.raises(SystemExit) as err:
        export.main([str(run_dir), "--out", str(tmp_path / "o"), "--format", "jax"])
    lines = capsys.readouterr().err.strip().splitlines()
    assert err.value.code == 2 and len(lines) == 1 and "needs flatbuffers" in lines[0]
