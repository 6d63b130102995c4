"""Safety rules: exact joint and speed extremes, feed-forward torques at every tick, bounds, the clamp, state
faults."""

from __future__ import annotations

import numpy as np
import pytest

from interfaces.messages import JointTrajectory
from interfaces.trajectory import eval_quintic, quintic_segment
from services.wam_driver.backends.fake import Q_REST_RIGHT
from services.wam_driver.config import DriverConfig
from services.wam_driver.safety import TrajectoryChecker, clamp_torque, malformed_reason, state_fault

Q0 = np.array(Q_REST_RIGHT)
ZERO = np.zeros(7)


@pytest.fixture(scope="module")
def checker(arm):
    return TrajectoryChecker(arm, DriverConfig())


def bump(joint: int, q_start: float, v0: float, T: float = 0.3) -> JointTrajectory:
    """Joint `joint` leaves q_start at +v0 and comes back at -v0: its extreme is inside the segment."""
    q0, q1, qd0, qd1 = Q0.copy(), Q0.copy(), ZERO.copy(), ZERO.copy()
    q0[joint] = q1[joint] = q_start
    qd0[joint], qd1[joint] = v0, -v0
    return JointTrajectory(stamp_ns=0, seq=1, segments=(quintic_segment(0, T, q0, qd0, ZERO, q1, qd1, ZERO),))


def peak(traj: JointTrajectory, joint: int, derivative: int = 0) -> float:
    seg = traj.segments[0]
    return max(abs(eval_quintic(seg.coeffs, t)[derivative][joint]) for t in np.linspace(0, seg.duration_s, 20001))


def test_an_interior_peak_beyond_the_limit_is_found_exactly(checker, arm):
    j = 3  # elbow: q_max 3.1, so the checked limit is 3.08
    limit = arm.q_max[j] - 0.02
    for v0, inside in [(0.5, True), (1.5, False)]:
        traj = bump(j, 3.0, v0)
        p = peak(traj, j)
        assert bool(p < limit) is inside  # both ends are inside; only the middle can break the limit
        result = checker.check(traj, 0)
        if inside:
            assert result is None, result
        else:
            kind, reason = result
            assert kind == "limits"
            assert f"joint 4 reaches {p:.4f} rad" in reason and "margin 0.02 rad" in reason


def test_a_peak_just_inside_is_accepted_and_just_outside_refused(checker, arm):
    j = 3
    limit = arm.q_max[j] - 0.02
    traj = bump(j, 3.0, 1.0)
    p = peak(traj, j)
    # Shift the whole bump so its peak is 1e-6 rad inside, then 1e-6 rad outside.
    for shift, ok in [(limit - p - 1e-6, True), (limit - p + 1e-6, False)]:
        assert (checker.check(bump(j, 3.0 + shift, 1.0), 0) is None) is ok


def test_only_the_part_that_runs_is_checked(checker):
    traj = bump(3, 3.0, 1.5)  # its peak (beyond the limit) is at 0.15 s
    assert checker.check(traj, 0) is not None
    assert checker.check(traj, 290_000_000) is None


def test_speed_limit_is_checked_between_samples(checker, arm):
    q0, q1 = Q0.copy(), Q0.copy()
    q1[0] += 1.5
    # Rest to rest over 0.2 s: peak speed 1.875 * 1.5 / 0.2 = 14 rad/s in the middle.
    traj = JointTrajectory(stamp_ns=0, seq=1, segments=(quintic_segment(0, 0.2, q0, ZERO, ZERO, q1, ZERO, ZERO),))
    kind, reason = checker.check(traj, 0)
    assert kind in ("limits", "torque")
    assert kind == "limits" and "joint 1 reaches +14.062 rad/s" in reason and "speed limit 10.0" in reason


def test_torque_limit_by_sampled_rnea(arm):
    q1 = Q0.copy()
    q1[1] += 0.5
    traj = JointTrajectory(stamp_ns=0, seq=1, segments=(quintic_segment(0, 0.15, Q0, ZERO, ZERO, q1, ZERO, ZERO),))
    kind, reason = TrajectoryChecker(arm, DriverConfig()).check(traj, 0)
    assert kind == "torque" and "joint 2 needs" in reason and "torque limit 84.20 N m" in reason
    slow = JointTrajectory(stamp_ns=0, seq=1, segments=(quintic_segment(0, 1.0, Q0, ZERO, ZERO, q1, ZERO, ZERO),))
    assert TrajectoryChecker(arm, DriverConfig()).check(slow, 0) is None
    # With only a fraction of tau_max for the feed-forward, the hanging arm's gravity load alone is too much.
    kind, reason = TrajectoryChecker(arm, DriverConfig(tau_ff_fraction=0.05)).check(slow, 0)
    assert kind == "torque" and "(0.05 of" in reason


def _stroke_then_hold(q1: np.ndarray, hold_s: float, move_s: float = 0.1) -> JointTrajectory:
    segs = [quintic_segment(0, move_s, Q0, ZERO, ZERO, q1, ZERO, ZERO)]
    segs.append(quintic_segment(segs[0].end_ns, hold_s, q1, ZERO, ZERO, q1, ZERO, ZERO))
    return JointTrajectory(stamp_ns=0, seq=1, segments=tuple(segs))


def test_a_short_violent_move_before_a_long_hold_is_refused(arm):
    """The issue's case: a 0.1 s move far beyond joint 2's torque limit, then 599 s of hold. A sparse sample
    saw only the move's ends (where qdd = 0); the duration bound refuses it, and so does the check at ticks."""
    q1 = Q0.copy()
    q1[1] += 0.5
    traj = _stroke_then_hold(q1, 599.0)
    assert "lasts 599.100 s, more than max_trajectory_s = 30 s" in TrajectoryChecker(arm, DriverConfig()).bounds(traj)
    unbounded = TrajectoryChecker(arm, DriverConfig(max_trajectory_s=600.0))
    assert unbounded.bounds(traj) is None
    kind, reason = unbounded.check(traj, 0)
    assert kind == "torque" and "joint 2 needs" in reason and "a control tick" in reason
    # The hold is checked once: the whole check costs one row per tick of the move and one for the hold.
    work = unbounded.torque_work(traj, 0, 0)
    assert work.ticks == 599_100_000_000 // 2_000_000 + 1
    assert work.rows == 0.1 / 0.002 + 1


def test_torques_are_checked_at_every_tick_and_only_there(arm):
    """A peak between ticks is never commanded; a peak at a tick is found whatever the tick phase."""
    checker = TrajectoryChecker(arm, DriverConfig())
    q1 = Q0.copy()
    q1[1] += 0.5
    traj = JointTrajectory(stamp_ns=0, seq=1, segments=(quintic_segment(0, 0.15, Q0, ZERO, ZERO, q1, ZERO, ZERO),))
    for phase in range(0, 2_000_000, 250_000):
        work = checker.torque_work(traj, 0, phase)
        assert work.ticks == len(range(phase, 150_000_001, 2_000_000))
        assert work.run(None) is not None


def test_a_torque_check_can_be_spread_over_ticks_with_the_same_answer(arm):
    checker = TrajectoryChecker(arm, DriverConfig())
    q1 = Q0.copy()
    q1[1] += 0.5
    fast = JointTrajectory(stamp_ns=0, seq=1, segments=(quintic_segment(0, 0.15, Q0, ZERO, ZERO, q1, ZERO, ZERO),))
    slow = JointTrajectory(stamp_ns=0, seq=1, segments=(quintic_segment(0, 1.0, Q0, ZERO, ZERO, q1, ZERO, ZERO),))
    for traj in (fast, slow):
        whole = checker.torque_work(traj, 0, 0).run(None)
        work = checker.torque_work(traj, 0, 0)
        pieces = []
        while not work.done and not pieces:
            reason = work.run(7)
            if reason is not None:
                pieces.append(reason)
        assert (pieces[0] if pieces else None) == whole
    assert checker.torque_work(slow, 0, 0).run(None) is None


def test_segment_and_duration_bounds(arm):
    checker = TrajectoryChecker(arm, DriverConfig(max_trajectory_segments=2, max_trajectory_s=1.0))
    segs = [quintic_segment(0, 0.3, Q0, ZERO, ZERO, Q0, ZERO, ZERO)]
    for _ in range(2):
        segs.append(quintic_segment(segs[-1].end_ns, 0.3, Q0, ZERO, ZERO, Q0, ZERO, ZERO))
    assert "3 segments, more than max_trajectory_segments = 2" in checker.bounds(
        JointTrajectory(stamp_ns=0, seq=1, segments=tuple(segs)))
    assert checker.bounds(JointTrajectory(stamp_ns=0, seq=1, segments=tuple(segs[:2]))) is None
    long = (quintic_segment(0, 1.001, Q0, ZERO, ZERO, Q0, ZERO, ZERO),)
    assert "lasts 1.001 s" in checker.bounds(JointTrajectory(stamp_ns=0, seq=1, segments=long))


def test_malformed_reason_accepts_good_trajectories():
    good = bump(0, 1.0, 0.1)
    assert malformed_reason(good) is None
    assert "not a JointTrajectory" in malformed_reason(None)


def test_clamp_torque(arm):
    tau = np.array([100.0, -100.0, 0.0, 26.8, -7.0, 0.0, 1.36])
    out, saturated = clamp_torque(tau, arm.tau_max)
    np.testing.assert_array_equal(out, [62.6, -84.2, 0.0, 26.8, -6.9, 0.0, 1.36])
    np.testing.assert_array_equal(saturated, [True, True, False, False, True, False, False])


def test_state_fault(arm):
    cfg = DriverConfig()
    assert state_fault(Q0, ZERO, arm, cfg) is None
    q = Q0.copy()
    q[6] = arm.q_min[6] - 0.049  # within the tolerance beyond the limit: not a fault
    assert state_fault(q, ZERO, arm, cfg) is None
    q[6] = arm.q_min[6] - 0.051
    assert "joint 7 measured" in state_fault(q, ZERO, arm, cfg)
    qd = ZERO.copy()
    qd[2] = -15.1
    assert "joint 3 measured at -15.10 rad/s" in state_fault(Q0, qd, arm, cfg)


def test_extremes_match_dense_sampling_also_for_degenerate_polynomials():
    from interfaces.trajectory import polynomial_extrema  # what the checker finds the extremes with

    rng = np.random.default_rng(5)
    for _ in range(50):
        c = rng.normal(size=(6, 7)) * rng.choice([0.0, 1.0], size=(6, 7), p=[0.3, 0.7])
        c[:, 0] = 0.0  # constant zero
        c[2:, 1] = 0.0  # linear
        c[5, 2] = 0.0  # quartic
        ta, tb = sorted(rng.uniform(0, 3, 2))
        lo, t_lo, hi, t_hi = polynomial_extrema(c, ta, tb)
        t = np.linspace(ta, tb, 20001)[:, None]
        v = sum(c[k] * t**k for k in range(6))
        np.testing.assert_allclose(lo, v.min(axis=0), atol=1e-6 * (1 + np.abs(v).max()))
        np.testing.assert_allclose(hi, v.max(axis=0), atol=1e-6 * (1 + np.abs(v).max()))
        assert np.all(lo <= v.min(axis=0) + 1e-12) and np.all(hi >= v.max(axis=0) - 1e-12)
        assert np.all((ta <= t_lo) & (t_lo <= tb) & (ta <= t_hi) & (t_hi <= tb))
