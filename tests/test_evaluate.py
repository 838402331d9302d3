"""Policy evaluation end to end: a real tiny checkpoint (trainer's API, `train.load_policy`) run
in a stand-in env whose outcomes are crafted, so the table's success rates are known exactly."""

from __future__ import annotations

import csv
import dataclasses
import json
import os
from pathlib import Path
from types import SimpleNamespace

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from brax.envs.base import State

from envs import randomize
from lf2wb_jax import evaluate as E
from lf2wb_jax import protocols as P
from tests.fixtures_train import fast_call

SCHEDULE_S = (0.2, 0.2)  # forward, backward seconds: 10 + 10 steps


class CraftedEnv:
    """The Lite3Env interface evaluate uses, with scripted outcomes per lane (`terrain_type`):
    lane 0 tracks the command exactly (success), lane 1 walks back only half the commanded
    distance (failure) and touches the terrain in the backward phase, lane 2 terminates at its
    12th step (failure) at level 0 only. The torso-frame velocity (privileged base_vel) is the
    commanded one times `gains` (forward phase, backward phase). Obs have the real env's shapes."""

    action_size = 12

    def __init__(self, cfg, gains=(1.0, 1.0)) -> None:
        self.cfg = cfg
        self.gains = gains
        self.dt = cfg.control.dt
        self.forward_steps = round(cfg.command.t_forward / self.dt)
        self.steps = self.forward_steps + round(cfg.command.t_backward / self.dt)
        cam = cfg.camera
        self.depth_shape = (cam.height, cam.width)
        self.num_params = randomize.params_vector(
            randomize.sample_params(
                jax.random.PRNGKey(0), cfg.randomization, cfg.control.n_substeps
            ),
            cfg.control.n_substeps,
        ).shape[0]
        from envs.elevation import map_shape

        self.map_shape = map_shape(cfg.map)

    def _obs(self, info):
        return {
            "proprio": jnp.zeros(45).at[42].set(info["command"][0]),
            "depth": jnp.ones(self.depth_shape),
            "depth_age": jnp.float32(0.0),
            "privileged": {
                "map": jnp.zeros(self.map_shape),
                "base_vel": jnp.stack([info["vx"], 0.0, 0.0]),
                "foot_contact": jnp.ones(4),
                "params": jnp.zeros(self.num_params),
            },
        }

    def _command(self, step):
        return jnp.stack([jnp.where(step >= self.forward_steps, -0.5, 0.5), 0.0, 0.0])

    def reset_on_lane(self, rng, level, terrain_type, clock, render=True):
        info = {
            "step": jnp.int32(0),
            "phase": jnp.int32(0),
            "command": self._command(0),
            "truncation": jnp.float32(0.0),
            "termination_cause": jnp.int32(0),
            "lane": jnp.asarray(terrain_type, jnp.int32),
            "level": jnp.asarray(level, jnp.int32),
            "vx": jnp.float32(0.0),
        }
        pipe = SimpleNamespace(qpos=jnp.zeros(19))
        return State(
            pipe,
            self._obs(info),
            jnp.float32(0),
            jnp.float32(0),
            {"body_collisions": jnp.float32(0)},
            info,
        )

    def step(self, state, action):
        info = dict(state.info)
        step = info["step"] + 1
        backward = info["phase"] == 1
        speed = jnp.where(backward & (info["lane"] == 1), 0.5, 1.0)
        x = state.pipeline_state.qpos[0] + speed * info["command"][0] * self.dt
        gain = jnp.where(backward, self.gains[1], self.gains[0])
        info["vx"] = (gain * speed * info["command"][0]).astype(jnp.float32)
        terminated = (info["lane"] == 2) & (info["level"] == 0) & (step == 12)
        timeout = step >= self.steps
        info.update(
            step=step,
            phase=(step >= self.forward_steps).astype(jnp.int32),
            truncation=(timeout & ~terminated).astype(jnp.float32),
            termination_cause=jnp.where(terminated, 3, 0).astype(jnp.int32),
        )
        info["command"] = self._command(step)
        collide = backward & (info["lane"] == 1)
        pipe = SimpleNamespace(qpos=state.pipeline_state.qpos.at[0].set(x))
        return state.replace(
            pipeline_state=pipe,
            obs=self._obs(info),
            done=(terminated | timeout).astype(jnp.float32),
            metrics={"body_collisions": collide.astype(jnp.float32)},
            info=info,
        )


jax.tree_util.register_pytree_node(
    SimpleNamespace, lambda s: ((s.qpos,), None), lambda _, c: SimpleNamespace(qpos=c[0])
)


def _cfg(**kw):
    base = dict(
        protocols=("P1",),
        durations=(("P1", *SCHEDULE_S),),
        deltas=(0.2, 0.8),
        trials=6,
        lanes_per_delta=3,
        batch=4,  # two batches: 4 + 2 (padded to 4)
    )
    base.update(kw)
    return E.EvalConfig(**base)


def test_evaluate_run_counts_crafted_outcomes(tiny_run_dir):
    cfg = _cfg()
    policy, cells = E.evaluate_run(
        tiny_run_dir, cfg, log=lambda s: None, make_env=lambda n, c: CraftedEnv(c)
    )
    assert policy.config.backbone in (
        "deltanet",
        "gated_deltanet",
        "linear_attention",
        "lstm",
        "transformer_xl",
    )
    assert [(c.protocol.name, c.delta) for c in cells] == [("P1", 0.2), ("P1", 0.8)]
    lanes = np.arange(6) % 3
    # Level 0: lanes 0 succeed, lanes 1 walk back half way, lanes 2 terminate; level 1: lanes 2 succeed.
    np.testing.assert_array_equal(cells[0].success, lanes == 0)
    np.testing.assert_array_equal(cells[1].success, lanes != 1)
    np.testing.assert_array_equal(cells[0].backward_collision, lanes == 1)
    np.testing.assert_array_equal(cells[0].collision_steps, np.where(lanes == 1, 10, 0))
    np.testing.assert_array_equal(cells[0].causes, np.where(lanes == 2, 3, 0))
    np.testing.assert_array_equal(cells[1].causes, np.zeros(6))
    rate, lo, hi = cells[0].rate()
    # Lane 0's trials all succeed, the others' all fail: 3 lanes count as 3 - 1 = 2 trials.
    np.testing.assert_array_equal(cells[0].lane, lanes)
    ref_lo, ref_hi = P.wilson_interval(2 / 6 * 2, 2)
    assert rate == pytest.approx(100 * 2 / 6)
    assert (lo, hi) == pytest.approx((100 * ref_lo, 100 * ref_hi))
    # RMSE traces stop where a trial terminated (step 12 is after the switch at step 10).
    assert np.isnan(cells[0].rmse[2, 12:]).all() and np.isfinite(cells[0].rmse[2, :12]).all()
    assert np.isfinite(cells[1].rmse).all()
    # Where they failed: lane 2 falls at the 12th step, 2 steps after the switch, having covered
    # 2 of the 10 commanded steps back; lane 1 walks back half way; nothing falls going forward.
    np.testing.assert_array_equal(cells[0].fell_forward, np.zeros(6, bool))
    np.testing.assert_array_equal(cells[0].fell_backward, lanes == 2)
    np.testing.assert_allclose(cells[0].backward_fraction, [1.0, 0.5, 0.2] * 2, rtol=1e-5)
    np.testing.assert_allclose(cells[1].backward_fraction, [1.0, 0.5, 1.0] * 2, rtol=1e-5)
    assert cells[0].fall_rates() == pytest.approx((0.0, 100 / 3))


def test_main_writes_the_promised_files_side_by_side(tiny_run_dir, tmp_path, monkeypatch):
    monkeypatch.setattr(E.registry, "make", lambda name, config: CraftedEnv(config))
    import shutil

    second = tmp_path / "second_run"
    shutil.copytree(tiny_run_dir, second)
    out = tmp_path / "cmp"
    args = [str(tiny_run_dir), str(second), "--protocols", "P1", "--durations", "P1=0.2,0.2",
            "--deltas", "0.2,0.8", "--trials", "3", "--lanes-per-delta", "3", "--out-dir", str(out)]  # fmt: skip
    paths = E.main(args)
    for run in (tiny_run_dir, second):
        for name in (
            "evaluation.md",
            "evaluation.csv",
            "evaluation_trials.csv",
            "evaluation_traces.npz",
            "evaluation_rmse.png",
            "evaluation_lag.png",
        ):
            assert (run / "eval" / name).stat().st_size > 0
    # Per trial: the positions re-score it; by the seen-ground rule they give its success again.
    trials = list(csv.DictReader(paths["trials_csv"].open()))
    assert len(trials) == 2 * 2 * 3 and {t["arm"] for t in trials} == {"memory"}
    for t in trials:
        x = {k: float(t[k]) for k in ("x_first", "x_rear_forward", "x_switch", "x_end")}
        rear = x["x_rear_forward"] - P.SEEN_MARGIN_M
        seen = min(x["x_switch"] - x["x_end"], x["x_switch"] - rear)
        ok = t["cause"] == "none" and seen >= 0.9 * float(t["commanded_backward_m"]) - 1e-4
        assert int(t["success"]) == ok, t
    assert [t["cause"] for t in trials[:3]] == ["none", "none", "fall"]  # lane 2 falls at level 0
    assert paths["markdown"] == out / "comparison.md"
    rows = list(csv.DictReader(paths["csv"].open()))
    assert len(rows) == 4  # 2 runs x 1 protocol x 2 deltas
    assert {r["protocol"] for r in rows} == {"P1"} and {float(r["delta"]) for r in rows} == {
        0.2,
        0.8,
    }
    assert [int(r["successes"]) for r in rows] == [1, 2, 1, 2] and {r["trials"] for r in rows} == {
        "3"
    }
    # Lane 2 falls 2 steps after the switch (level 0 only); lane 1 walks back half way.
    assert [r["fell_backward_pct"] for r in rows] == ["33.33", "0.00"] * 2
    assert [r["mean_backward_fraction"] for r in rows] == ["0.5667", "0.8333"] * 2
    md = paths["markdown"].read_text()
    assert (
        "P1 δ=0.2" in md and "33.3 [" in md and "66.7 [" in md and md.count("(second_run)") == 5
    )  # a row in each of the 5 tables
    assert "| deltanet (second_run) | 0.0 / 33.3 / 0.57 / 0.0 | 0.0 / 0.0 / 0.83 / 0.0 |" in md
    assert [r["past_start_pct"] for r in rows] == ["0.00"] * 4  # every walk back ends at the start
    # The lag at the end, re-scored from the trials CSV: the median over the survivors of the
    # commanded minus the walked distance (1 s is past the 0.2-s phase: no entry there).
    for r in rows:
        mine = [
            t for t in trials if t["run"] == r["run"] and float(t["delta"]) == float(r["delta"])
        ]
        ref = np.median([float(t["commanded_backward_m"]) - float(t["x_switch"]) + float(t["x_end"])
                         for t in mine if t["cause"] == "none"])  # fmt: skip
        assert float(r["lag_end_m"]) == pytest.approx(ref, abs=1e-4) and r["lag_1s_m"] == "nan"
    assert (out / "comparison_lag.png").stat().st_size > 0
    traces = np.load(out / "comparison_traces.npz")
    # Its trace starts at the switch's 0 (entry k is k steps after it, as the RMSE's is).
    lag_trace = traces["lag/deltanet (run)/P1/0.2"]
    assert lag_trace.shape == (11,) and lag_trace[0] == 0.0
    assert {k.startswith("lag/") for k in traces.files} == {True, False}
    assert "Where the walk back loses its distance" in md and "comparison_lag.png" in md
    assert (out / "comparison_rmse.png").stat().st_size > 0


def test_bad_input_is_a_clear_error(tmp_path, capsys):
    empty = tmp_path / "empty_run"
    empty.mkdir()
    with pytest.raises(FileNotFoundError, match="no complete checkpoint"):
        E.evaluate_run(empty, _cfg(), log=lambda s: None)
    with pytest.raises(FileNotFoundError, match="no such run directory"):
        E.evaluate_run(tmp_path / "missing", _cfg(), log=lambda s: None)
    with pytest.raises(SystemExit) as err:
        E.main([str(empty), "--protocols", "P1"])
    assert err.value.code == 2 and "no complete checkpoint" in capsys.readouterr().err
    with pytest.raises(ValueError, match="unknown protocol 'P7'"):
        E.EvalConfig(protocols=("P1", "P7"))
    with pytest.raises(SystemExit):
        E.main([str(empty), "--protocols", "P7"])
    assert "unknown protocol 'P7'" in capsys.readouterr().err
    with pytest.raises(ValueError, match="trials"):
        E.EvalConfig(trials=0)


def test_default_trials_bound_every_interval_to_five_points():
    n = E.EvalConfig().trials
    lo, hi = P.wilson_interval(np.arange(n + 1), n)
    assert np.max(hi - lo) / 2 <= 0.05


@pytest.mark.skipif(
    not os.environ.get("LF2WB_EVAL_REAL_ENV"),
    reason="compiles the MJX rollout of the real tiny env (~3 min on 2 CPU cores); "
    "set LF2WB_EVAL_REAL_ENV=1 to run it",
)
def test_evaluate_real_tiny_env(tiny_run_dir):
    cfg = _cfg(trials=2, lanes_per_delta=2, batch=2, zero_memory_at_switch=True)
    policy, cells = E.evaluate_run(tiny_run_dir, cfg, log=print)
    assert len(cells) == 2 and all(c.n == 2 for c in cells)
    assert all(np.isfinite(c.rmse[:, 0]).all() for c in cells)
    # The paired rollout on the real env (its state copied at the switch) against two plain
    # rollouts, never reset and reset at the switch: equal on a CPU, where MJX is deterministic
    # (on a GPU the reruns drift: why the ablation is paired).
    protocol = cfg.protocol_list()[0]
    env = E.registry.make(
        policy.config.run.env_name, config=E.eval_env_config(policy.config.env, protocol, cfg)
    )
    sched = protocol.schedule(env.dt)
    args = (
        policy.params,
        policy.normaliser,
        jax.random.split(jax.random.PRNGKey(3), 2),
        jnp.zeros(2, jnp.int32),
        jnp.arange(2, dtype=jnp.int32),
    )
    paired = E.make_rollout(env, policy, sched.total_steps, paired_at=sched.forward_steps)
    both = paired(*args, jnp.int32(-1))
    plain = E.make_rollout(env, policy, sched.total_steps)
    for arm, zero_at in enumerate((-1, sched.forward_steps)):
        ref = plain(*args, jnp.int32(zero_at))
        for name in ("alive", "phase"):
            np.testing.assert_array_equal(both[name][2 * arm : 2 * arm + 2], ref[name], name)
        for name in ("x", "rmse"):  # two compiled programs: equal up to float rounding
            np.testing.assert_allclose(
                both[name][2 * arm : 2 * arm + 2], ref[name], rtol=1e-5, atol=1e-6, err_msg=name
            )
    n_f = sched.forward_steps
    assert np.abs(both["rmse"][2:, n_f:] - both["rmse"][:2, n_f:]).max() > 0  # arms differ after


# ----------------------------------------------------------------------------------------------
# The memory ablation, velocity tracking, and what the command line says while it works

BACKBONES = ("deltanet", "gated_deltanet", "linear_attention", "lstm", "transformer_xl")


def _policy(kind: str):
    """A freshly initialised tiny-preset policy of backbone `kind` (no checkpoint on disk)."""
    from envs.constants import NUM_JOINTS
    from envs.elevation import map_shape
    from lf2wb_jax import config as config_lib
    from lf2wb_jax import normalizer as nz
    from lf2wb_jax import ppo, train
    from networks.estimator import example_obs

    cfg = config_lib.make_config("tiny", backbone=kind)
    env = CraftedEnv(cfg.env)
    nets = train.build_networks(cfg, NUM_JOINTS)
    cam = cfg.env.camera
    obs = example_obs(1, (cam.height, cam.width), 45, map_shape(cfg.env.map), env.num_params)
    params = ppo.init_params(nets, jax.random.PRNGKey(1), obs)
    normaliser = nz.init_normaliser(jax.tree.map(lambda x: x[0], ppo.normaliser_inputs(obs)))
    return train.LoadedPolicy(cfg, params, normaliser, nets.estimator, nets.actor_critic, 1, None)


def _rmse_with_resets(policy, env, level: int, lanes: np.ndarray, steps: int, reset_at: int):
    """Per-step map RMSE [N, T] of the policy in `env` with the estimator's reset flag raised at
    steps 0 and `reset_at`: the reference the ablation must equal (the crafted env's obs do not
    depend on the actions, so the trials see the same observations)."""
    n = len(lanes)
    keys = jax.random.split(jax.random.PRNGKey(0), n)
    state = jax.vmap(lambda k, ty: env.reset_on_lane(k, jnp.int32(level), ty, jnp.int32(0)))(
        keys, jnp.asarray(lanes, jnp.int32)
    )

    def body(carry, t):
        state, est = carry
        est, action, out = policy.act(est, state.obs, jnp.full((n,), (t == 0) | (t == reset_at)))
        rmse = jnp.sqrt(jnp.mean(jnp.square(out.map - state.obs["privileged"]["map"]), (-2, -1)))
        return (jax.vmap(env.step)(state, action), est), rmse

    init = (state, policy.estimator.initial_state(n))
    _, rmse = fast_call(lambda c: jax.lax.scan(body, c, jnp.arange(steps)), init)
    return np.asarray(rmse).T


def test_training_lanes_walk_the_runs_own_grid(tiny_run_dir):
    """benchmarks/training_lanes.py: trials on the run's own lanes (its terrain seed, levels and
    types, the evaluation's thigh rule), cycling the chosen types' lane indices."""
    from benchmarks.training_lanes import pooled, training_lanes_cell
    from lf2wb_jax.train import load_policy

    policy = load_policy(tiny_run_dir)
    terrain = policy.config.env.terrain
    built = []
    make_env = lambda n, c: built.append(c) or CraftedEnv(c)  # noqa: E731
    types = terrain.terrain_types[:2]
    cell = training_lanes_cell(policy, _cfg(trials=4), 0, types, make_env)
    (env_cfg,) = built
    assert env_cfg.terrain.seed == terrain.seed and env_cfg.terrain.deltas == terrain.deltas
    assert env_cfg.terrain.terrain_types == terrain.terrain_types
    assert env_cfg.episode.thigh_contact_terminates
    # Crafted lanes: type index 0 succeeds, 1 walks back half the distance.
    np.testing.assert_array_equal(cell.lane, [0, 1, 0, 1])
    np.testing.assert_array_equal(cell.success, [True, False, True, False])
    assert cell.delta == terrain.deltas[0]
    # Another terrain seed: the same grid, other lanes; pooled, the lanes stay apart.
    other = training_lanes_cell(policy, _cfg(trials=4), 0, types, make_env, terrain_seed=5)
    assert built[-1].terrain.seed == 5 and built[-1].terrain.deltas == terrain.deltas
    both = pooled([cell, other])
    assert both.n == 8 and np.unique(both.lane).size == 4
    np.testing.assert_array_equal(both.success, np.concatenate([cell.success, other.success]))
    with pytest.raises(ValueError, match="not among the run's"):
        training_lanes_cell(policy, _cfg(trials=4), 0, ("moon",), make_env)


def test_paired_successes_count_the_discordant_trials_with_a_sign_test():
    cell = lambda kept, zeroed: SimpleNamespace(  # noqa: E731
        success=np.array(kept), zeroed=SimpleNamespace(success=np.array(zeroed))
    )
    t, f = True, False
    assert E.paired_successes(cell([t, t, t, f, f], [f, f, t, f, t])) == (2, 1, 1.0)
    # 1 of 10 discordant trials the other way: p = 2 (C(10,0) + C(10,1)) / 2^10
    a, b, p = E.paired_successes(cell([t] * 9 + [f], [f] * 9 + [t]))
    assert (a, b) == (9, 1) and p == pytest.approx(2 * 11 / 1024)
    assert E.paired_successes(cell([t, f], [t, f]))[2] == 1.0  # nothing discordant
    with pytest.raises(ValueError, match="no memory-zeroed arm"):
        E.paired_successes(SimpleNamespace(success=np.array([t]), zeroed=None))


def test_paired_counts_by_lane_flip_each_lanes_net_count():
    # 2 lanes, all 6 discordant trials favouring the memory: p = 2 / 2^6 over trials, 2 / 2^2
    # over lanes; survival (nobody falls going forward) likewise.
    t, f = True, False
    kept = np.array([t, t, t, t, t, t, f, f])
    cell = SimpleNamespace(
        success=kept,
        fell_forward=np.zeros(8, bool),
        fell_backward=~kept,
        lane=np.array([0, 1, 0, 1, 0, 1, 0, 1]),
        zeroed=SimpleNamespace(success=np.zeros(8, bool), fell_backward=np.ones(8, bool)),
    )
    assert E.paired_successes(cell) == (6, 0, pytest.approx(2 / 64))
    assert E.paired_successes(cell, by_lane=True) == (6, 0, pytest.approx(0.5))
    assert E.paired_survival(cell, by_lane=True) == (6, 0, pytest.approx(0.5))
    assert E._fmt_paired(cell) == "6 / 0 (p = 0.031; by lane 0.5)"
    cell.lane = None
    assert E._fmt_paired(cell) == "6 / 0 (p = 0.031)"
    with pytest.raises(ValueError, match="Cell.lane"):
        E.paired_successes(cell, by_lane=True)


def test_paired_survival_counts_the_walks_back_survived_by_one_arm_only():
    t, f = True, False
    cell = SimpleNamespace(
        fell_forward=np.array([t, f, f, f, f, f]),  # trial 0 never walked back: not "of 5"
        fell_backward=np.array([f, f, t, f, f, t]),
        zeroed=SimpleNamespace(fell_backward=np.array([f, t, f, t, f, t])),
    )
    # memory only: trials 1 and 3; zeroed only: trial 2; both: 4; neither: 5
    assert E.paired_survival(cell) == (2, 1, 1.0)
    assert E._fmt_survival(cell) == "3 / 2 of 5; 2 / 1 (p = 1)"
    many = SimpleNamespace(
        fell_forward=np.zeros(12, bool),
        fell_backward=np.array([f] * 11 + [t]),
        zeroed=SimpleNamespace(fell_backward=np.array([t] * 10 + [f, f])),
    )
    a, b, p = E.paired_survival(many)  # 10 / 1: p = 2 (C(11,0) + C(11,1)) / 2^11
    assert (a, b) == (10, 1) and p == pytest.approx(2 * 12 / 2048)
    with pytest.raises(ValueError, match="no memory-zeroed arm"):
        E.paired_survival(SimpleNamespace(fell_forward=cell.fell_forward, zeroed=None))


def test_the_plan_counts_the_ablation_as_one_more_backward_phase():
    cfg = _cfg(protocols=("P1", "P3"), durations=(), trials=4, zero_memory_at_switch=True)
    p1, p3 = 500 + 500, 1000 + 1000  # steps of P1 (10 s -> 10 s) and P3 (20 s -> 20 s)
    assert cfg.planned_env_steps() == 4 * (2 * (p1 + p3) + 2 * (500 + 1000))
    assert cfg.planned_batches() == 2 * 2 * 1  # protocols x deltas x batches of 4
    tracked = dataclasses.replace(cfg, zero_memory_at_switch=False, tracking=True)
    assert tracked.planned_env_steps() == 4 * 3 * (p1 + p3)
    assert tracked.planned_batches() == 2 * 3


@pytest.mark.parametrize("kind", BACKBONES)
def test_zero_memory_at_switch_equals_a_reset_at_the_switch(kind):
    policy = _policy(kind)
    cfg = _cfg(deltas=(0.2,), trials=2, lanes_per_delta=2, batch=2, zero_memory_at_switch=True)
    envs = []
    cells = E.evaluate_policy(
        policy,
        cfg,
        log=lambda s: None,
        make_env=lambda n, c: envs.append(CraftedEnv(c)) or envs[-1],
    )
    cell = cells[0]
    n_f, normal, zeroed = cell.forward_steps, cell.rmse, cell.zeroed.rmse
    assert n_f == 10 and normal.shape == zeroed.shape == (2, 20)
    # The same trials up to the switch; from it on, the estimate starts from an empty memory.
    np.testing.assert_array_equal(zeroed[:, :n_f], normal[:, :n_f])
    assert np.abs(zeroed[:, n_f:] - normal[:, n_f:]).max() > 1e-4
    lanes = np.arange(2) % cfg.lanes_per_delta
    ref = _rmse_with_resets(policy, envs[0], 0, lanes, 20, reset_at=n_f)
    np.testing.assert_allclose(zeroed, ref, rtol=1e-5, atol=1e-6)
    # Both arms come from one paired rollout; the kept arm is the plain, never-reset trial.
    kept = _rmse_with_resets(policy, envs[0], 0, lanes, 20, reset_at=-1)
    np.testing.assert_allclose(normal, kept, rtol=1e-5, atol=1e-6)
    with pytest.raises(ValueError, match="switch step 20"):
        E.make_rollout(envs[0], policy, 20, paired_at=20)
    assert cell.zeroed.backward_rmse() == pytest.approx(P.pooled_rmse(ref[:, n_f:]), rel=1e-5)
    np.testing.assert_array_equal(
        cell.zeroed.success, cell.success
    )  # the crafted env ignores actions


def test_runs_of_one_architecture_share_a_compiled_rollout():
    """evaluate_policy's `compiled`: a second checkpoint of one architecture (other weights and
    curriculum rules, which no trial reads) reuses the first's rollout, and its trials equal
    those of a rollout compiled for it alone; another architecture compiles its own."""
    a = _policy("deltanet")
    curriculum = dataclasses.replace(a.config.env.curriculum, thigh_contact_blocks_promotion=True)
    env_b = dataclasses.replace(a.config.env, curriculum=curriculum)
    b = dataclasses.replace(
        a,
        config=dataclasses.replace(a.config, env=env_b),
        params=jax.tree.map(lambda x: 1.5 * x + 0.01, a.params),
    )
    cfg = _cfg(deltas=(0.2,), trials=2, lanes_per_delta=2, batch=2, zero_memory_at_switch=True)
    make = lambda n, c: CraftedEnv(c)  # noqa: E731
    logs: list[str] = []
    shared: dict = {}
    (cell_a,) = E.evaluate_policy(a, cfg, logs.append, make, compiled=shared)
    (cell_b,) = E.evaluate_policy(b, cfg, logs.append, make, compiled=shared)
    assert sum("compiled in" in line for line in logs) == 1, logs
    assert sum("compiled for an earlier run" in line for line in logs) == 1, logs
    (alone,) = E.evaluate_policy(b, cfg, lambda s: None, make)
    for shared_arm, own in ((cell_b, alone), (cell_b.zeroed, alone.zeroed)):
        np.testing.assert_allclose(shared_arm.rmse, own.rmse, rtol=1e-6, atol=1e-7)
    assert np.abs(cell_b.rmse - cell_a.rmse).max() > 1e-4  # each run's own weights
    env_cfg = E.eval_env_config(a.config.env, cfg.protocol_list()[0], cfg)
    keys = {E.rollout_key(p, env_cfg, 20, 10, 2) for p in (a, b)}
    assert len(keys) == 1 and E.rollout_key(_policy("lstm"), env_cfg, 20, 10, 2) not in keys
    assert E.rollout_key(a, env_cfg, 20, None, 2) not in keys  # the plain rollout differs


def test_where_trials_fail_from_records():
    sched = P.Protocol("T", 0.1, 0.1).schedule()  # 5 + 5 steps of 0.02 s
    protocol = sched.protocol
    cmd = np.where(np.arange(10) < 5, 0.5, -0.5)[None].repeat(3, 0)  # 0.05 m commanded back
    x = np.cumsum(np.where(np.arange(10) < 5, 0.01, -0.01), dtype=float)[None].repeat(3, 0)
    terminated = np.zeros((3, 10), bool)
    terminated[1, 2] = True  # trial 1 falls going forward
    terminated[2, 7] = True  # trial 2 falls walking back, 3 of 5 backward steps done
    x[2, 8:] = 9.0  # where a fallen robot lies later does not count
    alive = ~np.maximum.accumulate(np.roll(terminated, 1, axis=1), axis=1)
    rec = {
        "terminated": terminated,
        "x": x,
        "cmd_vx": cmd,
        "collision": np.zeros((3, 10), bool),
        "alive": alive,
        "rmse": np.ones((3, 10)),
        "cause": terminated.astype(int) * 2,
    }
    cell = E.cell_from_records(protocol, 0.2, sched, rec, 0.02)
    np.testing.assert_array_equal(cell.success, [True, False, False])
    np.testing.assert_array_equal(cell.fell_forward, [False, True, False])
    np.testing.assert_array_equal(cell.fell_backward, [False, False, True])
    np.testing.assert_allclose(cell.backward_fraction, [1.0, np.nan, 0.6], rtol=1e-9)
    assert cell.fall_rates() == pytest.approx((100 / 3, 100 / 3))
    assert cell.mean_backward_fraction() == pytest.approx(0.8)  # over the two that reached it
    np.testing.assert_array_equal(cell.past_start, [False, False, False])
    np.testing.assert_array_equal(cell.end_step, [9, 2, 7])
    nan = np.nan  # trial 1 fell at step 2: no switch, its rearmost x only up to its fall
    marks = [[0.01, 0.01, 0.05, 0.0], [0.01, 0.01, nan, 0.03], [0.01, 0.01, 0.05, 0.02]]
    np.testing.assert_allclose(cell.x_marks, marks, atol=1e-12)
    np.testing.assert_allclose(cell.commanded_backward, 0.05, rtol=1e-9)
    # The lag: trials 0 and 2 track the command (0); trial 2's stops at its fall (its terminating
    # step is its last), trial 1 never walked back.
    np.testing.assert_allclose(cell.lag[0], 0.0, atol=1e-12)
    np.testing.assert_allclose(cell.lag[2, :3], 0.0, atol=1e-12)
    assert np.isnan(cell.lag[2, 3:]).all() and np.isnan(cell.lag[1]).all()
    # Trial 0 standing for the first 2 backward steps: 0.01 m behind each, then tracking.
    late = dict(rec, x=rec["x"].copy())
    late["x"][0, 5:] = np.concatenate([[0.05, 0.05], 0.05 - 0.01 * np.arange(1, 4)])
    cell_late = E.cell_from_records(protocol, 0.2, sched, late, 0.02)
    np.testing.assert_allclose(cell_late.lag[0], [0.01, 0.02, 0.02, 0.02, 0.02], atol=1e-12)
    # Medians over the trials still walking: 0.02 s in (after the first backward step) trials 0
    # and 2 (0.01, 0), 0.04 s in the same (0.02, 0); at the end the survivor, trial 0, alone.
    medians = cell_late.lag_medians(seconds=(0.02, 0.04, 1.0))
    assert medians == pytest.approx([0.005, 0.01, np.nan, 0.02], nan_ok=True)
    # A trial that falls on the last step has not survived: trial 2 tracking to step 9 and
    # falling there leaves trial 0's 0.02 as the end median (with trial 2's 0 it would be 0.01).
    fell_last = np.zeros((3, 10), bool)
    fell_last[1, 2] = fell_last[2, 9] = True
    on_last = dict(late, x=late["x"].copy(), terminated=fell_last, cause=fell_last.astype(int) * 2)
    on_last["x"][2] = on_last["x"][1]  # trial 1's x: the tracking walk
    before = np.pad(fell_last[:, :-1], ((0, 0), (1, 0)))  # a fall ends the steps after it
    on_last["alive"] = ~np.maximum.accumulate(before, axis=1)
    cell_last = E.cell_from_records(protocol, 0.2, sched, on_last, 0.02)
    assert np.isfinite(cell_last.lag[2, -1])
    assert cell_last.lag_medians(seconds=())[-1] == pytest.approx(0.02, abs=1e-12)
    # Commanded 0.5 m back, trial 0 stops 0.05 m in and backs the whole 0.5 m, onto ground
    # 0.45 m behind its start: over the forward walk's ground only 0.04 m + the 0.25 m margin.
    stall = dict(rec, x=rec["x"].copy(), cmd_vx=np.where(cmd > 0, cmd, -5.0))
    stall["x"][0] = np.cumsum(np.where(np.arange(10) < 5, 0.01, -0.1))
    cell = E.cell_from_records(protocol, 0.2, sched, stall, 0.02)
    np.testing.assert_array_equal(cell.success, [False, False, False])
    np.testing.assert_allclose(cell.backward_fraction[0], 1.0, rtol=1e-9)
    np.testing.assert_array_equal(cell.past_start, [True, False, False])
    assert cell.past_start_rate() == pytest.approx(100 / 3)


def test_tracking_error_per_phase_from_records():
    sched = P.Protocol("T", 0.1, 0.1).schedule()  # 5 + 5 steps
    cmd = np.where(np.arange(10) < 5, 0.5, -0.4)[None].repeat(3, 0)
    vx = cmd.copy()
    vx[0] += 0.1  # trial 0: 0.1 m/s off throughout
    vx[1, :5] -= 0.3  # trial 1: 0.3 forward, exact backward
    vx[1, 0] = 9.0  # ... except in the settling step, left out
    vx[2] += 0.2  # trial 2 falls at step 7: its steps 7.. do not count
    vx[2, 7:] = 5.0
    alive = np.ones((3, 10), bool)
    alive[2, 8:] = False
    terminated = np.zeros((3, 10), bool)
    terminated[2, 7] = True
    x = np.cumsum(vx * sched.dt, axis=1)  # base x after each step
    rec = {"vx": vx, "cmd_vx": cmd, "alive": alive, "terminated": terminated, "x": x}
    tr = E.tracking_from_records(sched.protocol, sched, rec, settle_s=0.02)
    np.testing.assert_allclose(tr.forward_error, [0.1, 0.3, 0.2], atol=1e-12)
    np.testing.assert_allclose(tr.backward_error, [0.1, 0.0, 0.2], atol=1e-12)  # step 6 only
    np.testing.assert_array_equal(tr.terminated, [False, False, True])
    mean, sd, n = tr.forward()
    assert (mean, sd, n) == pytest.approx((0.2, 0.1, 3))
    assert tr.backward()[:2] == pytest.approx((0.1, 0.1))
    # Which way: trial 0 walks 0.1 m/s fast forward and 0.1 m/s slow backward (cmd -0.4, vx
    # -0.3), trial 1 0.3 slow forward, trial 2 0.2 fast forward and 0.2 slow back at step 6.
    np.testing.assert_allclose(tr.forward_shortfall, [-0.1, 0.3, -0.2], atol=1e-12)
    np.testing.assert_allclose(tr.backward_shortfall, [0.1, 0.0, 0.2], atol=1e-12)
    (f_mean, _, _), (b_mean, _, b_n) = tr.shortfalls()
    assert (f_mean, b_mean, b_n) == pytest.approx((0.0, 0.1, 3))
    # The success rule on these trials, the switch's first step included: commanded 0.4 m/s x 5
    # steps; trial 0 walks back at 0.3 (0.75 of it), trial 1 all of it, trial 2 up to its fall
    # at step 7 (its 5 m/s then carries it forward: -2.3 of it; the steps after do not count).
    ends = [10, 10, 8]
    walked = [-vx[i, 5:e].sum() / (0.4 * 5) for i, e in enumerate(ends)]
    np.testing.assert_allclose(tr.backward_fraction, walked, rtol=1e-9)
    np.testing.assert_allclose(walked, [0.75, 1.0, -2.3], rtol=1e-9)
    np.testing.assert_array_equal(tr.success, [False, True, False])
    assert tr.flat_success() == pytest.approx((100 / 3, 0.75))
    # A trial that falls going forward has no backward fraction.
    terminated[1, 3] = True
    tr = E.tracking_from_records(sched.protocol, sched, {**rec, "terminated": terminated}, 0.02)
    assert np.isnan(tr.backward_fraction[1]) and not tr.success[1]


def test_main_reports_the_ablation_and_tracking_and_says_what_it_does(
    tiny_run_dir, tmp_path, monkeypatch, capsys
):
    monkeypatch.setattr(E.registry, "make", lambda name, config: CraftedEnv(config, (0.8, 0.6)))
    import shutil

    run = tmp_path / "run"
    shutil.copytree(tiny_run_dir, run)
    args = [str(run), "--protocols", "P1", "--durations", "P1=0.2,0.2", "--deltas", "0.2",
            "--trials", "3", "--lanes-per-delta", "3", "--batch", "2", "--zero-memory-at-switch",
            "--tracking", "--tracking-settle-s", "0.04"]  # fmt: skip
    paths = E.main(args)
    out, err = capsys.readouterr()
    # Where it writes comes first, before any compile; then what it compiles; the paths at the end.
    where = out.index(f"results of {run} go to {run / 'eval'}/")
    assert where < out.index(
        "compiling the rollout of P1 (F0.2s->B0.2s) (20 steps x 2 trials, twice that from the "
        "switch at step 10)"
    )
    assert out.index("compiled in") < out.index("evaluate: wrote")
    assert out.rstrip().endswith(str(run / "eval" / "eval_config.json"))
    for p in paths.values():
        assert f"  {p}\n" in out and p.stat().st_size > 0
    # A progress bar over the 2 + 2 batches (the cell with its ablation in the same paired
    # rollout, tracking) with an ETA.
    assert "4/4" in err and "batch" in err and "<" in err
    md = paths["markdown"].read_text()
    assert md.startswith("# Policy evaluation: deltanet (run)\n")
    assert "(evaluation)" not in md and "## Memory zeroed at the forward->backward switch" in md
    assert "Paired: trials that succeed with the memory only" in md
    assert "Paired survival of the walk back" in md
    assert "| deltanet (run) | P1 (F0.2s->B0.2s) | 3 | 0 | 0.100 ± 0.000 | 0.200 ± 0.000 |" in md
    row = next(csv.DictReader(paths["csv"].open()))
    assert row["zeroed_successes"] == "1" and float(row["zeroed_backward_rmse_m"]) > 0
    arms = [t["arm"] for t in csv.DictReader(paths["trials_csv"].open())]
    assert arms == ["memory"] * 3 + ["zeroed"] * 3  # each trial of the cell, then its ablation
    track = next(csv.DictReader(paths["tracking_csv"].open()))
    assert float(track["forward_mean_mps"]) == pytest.approx(0.1, abs=1e-5)
    assert float(track["backward_mean_mps"]) == pytest.approx(0.2, abs=1e-5)
    assert track["backward_trials"] == "3" and track["settle_s"] == "0.04"
    # The crafted flat lane moves x by the command itself: every trial walks all of it back.
    assert track["flat_success_pct"] == "100.00"
    assert float(track["median_backward_fraction"]) == pytest.approx(1.0, abs=1e-4)
    # Without --tracking, a later evaluation of the run into --out-dir leaves RUN/eval as it was
    # and writes no tracking table, and one into RUN/eval removes the earlier tracking table.
    quick = [str(run), "--protocols", "P1", "--durations", "P1=0.2,0.2", "--deltas", "0.2",
             "--trials", "2", "--lanes-per-delta", "2"]  # fmt: skip
    before = {p.name: p.read_bytes() for p in (run / "eval").iterdir()}
    elsewhere = E.main([*quick, "--out-dir", str(tmp_path / "elsewhere")])
    assert elsewhere["markdown"] == tmp_path / "elsewhere" / "evaluation.md"
    assert {p.name: p.read_bytes() for p in (run / "eval").iterdir()} == before
    assert not (tmp_path / "elsewhere" / "evaluation_tracking.csv").exists()
    E.main(quick)
    assert not (run / "eval" / "evaluation_tracking.csv").exists()
    assert next(csv.DictReader((run / "eval" / "evaluation.csv").open()))["trials"] == "2"


def test_thigh_contact_continues_reaches_every_env_and_the_report(
    tiny_run_dir, tmp_path, monkeypatch, capsys
):
    """--thigh-contact-continues (a diagnostic) builds every env of the evaluation, cells and
    flat lanes alike, with thigh contacts not ending a trial, and the report says so; without
    it every env ends a trial on a thigh, as the protocols define success."""
    made = []

    def make(name, config):
        if config.command.t_forward == 0.2:  # the protocol's envs, not the run's own
            made.append(config.episode.thigh_contact_terminates)
        return CraftedEnv(config, (0.8, 0.6))

    monkeypatch.setattr(E.registry, "make", make)
    args = [str(tiny_run_dir), "--protocols", "P1", "--durations", "P1=0.2,0.2", "--deltas",
            "0.2", "--trials", "2", "--lanes-per-delta", "2", "--batch", "2", "--tracking",
            "--tracking-settle-s", "0.04"]  # fmt: skip
    paths = E.main([*args, "--out-dir", str(tmp_path / "strict")])
    assert made == [True, True] and "Thigh contacts do not end" not in paths["markdown"].read_text()
    made.clear()
    paths = E.main([*args, "--thigh-contact-continues", "--out-dir", str(tmp_path / "loose")])
    assert made == [False, False]
    assert "Thigh contacts do not end a trial here" in paths["markdown"].read_text()
    out = capsys.readouterr().out  # said once, before the work, in the plan
    assert out.count("a diagnostic: thigh contacts do not end a trial") == 1
    saved = json.loads((tmp_path / "loose" / "eval_config.json").read_text())
    assert saved["thigh_contact_ends"] is False


def test_a_large_job_on_a_cpu_suggests_smaller_options():
    big = E._plan_lines(E.EvalConfig(), [Path("runs/a")], [Path("runs/a/eval")], None)
    assert big[0].startswith("evaluate: 1 run x 5 protocols x 4 deltas x 381 trials = ")
    assert any(E.QUICK_OPTIONS in line for line in big) == (jax.devices()[0].platform == "cpu")
    runs = [Path("runs/a"), Path("runs/b")]
    small = E._plan_lines(_cfg(trials=3), runs, [r / "eval" for r in runs], Path("cmp"))
    assert not any(E.QUICK_OPTIONS in line for line in small)
    assert "  the runs side by side go to cmp/ (comparison.md, .csv, ...)" in small
    with pytest.raises(ValueError, match="tracking_settle_s=0.2 s leaves nothing"):
        _cfg(tracking=True, tracking_settle_s=0.2)


def test_a_run_without_checkpoints_is_named_once(tmp_path):
    from lf2wb_jax.evaluate import EvalConfig, evaluate_run

    (tmp_path / "empty" / "checkpoints").mkdir(parents=True)
    with pytest.raises(FileNotFoundError) as info:
        evaluate_run(tmp_path / "empty", EvalConfig(trials=1), log=lambda _: None)
    message = str(info.value)
    assert message.count("no complete checkpoint") == 1 and "empty" in message, message
