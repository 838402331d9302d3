"""Reward and command design: a standing, tracking robot earns a positive step reward even with
the initial exploration noise; dying never pays; the backward command stays on seen terrain."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs import constants as C
from envs import lite3, rewards
from envs.lite3 import CommandConfig, sample_speeds

DT = 0.02


def _inputs(action_noise: float = 1.0, terminated: bool = False, seed: int = 0, **kw):
    """A Lite3 standing at its nominal height on flat ground, tracking `command` exactly, whose
    actions are independent draws of the initial policy's noise (std `action_noise` per joint)."""
    k1, k2 = jax.random.split(jax.random.PRNGKey(seed))
    command = jnp.array([0.5, 0.0, 0.0])
    q0 = jnp.asarray(C.DEFAULT_POSE, jnp.float32)
    base = dict(
        command=command,
        base_lin_vel=command,
        base_ang_vel=jnp.zeros(3),
        gravity=jnp.array([0.0, 0.0, -1.0]),
        base_height=jnp.float32(C.STANDING_BASE_HEIGHT),
        body_collisions=jnp.float32(0.0),
        foot_stumble=jnp.zeros(4, bool),
        first_contact=jnp.zeros(4, bool),
        feet_air_time=jnp.zeros(4),
        action=action_noise * jax.random.normal(k1, (12,)),
        last_action=action_noise * jax.random.normal(k2, (12,)),
        torques=jnp.full(12, 5.0),  # N m: holding the stance
        dq=jnp.zeros(12),
        last_dq=jnp.zeros(12),
        q=q0,
        q_low=q0 - 1.0,
        q_high=q0 + 1.0,
        terminated=jnp.asarray(terminated),
        dt=DT,
    )
    base.update(kw)
    return rewards.RewardInputs(**base)


def test_standing_tracking_robot_earns_a_positive_step_reward():
    cfg = rewards.RewardConfig()
    unclipped = dataclasses.replace(cfg, only_positive_rewards=False)
    totals = [float(rewards.compute_reward(_inputs(seed=s), unclipped)[0]) for s in range(64)]
    # Even unclipped, with std-1 exploration noise on every joint, tracking pays more than the
    # noise costs (at the old action_rate = -0.1 the mean was negative: dying early paid).
    assert np.mean(totals) > 0.01 and np.min(totals) > 0.0, (np.mean(totals), np.min(totals))
    old = dataclasses.replace(unclipped, action_rate=-0.1)
    assert np.mean([float(rewards.compute_reward(_inputs(seed=s), old)[0]) for s in range(64)]) < 0


def test_tracking_still_pays_while_a_shank_touches():
    # With one body part on the ground, tracking must still earn more than the contact costs
    # (else the clip at 0 hides the tracking signal: at collision = -10 body contact doubled in
    # the first GPU run), and every contact must cost something.
    cfg = dataclasses.replace(rewards.RewardConfig(), only_positive_rewards=False)
    clean = float(rewards.compute_reward(_inputs(action_noise=0.0), cfg)[0])
    kneel = float(rewards.compute_reward(_inputs(action_noise=0.0, body_collisions=1.0), cfg)[0])
    assert 0.0 < kneel < clean
    old = dataclasses.replace(cfg, collision=-10.0)
    assert float(rewards.compute_reward(_inputs(action_noise=0.0, body_collisions=1.0), old)[0]) < 0


def test_alive_steps_never_score_below_zero_and_termination_always_costs():
    cfg = rewards.RewardConfig()
    # A robot failing every term (no tracking, tilted, colliding, jerky) still scores >= 0 alive...
    bad = dict(
        base_lin_vel=jnp.array([-1.0, 1.0, 1.0]),
        base_ang_vel=jnp.array([2.0, 2.0, 2.0]),
        gravity=jnp.array([0.7, 0.0, -0.7]),
        body_collisions=jnp.float32(3.0),
        action_noise=3.0,
    )
    alive, terms = rewards.compute_reward(_inputs(**bad), cfg)
    assert float(alive) == 0.0 and sum(float(v) for v in terms.values()) < 0.0
    assert float(rewards.clipped_to_zero(terms, cfg)) == 1.0  # ...which the metric reports
    unclipped = dataclasses.replace(cfg, only_positive_rewards=False)
    assert float(rewards.clipped_to_zero(terms, unclipped)) == 0.0
    assert float(rewards.clipped_to_zero(rewards.compute_reward(_inputs(), cfg)[1], cfg)) == 0.0
    # ...and the termination penalty comes after the clip, so terminating is strictly worse.
    dead, terms = rewards.compute_reward(_inputs(terminated=True, **bad), cfg)
    np.testing.assert_allclose(float(dead), cfg.termination * DT, rtol=1e-6)
    good, _ = rewards.compute_reward(_inputs(), cfg)
    good_dead, _ = rewards.compute_reward(_inputs(terminated=True), cfg)
    np.testing.assert_allclose(float(good_dead), float(good) + cfg.termination * DT, rtol=1e-5)


def test_unclipped_collision_costs_every_touching_part_where_the_clip_hides_it():
    # A badly tracking step with legs on the terrain: the clip at 0 makes a second and a third
    # touching part free; with unclipped_terms = ("collision",) each one costs collision * dt.
    cfg = rewards.RewardConfig()
    kept = dataclasses.replace(cfg, unclipped_terms=("collision",))
    slow = dict(base_lin_vel=jnp.array([0.0, 0.4, 0.0]), action_noise=3.0)
    totals = {}
    for name, c in (("clipped", cfg), ("kept", kept)):
        totals[name] = [
            float(rewards.compute_reward(_inputs(body_collisions=jnp.float32(n), **slow), c)[0])
            for n in (1, 2, 3)
        ]
    assert totals["clipped"] == [0.0, 0.0, 0.0]
    np.testing.assert_allclose(np.diff(totals["kept"]), cfg.collision * DT, rtol=1e-5)
    # The rest is clipped as before: the total is the clipped rest plus the contacts' cost.
    _, terms = rewards.compute_reward(_inputs(body_collisions=jnp.float32(2.0), **slow), kept)
    rest = sum(float(v) for k, v in terms.items() if k not in ("collision", "termination"))
    np.testing.assert_allclose(totals["kept"][1], max(rest, 0.0) + float(terms["collision"]))
    assert float(rewards.clipped_to_zero(terms, kept)) == float(rest < 0)
    # A clean, tracking step is unchanged; a name that is no term is refused by name.
    good = _inputs()
    assert float(rewards.compute_reward(good, kept)[0]) == float(
        rewards.compute_reward(good, cfg)[0]
    )
    with pytest.raises(ValueError, match="unclipped_terms: 'colision' is not a reward term"):
        rewards.RewardConfig(unclipped_terms=("colision",))


@pytest.mark.parametrize(
    "command",
    [
        CommandConfig(),
        CommandConfig(forward_speed=(0.1, 0.4), backward_speed=(0.3, 0.8)),
        CommandConfig(t_forward=20.0, t_backward=10.0),
        CommandConfig(t_forward=10.0, t_backward=20.0),
        CommandConfig(t_forward=1.0, t_backward=1.0),
    ],
)
def test_backward_distance_never_exceeds_the_forward_one(command):
    keys = jax.random.split(jax.random.PRNGKey(1), 2 * 20_000).reshape(20_000, 2, 2)
    speeds = np.asarray(jax.vmap(lambda k: sample_speeds(k[0], k[1], command))(keys))
    v_f, v_b = speeds[:, 0], speeds[:, 1]
    assert np.all(v_b * command.t_backward <= v_f * command.t_forward * (1 + 1e-6))
    assert v_f.min() >= command.forward_speed[0] and v_f.max() <= command.forward_speed[1]
    assert v_b.max() <= command.backward_speed[1] + 1e-6 and v_b.min() > 0.0
    # The cap only bites where it must: otherwise v_b spans its configured range.
    free = v_f * command.t_forward / command.t_backward >= command.backward_speed[1]
    if free.sum() > 1000:
        lo, hi = command.backward_speed
        assert v_b[free].min() < lo + 0.05 * (hi - lo) and v_b[free].max() > hi - 0.05 * (hi - lo)
    # Drawn independently (the old rule), the backward distance often exceeded the forward one.
    independent = CommandConfig(**{**dataclasses.asdict(command), "backward_within_forward": False})
    old = np.asarray(jax.vmap(lambda k: sample_speeds(k[0], k[1], independent))(keys))
    if command == CommandConfig():
        assert np.mean(old[:, 1] > old[:, 0]) > 0.25


def test_drawn_phases_cap_the_backward_speed_by_each_episodes_own_durations():
    cmd = CommandConfig(t_forward=5.0, t_forward_max=30.0, t_backward=5.0, t_backward_max=30.0)
    n = 20_000
    keys = jax.random.split(jax.random.PRNGKey(3), 3 * n).reshape(n, 3, 2)
    t = np.asarray(jax.random.uniform(jax.random.PRNGKey(4), (n, 2), minval=5.0, maxval=30.0))
    speeds = np.asarray(
        jax.vmap(lambda k, d: sample_speeds(k[0], k[1], cmd, (d[0], d[1])))(keys, jnp.asarray(t))
    )
    v_f, v_b = speeds[:, 0], speeds[:, 1]
    assert np.all(v_b * t[:, 1] <= v_f * t[:, 0] * (1 + 1e-5))
    assert v_b.min() > 0.0 and v_b.max() <= cmd.backward_speed[1] + 1e-6
    # A long forward phase before a short backward one leaves the speed its whole range.
    free = v_f * t[:, 0] / t[:, 1] >= cmd.backward_speed[1]
    lo, hi = cmd.backward_speed
    assert v_b[free].min() < lo + 0.05 * (hi - lo) and v_b[free].max() > hi - 0.05 * (hi - lo)
    # Capped by the config's nominal 5 s / 5 s instead, a third of these episodes would walk
    # further back than they came.
    nominal = np.asarray(jax.vmap(lambda k: sample_speeds(k[0], k[1], cmd))(keys))
    assert np.mean(nominal[:, 1] * t[:, 1] > nominal[:, 0] * t[:, 0] * (1 + 1e-5)) > 0.2


@pytest.mark.parametrize("t_forward", [10.0, 1.5, 1.01])
def test_fixed_phase_resets_draw_what_they_drew_before_phases_could_be_drawn(t_forward):
    """The reset's command with fixed phases: the speeds of `sample_speeds` from the same keys,
    bit for bit, the configured schedule, and the commanded distances v * t of the config's
    seconds (1.01 s is not a whole number of 20 ms steps: it keeps its value)."""
    cmd = CommandConfig(t_forward=t_forward, t_backward=1.5)
    cfg = dataclasses.replace(lite3.EnvConfig(), command=cmd)
    keys = jax.random.split(jax.random.PRNGKey(5), 2 * 2000).reshape(2000, 2, 2)
    sched, speeds = jax.vmap(lambda k: lite3.sample_episode_command(k[0], k[1], cfg))(keys)
    old = jax.vmap(lambda k: sample_speeds(k[0], k[1], cmd))(keys)
    np.testing.assert_array_equal(np.asarray(speeds), np.asarray(old))
    np.testing.assert_array_equal(
        np.asarray(sched), [[cfg.forward_steps, cfg.episode_steps]] * 2000
    )
    commanded = speeds * lite3.episode_durations(sched, cfg)
    np.testing.assert_array_equal(
        np.asarray(commanded), np.asarray(old * jnp.array([t_forward, 1.5]))
    )


def test_drawn_phase_resets_walk_back_only_over_what_they_walked_forward():
    cmd = CommandConfig(t_forward=10.0, t_forward_max=30.0, t_backward=10.0, t_backward_max=30.0)
    cfg = dataclasses.replace(lite3.EnvConfig(), command=cmd)
    keys = jax.random.split(jax.random.PRNGKey(6), 2 * 5000).reshape(5000, 2, 2)
    sched, speeds = jax.vmap(lambda k: lite3.sample_episode_command(k[0], k[1], cfg))(keys)
    t = np.asarray(lite3.episode_durations(sched, cfg))
    sched, v = np.asarray(sched), np.asarray(speeds)
    np.testing.assert_allclose(t, np.stack([sched[:, 0], sched[:, 1] - sched[:, 0]], -1) * 0.02)
    assert np.ptp(t[:, 0]) > 19.0 and np.ptp(t[:, 1]) > 19.0  # the phases are drawn
    assert np.all(v[:, 1] * t[:, 1] <= v[:, 0] * t[:, 0] * (1 + 1e-5))
    # A short forward walk before a long backward phase is walked back slower than the range's
    # low end: that is the cap keeping the robot on ground it saw (docs/env.md).
    slow = v[:, 1] < cmd.backward_speed[0] - 1e-6
    assert 0.02 < slow.mean() < 0.3
    np.testing.assert_allclose(v[slow, 1] * t[slow, 1], v[slow, 0] * t[slow, 0], rtol=1e-5)


def test_env_resets_draw_capped_backward_commands(tiny_env_batch):
    state = tiny_env_batch.reset(jax.random.PRNGKey(7))
    cmd = tiny_env_batch.env.cfg.command
    speeds = np.asarray(state.info["speeds"])
    assert np.all(speeds[:, 1] * cmd.t_backward <= speeds[:, 0] * cmd.t_forward * (1 + 1e-6))


def test_a_stumble_is_a_foot_contact_steeper_than_the_threshold():
    """lite3.foot_contacts on crafted contacts: a touching foot stumbles only when its normal's
    |n_z| is under `rewards.stumble_normal_z`; near contacts and other geoms never count."""
    feet = jnp.array([10, 11, 12, 13])
    geom = jnp.array([[0, 10], [11, 0], [0, 12], [5, 6], [13, 0]])
    dist = jnp.array([0.0, -0.002, 0.01, 0.0, 0.0])  # m: the third is 1 cm away
    normal_z = jnp.array([1.0, 0.3, 0.0, 0.0, -0.1])  # flat, 73 deg, -, -, 84 deg (sign ignored)
    touching, at_half = lite3.foot_contacts(geom, dist, normal_z, feet, 0.5)
    _, at_legged_gym = lite3.foot_contacts(geom, dist, normal_z, feet, 0.2)
    np.testing.assert_array_equal(touching, [True, True, False, True])
    np.testing.assert_array_equal(at_half, [False, True, False, True])
    np.testing.assert_array_equal(at_legged_gym, [False, False, False, True])
    with pytest.raises(ValueError, match="rewards.stumble_normal_z"):
        rewards.RewardConfig(stumble_normal_z=1.5)


def test_feet_standing_on_flat_ground_touch_without_stumbling(tiny_env_batch):
    """The env's own contacts (MJX): once the robot has landed at the default pose on a start
    pad (it starts just above it: 10 steps), the feet touch with normals near vertical, so a
    threshold up to 0.9 makes no stumble of them and one above 1 makes every touch one."""
    env, fns = tiny_env_batch.env, tiny_env_batch
    state = fns.reset(jax.random.PRNGKey(0))
    for _ in range(10):
        state = fns.step(state, jnp.zeros((fns.batch, 12)))
    con = state.pipeline_state._impl.contact
    for b in range(fns.batch):
        args = (con.geom[b], con.dist[b], con.frame[b, :, 0, 2], env._foot_geoms)
        touching, stumble = lite3.foot_contacts(*args, 0.9)
        assert int(touching.sum()) >= 3, b
        assert not bool(stumble.any()), b
        _, all_steep = lite3.foot_contacts(*args, 1.01)  # every contact counts as steep
        np.testing.assert_array_equal(all_steep, touching)


def test_backward_position_pays_for_being_where_the_command_has_taken_the_robot():
    """`backward_position`: exp(-lag^2 / sigma) walking back, nothing going forward, scaled per
    second like tracking; off (scale 0) by default, so the paper's reward is unchanged."""
    cfg = rewards.RewardConfig(backward_position=2.0, backward_position_sigma=0.05)
    for lag, phase in ((0.0, True), (0.3, True), (-0.3, True), (0.0, False)):
        x = _inputs(backward_lag=jnp.float32(lag), backward_phase=jnp.asarray(phase))
        term = rewards.term_values(x, cfg)["backward_position"]
        expected = np.exp(-(lag**2) / 0.05) if phase else 0.0
        assert float(term) == pytest.approx(expected, rel=1e-6), (lag, phase)
        scaled = rewards.compute_reward(x, cfg)[1]["backward_position"]
        assert float(scaled) == pytest.approx(2.0 * expected * DT, rel=1e-6)
    on_track = _inputs(backward_lag=jnp.float32(0.0), backward_phase=jnp.asarray(True))
    assert (
        float(rewards.compute_reward(on_track, rewards.RewardConfig())[1]["backward_position"])
        == 0.0
    )
    with pytest.raises(ValueError, match="rewards.backward_position_sigma"):
        rewards.RewardConfig(backward_position_sigma=0.0)
