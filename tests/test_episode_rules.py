"""The env's per-step rules as pure functions: touchdowns (air time), episode end, drawn phase
lengths, level deltas."""

from __future__ import annotations

import dataclasses
import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs import lite3
from envs import terrain as tr
from lf2wb_jax import protocols as P

DT = 0.02


def _legged_gym_air_time(contacts: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """legged_gym's `_reward_feet_air_time` bookkeeping, transcribed loop by loop: [T, 4] bools ->
    (first_contact [T, 4], air time scored at each first contact [T, 4])."""
    last = np.zeros(4, bool)
    air = np.zeros(4)
    firsts, swings = [], []
    for contact in contacts:
        contact_filt = np.logical_or(contact, last)
        last = contact
        first = (air > 0.0) * contact_filt
        air = air + dt
        firsts.append(first.astype(bool))
        swings.append(air * first)
        air = air * ~contact_filt
    return np.array(firsts), np.array(swings)


def _touchdowns(contacts: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """The env's `touchdowns` run over [T, 4] contacts, from no air time and no earlier contact."""
    last = jnp.zeros(4, bool)
    air = jnp.zeros(4)
    firsts, swings = [], []
    for contact in contacts:
        first, swing, air = lite3.touchdowns(jnp.asarray(contact), last, air, dt)
        last = jnp.asarray(contact)
        firsts.append(np.asarray(first))
        swings.append(np.asarray(swing) * np.asarray(first))
    return np.array(firsts), np.array(swings)


def test_touchdowns_match_legged_gym_on_random_contacts():
    rng = np.random.default_rng(0)
    contacts = rng.random((200, 4)) < 0.6  # flickers, one-step lifts and long swings
    first, swing = _touchdowns(contacts, DT)
    ref_first, ref_swing = _legged_gym_air_time(contacts, DT)
    assert ref_first.sum() > 20  # the sequence exercises touchdowns
    np.testing.assert_array_equal(first, ref_first)
    np.testing.assert_allclose(swing, ref_swing, atol=1e-6)


@pytest.mark.parametrize("lift", [1, 2, 3, 10])
def test_a_swing_of_k_steps_scores_k_dt_and_a_one_step_lift_is_a_flicker(lift):
    contacts = np.ones((30, 4), bool)
    contacts[5 : 5 + lift, 0] = False  # foot 0 airborne for `lift` control steps
    first, swing = _touchdowns(contacts, DT)
    assert not first[:, 1:].any()  # feet that stayed down never "touch down"
    if lift == 1:
        assert not first.any()
    else:
        assert np.flatnonzero(first[:, 0]).tolist() == [5 + lift]
        assert swing[5 + lift, 0] == pytest.approx(lift * DT)


def test_episode_end_thigh_rule_causes_and_truncation():
    f, t = jnp.asarray(False), jnp.asarray(True)
    thigh = jnp.array([False, False, True, False])
    none4 = jnp.zeros(4, bool)

    def end(torso=f, thighs=none4, tilted=f, fallen=f, finite=t, timeout=f, thigh_terminates=False):
        out = lite3.episode_end(torso, thighs, tilted, fallen, finite, timeout, thigh_terminates)
        return tuple(int(x) for x in out)

    C = lite3
    assert end() == (0, 0, C.CAUSE_NONE)
    assert end(thighs=thigh) == (0, 0, C.CAUSE_NONE)  # training: a thigh only costs reward
    assert end(thighs=thigh, thigh_terminates=True) == (1, 0, C.CAUSE_THIGH_CONTACT)
    assert end(torso=t) == (1, 0, C.CAUSE_TORSO_CONTACT)
    # A torso outranks a thigh touching down on the same step.
    assert end(torso=t, thighs=thigh, thigh_terminates=True) == (1, 0, C.CAUSE_TORSO_CONTACT)
    assert end(timeout=t) == (0, 1, C.CAUSE_TIMEOUT)  # a pure time-out is a truncation
    # A termination on the last step outranks the time-out, and the causes keep their order.
    assert end(tilted=t, timeout=t) == (1, 0, C.CAUSE_ORIENTATION)
    assert end(fallen=t, tilted=t) == (1, 0, C.CAUSE_ORIENTATION)
    assert end(fallen=t) == (1, 0, C.CAUSE_FALL)
    assert end(torso=t, finite=f) == (1, 0, C.CAUSE_NONFINITE)
    for flags in itertools.product([False, True], repeat=5):  # never both; any check ends it
        torso, tilted, fallen, finite, timeout = (jnp.asarray(x) for x in flags)
        term, trunc, _ = end(torso, none4, tilted, fallen, finite, timeout)
        assert not (term and trunc)
        assert term == (flags[0] or flags[1] or flags[2] or not flags[3])


def test_protocols_end_a_trial_on_thigh_contact_whatever_training_used():
    env_cfg = lite3.EnvConfig()
    assert env_cfg.episode.thigh_contact_terminates is False
    proto = P.get_protocols("P1")[0]
    cfg = P.protocol_env_config(env_cfg, proto, (0.2,), ("steps",), seed=7)
    assert cfg.episode.thigh_contact_terminates is True
    # Nothing else of the episode changes.
    assert dataclasses.replace(cfg.episode, thigh_contact_terminates=False) == env_cfg.episode


def _schedules(cfg: lite3.EnvConfig, n: int = 4000) -> np.ndarray:
    keys = jax.random.split(jax.random.PRNGKey(2), n)
    return np.asarray(jax.vmap(lambda k: lite3.sample_schedule(k, cfg))(keys))


def test_fixed_phases_give_every_episode_the_configured_schedule():
    cfg = lite3.EnvConfig()
    assert not cfg.command.varied and cfg.command.longest == (10.0, 10.0)
    sched = _schedules(cfg, 64)
    np.testing.assert_array_equal(sched, np.broadcast_to([500, 1000], sched.shape))
    assert (cfg.forward_steps, cfg.episode_steps) == (500, 1000)


def test_drawn_phases_span_their_ranges_in_whole_control_steps():
    cmd = lite3.CommandConfig(
        t_forward=10.0, t_forward_max=30.0, t_backward=5.0, t_backward_max=30.0
    )
    cfg = dataclasses.replace(lite3.EnvConfig(), command=cmd)
    assert cmd.varied and cmd.longest == (30.0, 30.0)
    assert cmd.describe() == "10-30 s forward → 5-30 s back"
    assert lite3.CommandConfig().describe() == "10 s forward → 10 s back"
    assert (cfg.forward_steps, cfg.episode_steps) == (1500, 3000)  # the longest episode
    sched = _schedules(cfg)
    fwd, bwd = sched[:, 0], sched[:, 1] - sched[:, 0]
    assert sched.dtype == np.int32
    # U(10 s, 30 s) and U(5 s, 30 s) at 50 Hz: both ends reachable, means in the middle.
    assert fwd.min() >= 500 and fwd.max() <= 1500 and bwd.min() >= 250 and bwd.max() <= 1500
    assert fwd.min() < 510 and fwd.max() > 1490 and bwd.min() < 260 and bwd.max() > 1490
    assert abs(fwd.mean() - 1000) < 15 and abs(bwd.mean() - 875) < 15
    assert abs(np.corrcoef(fwd, bwd)[0, 1]) < 0.05  # drawn independently
    # One phase drawn, the other fixed.
    only_b = dataclasses.replace(cfg, command=dataclasses.replace(cmd, t_forward_max=None))
    sched = _schedules(only_b, 500)
    assert np.all(sched[:, 0] == 500) and np.ptp(sched[:, 1]) > 500


@pytest.mark.parametrize(
    ("field", "value", "match"),
    [
        ("t_forward_max", 5.0, "CommandConfig.t_forward_max must be None or >= t_forward"),
        ("t_backward_max", 9.9, "CommandConfig.t_backward_max must be None or >= t_backward"),
        ("t_backward_max", float("inf"), "CommandConfig.t_backward_max"),
    ],
)
def test_a_drawn_phase_shorter_than_its_base_is_refused(field, value, match):
    with pytest.raises(ValueError, match=match):
        lite3.CommandConfig(**{field: value})


def test_the_lane_must_hold_the_longest_drawn_forward_phase():
    terrain = dataclasses.replace(tr.TerrainConfig(), protocol_forward_s=10.0, lane_length=14.0)
    lite3.EnvConfig(terrain=terrain)  # 10 s at 1 m/s fits a 14 m lane
    with pytest.raises(ValueError, match="TerrainConfig.lane_length=14.0: too short for 20.0 s"):
        lite3.EnvConfig(terrain=terrain, command=lite3.CommandConfig(t_forward_max=20.0))


def test_protocols_fix_their_phases_whatever_training_drew():
    cmd = lite3.CommandConfig(t_forward_max=30.0, t_backward_max=30.0)
    env_cfg = lite3.EnvConfig(command=cmd)
    proto = P.get_protocols("P3")[0]
    cfg = P.protocol_env_config(env_cfg, proto, (0.2,), ("steps",), seed=7)
    assert not cfg.command.varied
    assert (cfg.command.t_forward, cfg.command.t_backward) == (20.0, 20.0)
    assert (cfg.forward_steps, cfg.episode_steps) == (1000, 2000)


@pytest.mark.parametrize("num_levels", [1, 2, 10])
def test_level_zero_is_flat_and_the_top_level_is_delta_one(num_levels):
    cfg = dataclasses.replace(tr.TerrainConfig(), num_levels=num_levels)
    deltas = cfg.deltas
    assert len(deltas) == num_levels and deltas[-1] == 1.0
    assert np.all(np.diff(deltas) > 0)
    if num_levels > 1:
        assert deltas[0] == 0.0
        for kind in tr.TERRAIN_TYPES:  # every lane type is flat at level 0
            heights = tr.lane_profile(cfg, deltas[0], kind, np.random.default_rng(0))
            assert np.ptp(heights) == 0.0, kind
