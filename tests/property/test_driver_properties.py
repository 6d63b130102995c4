"""Driver safety properties: torques within limits whatever happens, trajectories leaving the joint
limits refused, accepted trajectories within limits everywhere, the hold within one period of the end, and
a check spread over ticks by the budget giving the verdict of a check in one go."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from interfaces.messages import JointTrajectory
from interfaces.trajectory import evaluate, quintic_segment
from services.arm_model import load_arm_model
from services.wam_driver import DriverConfig, DriverCore

FAST = settings(max_examples=100, deadline=None)
ARM = load_arm_model()
CONFIG = DriverConfig()
PERIOD = CONFIG.control_period_ns
MARGIN = CONFIG.q_margin_rad
Q_LO, Q_HI = ARM.q_min + MARGIN, ARM.q_max - MARGIN
ZERO = np.zeros(7)


def unit_vec() -> st.SearchStrategy[np.ndarray]:
    return hnp.arrays(np.float64, (7,), elements=st.floats(0.0, 1.0))


def in_box(u: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    return lo + u * (hi - lo)


def holding_core(q: np.ndarray, qd: np.ndarray = ZERO, t_ns: int = 0) -> DriverCore:
    core = DriverCore(CONFIG, ARM)
    core.on_state(t_ns, q, qd)
    core.tick(t_ns)
    return core


@st.composite
def wild_trajectories(draw, t0_ns: int) -> JointTrajectory:
    """1-3 quintic segments between arbitrary (possibly unreachable, too fast) boundary states."""
    n = draw(st.integers(1, 3))
    states = [tuple(draw(hnp.arrays(np.float64, (7,), elements=st.floats(-b, b))) for b in (4.0, 15.0, 300.0))
              for _ in range(n + 1)]
    segs, t = [], t0_ns
    for i in range(n):
        seg = quintic_segment(t, draw(st.floats(0.01, 1.0)), *states[i], *states[i + 1])
        segs.append(seg)
        t = seg.end_ns
    return JointTrajectory(stamp_ns=0, seq=draw(st.integers(0, 10)), segments=tuple(segs))


@FAST
@given(data=st.data(), u_q=unit_vec(), u_qd=unit_vec(), start_at_state=st.booleans())
def test_torques_sent_are_always_within_limits(data, u_q, u_qd, start_at_state):
    """Any measured states (even beyond the limits, as far as the fault threshold) and any trajectory."""
    band = CONFIG.fault_q_beyond_limit_rad * 0.9
    q = in_box(u_q, ARM.q_min - band, ARM.q_max + band)
    qd = in_box(u_qd, -1.4 * ARM.qd_max, 1.4 * ARM.qd_max)
    core = holding_core(q, qd)
    traj = data.draw(wild_trajectories(PERIOD))
    if start_at_state:  # make it join the hold so that a sane one can be accepted
        traj = JointTrajectory(stamp_ns=0, seq=1, segments=(
            quintic_segment(PERIOD, data.draw(st.floats(0.3, 1.0)), core._hold.at(PERIOD)[0],
                            core._hold.at(PERIOD)[1], core._hold.at(PERIOD)[2], q, ZERO, ZERO),))
    core.on_trajectory(traj, PERIOD)
    for k in range(1, 30):
        t = k * PERIOD
        state = data.draw(st.one_of(st.none(), st.tuples(unit_vec(), unit_vec())))
        if state is not None:
            core.on_state(t, in_box(state[0], ARM.q_min - band, ARM.q_max + band),
                          in_box(state[1], -1.4 * ARM.qd_max, 1.4 * ARM.qd_max))
        cmd = core.tick(t)
        if cmd.tau is not None:
            assert np.isfinite(cmd.tau).all()
            assert np.all(np.abs(cmd.tau) <= ARM.tau_max)


@FAST
@given(u_hold=unit_vec(), joint=st.integers(0, 6), excess=st.floats(1e-4, 1.0), upper=st.booleans(),
       T=st.floats(0.2, 2.0), via=st.booleans())
def test_trajectories_that_leave_the_joint_limits_are_refused(u_hold, joint, excess, upper, T, via):
    """From the hold posture to beyond a joint limit (less the margin): at the end, or only on the way."""
    q_hold = in_box(u_hold, Q_LO + 0.01, Q_HI - 0.01)
    core = holding_core(q_hold)
    q_out = q_hold.copy()
    q_out[joint] = Q_HI[joint] + excess if upper else Q_LO[joint] - excess
    seg1 = quintic_segment(PERIOD, T, q_hold, ZERO, ZERO, q_out, ZERO, ZERO)
    segs = (seg1,)
    if via:  # out and back in: both ends inside, the middle outside
        segs = (seg1, quintic_segment(seg1.end_ns, T, q_out, ZERO, ZERO, q_hold, ZERO, ZERO))
    verdict = core.on_trajectory(JointTrajectory(stamp_ns=0, seq=1, segments=segs), PERIOD)
    assert not verdict.accepted
    assert f"joint {joint + 1} reaches" in verdict.reason
    assert "limit" in verdict.reason
    assert core.counters["refused_limits"] == 1


@FAST
@given(u_hold=unit_vec(), u_goal=unit_vec(), u_qd=unit_vec(), T=st.floats(0.05, 1.5))
def test_accepted_trajectories_stay_within_the_limits_everywhere(u_hold, u_goal, u_qd, T):
    q_hold = in_box(u_hold, Q_LO, Q_HI)
    core = holding_core(q_hold)
    q_goal = np.clip(q_hold + in_box(u_goal, -1.0, 1.0), ARM.q_min - 0.2, ARM.q_max + 0.2)
    qd_goal = in_box(u_qd, -4.0, 4.0)
    traj = JointTrajectory(stamp_ns=0, seq=1, segments=(
        quintic_segment(PERIOD, T, q_hold, ZERO, ZERO, q_goal, qd_goal, ZERO),))
    if not core.on_trajectory(traj, PERIOD).accepted:
        return
    seg = traj.segments[0]
    for t in np.linspace(seg.t0_ns, seg.end_ns, 400).astype(np.int64):
        q, qd, _ = evaluate(traj, int(t))
        assert np.all(q >= Q_LO - 2e-9) and np.all(q <= Q_HI + 2e-9)
        assert np.all(np.abs(qd) <= ARM.qd_max + 2e-9)


@FAST
@given(u_hold=unit_vec(), u_goal=unit_vec(), duration_ns=st.integers(1_000_000, 400_000_000),
       start_ns=st.integers(0, 10_000_000), phase_ns=st.integers(0, PERIOD - 1))
def test_hold_starts_within_one_control_period_after_the_trajectory_runs_out(u_hold, u_goal, duration_ns,
                                                                             start_ns, phase_ns):
    q_hold = in_box(u_hold, Q_LO + 0.05, Q_HI - 0.05)
    core = holding_core(q_hold, t_ns=phase_ns)
    q_goal = np.clip(q_hold + in_box(u_goal, -2.0, 2.0) * (duration_ns / 1e9) ** 2, Q_LO, Q_HI)  # <= 12 rad/s^2
    t0 = phase_ns + start_ns
    traj = JointTrajectory(stamp_ns=0, seq=1, segments=(
        quintic_segment(t0, duration_ns / 1e9, q_hold, ZERO, ZERO, q_goal, ZERO, ZERO),))
    verdict = core.on_trajectory(traj, phase_ns)
    assert verdict.accepted, verdict.reason
    end = traj.segments[-1].end_ns
    t = phase_ns
    while True:
        t += PERIOD
        sample = evaluate(traj, t)
        q, qd = (sample[0], sample[1]) if sample is not None else (q_goal, ZERO)
        core.on_state(t, q, qd)
        cmd = core.tick(t)
        if t < t0:
            assert cmd.state == "holding"
        elif t <= end:
            assert cmd.state == "active" and cmd.trajectory_seq == 1
        else:
            assert cmd.state == "holding" and "ended" in cmd.reason
            assert t - end <= PERIOD
            break


@FAST
@given(u_hold=unit_vec(), joint=st.integers(0, 6), ratio=st.floats(0.0, 2.0), velocity=st.booleans(),
       sign=st.sampled_from([-1.0, 1.0]))
def test_splice_is_accepted_exactly_within_the_tolerance(u_hold, joint, ratio, velocity, sign):
    q_hold = in_box(u_hold, Q_LO + 0.05, Q_HI - 0.05)
    core = holding_core(q_hold)
    dq, dqd = np.zeros(7), np.zeros(7)
    if velocity:
        dqd[joint] = sign * ratio * CONFIG.splice_qd_tol_rad_s
    else:
        dq[joint] = sign * ratio * CONFIG.splice_q_tol_rad
    traj = JointTrajectory(stamp_ns=0, seq=1, segments=(
        quintic_segment(PERIOD, 1.0, q_hold + dq, dqd, ZERO, q_hold, ZERO, ZERO),))
    verdict = core.on_trajectory(traj, PERIOD)
    if abs(ratio - 1.0) > 1e-6:  # away from the boundary, where rounding decides
        assert verdict.accepted is (ratio < 1.0), verdict.reason


@st.composite
def gentle_trajectories(draw, t0_ns: int) -> JointTrajectory:
    """From the hold at Q_mid, 1-3 segments that are mostly within the limits, some just beyond the torque
    limit: the cases where a spread check must give the same answer as a whole one."""
    q_mid = 0.5 * (Q_LO + Q_HI)
    n = draw(st.integers(1, 3))
    states = [(q_mid, ZERO, ZERO)]
    for _ in range(n):
        dq = draw(hnp.arrays(np.float64, (7,), elements=st.floats(-0.4, 0.4)))
        states.append((q_mid + dq, ZERO, ZERO))
    segs, t = [], t0_ns
    for i in range(n):
        seg = quintic_segment(t, draw(st.floats(0.1, 1.5)), *states[i], *states[i + 1])
        segs.append(seg)
        t = seg.end_ns
    return JointTrajectory(stamp_ns=0, seq=1, segments=tuple(segs))


@FAST
@given(data=st.data(), budget=st.integers(10, 3000), base=st.integers(0, 500), phase_ns=st.integers(0, PERIOD - 1))
def test_a_check_spread_over_ticks_gives_the_verdict_of_a_check_in_one_go(data, budget, base, phase_ns):
    """Queued and checked within a budget, a trajectory that starts in the future gets the verdict it gets
    when checked at once (and, refused, for the same first tick beyond the limit)."""
    import dataclasses

    q_mid = 0.5 * (Q_LO + Q_HI)
    t_start = 2 * PERIOD + phase_ns
    traj = data.draw(gentle_trajectories(t_start + 400_000_000))
    whole = holding_core(q_mid, t_ns=t_start).on_trajectory(traj, t_start)
    cfg = dataclasses.replace(CONFIG, check_budget_per_tick=budget, check_base_cost=base)
    core = DriverCore(cfg, ARM)
    core.on_state(t_start, q_mid, ZERO)
    core.tick(t_start)
    core.submit(traj)
    verdicts, t = [], t_start
    while not verdicts:
        verdicts = core.take_in(t)
        t += PERIOD
        core.on_state(t, q_mid, ZERO)
        core.tick(t)
    assert verdicts[0].accepted == whole.accepted, (verdicts[0].reason, whole.reason)
    if not whole.accepted:
        assert verdicts[0].reason.split(" at ")[0] == whole.reason.split(" at ")[0]
