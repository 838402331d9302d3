"""Protocol schedules, the success function, Wilson intervals and RMSE helpers (pure NumPy)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from lf2wb_jax import protocols as P

PAPER_SECONDS = {"P1": (10, 10), "P2": (20, 10), "P3": (20, 20), "P4": (30, 10), "P5": (30, 30)}


@pytest.mark.parametrize("name", list(PAPER_SECONDS))
def test_schedule_switches_at_the_right_step(name):
    fwd_s, bwd_s = PAPER_SECONDS[name]
    sched = P.get_protocols(name)[0].schedule(dt=0.02)
    assert (sched.forward_steps, sched.backward_steps) == (fwd_s * 50, bwd_s * 50)
    phases = sched.phases()
    assert phases.shape == (sched.total_steps,)
    # Exactly one switch, from 0 to 1, at the first step past the forward time.
    switch = np.flatnonzero(np.diff(phases))
    assert switch.tolist() == [fwd_s * 50 - 1]
    assert phases[0] == 0 and phases[-1] == 1
    vx = sched.commanded_vx(0.6, 0.4)
    ref = np.where(np.arange(sched.total_steps) < fwd_s * 50, 0.6, -0.4)
    np.testing.assert_allclose(vx, ref, rtol=1e-6)
    assert int(sched.phase(fwd_s * 50 - 1)) == 0 and int(sched.phase(fwd_s * 50)) == 1


def test_configurable_durations_and_p5_variant():
    assert P.get_protocols("P5", p5_backward_s=20.0)[0].backward_s == 20.0
    (p2,) = P.get_protocols(["p2"], durations={"P2": (4.0, 2.0)})
    sched = p2.schedule(dt=0.1)
    assert (sched.forward_steps, sched.backward_steps) == (40, 20)
    (lower,) = P.get_protocols("p1", durations={"p1": (2.0, 2.0)})  # p1 is the paper's P1
    assert (lower.name, lower.forward_s) == ("P1", 2.0)
    (custom,) = P.get_protocols("X", durations={"X": (0.5, 0.3)})
    assert custom.schedule(0.02).total_steps == 40
    assert [p.name for p in P.get_protocols()] == ["P1", "P2", "P3", "P4", "P5"]
    assert P.get_protocols("P1")[0].label == "P1 (F10s->B10s)"


def test_bad_protocol_input_is_a_clear_error():
    with pytest.raises(ValueError, match="unknown protocol 'P9'"):
        P.get_protocols("P1,P9")
    with pytest.raises(ValueError, match="durations given for P9, which is not among the selected"):
        P.get_protocols("P1", durations={"P9": (2.0, 2.0)})  # would be silently unused
    with pytest.raises(ValueError, match="deltas must be numbers in \\(0, 1\\], got \\['abc'\\]"):
        P.parse_deltas("abc")
    with pytest.raises(ValueError, match="forward_s"):
        P.Protocol("P1", 0.0, 10.0)
    with pytest.raises(ValueError, match="not a positive multiple of dt"):
        P.Protocol("Q", 0.03, 1.0).schedule(dt=0.02)
    with pytest.raises(ValueError, match="delta"):
        P.parse_deltas("0.2,1.5")
    assert P.parse_deltas("0.2, 0.8") == (0.2, 0.8)


def _walk(sched, v_f=0.5, v_b=0.5, back_fraction=1.0, dt=0.02):
    """Base x after each step for a robot that tracks the forward command and covers
    `back_fraction` of the backward one."""
    vx = np.where(sched.phases() == 0, v_f, -v_b * back_fraction)
    return np.cumsum(vx * dt), sched.commanded_vx(v_f, v_b)


def test_backward_lag_against_the_distances_of_each_prefix():
    """Entry t equals the commanded distance and the travel of the walk cut after backward step
    t, and the turn-around's lag stays once the robot tracks the command."""
    sched = P.Protocol("T", 0.2, 0.2).schedule(0.02)  # 10 + 10 steps
    n_f = sched.forward_steps
    x, cmd = _walk(sched, v_f=0.5, v_b=0.4)
    x = x.copy()
    x[n_f : n_f + 3] = x[n_f - 1]  # stands for 3 steps after the switch, then tracks -0.4 m/s
    x[n_f + 3 :] = x[n_f - 1] - 0.4 * 0.02 * np.arange(1, 8)
    lag = P.backward_lag(x, cmd, n_f)
    for t in range(sched.total_steps - n_f):
        cut = n_f + t + 1
        ref = P.commanded_backward_distance(cmd[:cut], n_f) - P.backward_travel(x[:cut], n_f)
        assert lag[t] == pytest.approx(ref, abs=1e-12)
    np.testing.assert_allclose(lag[:3], [0.008, 0.016, 0.024], atol=1e-12)
    np.testing.assert_allclose(lag[3:], 0.024, atol=1e-12)  # tracking keeps the lag it had
    both = P.backward_lag(np.stack([x, x - 1.0]), cmd, n_f)  # batched, a [T] command broadcast
    np.testing.assert_allclose(both, np.stack([lag, lag]), atol=1e-12)


def test_success_on_crafted_trajectories():
    sched = P.Protocol("T", 1.0, 1.0).schedule(0.02)  # 50 + 50 steps
    T, n_f = sched.total_steps, sched.forward_steps
    none = np.zeros(T, bool)
    x, cmd = _walk(sched)
    assert P.success(none, x, cmd, n_f)
    np.testing.assert_allclose(P.backward_travel(x, n_f), 0.5 * 50 * 0.02, rtol=1e-12)
    # Commanded: 0.5 m/s for 50 steps of 0.02 s; a forward command in that phase adds nothing.
    np.testing.assert_allclose(P.commanded_backward_distance(cmd, n_f), 0.5, rtol=1e-12)
    assert P.commanded_backward_distance(np.abs(cmd), n_f) == 0.0
    # A termination anywhere (forward phase included) fails the trial.
    for t in (3, n_f - 1, n_f, T - 1):
        term = none.copy()
        term[t] = True
        assert not P.success(term, x, cmd, n_f)
    # 90% of the commanded backward distance is the threshold.
    assert P.success(none, *_walk(sched, back_fraction=0.91), n_f)
    assert not P.success(none, *_walk(sched, back_fraction=0.89), n_f)
    # Standing still or walking forward in the backward phase is a failure.
    assert not P.success(none, *_walk(sched, back_fraction=0.0), n_f)
    assert not P.success(none, *_walk(sched, back_fraction=-1.0), n_f)
    # Stopping short going forward and backing onto the ground behind the start (never seen)
    # fails, however far back it goes: only travel over the forward walk's ground counts.
    stall = np.cumsum(np.where(sched.phases() == 0, 0.1, -0.5) * 0.02)  # 0.1 m on, 0.5 m back
    np.testing.assert_allclose(P.backward_travel(stall, n_f), 0.5, rtol=1e-12)
    seen = 0.1 - 0.002 + P.SEEN_MARGIN_M  # from 0.1 m to the first step's x, and the margin
    np.testing.assert_allclose(P.seen_backward_travel(stall, n_f), seen, rtol=1e-9)
    assert not P.success(none, stall, cmd, n_f)
    # ... while a walk back that ends at the start, or before it, counts in full.
    for walk in (x, _walk(sched, back_fraction=0.91)[0]):
        np.testing.assert_allclose(
            P.seen_backward_travel(walk, n_f), P.backward_travel(walk, n_f), rtol=1e-12
        )
    # Batched: [N, T] trajectories with a shared [T] command.
    xs = np.stack([_walk(sched, back_fraction=f)[0] for f in (1.0, 0.5, 0.95)])
    terms = np.stack([none, none, none])
    np.testing.assert_array_equal(P.success(terms, xs, cmd, n_f), [True, False, True])
    with pytest.raises(ValueError, match="no backward phase"):
        P.success(none[:n_f], x[:n_f], cmd[:n_f], n_f)


def _wilson_reference(k, n, z=P.Z_95):
    """Wilson endpoints as the roots in p of (k/n - p)^2 = z^2 p (1 - p) / n."""
    ph = k / n
    a = 1 + z * z / n
    b = -(2 * ph + z * z / n)
    c = ph * ph
    roots = np.sort(np.real(np.roots([a, b, c])))
    return roots[0], roots[-1]


@given(n=st.integers(1, 2000), frac=st.floats(0, 1))
def test_wilson_interval_matches_quadratic_roots(n, frac):
    k = int(round(frac * n))
    lo, hi = P.wilson_interval(k, n)
    ref_lo, ref_hi = _wilson_reference(k, n)
    np.testing.assert_allclose([lo, hi], [ref_lo, ref_hi], atol=1e-9)
    assert 0.0 <= lo <= k / n <= hi <= 1.0


def test_trials_for_half_width_is_the_smallest_sufficient_n():
    def widest(n):
        return max(np.subtract(*_wilson_reference(k, n)[::-1]) / 2 for k in range(n + 1))

    n = P.trials_for_half_width(0.05)
    assert widest(n) <= 0.05 < widest(n - 1)
    n10 = P.trials_for_half_width(0.1)
    assert widest(n10) <= 0.1 < widest(n10 - 1)
    with pytest.raises(ValueError, match="half_width"):
        P.trials_for_half_width(0.0)
    with pytest.raises(ValueError, match="successes"):
        P.wilson_interval(5, 3)


def test_design_effect_closed_forms():
    # Lanes that all succeed or all fail: the rate's spread is the lanes', J - 1 effective trials.
    lane = np.repeat(np.arange(8), 16)
    s = np.isin(lane, [1, 4, 6])
    assert P.design_effect(s, lane) == pytest.approx(s.size / 7)
    lo, hi = P.clustered_wilson_interval(s, lane)
    ref = _wilson_reference(3 / 8 * 7, 7)
    np.testing.assert_allclose([lo, hi], ref, atol=1e-9)
    # One trial a lane: the ratio estimator's N / (N - 1) over the binomial variance.
    s1 = np.arange(40) % 5 == 0
    assert P.design_effect(s1, np.arange(40)) == pytest.approx(40 / 39)
    # No spread between lanes (or a single lane, or no success): Wilson's interval itself.
    even = np.tile([True, False, False, False], 8)
    assert P.design_effect(even, np.repeat(np.arange(8), 4)) == 1.0
    np.testing.assert_allclose(
        P.clustered_wilson_interval(even, np.zeros(32, int)), _wilson_reference(8, 32), atol=1e-9
    )
    assert P.design_effect(np.zeros(32, bool), np.arange(32) % 4) == 1.0
    with pytest.raises(ValueError, match="cluster"):
        P.design_effect(s, lane[:-1])


@pytest.mark.parametrize("icc, floor", [(0.0, 0.93), (0.15, 0.88)])
def test_clustered_interval_covers_where_wilson_does_not(icc, floor):
    # Monte Carlo against the model it is for: 8 lanes of 16 trials, each lane's success
    # probability drawn from a beta with mean 0.25 and intra-lane correlation `icc`.
    rng = np.random.default_rng(0)
    lanes, per_lane, mu, sims = 8, 16, 0.25, 1000
    lane = np.repeat(np.arange(lanes), per_lane)
    covered = np.zeros(2)
    for _ in range(sims):
        if icc:
            p = rng.beta(mu * (1 / icc - 1), (1 - mu) * (1 / icc - 1), lanes)
        else:
            p = np.full(lanes, mu)
        s = (rng.random((lanes, per_lane)) < p[:, None]).ravel()
        lo, hi = P.clustered_wilson_interval(s, lane)
        w_lo, w_hi = P.wilson_interval(int(s.sum()), s.size)
        covered += [lo <= mu <= hi, w_lo <= mu <= w_hi]
    clustered, wilson = covered / sims
    assert clustered >= floor
    if icc:
        assert wilson < 0.8 < clustered  # independent-trial intervals undercover clustered lanes


def test_clustered_sign_test_closed_forms():
    # One pair a cluster: the exact sign test over trials (McNemar's), whatever the cluster ids.
    rng = np.random.default_rng(3)
    for n in (1, 7, 40):
        a, b = rng.random((2, n)) < 0.5
        _, _, p = P.sign_test(a, b)
        assert P.clustered_sign_test(a, b, rng.permutation(n)) == pytest.approx(p, rel=1e-12)
    # 9 against 1 discordant trials: 2 (C(10,0) + C(10,1)) / 2^10.
    a9 = np.array([True] * 9 + [False])
    assert P.sign_test(a9, ~a9) == (9, 1, pytest.approx(2 * 11 / 1024))
    # 4 lanes whose every discordant trial favours a: only the 2 all-same-sign flips of 2^4 are
    # as extreme, however many trials each lane holds (the sign test over 32 trials: 2 / 2^32).
    lane = np.repeat(np.arange(4), 8)
    a, b = np.ones(32, bool), np.zeros(32, bool)
    assert P.clustered_sign_test(a, b, lane) == pytest.approx(2 / 16)
    assert P.sign_test(a, b)[2] == pytest.approx(2 / 2**32)
    # Lanes of net counts 3, 1, -1 (observed sum 3): the 8 sign patterns of +-3 +-1 +-1 give
    # |sum| 5, 3, 3 and 1, each twice, so 6 of 8 are at least as extreme.
    lane3 = np.array([0, 0, 0, 1, 2])
    a3 = np.array([True, True, True, True, False])
    assert P.clustered_sign_test(a3, ~a3 & (lane3 == 2), lane3) == pytest.approx(6 / 8)
    # Nothing discordant, or the lanes' counts cancel: no evidence either way.
    assert P.clustered_sign_test(a, a, lane) == 1.0
    assert P.clustered_sign_test(np.array([1, 0], bool), np.array([0, 1], bool), [0, 1]) == 1.0
    with pytest.raises(ValueError, match="cluster"):
        P.clustered_sign_test(a, b, lane[:-1])


def test_clustered_sign_test_holds_its_level_where_the_trial_sign_test_does_not():
    # Monte Carlo under a clustered null: 8 lanes of 32 paired trials, a third of them
    # discordant; each lane leans to one arm (a fair coin per lane), 85% of its discordant
    # trials that way. The arms are exchangeable, so a test at 5% should reject 5% at most.
    rng = np.random.default_rng(0)
    lanes, per_lane, sims = 8, 32, 600
    lane = np.repeat(np.arange(lanes), per_lane)
    rejected = np.zeros(2)
    for _ in range(sims):
        lean = rng.random(lanes) < 0.5
        discordant = rng.random(lane.size) < 1 / 3
        to_a = np.where(rng.random(lane.size) < 0.85, lean[lane], ~lean[lane])
        a, b = discordant & to_a, discordant & ~to_a
        rejected += [P.clustered_sign_test(a, b, lane) < 0.05, P.sign_test(a, b)[2] < 0.05]
    clustered, trials = rejected / sims
    assert clustered <= 0.07  # 5% + about 2 Monte Carlo standard errors
    assert trials > 0.3  # 40%: the trial-level test takes the lanes' lean for an effect


def test_rmse_helpers_against_numpy_loops():
    rng = np.random.default_rng(0)
    pred, target = rng.normal(size=(2, 3, 7, 5, 4))
    rmse = P.map_rmse(pred, target)
    assert rmse.shape == (3, 7)
    for i in range(3):
        for t in range(7):
            sq = [(pred[i, t, a, b] - target[i, t, a, b]) ** 2 for a in range(5) for b in range(4)]
            assert rmse[i, t] == pytest.approx(np.sqrt(sum(sq) / len(sq)), rel=1e-12)
    mask = rng.random((3, 7)) < 0.6
    cells = [
        (pred[i, t] - target[i, t]).ravel() ** 2 for i in range(3) for t in range(7) if mask[i, t]
    ]
    assert P.pooled_rmse(rmse, mask) == pytest.approx(np.sqrt(np.concatenate(cells).mean()))
    assert np.isnan(P.pooled_rmse(rmse, np.zeros((3, 7), bool)))
    # Mean trace over trials skips dead steps and is NaN where every trial has fallen.
    alive = np.ones((3, 7), bool)
    alive[0, 4:] = False
    alive[1:, 5:] = False
    trace = P.mean_trace(rmse, alive)
    for t in range(7):
        vals = [rmse[i, t] for i in range(3) if alive[i, t]]
        if vals:
            assert trace[t] == pytest.approx(sum(vals) / len(vals))
        else:
            assert np.isnan(trace[t])


def test_a_pause_stands_between_the_phases():
    p = P.PROTOCOLS["P1"].with_pause(5.0)
    assert (p.name, p.label) == ("P1_pause5", "P1_pause5 (F10s->S5s->B10s)")
    assert P.PROTOCOLS["P1"].with_pause(0.0) == P.PROTOCOLS["P1"]
    sched = p.schedule(0.02)
    assert (sched.forward_steps, sched.pause_steps, sched.backward_steps) == (500, 250, 500)
    assert (sched.backward_start, sched.total_steps) == (750, 1250)
    phases = sched.phases()
    assert np.flatnonzero(np.diff(phases)).tolist() == [499, 749]  # two switches
    assert set(phases[500:750]) == {P.STANDING} and set(phases[750:]) == {P.BACKWARD}
    vx = sched.commanded_vx(0.6, 0.4)
    np.testing.assert_allclose(vx, np.r_[np.full(500, 0.6), np.zeros(250), np.full(500, -0.4)])
    with pytest.raises(ValueError, match="pause_s.*not a non-negative multiple"):
        P.Protocol("Q", 1.0, 1.0, pause_s=0.03).schedule(0.02)


def test_backward_trace_figure_keeps_its_title_inside_the_image(tmp_path):
    """A title wider than a one-panel grid is wrapped, not cut off at the image's edges."""
    import matplotlib.image as mpimg

    traces = {("a", "P1", 0.2): np.random.default_rng(0).uniform(0, 1, (2, 50))}
    title = "Terrain-memory benchmark (tiny, cpu): map RMSE along the backward path, 2 seeds"
    path = tmp_path / "f.png"
    P.plot_backward_traces(path, traces, [P.PROTOCOLS["P1"]], [0.2], ["a"], title=title)
    dark = mpimg.imread(path)[..., :3].mean(axis=-1) < 0.5
    assert not dark[:, :2].any() and not dark[:, -2:].any() and not dark[:2].any()
    assert dark[: dark.shape[0] // 8].any()  # the title is there, at the top


def test_gap_recall_profile_of_a_crafted_map():
    """A gap one row wide, seen ahead, then behind: its counted cells, depths relative to the
    step's flat ground (the truth clipped as the target is) and the share predicted as a gap."""
    xs = np.array([-0.2, -0.1, 0.0, 0.1, 0.2])  # 5 rows, row 0 rearmost
    ys = np.array([-0.1, 0.0, 0.1, 0.4])  # the last column is outside the centre band
    offsets = np.stack(np.meshgrid(xs, ys, indexing="ij"), axis=-1)
    flat = -0.33
    truth = np.full((3, 5, 4), flat)
    pred = np.full((3, 5, 4), flat)
    truth[0, 4, :] = -2.0  # step 0: the gap at x = +0.2 (clipped to -1.0: 0.67 below flat)
    pred[0, 4, :] = -0.9  # ... predicted 0.57 below flat: detected
    truth[1, 0, :] = -2.0  # step 1: the same gap now at x = -0.2
    pred[1, 0, :] = -0.43  # ... predicted 0.1 below flat: missed
    truth[2, 2, :] = -2.0  # step 2 is not selected
    steps = np.array([True, True, False])
    r = P.gap_recall_profile(truth, pred, offsets, steps)
    np.testing.assert_allclose(r.x, xs, atol=1e-9)
    np.testing.assert_array_equal(r.count, [3, 0, 0, 0, 3])  # 3 centre columns each
    np.testing.assert_allclose(r.true_depth[[0, 4]], [-0.67, -0.67], atol=1e-9)
    np.testing.assert_allclose(r.predicted_depth[[0, 4]], [-0.10, -0.57], atol=1e-9)
    np.testing.assert_allclose(r.detected[[0, 4]], [0.0, 1.0])
    assert np.isnan(r.true_depth[2]) and np.isnan(r.detected[1])
    empty = P.gap_recall_profile(truth, pred, offsets, np.zeros(3, bool))
    assert empty.count.sum() == 0 and np.isnan(empty.predicted_depth).all()
    # The depth mass: per selected step, 3 centre cells x their depth, over the 2 steps.
    assert r.steps == 2
    np.testing.assert_allclose(r.true_mass, [-1.005, 0, 0, 0, -1.005], atol=1e-9)
    np.testing.assert_allclose(r.predicted_mass, [-0.15, 0, 0, 0, -0.855], atol=1e-9)
    assert P.kept_mass(r, 0.15, 0.3) == pytest.approx(0.855 / 1.005)
    assert P.kept_mass(r, -0.3, -0.15) == pytest.approx(0.15 / 1.005)
    assert np.isnan(P.kept_mass(r, -0.05, 0.05))  # no true depth there
    # Blurred, not forgotten: the gap behind spread over three rows at a third of its depth is
    # seen as a gap nowhere, yet the region keeps all of its depth.
    blur = pred.copy()
    blur[1, :3, :] = flat - 0.67 / 3
    b = P.gap_recall_profile(truth, blur, offsets, steps)
    assert b.detected[0] == 0.0 and P.kept_mass(b, -0.3, 0.05) == pytest.approx(1.0)


def test_recall_profiles_pool_like_one_profile_of_all_steps():
    """benchmarks/recall_profile.py pools rollouts' profiles: the same as one over every step."""
    from benchmarks.recall_profile import pool, table

    rng = np.random.default_rng(1)
    offsets = np.stack(
        np.meshgrid(np.linspace(-1, 1, 9), np.linspace(-0.2, 0.2, 3), indexing="ij"), -1
    )
    truth = np.where(rng.random((40, 9, 3)) < 0.2, -1.5, -0.33)
    pred = truth * rng.uniform(0.2, 1.0, truth.shape)
    steps = rng.random(40) < 0.7
    first, second = steps.copy(), steps.copy()
    first[20:], second[:20] = False, False
    both = P.gap_recall_profile(truth, pred, offsets, steps)
    pooled = pool([P.gap_recall_profile(truth, pred, offsets, s) for s in (first, second)])
    np.testing.assert_array_equal(pooled.count, both.count)
    for field in ("true_depth", "predicted_depth", "detected", "true_mass", "predicted_mass"):
        np.testing.assert_allclose(getattr(pooled, field), getattr(both, field), atol=1e-12)
    assert pooled.steps == both.steps == steps.sum()
    text = table(both, both, "### t")
    # header + rows, then the kept-mass table: header + 3 regions
    assert text.count("\n| ") == 1 + int((both.count >= 30).sum()) + 1 + 3


def test_terrain_behind_classifies_the_ground_the_hind_feet_step_onto_walking_back():
    xs = np.round(np.arange(-1.0, 1.01, 0.1), 2)  # 21 rows, row 0 rearmost
    ys = np.array([-0.1, 0.0, 0.1, 0.5])  # the last column is outside the centre band
    offsets = np.stack(np.meshgrid(xs, ys, indexing="ij"), axis=-1)
    row = {float(x): i for i, x in enumerate(xs)}
    truth = np.full((6, len(xs), len(ys)), -0.33)
    truth[1, row[-0.5], :3] += 0.1  # a step up behind
    truth[2, row[-0.7] : row[-0.4] + 1, :3] -= 0.1  # a step down behind
    truth[3, row[-0.3], :3] -= 0.6  # a gap behind, and a step up beside it: the gap wins
    truth[3, row[-0.6], :3] += 0.2
    truth[4, row[-0.9], :3] -= 0.6  # a gap beyond the window, and a deep cell outside the band
    truth[4, row[-0.5], 3] -= 0.6
    truth[5] += 0.2  # the whole map higher (the base lower): still flat
    classes = P.terrain_behind(truth, offsets)
    assert [P.TERRAIN_CLASSES[c] for c in classes] == [
        "flat", "step up", "step down", "gap", "flat", "flat",
    ]  # fmt: skip
    with pytest.raises(ValueError, match="no centre cells"):
        P.terrain_behind(truth, offsets, behind_m=(-3.0, -2.0))


def test_backward_speed_by_terrain_on_a_crafted_walk_back():
    """0.5 m/s back over flat ground, a stall in front of a step up, then 0.3 m/s; the steps
    whose 0.2 s window straddles two segments are not selected."""
    dt, k = 0.02, 5
    v = np.array([0.5] * 30 + [0.0] * 30 + [0.3] * 30)
    x = 10.0 - np.concatenate([[0.0], np.cumsum(v[:-1] * dt)])  # x after each step
    terrain = np.array([0] * 30 + [1] * 30 + [0] * 30)
    t = np.arange(90)
    selected = np.zeros(90, bool)
    for lo in (0, 30, 60):  # the steps whose whole window lies in one segment
        selected[(t >= lo + k) & (t < lo + 30 - k)] = True
    r = P.backward_speed_by_terrain(x, selected, terrain, dt, window_s=0.2)
    assert r.classes == P.TERRAIN_CLASSES
    np.testing.assert_array_equal(r.steps, [40, 20, 0, 0])
    np.testing.assert_allclose(r.speed[:2], [(20 * 0.5 + 20 * 0.3) / 40, 0.0], atol=1e-9)
    np.testing.assert_allclose(r.stalled[:2], [0.0, 1.0])
    assert np.isnan(r.speed[2:]).all() and np.isnan(r.stalled[2:]).all()
    # Pooled with a second walk of one flat step at 0.8 m/s: step-weighted means.
    other = P.BackwardSpeed(P.TERRAIN_CLASSES, np.array([1, 0, 0, 0]),
                            np.array([0.8, np.nan, np.nan, np.nan]),
                            np.array([0.0, np.nan, np.nan, np.nan]))  # fmt: skip
    pooled = P.pool_backward_speeds([r, other])
    np.testing.assert_array_equal(pooled.steps, [41, 20, 0, 0])
    np.testing.assert_allclose(pooled.speed[:2], [(20 * 0.5 + 20 * 0.3 + 0.8) / 41, 0.0])
    # Every step selected: the first and last k steps have no whole window and are left out.
    assert P.backward_speed_by_terrain(x, np.ones(90, bool), terrain, dt).steps.sum() == 90 - 2 * k
    assert np.isnan(pooled.speed[3])


def test_backward_speed_table_reads_each_class_against_flat_ground():
    from benchmarks.backward_speed import table

    speeds = P.BackwardSpeed(P.TERRAIN_CLASSES, np.array([30, 10, 0, 10]),
                             np.array([0.5, 0.25, np.nan, 0.1]),
                             np.array([0.0, 0.4, np.nan, 0.9]))  # fmt: skip
    relative = speeds._replace(speed=speeds.speed / 0.5)  # a command of 0.5 m/s
    md = table(speeds, relative, "### title").splitlines()
    assert md[0] == "### title"
    assert "| flat | 30 | 0.60 | 0.500 | 1.00 | 1.00 | 0.00 |" in md
    assert "| step up | 10 | 0.20 | 0.250 | 0.50 | 0.50 | 0.40 |" in md
    assert "| step down | 0 | 0.00 | | | | |" in md
    assert "| gap | 10 | 0.20 | 0.100 | 0.20 | 0.20 | 0.90 |" in md


def test_paired_by_lane_rescores_a_written_evaluation_as_the_cells_do(tmp_path):
    """benchmarks/paired_by_lane.py, from the trials CSV alone, against the cells it was written from."""
    from benchmarks.paired_by_lane import paired_row, read_pairs
    from lf2wb_jax import evaluate as E

    rng = np.random.default_rng(5)
    protocol = P.get_protocols("P1")[0]
    n, fwd = 40, protocol.schedule().forward_steps
    end_fwd = rng.integers(0, fwd, n)

    def arm(fell_forward: np.ndarray, lane: np.ndarray) -> E.Cell:
        fell_back = ~fell_forward & (rng.random(n) < 0.4)
        end = np.where(
            fell_forward, end_fwd, np.where(fell_back, rng.integers(fwd, 2 * fwd, n), 999)
        )
        causes = np.where(fell_forward | fell_back, 1, 0)
        success = (causes == 0) & (rng.random(n) < 0.6)
        zeros = np.zeros(n)
        return E.Cell(protocol, 0.2, fwd, success, zeros > 0, zeros.astype(int), causes,
                      np.zeros((n, 2)), fell_forward, fell_back, zeros, zeros > 0,
                      np.zeros((n, 4)), end, zeros, lane=lane)  # fmt: skip

    fell_forward = rng.random(n) < 0.2
    cell = arm(fell_forward, np.arange(n) % 8)
    cell.zeroed = arm(fell_forward, cell.lane)
    E.write_trials(tmp_path / "evaluation_trials.csv", [("run", [cell])])
    (pairs,) = read_pairs(tmp_path).values()
    row = paired_row(pairs)
    a, b, p = E.paired_successes(cell)
    assert (row["memory_only"], row["zeroed_only"], row["p_trials"]) == (a, b, p)
    assert row["p_lanes"] == E.paired_successes(cell, by_lane=True)[2]
    sa, sb, sp = E.paired_survival(cell, by_lane=True)
    assert (row["survived_memory_only"], row["survived_zeroed_only"]) == (sa, sb)
    assert row["survived_p_lanes"] == sp
    assert (row["trials"], row["lanes"], row["reached"]) == (n, 8, int((~fell_forward).sum()))
    # A CSV without the lane column (written before session 31): lanes are trial mod 8.
    cell.lane = cell.zeroed.lane = None
    E.write_trials(tmp_path / "evaluation_trials.csv", [("run", [cell])])
    (old,) = read_pairs(tmp_path).values()
    np.testing.assert_array_equal(old["lane"], np.arange(n) % 8)
