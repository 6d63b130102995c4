"""Stage trajectories: boundary states, splicing state, and the limit checks (which joint, which limit, when)."""

import numpy as np
import pinocchio as pin
import pytest

from interfaces.messages import JointTrajectory
from interfaces.trajectory import evaluate, quintic_segment
from services.planner.trajectory_planner import JointState, TrajectoryChecks, TrajectoryPlanner, state_at

Q_COMFORT = np.array((1.0, -0.2, -0.1, 1.8, -1.57, 0.1, 0.3))
Q_PREP = np.array((1.06, -0.32, -0.15, 1.91, -1.68, -0.13, 0.37))
T0 = 1_000_000_000_000  # absolute times far from zero, as on a wall clock


@pytest.fixture(scope="module")
def tp(arm):
    return TrajectoryPlanner(arm)


def test_posture_move_meets_its_boundary_states(tp):
    start = JointState(Q_COMFORT, np.full(7, 0.2), np.full(7, -0.5))
    plan = tp.to_posture(T0, start, Q_PREP)
    assert plan.ok, plan.reason
    (seg,) = plan.segments
    q, qd, qdd = evaluate(JointTrajectory(stamp_ns=T0, seq=1, segments=plan.segments), T0)
    assert np.allclose(q, start.q, atol=1e-12) and np.allclose(qd, start.qd, atol=1e-12)
    assert np.allclose(qdd, start.qdd, atol=1e-12)
    end = state_at(plan.segments, seg.end_ns)
    assert np.allclose(end.q, Q_PREP, atol=1e-9) and np.allclose(end.qd, 0.0, atol=1e-9)
    assert seg.duration_s >= tp.min_move_s


def test_hitting_plan_reaches_the_hit_state_at_the_hit_time_and_stops(tp):
    q_hit = Q_COMFORT + np.array([-0.3, 0.5, 0.0, -0.6, 0.1, -0.6, -0.1])
    qd_hit = np.array([-1.0, 2.0, 0.2, -2.5, 0.8, -1.5, -0.8])
    t_hit = T0 + 400_000_000
    q_fin, T_fin = tp.follow_through(q_hit, qd_hit, 0.4)
    plan = tp.hitting(T0, JointState.at_rest(Q_PREP), q_hit, qd_hit, t_hit, q_fin, T_fin)
    assert plan.ok, plan.reason
    hit, fin = plan.segments
    assert hit.end_ns == t_hit == fin.t0_ns
    traj = JointTrajectory(stamp_ns=T0, seq=1, segments=plan.segments)
    q, qd, qdd = evaluate(traj, t_hit)
    assert np.allclose(q, q_hit, atol=1e-9) and np.allclose(qd, qd_hit, atol=1e-9)
    assert np.allclose(qdd, 0.0, atol=1e-6)
    q, qd, _ = evaluate(traj, fin.end_ns)
    assert np.allclose(q, q_fin, atol=1e-9) and np.allclose(qd, 0.0, atol=1e-9)
    # the follow-through decelerates monotonically: no joint reverses during finishing
    for t in np.linspace(fin.t0_ns, fin.end_ns, 50).astype(np.int64):
        _, qd_t, _ = evaluate(traj, int(t))
        assert np.all(qd_t * qd_hit >= -1e-9)


def test_state_after_the_end_is_the_end_point_at_rest(tp):
    plan = tp.to_posture(T0, JointState.at_rest(Q_COMFORT), Q_PREP)
    s = state_at(plan.segments, plan.end_ns + 10**9)
    assert np.allclose(s.q, Q_PREP, atol=1e-9) and not s.qd.any() and not s.qdd.any()
    inside = plan.start_ns + 123_456_789
    q, qd, qdd = evaluate(JointTrajectory(stamp_ns=T0, seq=1, segments=plan.segments), inside)
    s = state_at(plan.segments, inside)
    assert np.array_equal(s.q, q) and np.array_equal(s.qd, qd) and np.array_equal(s.qdd, qdd)


def test_position_limit_violation_names_joint_and_time(tp, arm):
    q1 = Q_COMFORT.copy()
    q1[3] = arm.q_max[3] - 0.001  # beyond the 0.02 rad margin
    plan = tp.check((quintic_segment(T0, 0.5, Q_COMFORT, np.zeros(7), np.zeros(7), q1, np.zeros(7), np.zeros(7)),))
    assert not plan.ok
    v = plan.violation
    assert v.kind == "position" and v.joint == 4 and v.segment == 0
    assert T0 < v.t_ns <= T0 + 500_000_000
    assert "joint 4 position" in plan.reason


def test_position_overshoot_between_the_ends_is_caught(tp, arm):
    # ends inside the limits, but the velocity at the start carries joint 6 past its upper limit
    q0 = Q_COMFORT.copy()
    q0[5] = arm.q_max[5] - 0.1
    seg = quintic_segment(T0, 0.5, q0, np.eye(7)[5] * 3.0, np.zeros(7), q0, np.zeros(7), np.zeros(7))
    plan = tp.check((seg,))
    assert not plan.ok and plan.violation.kind == "position" and plan.violation.joint == 6
    assert plan.violation.value > tp.q_hi[5]


def test_speed_limit_violation_is_caught(tp):
    q1 = Q_COMFORT + np.eye(7)[6] * 1.5  # the light wrist joint 7, 1.5 rad in 0.2 s: peak 14 rad/s
    plan = tp.check((quintic_segment(T0, 0.2, Q_COMFORT, np.zeros(7), np.zeros(7), q1, np.zeros(7), np.zeros(7)),))
    assert not plan.ok and plan.violation.kind == "velocity" and plan.violation.joint == 7
    assert abs(plan.violation.value) > tp.qd_lim[6]
    assert 1.4 < plan.peak_velocity_ratio < 1.41  # 1.875 * 1.5 / 0.2 / 10, found between grid points


def test_torque_limit_violation_is_caught_and_matches_rnea(tp, arm):
    q1 = Q_COMFORT + np.eye(7)[3] * 0.6  # the elbow, 0.6 rad in 0.15 s: about 150 rad/s^2
    seg = quintic_segment(T0, 0.15, Q_COMFORT, np.zeros(7), np.zeros(7), q1, np.zeros(7), np.zeros(7))
    plan = tp.check((seg,))
    assert not plan.ok and plan.violation.kind == "torque"
    v = plan.violation
    q, qd, qdd = evaluate(JointTrajectory(stamp_ns=T0, seq=1, segments=(seg,)), v.t_ns)
    tau = pin.rnea(arm.model, arm.model.createData(), q, qd, qdd) + arm.model.damping * qd
    assert abs(tau[v.joint - 1] - v.value) < 1e-6 * max(1.0, abs(v.value))
    assert abs(v.value) > tp.tau_lim[v.joint - 1]


def test_gentle_move_passes_with_margins(tp):
    plan = tp.check((quintic_segment(T0, 1.0, Q_COMFORT, np.zeros(7), np.zeros(7), Q_PREP, np.zeros(7),
                                     np.zeros(7)),))
    assert plan.ok
    assert 0 < plan.peak_torque_ratio < tp.checks.torque_factor
    assert 0 < plan.peak_velocity_ratio < tp.checks.velocity_factor


def test_racket_into_the_table_is_caught(arm):
    # The real table is out of the racket's reach from this mount (its end is 1.15 m from the shoulder,
    # at table height); a table stretched under the rest posture's racket (z = -0.01) shows the check.
    tp = TrajectoryPlanner(arm, TrajectoryChecks(table_half_y=2.5, table_clearance=0.03))
    seg = quintic_segment(T0, 1.0, Q_COMFORT, np.zeros(7), np.zeros(7), Q_PREP, np.zeros(7), np.zeros(7))
    plan = tp.check((seg,))
    assert not plan.ok and plan.violation.kind == "table" and plan.violation.joint == 0
    assert plan.violation.value < 0.03 and "above the table" in plan.reason
    assert TrajectoryPlanner(arm, TrajectoryChecks(table_half_y=2.5, check_table=False)).check((seg,)).ok
    assert TrajectoryPlanner(arm).check((seg,)).ok  # the real table


def test_follow_through_is_shortened_near_a_limit(tp, arm):
    q_hit = Q_COMFORT.copy()
    q_hit[1] = arm.q_max[1] - 0.2
    qd_hit = np.eye(7)[1] * 4.0  # 0.4 s would carry joint 2 0.8 rad further
    q_fin, T = tp.follow_through(q_hit, qd_hit, 0.4)
    assert T < 0.4 and np.all(q_fin <= tp.q_hi) and np.all(q_fin >= tp.q_lo)
    plan = tp.hitting(T0, JointState.at_rest(q_hit - 0.6 * np.eye(7)[1]), q_hit, qd_hit, T0 + 400_000_000,
                      q_fin, T)
    assert plan.violation is None or plan.violation.kind != "position", plan.reason


def test_hit_time_not_after_start_is_refused(tp):
    plan = tp.hitting(T0, JointState.at_rest(Q_COMFORT), Q_PREP, np.zeros(7), T0, Q_PREP, 0.4)
    assert not plan.ok and "not after" in plan.reason
