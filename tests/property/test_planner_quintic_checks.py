"""Property tests of the planner's quintics: exact boundary conditions, and limit checks that miss nothing.

The checks find position and speed extrema between grid points; here they are compared with a brute-force
evaluation of the same quintic on a grid 100 times finer.
"""

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from interfaces.trajectory import eval_quintic, quintic_segment
from services.arm_model import load_arm_model
from services.planner.trajectory_planner import JointState, TrajectoryChecks, TrajectoryPlanner

ARM = load_arm_model()
# Default margins; the table is out of reach anyway. Torque violations may come first, which is fine: every
# property below only needs "refused" or the first violation to be real.
TP = TrajectoryPlanner(ARM, TrajectoryChecks(check_table=False))
T0 = 1_700_000_000_000_000_000  # a wall-clock-like absolute time [ns]
Q_MID = 0.5 * (ARM.q_min + ARM.q_max)
HALF = 0.5 * (ARM.q_max - ARM.q_min)

unit = st.floats(-1.0, 1.0)
joint_vec = st.lists(unit, min_size=7, max_size=7).map(np.array)
durations = st.floats(0.05, 2.0)


@settings(max_examples=200, deadline=None)
@given(a=joint_vec, b=joint_vec, va=joint_vec, vb=joint_vec, aa=joint_vec, ab=joint_vec, T=durations)
def test_quintic_boundary_conditions_hold_at_both_ends(a, b, va, vb, aa, ab, T):
    q0, q1 = Q_MID + HALF * a, Q_MID + HALF * b
    qd0, qd1, qdd0, qdd1 = 5 * va, 5 * vb, 50 * aa, 50 * ab
    seg = quintic_segment(T0, T, q0, qd0, qdd0, q1, qd1, qdd1)
    for t, (q, qd, qdd) in ((0.0, (q0, qd0, qdd0)), (seg.duration_s, (q1, qd1, qdd1))):
        got = eval_quintic(seg.coeffs, t)
        assert np.allclose(got[0], q, rtol=0, atol=1e-9)
        assert np.allclose(got[1], qd, rtol=0, atol=1e-9 * max(1.0, 1.0 / T))
        assert np.allclose(got[2], qdd, rtol=0, atol=1e-9 * max(1.0, 1.0 / T**2))
    assert seg.end_ns == T0 + round(T * 1e9)


def _brute(seg, n=20001):
    """q and qd on a fine grid, vectorised (eval_quintic broadcasts over times given as a column)."""
    ts = np.linspace(0.0, seg.duration_s, n)[:, None]
    q, qd, _ = eval_quintic(seg.coeffs[:, None, :], ts)
    return q, qd


@settings(max_examples=60, deadline=None)
@given(a=joint_vec, b=joint_vec, va=joint_vec, vb=joint_vec, T=durations)
def test_position_and_speed_checks_agree_with_brute_force(a, b, va, vb, T):
    # ends near the limits and fast boundary velocities, so that some quintics overshoot
    q0, q1 = Q_MID + 0.95 * HALF * a, Q_MID + 0.95 * HALF * b
    seg = quintic_segment(T0, T, q0, 8 * va, np.zeros(7), q1, 8 * vb, np.zeros(7))
    plan = TP.check((seg,))
    Q, QD = _brute(seg)
    pos_excess = np.max(np.maximum(Q - TP.q_hi, TP.q_lo - Q))
    vel_excess = np.max(np.abs(QD) - TP.qd_lim)
    if pos_excess > 1e-9 or vel_excess > 1e-9:
        assert not plan.ok, f"missed a violation: position {pos_excess:.3g} rad, speed {vel_excess:.3g} rad/s"
    if plan.ok:
        assert pos_excess <= 1e-6 and vel_excess <= 1e-6
    elif plan.violation.kind == "position":
        assert pos_excess > -1e-6  # a reported position violation is real
    elif plan.violation.kind == "velocity":
        assert vel_excess > -1e-6
    # the reported peak speed ratio is the true one (up to the brute-force grid)
    true_peak = float(np.max(np.abs(QD) / ARM.qd_max))
    assert plan.peak_velocity_ratio >= true_peak - 1e-6


@settings(max_examples=40, deadline=None)
@given(a=joint_vec, excess=st.floats(1e-4, 0.05), j=st.integers(0, 6), T=st.floats(0.3, 1.5))
def test_a_rest_to_rest_move_past_a_limit_is_refused(a, excess, j, T):
    q0 = Q_MID + 0.5 * HALF * a
    q1 = q0.copy()
    q1[j] = TP.q_hi[j] + excess
    plan = TP.check((quintic_segment(T0, T, q0, np.zeros(7), np.zeros(7), q1, np.zeros(7), np.zeros(7)),))
    assert not plan.ok
    v = plan.violation
    assert (v.kind, v.joint) == ("position", j + 1) or v.kind in ("velocity", "torque")


@settings(max_examples=30, deadline=None)
@given(a=joint_vec, b=joint_vec, T=st.floats(0.2, 1.0))
def test_hitting_plan_is_continuous_at_the_hit(a, b, T):
    q0 = Q_MID + 0.3 * HALF * a
    q_hit = Q_MID + 0.3 * HALF * b
    qd_hit = 2.0 * b
    q_fin, T_fin = TP.follow_through(q_hit, qd_hit, 0.4)
    plan = TP.hitting(T0, JointState.at_rest(q0), q_hit, qd_hit, T0 + round(T * 1e9), q_fin, T_fin)
    hit, fin = plan.segments
    end = eval_quintic(hit.coeffs, hit.duration_s)
    start = eval_quintic(fin.coeffs, 0.0)
    for x, y in zip(end, start, strict=True):
        assert np.allclose(x, y, atol=1e-9)
    assert np.allclose(end[0], q_hit, atol=1e-9) and np.allclose(end[1], qd_hit, atol=1e-9)
