"""The training loop: end to end, resume exactness, NaN stops, bad input, 2 devices == 1 device."""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from lf2wb_jax import checkpoint as ckpt
from lf2wb_jax import config as C
from lf2wb_jax import ppo
from lf2wb_jax.train import (
    CHECKPOINT_DIR,
    COMPACT_DIR,
    TrainingDiverged,
    ppo_config,
    read_metrics,
    train,
)
from tests.fixtures_train import fake_train_config, fast_call

REPO = Path(__file__).resolve().parents[1]


def _run_python(code, *args, **env_vars):
    """Run `code` in a fresh CPU Python process at the repo root; fail with its output."""
    env = dict(os.environ, JAX_PLATFORMS="cpu", **env_vars)
    env["PYTHONPATH"] = str(REPO) + os.pathsep + env.get("PYTHONPATH", "")
    out = subprocess.run(
        [sys.executable, "-c", code, *map(str, args)],
        cwd=REPO,
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-3000:]
    return out


def _final_policy(run_dir):
    return ckpt.restore_policy(Path(run_dir) / CHECKPOINT_DIR)


def test_end_to_end_finite_losses_falling_estimator_loss(fake_trainer, tmp_path):
    cfg = fake_train_config(tmp_path / "run", **{"run.iterations": 8, "run.checkpoint_every": 4})
    run_dir = train(cfg, trainer=fake_trainer)
    rows = read_metrics(run_dir)
    assert [r["iteration"] for r in rows] == list(range(1, 9))
    for r in rows:
        for k, v in r.items():
            assert np.isfinite(v), (r["iteration"], k, v)
    est = [r["loss/estimator"] for r in rows]
    assert np.mean(est[-3:]) < 0.7 * np.mean(est[:2]), est
    assert rows[-1]["env_steps"] == 8 * cfg.ppo.num_envs * cfg.ppo.window_length
    saved = json.loads((run_dir / "config.json").read_text())
    assert C.from_dict(C.TrainConfig, saved["config"]) == cfg
    assert ckpt.latest_step(run_dir / CHECKPOINT_DIR) == 8
    assert any((run_dir / "tb").iterdir())


def test_ppo_learns_the_fake_memory_task_beyond_what_no_memory_allows(fake_trainer, tmp_path):
    """The whole learner learns: the fake reward's tracking term -(a_0 - c)^2 needs the episode's
    c, visible in depth only for 3 steps of an episode of 6-12 (fixtures_train). Without memory
    the best policy scores -Var(c) = -1/3 on the 2/3 of steps that no longer show c: about -0.22
    at zero noise. Measured (seeds 0 / 1 / 2): about -1.0 at the start, -0.11 / -0.15 / -0.11
    over iterations 51-60; with the fake estimator made memoryless (its state = the current
    encoding), -0.31."""
    cfg = fake_train_config(
        tmp_path / "learn", **{"run.iterations": 60, "run.checkpoint_every": 60}
    )
    track = [r["env/reward/track"] for r in read_metrics(train(cfg, trainer=fake_trainer))]
    assert np.mean(track[:3]) < -0.6, track[:3]
    assert np.mean(track[-10:]) > -0.2, track[-10:]


def test_resume_continues_exactly(fake_trainer, tmp_path):
    straight = train(fake_train_config(tmp_path / "a"), trainer=fake_trainer)
    split = fake_train_config(tmp_path / "b")
    train(split, trainer=fake_trainer, stop_after=2)  # "killed" after its checkpoint at 2
    assert ckpt.latest_step(tmp_path / "b" / CHECKPOINT_DIR) == 2
    train(C.apply_overrides(split, {"run.resume": True}), trainer=fake_trainer)
    a, b = _final_policy(straight), _final_policy(tmp_path / "b")
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        np.testing.assert_array_equal(x, y)
    rows_a, rows_b = read_metrics(straight), read_metrics(tmp_path / "b")
    assert [r["iteration"] for r in rows_b] == [1, 2, 3, 4]
    for ra, rb in zip(rows_a, rows_b, strict=True):
        assert ra["loss/total"] == rb["loss/total"]


def test_a_checkpoint_older_than_a_config_field_resumes_with_the_fields_value(
    fake_trainer, tmp_path, capsys
):
    """A field the code gained after a checkpoint was written (missing from the checkpoint's
    stored config) is no mismatch: the resume takes its current value and says so. A field the
    checkpoint has, with another value, is still refused."""
    cfg = fake_train_config(tmp_path / "old", **{"run.iterations": 2, "run.checkpoint_every": 2})
    run_dir = train(cfg, trainer=fake_trainer)
    for d in (run_dir / CHECKPOINT_DIR, run_dir / "compact"):  # as if written before schedule_kl
        meta = d / "2" / ckpt.CONFIG_ITEM / ckpt.CONFIG_FILENAME
        saved = json.loads(meta.read_text())
        del saved["ppo"]["schedule_kl"]
        meta.write_text(json.dumps(saved))
    capsys.readouterr()
    resumed = C.apply_overrides(cfg, {"run.resume": True, "run.iterations": 3})
    train(resumed, trainer=fake_trainer)
    out = capsys.readouterr().out
    assert (
        "predates 1 config fields; they take this run's values: ppo.schedule_kl='actor_bounded'"
        in out
    )
    assert [r["iteration"] for r in read_metrics(run_dir)] == [1, 2, 3]
    changed = C.apply_overrides(resumed, {"ppo.entropy_coef": 0.02, "run.iterations": 4})
    with pytest.raises(ckpt.ConfigMismatchError, match="ppo.entropy_coef"):
        train(changed, trainer=fake_trainer)


def test_nan_stops_with_iteration_and_quantity_and_keeps_last_checkpoint(fake_trainer, tmp_path):
    cfg = fake_train_config(tmp_path / "nan", **{"run.iterations": 6})
    real = fake_trainer.compiled.get("update") or fake_trainer.compile_update(
        fake_trainer.init(jax.random.PRNGKey(0))
    )
    calls = {"n": 0}

    def poisoned(state):
        state, metrics = real(state)
        calls["n"] += 1
        if calls["n"] == 3:
            metrics = dict(metrics, **{"loss/value": metrics["loss/value"] * np.nan})
        return state, metrics

    trainer = fake_trainer._replace(compiled=dict(fake_trainer.compiled, update=poisoned))
    with pytest.raises(TrainingDiverged, match=r"iteration 3: loss/value is nan.*step 2"):
        train(cfg, trainer=trainer)
    assert ckpt.latest_step(tmp_path / "nan" / CHECKPOINT_DIR) == 2


def test_bad_input_fails_before_compute(fake_trainer, tmp_path):
    with pytest.raises(ValueError, match="backbone"):
        C.make_config("tiny", backbone="mamba")
    with pytest.raises(ValueError, match="preset"):
        C.make_config("huge")
    with pytest.raises(ValueError, match="learning_rte"):
        C.make_config("tiny", overrides={"ppo.learning_rte": 1e-3})
    with pytest.raises(ValueError, match="ppo.gamma"):
        C.make_config("tiny", overrides={"ppo.gamma": 1.5})
    with pytest.raises(ValueError, match="map_shape"):
        C.make_config("tiny", overrides={"estimator.map_shape": (3, 3)})
    with pytest.raises(ValueError, match="ppo.action_bound=3.0 must equal env.control.action_clip"):
        C.make_config("tiny", overrides={"ppo.action_bound": 3.0})
    # Unset, the bound is the env's clip, whatever the clip is set to.
    assert ppo_config(C.make_config("tiny")).action_bound == 5.0
    clip3 = C.make_config("tiny", overrides={"env.control.action_clip": 3.0})
    assert clip3.ppo.action_bound is None and ppo_config(clip3).action_bound == 3.0
    with pytest.raises(SystemExit):
        C.parse_args(["--preset", "tiny", "--ppo.no-such-field", "1"])
    # A checkpoint from another config: refused when resuming, before anything is built.
    cfg = fake_train_config(tmp_path / "run", **{"run.iterations": 2})
    train(cfg, trainer=fake_trainer)
    other = C.apply_overrides(
        cfg, {"run.resume": True, "ppo.entropy_coef": 0.02, "run.iterations": 4}
    )
    with pytest.raises(ckpt.ConfigMismatchError, match="ppo.entropy_coef"):
        train(other, trainer=None)  # trainer=None: it would have to build; the check comes first
    with pytest.raises(FileExistsError, match="--resume"):
        train(cfg, trainer=fake_trainer)


def test_cli_overrides_by_dotted_name_and_round_trip():
    cfg, preset = C.parse_args(
        [
            "--preset",
            "tiny",
            "--backbone",
            "lstm",
            "--seed",
            "3",
            "--ppo.learning-rate",
            "3e-4",
            "--env.command.t-forward",
            "1.5",
            "--run-dir",
            "runs/x",
            "--resume",
        ]
    )
    assert preset == "tiny" and cfg.backbone == "lstm" and cfg.run.seed == 3 and cfg.run.resume
    assert cfg.ppo.learning_rate == 3e-4 and cfg.env.command.t_forward == 1.5
    assert C.from_dict(C.TrainConfig, json.loads(json.dumps(C.to_dict(cfg)))) == cfg
    assert C.default_preset() == ("tiny" if jax.default_backend() == "cpu" else "paper")


_TWO_DEVICES = textwrap.dedent(
    """
    import sys, jax, numpy as np
    from lf2wb_jax import ppo
    from lf2wb_jax.sharding import make_mesh
    from lf2wb_jax.train import build_trainer
    from tests.fixtures_train import fake_train_config, make_fake
    assert len(jax.devices()) == 2
    cfg = fake_train_config(sys.argv[1])
    env, est, ac = make_fake(cfg.ppo.num_envs)
    trainer = build_trainer(cfg, env=env, local_env=env, nets=ppo.Networks(est, ac), mesh=make_mesh(2))
    state = trainer.init(jax.random.PRNGKey(0))
    assert len(state.env_state.obs["proprio"].sharding.device_set) == 2
    update = trainer.compile_update(state)
    for _ in range(2):
        state, metrics = update(state)
    leaves = jax.tree.leaves(jax.device_get((state.params, state.normaliser, metrics)))
    np.savez(sys.argv[2], *leaves)
    """
)


def test_two_devices_match_one_device(fake_trainer, tmp_path):
    """The same 8 envs split over 2 (forced host) devices give the 1-device update."""
    out_file = tmp_path / "two.npz"
    _run_python(
        _TWO_DEVICES, tmp_path, out_file, XLA_FLAGS="--xla_force_host_platform_device_count=2"
    )
    state = fake_trainer.init(jax.random.PRNGKey(0))
    update = fake_trainer.compile_update(state)
    for _ in range(2):
        state, metrics = update(state)
    one = jax.tree.leaves(jax.device_get((state.params, state.normaliser, metrics)))
    two = np.load(out_file)
    assert len(two.files) == len(one)
    names = sorted(metrics)  # metrics come last among the leaves, in sorted key order
    for i, a in enumerate(one):
        label = names[i - len(one) + len(names)] if i >= len(one) - len(names) else f"leaf {i}"
        np.testing.assert_allclose(two[f"arr_{i}"], a, rtol=2e-4, atol=2e-6, err_msg=label)


@pytest.mark.slow
def test_real_tiny_trainer_runs_and_loads(tiny_trainer, tmp_path):
    """The real Lite3 env + DeltaNet estimator: a few iterations, then `load_policy` acts."""
    from lf2wb_jax.train import load_policy

    cfg = C.apply_overrides(
        tiny_trainer.cfg, {"run.run_dir": str(tmp_path / "real"), "run.iterations": 3}
    )
    run_dir = train(cfg, trainer=tiny_trainer)
    rows = read_metrics(run_dir)
    assert all(np.isfinite(v) for r in rows for v in r.values())
    assert rows[-1]["loss/estimator"] < rows[0]["loss/estimator"]
    # Each update's first minibatch replays the rollout at its own parameters (exact on a CPU);
    # the later ones have moved, so the mean KL is above it.
    for r in rows:
        assert (
            abs(r["ppo/kl_first_minibatch"]) < 1e-6 and r["ppo/clip_fraction_first_minibatch"] == 0
        )
        assert r["ppo/kl"] > 1e-6
    policy = load_policy(run_dir)
    assert policy.step == 3 and policy.config == cfg
    # The checkpoint against the run it came from: the policy that evaluation, export and the
    # viewer load acts as the trainer's rollout did. One window from the saved TrainState; the
    # loaded policy's deterministic action at each step must be the rollout's action mean.
    state, _ = ckpt.restore(run_dir / CHECKPOINT_DIR, tiny_trainer.init(jax.random.PRNGKey(1)))
    env, nets = tiny_trainer.env, tiny_trainer.nets
    # Envs 0-3 time out at window steps 1-4 (on full schedules: a first episode may still be
    # a staggered one), so the window holds auto-resets and blank frames.
    info = state.env_state.info
    ends = jnp.arange(cfg.ppo.num_envs)
    step = jnp.where(ends < 4, cfg.env.episode_steps - 1 - ends, info["step"]).astype(
        info["step"].dtype
    )
    full = jnp.array([cfg.env.forward_steps, cfg.env.episode_steps], info["schedule"].dtype)
    schedule = jnp.where((ends < 4)[:, None], full, info["schedule"])
    info = dict(info, step=step, schedule=schedule)
    state = state._replace(env_state=state.env_state.replace(info=info))

    def replay(s):
        _, window, _ = ppo.collect_window(cfg.ppo, env, nets, s)
        obs = window.obs
        envs = jnp.arange(cfg.ppo.num_envs)[None, :]
        frames = obs["depth"][obs["depth_frame_index"], envs]  # [K, B, H, W]: each step's frame
        # ... or a blank one after an auto-reset, until the camera's next refresh.
        depth = jnp.where(obs["depth_frame_blank"][..., None, None], 0.0, frames)

        def act(est, t):
            o = {"proprio": obs["proprio"][t], "depth": depth[t], "depth_age": obs["depth_age"][t]}
            est, mean, _ = policy.act(est, o, window.reset[t])
            return est, mean

        _, means = jax.lax.scan(act, window.est_start, jnp.arange(cfg.ppo.window_length))
        return means, window.action_mean, window.reset, obs["depth_frame_blank"]

    means, rollout_means, reset, blank = fast_call(replay, state)
    assert means.shape == (cfg.ppo.window_length, cfg.ppo.num_envs, cfg.policy.num_actions)
    assert np.asarray(reset)[1:].any() and np.asarray(blank).any()  # resets inside the window
    np.testing.assert_allclose(means, rollout_means, rtol=1e-5, atol=1e-5)
    # The compact checkpoint (what pretrained/ ships) holds the same policy.
    compact = load_policy(run_dir / COMPACT_DIR)
    assert compact.step == 3
    saved = jax.tree.leaves((compact.params, compact.normaliser))
    for a, b in zip(saved, jax.tree.leaves((policy.params, policy.normaliser)), strict=True):
        np.testing.assert_array_equal(a, b)
    # A warm start onto another default pose re-expresses the actions (tests/test_action_map.py
    # checks the targets): here, that warm_start applies it to the trainer's own trees.
    from lf2wb_jax import action_map
    from lf2wb_jax.train import warm_start

    hind = dataclasses.replace(cfg.env.control, default_pose_hind=(0.0, -0.75, 1.3))
    moved = warm_start(tiny_trainer.init(jax.random.PRNGKey(2)), run_dir, control=hind)
    want, want_norm = action_map.remap_policy(
        policy.params, policy.normaliser, cfg.env.control, hind
    )
    got = jax.tree.leaves((moved.params, moved.normaliser.mean, moved.normaliser.var))
    ref = jax.tree.leaves((want, want_norm.mean, want_norm.var))
    for a, b in zip(got, ref, strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-6)
    out = moved.params["actor_critic"]["actor"]["params"]["mlp"]
    last = action_map.output_layer(out)
    bias = np.asarray(out[last]["bias"])
    trained_bias = np.asarray(policy.params["actor_critic"]["actor"]["params"]["mlp"][last]["bias"])
    np.testing.assert_allclose(bias - trained_bias, [0, 0, 0] * 2 + [0, 0.4, 0] * 2, atol=1e-6)


# ----------------------------------------------------------------------------------------------
# Training across machines: the time budget, compact checkpoints, warm starts
# ----------------------------------------------------------------------------------------------

_RESUME_COMPACT = textwrap.dedent(
    """
    import sys
    from lf2wb_jax import ppo
    from lf2wb_jax.config import apply_overrides
    from lf2wb_jax.jax_setup import enable_compilation_cache
    from lf2wb_jax.train import build_trainer, train
    from tests.fixtures_train import fake_train_config, make_fake
    enable_compilation_cache()
    cfg = apply_overrides(fake_train_config(sys.argv[1]), {"run.resume": True})
    env, est, ac = make_fake(cfg.ppo.num_envs)
    train(cfg, trainer=build_trainer(cfg, env=env, local_env=env, nets=ppo.Networks(est, ac)))
    """
)


def _compact(run_dir, step):
    from lf2wb_jax.train import COMPACT_DIR

    return ckpt._restore_item(Path(run_dir) / COMPACT_DIR, step, ckpt.COMPACT_ITEM)[0]


def _adam_counts(tree):
    leaves = jax.tree_util.tree_leaves_with_path(tree["opt_state"])
    return [int(x) for p, x in leaves if "count" in jax.tree_util.keystr(p)]


def test_time_budget_stops_after_the_crossing_iteration_and_checkpoints(
    fake_trainer, tmp_path, capsys
):
    from lf2wb_jax.train import COMPACT_DIR

    cfg = fake_train_config(
        tmp_path / "budget",
        **{"run.iterations": 50, "run.checkpoint_every": 20, "run.log_every": 7},
    )
    run_dir = train(C.apply_overrides(cfg, {"run.time_budget_min": 1e-9}), trainer=fake_trainer)
    assert "time budget of 1e-09 min reached after iteration 1 of 50" in capsys.readouterr().out
    assert [r["iteration"] for r in read_metrics(run_dir)] == [1]  # logged though 1 % 7 != 0
    assert ckpt.latest_step(run_dir / CHECKPOINT_DIR) == 1
    assert ckpt.latest_step(run_dir / COMPACT_DIR) == 1
    with pytest.raises(ValueError, match="time_budget_min"):
        C.make_config("tiny", overrides={"run.time_budget_min": 0.0})


def test_compact_checkpoint_resumes_in_a_fresh_process(fake_trainer, tmp_path):
    """Only the compact checkpoint crosses to the "new machine" (a subprocess); the run goes on
    with its iteration count, optimiser (Adam's step counts) and learning rate."""
    import shutil

    cfg = fake_train_config(tmp_path / "c")  # 4 iterations, checkpoints every 2
    train(cfg, trainer=fake_trainer, stop_after=2)
    at2 = _compact(tmp_path / "c", 2)
    assert int(at2["iteration"]) == 2
    steps_per_update = cfg.ppo.num_epochs * cfg.ppo.num_minibatches
    assert _adam_counts(at2) == [2 * steps_per_update] * 2  # estimator and actor-critic
    shutil.rmtree(tmp_path / "c" / CHECKPOINT_DIR)  # the full TrainState stays behind
    out = _run_python(_RESUME_COMPACT, tmp_path / "c")
    assert "compact checkpoint" in out.stdout and "not bit-exact" in out.stdout
    assert "\ndevices: 1 x cpu (cpu)\n" in out.stdout  # the log names the machine
    rows = read_metrics(tmp_path / "c")
    assert [r["iteration"] for r in rows] == [1, 2, 3, 4]
    at4 = _compact(tmp_path / "c", 4)
    assert int(at4["iteration"]) == 4
    assert _adam_counts(at4) == [4 * steps_per_update] * 2  # the optimiser went on, not afresh
    # The adaptive learning rate continued from the checkpoint's (its first value after resume
    # is the saved one moved by at most one factor 1.5 per gradient step).
    lr2, lr3 = float(at2["learning_rate"]), rows[2]["ppo/learning_rate"]
    assert lr2 / 1.5**steps_per_update <= lr3 <= lr2 * 1.5**steps_per_update


def test_init_from_warm_starts_a_run_with_another_env_config(fake_trainer, tmp_path):
    import shutil

    from lf2wb_jax import ppo
    from lf2wb_jax.curves import STAGE_KEY, cumulative_env_steps, stage_starts
    from lf2wb_jax.train import build_trainer, load_policy, read_history, warm_start
    from tests.fixtures_train import make_fake

    source = train(
        fake_train_config(tmp_path / "a", **{"run.iterations": 2, "run.checkpoint_every": 1}),
        trainer=fake_trainer,
    )
    trained = load_policy(source)
    staged = fake_train_config(
        tmp_path / "b",
        **{"run.iterations": 1, "env.command.t_forward": 1.5, "run.init_from": str(source)},
    )
    env, est, ac = make_fake(staged.ppo.num_envs)
    trainer = build_trainer(staged, env=env, local_env=env, nets=ppo.Networks(est, ac))
    start = warm_start(trainer.init(jax.random.PRNGKey(0)), source)
    for x, y in zip(jax.tree.leaves(start.params), jax.tree.leaves(trained.params), strict=True):
        np.testing.assert_array_equal(x, y)
    np.testing.assert_array_equal(start.normaliser.count, trained.normaliser.count)
    run_dir = train(staged, trainer=trainer)
    assert [r["iteration"] for r in read_metrics(run_dir)] == [1]
    # The source's metrics travel with the new run as its first stage, and a third stage
    # warm-started from it sees both before its own.
    history = read_history(run_dir)
    assert [(r["iteration"], r[STAGE_KEY]) for r in history] == [(1, 0), (2, 0), (1, 1)]
    assert history[0] == {**read_metrics(source)[0], STAGE_KEY: 0}
    third = fake_train_config(
        tmp_path / "c", **{"run.iterations": 1, "run.init_from": str(run_dir)}
    )
    history3 = read_history(train(third, trainer=fake_trainer))
    assert [r[STAGE_KEY] for r in history3] == [0, 0, 1, 2]
    steps = cumulative_env_steps(history3)  # each stage's count continues the one before
    per_iter = staged.env_steps_per_iteration
    np.testing.assert_array_equal(steps, [per_iter, 2 * per_iter, 3 * per_iter, 4 * per_iter])
    assert stage_starts(history3) == [2, 3]
    # From the source's step-1 checkpoint: its history holds the rows up to that step only.
    early = fake_train_config(
        tmp_path / "d", **{"run.iterations": 1, "run.init_from": str(source / "compact" / "1")}
    )
    history_d = read_history(train(early, trainer=fake_trainer))
    assert [(r["iteration"], r[STAGE_KEY]) for r in history_d] == [(1, 0), (1, 1)]
    assert (
        _adam_counts(_compact(tmp_path / "d", 1))
        == [2 * staged.ppo.num_epochs * staged.ppo.num_minibatches] * 2
    )
    # A fresh start in that directory without --init-from drops the stale history.
    shutil.rmtree(tmp_path / "d" / CHECKPOINT_DIR)
    shutil.rmtree(tmp_path / "d" / COMPACT_DIR)
    plain = fake_train_config(tmp_path / "d", **{"run.iterations": 1})
    assert [r[STAGE_KEY] for r in read_history(train(plain, trainer=fake_trainer))] == [0]
    # The optimiser went on from the source's (2 updates there, 1 here; from a run dir the full
    # checkpoint is read and its compact twin gives the moments), and from its step-1 checkpoint
    # after 1; the adaptive rate started at the source's, not the config's.
    spu = staged.ppo.num_epochs * staged.ppo.num_minibatches
    assert _adam_counts(_compact(run_dir, 1)) == [3 * spu] * 2
    assert _adam_counts(_compact(tmp_path / "d", 1)) == [spu] * 2  # fresh, "plain" above
    source_lr = float(_compact(source, 2)["learning_rate"])
    assert source_lr != pytest.approx(staged.ppo.learning_rate)  # the schedule moved it there
    assert float(start.learning_rate) == float(trainer.init(jax.random.PRNGKey(0)).learning_rate)
    moved = warm_start(start, source, optimizer=True, ppo_cfg=staged.ppo)
    assert float(moved.learning_rate) == pytest.approx(source_lr)
    assert _adam_counts({"opt_state": moved.opt_state}) == [2 * spu] * 2
    # --run.no-init-optimizer: Adam and the rate start afresh.
    fresh = fake_train_config(
        tmp_path / "e",
        **{"run.iterations": 1, "run.init_from": str(source), "run.init_optimizer": False},
    )
    assert _adam_counts(_compact(train(fresh, trainer=fake_trainer), 1)) == [spu] * 2
    # Networks of another shape are refused, naming the parameter.
    state = trainer.init(jax.random.PRNGKey(0))
    params = jax.tree.map(lambda x: x, state.params)
    params["actor_critic"]["log_std"] = np.zeros(7, np.float32)
    with pytest.raises(ValueError, match=r"log_std.*shape"):
        warm_start(state._replace(params=params), source)
    with pytest.raises(FileNotFoundError, match="init-from"):
        train(fake_train_config(tmp_path / "x", **{"run.init_from": str(tmp_path / "nope")}))


def test_resume_needs_a_run_dir():
    with pytest.raises(ValueError, match="--resume needs --run-dir"):
        C.parse_args(["--preset", "tiny", "--resume"])
    with pytest.raises(ValueError, match="--resume needs --run-dir"):
        C.parse_args(["--preset", "tiny", "--run.resume"])
    with pytest.raises(ValueError, match="--seed needs an integer, got 'abc'"):
        C.parse_args(["--seed", "abc"])
    with pytest.raises(ValueError, match="unknown option --backbon: did you mean --backbone"):
        C.parse_args(["--backbon", "lstm"])  # tyro's own suggestions list dotted fields only
    cfg, _ = C.parse_args(["--preset", "tiny", "--time-budget-min", "8", "--init-from", "runs/a"])
    assert cfg.run.time_budget_min == 8.0 and cfg.run.init_from == "runs/a"


def test_resume_takes_its_defaults_from_the_runs_config(tmp_path):
    """`--resume` reads the run's config.json (and its preset): the flags it was started with
    need not be typed again, a flag given now still applies, a per-call budget does not carry."""
    started = C.make_config(
        "paper",
        backbone="lstm",
        run_dir=str(tmp_path / "old_place"),
        overrides={
            "ppo.learning_rate": 3e-4,
            "run.time_budget_min": 8.0,
            "ppo.num_envs": 64,
            "run.progress": False,
            "run.log_every": 5,
        },
    )
    C.save_config(started, tmp_path / "config.json", preset="paper")
    cfg, preset = C.parse_args(
        ["--run-dir", str(tmp_path), "--resume", "--ppo.entropy-coef", "0.02"]
    )
    assert preset == "paper" and cfg.run.resume and cfg.run.run_dir == str(tmp_path)
    assert cfg.backbone == "lstm" and cfg.ppo.learning_rate == 3e-4 and cfg.ppo.num_envs == 64
    assert cfg.ppo.entropy_coef == 0.02 and cfg.run.time_budget_min is None
    assert cfg.run.progress and cfg.run.log_every == 5  # this machine's bar, the run's logging
    again, _ = C.parse_args(["--run.run-dir", str(tmp_path), "--run.resume", "--preset", "paper"])
    assert again.ppo.learning_rate == 3e-4 and again.run.resume
    with pytest.raises(ValueError, match="started from --preset paper, not tiny"):
        C.parse_args(["--preset", "tiny", "--run-dir", str(tmp_path), "--resume"])
    (tmp_path / "config.json").write_text("{not json")
    with pytest.raises(ValueError, match="cannot read"):
        C.parse_args(["--run-dir", str(tmp_path), "--resume"])


@pytest.mark.slow
def test_compact_restore_restarts_envs_on_their_saved_lanes(tiny_trainer, tmp_path):
    """The real tiny env: a compact checkpoint's curriculum lanes come back as the envs' lanes,
    each env standing at its lane's start; parameters and counters are the saved ones."""
    from envs.terrain import lane_start
    from lf2wb_jax.train import COMPACT_DIR, ResumePoint, _restore_compact, compact_tree

    cfg = tiny_trainer.cfg
    key = jax.random.PRNGKey(0)
    state = tiny_trainer.init(key)
    n, terrain = cfg.ppo.num_envs, cfg.env.terrain
    levels = np.arange(n, dtype=np.int32) % terrain.num_levels
    types = (np.arange(n, dtype=np.int32) + 1) % terrain.num_types
    tree = compact_tree(state._replace(iteration=np.int32(7)))
    tree["curriculum"] = {"level": levels, "terrain_type": types}
    manager = ckpt.open_manager(tmp_path / COMPACT_DIR)
    ckpt.save_compact(manager, 7, tree, C.to_dict(cfg))
    manager.wait_until_finished()
    manager.close()
    point = ResumePoint(tmp_path / COMPACT_DIR, 7, True)
    restored, step = _restore_compact(tiny_trainer, cfg, key, point)
    assert step == 7 and int(restored.iteration) == 7
    info = restored.env_state.info
    np.testing.assert_array_equal(info["curriculum"]["level"], levels)
    np.testing.assert_array_equal(info["curriculum"]["terrain_type"], types)
    starts = np.stack(
        [np.asarray(lane_start(terrain, lv, ty)) for lv, ty in zip(levels, types, strict=True)]
    )
    np.testing.assert_allclose(info["start"], starts, atol=1e-6)
    for x, y in zip(jax.tree.leaves(restored.params), jax.tree.leaves(state.params), strict=True):
        np.testing.assert_array_equal(x, y)


def test_a_run_starts_its_envs_on_staggered_first_episodes(tiny_trainer):
    """ppo.init_state through the Lite3 stack: every env's first episode is cut to its own
    share of the phases (EpisodeConfig.stagger_first), at no change to the lanes or the rest."""
    cfg = tiny_trainer.cfg
    info = tiny_trainer.init(jax.random.PRNGKey(0)).env_state.info
    sched = np.asarray(info["schedule"])
    n_f, total = cfg.env.forward_steps, cfg.env.episode_steps
    assert np.all(sched[:, 1] < total) and len(np.unique(sched[:, 1])) >= cfg.ppo.num_envs - 1
    f, b = sched[:, 0], sched[:, 1] - sched[:, 0]
    assert np.all(f >= 1) and np.all(b * n_f <= f * (total - n_f))
    assert np.all(np.asarray(info["step"]) == 0)


@pytest.mark.slow
def test_init_curriculum_starts_the_envs_on_the_source_lanes(tiny_trainer, tmp_path):
    """--run.init-curriculum: the lanes of the source's compact checkpoint (not the initial
    levels) come back as the fresh run's lanes; lanes of other terrain are refused by name."""
    from lf2wb_jax.train import COMPACT_DIR, compact_tree, init_on_lanes, source_lanes

    cfg = tiny_trainer.cfg
    key = jax.random.PRNGKey(0)
    n, terrain = cfg.ppo.num_envs, cfg.env.terrain
    levels = (np.arange(n, dtype=np.int32) * 3 + 1) % terrain.num_levels
    types = (np.arange(n, dtype=np.int32) + 2) % terrain.num_types
    tree = compact_tree(tiny_trainer.init(key))
    tree["curriculum"] = {"level": levels, "terrain_type": types}
    manager = ckpt.open_manager(tmp_path / COMPACT_DIR)
    ckpt.save_compact(manager, 5, tree, C.to_dict(cfg))
    manager.wait_until_finished()
    manager.close()
    lanes = source_lanes(tmp_path, cfg)
    np.testing.assert_array_equal(lanes[0], levels)
    np.testing.assert_array_equal(lanes[1], types)
    fresh = tiny_trainer.init(key).env_state.info["curriculum"]["level"]
    assert not np.array_equal(fresh, levels)  # the initial levels are not those lanes
    info = init_on_lanes(tiny_trainer, key, lanes).env_state.info
    np.testing.assert_array_equal(info["curriculum"]["level"], levels)
    np.testing.assert_array_equal(info["curriculum"]["terrain_type"], types)
    harder = tuple(min(1.0, d + 0.1) for d in terrain.level_deltas)
    other = C.apply_overrides(cfg, {"env.terrain.level_deltas": harder})
    with pytest.raises(ValueError, match=r"env\.terrain\.level_deltas"):
        source_lanes(tmp_path, other)
    more = C.apply_overrides(cfg, {"ppo.num_envs": 2 * n})
    with pytest.raises(ValueError, match=rf"lanes for {n} envs, ppo\.num_envs is {2 * n}"):
        source_lanes(tmp_path, more)


def test_a_run_warm_started_on_its_source_lanes_resumes_from_the_command_line(tmp_path):
    """--resume of a run started with --init-from and --run.init-curriculum: both belong to the
    first call only, so the resume's defaults drop both (the flag alone would be refused)."""
    started = C.make_config(
        "tiny",
        run_dir=str(tmp_path),
        overrides={"run.init_from": "runs/src", "run.init_curriculum": True},
    )
    C.save_config(started, tmp_path / "config.json", preset="tiny")
    cfg, _ = C.parse_args(["--run-dir", str(tmp_path), "--resume"])
    assert cfg.run.resume and cfg.run.init_from is None and not cfg.run.init_curriculum


def test_init_curriculum_needs_init_from_and_a_curriculum(fake_trainer, tmp_path):
    """Without --init-from the flag is refused at config time; from a run whose env has no
    curriculum (the fake env) it is refused before the run compiles or trains."""
    with pytest.raises(ValueError, match="run.init_curriculum needs run.init_from"):
        fake_train_config(tmp_path / "x", **{"run.init_curriculum": True})
    source = train(fake_train_config(tmp_path / "a", **{"run.iterations": 1}), trainer=fake_trainer)
    staged = fake_train_config(
        tmp_path / "b",
        **{"run.iterations": 1, "run.init_from": str(source), "run.init_curriculum": True},
    )
    with pytest.raises(ValueError, match="holds no curriculum lanes"):
        train(staged, trainer=fake_trainer)
    assert not (tmp_path / "b" / COMPACT_DIR).exists()


def test_a_warm_start_reads_its_source_checkpoint_once(fake_trainer, tmp_path, monkeypatch):
    """--init-from with --run.init-curriculum and the optimiser: the lanes, the parameters and
    the Adam moments come from one read of the source's policy and compact items."""
    from lf2wb_jax.train import WarmSource, _warm_start, source_lanes

    source = train(fake_train_config(tmp_path / "a", **{"run.iterations": 1}), trainer=fake_trainer)
    reads = {"restore_policy": 0, "restore_compact": 0}

    def counting(name: str):
        read = getattr(ckpt, name)

        def counted(*args, **kwargs):
            reads[name] += 1
            return read(*args, **kwargs)

        return counted

    for name in reads:
        monkeypatch.setattr(ckpt, name, counting(name))
    cfg = fake_train_config(tmp_path / "b", **{"run.init_from": str(source)})
    opened = WarmSource.open(source)
    with pytest.raises(ValueError, match="holds no curriculum lanes"):  # the fake env has none
        source_lanes(opened, cfg)
    state = fake_trainer.init(jax.random.PRNGKey(0))
    _, _, step, carried = _warm_start(state, opened, True, cfg.ppo, None)
    assert step == 1 and "optimiser" in carried
    assert reads == {"restore_policy": 1, "restore_compact": 1}


def test_policy_loads_from_a_relative_compact_only_run_dir(fake_trainer, tmp_path, monkeypatch):
    """`python -m lf2wb_jax.evaluate pretrained/deltanet`: a relative path, compact/ only."""
    import shutil

    from lf2wb_jax.train import load_policy

    run_dir = train(
        fake_train_config(tmp_path / "rel", **{"run.iterations": 2}), trainer=fake_trainer
    )
    full = load_policy(run_dir)
    shutil.rmtree(run_dir / CHECKPOINT_DIR)
    monkeypatch.chdir(tmp_path)
    policy = load_policy("rel")
    assert policy.step == 2 and policy.path.name == "compact"
    for x, y in zip(jax.tree.leaves(policy.params), jax.tree.leaves(full.params), strict=True):
        np.testing.assert_array_equal(x, y)
