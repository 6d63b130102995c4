"""The driver core: splice rules, hold, watchdogs, status reasons, and the feed-forward against MuJoCo."""

from __future__ import annotations

import dataclasses

import mujoco
import numpy as np
import pytest

from interfaces.messages import WAM_STATES, JointTrajectory, WamState, WamStatus
from interfaces.trajectory import evaluate, quintic_segment
from services.arm_model import DEFAULT_WAM_MJCF
from services.wam_driver import DriverConfig, DriverCore, tick_with_backend
from services.wam_driver.backends.fake import Q_REST_RIGHT, FakeBackend

PERIOD = 2_000_000
Q0 = np.array(Q_REST_RIGHT)
ZERO = np.zeros(7)


@pytest.fixture
def core(arm) -> DriverCore:
    return DriverCore(DriverConfig(), arm)


def move(t0_ns: int, q0, q1, T: float = 0.5, seq: int = 1, qd0=ZERO, qd1=ZERO) -> JointTrajectory:
    return JointTrajectory(stamp_ns=0, seq=seq, segments=(quintic_segment(t0_ns, T, q0, qd0, ZERO, q1, qd1, ZERO),))


def holding_core(core: DriverCore, q=Q0, t_ns: int = 0) -> DriverCore:
    """A core that has seen the arm at rest at q and ticked once (so it holds q)."""
    core.on_state(t_ns, q, ZERO)
    assert core.tick(t_ns).state == "holding"
    return core


def track(core: DriverCore, traj: JointTrajectory, t_from: int, t_to: int) -> list:
    """Tick from t_from to t_to with the arm exactly on the desired path (perfect tracking)."""
    commands = []
    q, qd = core._q, core._qd
    for t in range(t_from, t_to + 1, PERIOD):
        sample = evaluate(traj, t)
        if sample is not None:
            q, qd = sample[0], sample[1]
        elif commands:
            q, qd = commands[-1].q_desired, commands[-1].qd_desired
        core.on_state(t, q, qd)
        commands.append(core.tick(t))
    return commands


# ---- start-up and hold -----------------------------------------------------------------------------
def test_idle_until_the_first_state_then_holds_where_the_arm_is(core):
    cmd = core.tick(0)
    assert (cmd.state, cmd.tau) == ("idle", None)
    assert cmd.wam_state() is None
    assert "first arm state" in cmd.reason
    core.on_state(0, Q0, ZERO)
    cmd = core.tick(0)
    assert cmd.state == "holding" and "no trajectory yet" in cmd.reason
    np.testing.assert_allclose(cmd.q_desired, Q0)
    assert np.all(np.abs(cmd.tau) <= core.arm.tau_max)


def test_hold_is_gravity_compensation_at_rest(core, arm):
    import pinocchio as pin

    holding_core(core)
    core.on_state(PERIOD, Q0, ZERO)
    cmd = core.tick(PERIOD)
    gravity = pin.computeGeneralizedGravity(arm.model, arm.model.createData(), Q0)
    np.testing.assert_allclose(cmd.tau, gravity, atol=1e-9)


def test_hold_brings_a_moving_arm_smoothly_to_rest_inside_the_limits(core):
    qd = np.array([2.0, -1.0, 0.5, 1.0, 0.0, 0.0, 3.0])
    core.on_state(0, Q0, qd)
    cmd = core.tick(0)
    np.testing.assert_allclose(cmd.q_desired, Q0)
    np.testing.assert_allclose(cmd.qd_desired, qd)  # starts from the measured state: no jump
    hold = core._hold
    T = hold.duration_ns / 1e9
    assert abs(T - max(0.2, 1.5 * 3.0 / 50.0)) < 1e-9
    q_end, qd_end, _ = hold.at(hold.duration_ns + 1)
    np.testing.assert_allclose(qd_end, 0.0)
    np.testing.assert_allclose(q_end, Q0 + qd * T / 2)
    peak = max(np.abs(hold.at(t)[2]).max() for t in range(0, hold.duration_ns, PERIOD))
    assert peak <= 50.0 * (1 + 1e-6)


def test_hold_target_is_clipped_into_the_limits(core, arm):
    q = arm.q_max - 0.05
    q[4:] = Q0[4:]
    core.on_state(0, q, np.array([5.0, 0, 0, 0, 0, 0, 0]))
    core.tick(0)
    assert core._hold.q_target[0] <= arm.q_max[0] - core.config.q_margin_rad + 1e-12


# ---- trajectories and the splice -------------------------------------------------------------------
def test_accepts_a_trajectory_that_starts_at_the_hold_and_tracks_it(core):
    holding_core(core)
    traj = move(10 * PERIOD, Q0, Q0 + 0.2)
    verdict = core.on_trajectory(traj, PERIOD)
    assert verdict.accepted, verdict.reason
    assert verdict.seq == 1
    cmds = track(core, traj, 2 * PERIOD, 10 * PERIOD + 500_000_000 + 4 * PERIOD)
    states = [c.state for c in cmds]
    assert states[0] == "holding"  # before its start: still holding
    assert "active" in states and states[-1] == "holding"
    active = [c for c in cmds if c.state == "active"]
    assert all(c.trajectory_seq == 1 and c.reason == "tracking trajectory 1" for c in active)
    assert "trajectory 1 ended" in cmds[-1].reason
    np.testing.assert_allclose(cmds[-1].q_desired, Q0 + 0.2, atol=1e-12)
    assert cmds[-1].counters["completed"] == 1


@pytest.mark.parametrize(("dq", "dqd", "accepted"), [
    (0.9e-3, 0.0, True), (1.1e-3, 0.0, False), (0.0, 0.9e-2, True), (0.0, 1.1e-2, False)])
def test_splice_tolerance_against_the_hold(core, dq, dqd, accepted):
    holding_core(core)
    offset, vel = np.zeros(7), np.zeros(7)
    offset[2], vel[5] = dq, dqd
    traj = move(PERIOD, Q0 + offset, Q0 + 0.1, qd0=vel)
    verdict = core.on_trajectory(traj, PERIOD)
    assert verdict.accepted is accepted, verdict.reason
    if not accepted:
        assert "jump" in verdict.reason and "vs the hold" in verdict.reason
        assert core.counters["refused_splice"] == 1
        assert ("joint 3 position" if dq else "joint 6 velocity") in verdict.reason


def test_a_new_trajectory_replaces_the_future_of_the_current_one(core):
    holding_core(core)
    first = move(PERIOD, Q0, Q0 + 0.3, T=1.0, seq=1)
    assert core.on_trajectory(first, PERIOD).accepted
    track(core, first, PERIOD, 100 * PERIOD)
    t_splice = 150 * PERIOD
    q_s, qd_s, qdd_s = evaluate(first, t_splice)
    second = JointTrajectory(stamp_ns=0, seq=2, segments=(
        quintic_segment(t_splice, 0.4, q_s, qd_s, qdd_s, Q0 - 0.1, ZERO, ZERO),))
    verdict = core.on_trajectory(second, 101 * PERIOD)
    assert verdict.accepted, verdict.reason
    cmds = track(core, first, 101 * PERIOD, 149 * PERIOD)
    assert {c.trajectory_seq for c in cmds} == {1}  # the current one runs until the splice
    core.on_state(t_splice, q_s, qd_s)
    cmd = core.tick(t_splice)
    assert cmd.trajectory_seq == 2
    np.testing.assert_allclose(cmd.q_desired, evaluate(second, t_splice)[0])


def test_a_splice_that_jumps_from_the_current_trajectory_is_refused_and_the_current_one_continues(core):
    holding_core(core)
    first = move(PERIOD, Q0, Q0 + 0.3, T=1.0, seq=1)
    assert core.on_trajectory(first, PERIOD).accepted
    q_s, _, _ = evaluate(first, 100 * PERIOD)
    second = move(100 * PERIOD, q_s, Q0, seq=2)  # starts at rest, but the first is moving there
    verdict = core.on_trajectory(second, 50 * PERIOD)
    assert not verdict.accepted
    assert "velocity differs" in verdict.reason and "vs trajectory 1" in verdict.reason
    cmds = track(core, first, 50 * PERIOD, 110 * PERIOD)
    assert {c.trajectory_seq for c in cmds} == {1}
    assert "last: refused trajectory 2" in cmds[-1].reason
    assert cmds[-1].wam_status().reason == cmds[-1].reason


def test_a_trajectory_in_the_past_is_joined_at_now(core):
    holding_core(core)
    # Started 10 ms ago at the hold posture, now at some distance from it: refused (joined at now).
    traj = move(0, Q0, Q0 + 0.5, T=0.2)
    verdict = core.on_trajectory(traj, 50 * PERIOD)
    assert not verdict.accepted and "jump at its start 0.100 s" in verdict.reason
    # Entirely in the past: late.
    verdict = core.on_trajectory(move(0, Q0, Q0, T=0.01), 50 * PERIOD)
    assert not verdict.accepted and "ms before now" in verdict.reason
    assert core.counters["refused_late"] == 1


def test_refuses_without_state_and_in_fault(core):
    traj = move(PERIOD, Q0, Q0 + 0.1)
    verdict = core.on_trajectory(traj, 0)
    assert not verdict.accepted and "no arm state" in verdict.reason
    core.on_state(0, Q0, ZERO)
    core.tick(20 * PERIOD)  # 40 ms old: fault
    verdict = core.on_trajectory(move(30 * PERIOD, Q0, Q0 + 0.1), 21 * PERIOD)
    assert not verdict.accepted and "driver in fault" in verdict.reason
    assert core.counters["refused_no_state"] == 1 and core.counters["refused_fault"] == 1


def test_future_start_after_the_current_ends_is_joined_to_the_predicted_hold(core):
    holding_core(core)
    first = move(PERIOD, Q0, Q0 + 0.1, T=0.3, seq=1)
    assert core.on_trajectory(first, PERIOD).accepted
    end = first.segments[0].end_ns
    second = move(end + 50 * PERIOD, Q0 + 0.1, Q0, T=0.3, seq=2)  # starts where the first comes to rest
    verdict = core.on_trajectory(second, 2 * PERIOD)
    assert verdict.accepted, verdict.reason
    cmds = track(core, first, 2 * PERIOD, end + 50 * PERIOD)
    assert cmds[-1].trajectory_seq == 2
    assert any(c.state == "holding" and "trajectory 1 ended" in c.reason for c in cmds)


def test_the_hold_after_a_plan_starts_where_the_plan_ended_so_the_next_plan_joins_it(core):
    holding_core(core)
    first = move(PERIOD, Q0, Q0 + 0.1, T=0.3, seq=1)
    assert core.on_trajectory(first, PERIOD).accepted
    end = first.segments[0].end_ns
    second = move(end + 50 * PERIOD, Q0 + 0.1, Q0, T=0.3, seq=2)
    assert core.on_trajectory(second, 2 * PERIOD).accepted
    # The arm ends 5 mrad off the first trajectory's end; the hold is at the plan's end, not at the arm.
    track(core, first, 2 * PERIOD, end)
    off = np.full(7, 0.005)
    for t in range(end + PERIOD, end + 50 * PERIOD, PERIOD):
        core.on_state(t, Q0 + 0.1 + off, ZERO)
        cmd = core.tick(t)
        assert cmd.state == "holding"
        np.testing.assert_allclose(cmd.q_desired, Q0 + 0.1, atol=1e-12)
    core.on_state(end + 50 * PERIOD, Q0 + 0.1 + off, ZERO)
    cmd = core.tick(end + 50 * PERIOD)
    assert cmd.state == "active"
    assert cmd.counters["refused_at_start"] == 0


def test_a_trajectory_joined_to_a_predicted_hold_is_checked_again_when_it_starts(core):
    # No plan and no hold yet: a trajectory is joined to the hold predicted at the measured state ...
    core.on_state(0, Q0, ZERO)
    later = move(50 * PERIOD, Q0, Q0 + 0.1, T=0.3, seq=1)
    assert core.on_trajectory(later, 0).accepted
    # ... but the arm moves 5 mrad before the hold really starts: the trajectory would jump, so it is refused.
    off = np.full(7, 0.005)
    for t in range(PERIOD, 51 * PERIOD, PERIOD):
        core.on_state(t, Q0 + off, ZERO)
        cmd = core.tick(t)
    assert cmd.state == "holding"
    assert "refused trajectory 1: jump when it started" in cmd.reason
    assert cmd.counters["refused_at_start"] == 1


def test_hold_starts_within_one_period_after_the_trajectory_runs_out(core):
    holding_core(core)
    traj = move(PERIOD + 333_333, Q0, Q0 + 0.1, T=0.1234567)
    assert core.on_trajectory(traj, PERIOD).accepted
    end = traj.segments[-1].end_ns
    cmds = track(core, traj, 2 * PERIOD, end + 3 * PERIOD)
    first_hold = next(c for c in cmds if c.stamp_ns > end)
    assert first_hold.state == "holding"
    assert first_hold.stamp_ns - end <= PERIOD
    assert all(c.state == "active" for c in cmds if traj.segments[0].t0_ns <= c.stamp_ns <= end)


# ---- malformed input -------------------------------------------------------------------------------
def test_malformed_trajectories_from_in_process_callers_never_reach_the_arm(core):
    holding_core(core)
    good = move(PERIOD, Q0, Q0 + 0.1)
    nan = good.segments[0].coeffs.copy()
    nan[3, 2] = np.nan
    bad_seg = dataclasses.replace(good.segments[0])
    object.__setattr__(bad_seg, "coeffs", nan)
    with_nan = dataclasses.replace(good)
    object.__setattr__(with_nan, "segments", (bad_seg,))
    short_seg = dataclasses.replace(good.segments[0])
    object.__setattr__(short_seg, "coeffs", np.zeros((6, 6)))
    short = dataclasses.replace(good)
    object.__setattr__(short, "segments", (short_seg,))
    gap_seg = dataclasses.replace(good.segments[0], t0_ns=good.segments[0].end_ns + 5_000)
    gap = dataclasses.replace(good)
    object.__setattr__(gap, "segments", (good.segments[0], gap_seg))
    empty = dataclasses.replace(good)
    object.__setattr__(empty, "segments", ())
    for traj, words in [(with_nan, "not finite"), (short, "(6, 7) float array"), (gap, "starts 5000 ns after"),
                        (empty, "expected 1 to 16 segments"), ({"segments": []}, "not a JointTrajectory")]:
        verdict = core.on_trajectory(traj, PERIOD)
        assert not verdict.accepted and words in verdict.reason, verdict.reason
    assert core.counters["refused_malformed"] == 5
    core.on_state(PERIOD, Q0, ZERO)
    cmd = core.tick(PERIOD)
    assert cmd.state == "holding"
    np.testing.assert_allclose(cmd.q_desired, Q0)


def test_bad_states_are_refused_and_counted(core):
    assert core.on_state(10, Q0, ZERO)
    assert not core.on_state(11, np.full(7, np.nan), ZERO)
    assert not core.on_state(12, Q0[:6], ZERO)
    assert not core.on_state(5, Q0, ZERO)  # older than the last one
    assert not core.on_state(1.5, Q0, ZERO)
    assert core.counters["states_refused"] == 4


# ---- watchdogs and faults --------------------------------------------------------------------------
def test_state_watchdog_faults_within_20_ms_and_stops_commanding_until_reset(core):
    holding_core(core)
    last_state = 0
    t = 0
    while True:
        t += PERIOD
        cmd = core.tick(t)
        if cmd.tau is None:
            break
    assert cmd.state == "fault"
    assert t - last_state <= 20_000_000
    assert t - last_state > core.config.state_timeout_ns
    assert "arm state is 12.0 ms old (limit 10 ms)" in cmd.reason
    assert cmd.counters["fault_state_timeout"] == 1
    # A fresh state alone does not clear the fault.
    core.on_state(t, Q0, ZERO)
    assert core.tick(t + PERIOD).tau is None
    core.reset()
    core.on_state(t + 2 * PERIOD, Q0, ZERO)
    cmd = core.tick(t + 2 * PERIOD)
    assert cmd.state == "holding" and cmd.tau is not None
    assert cmd.counters["resets"] == 1


def test_reset_starts_over_and_accepts_a_restarted_clock(core):
    holding_core(core, t_ns=10 * PERIOD)
    assert core.on_trajectory(move(11 * PERIOD, Q0, Q0 + 0.1), 10 * PERIOD).accepted
    core.reset()
    assert core.state == "idle"
    assert core.tick(0).state == "idle"  # no state since the reset: nothing to command
    assert core.on_state(0, Q0 + 0.05, ZERO)  # the clock started again at 0
    cmd = core.tick(0)
    assert cmd.state == "holding" and "no trajectory covers now" in cmd.reason
    np.testing.assert_allclose(cmd.q_desired, Q0 + 0.05)
    assert core.status(0).state == "holding"


def test_measured_state_beyond_the_limits_is_a_fault(core, arm):
    holding_core(core)
    q = Q0.copy()
    q[3] = arm.q_max[3] + 0.06
    core.on_state(PERIOD, q, ZERO)
    cmd = core.tick(PERIOD)
    assert cmd.state == "fault" and cmd.tau is None and "joint 4 measured" in cmd.reason
    core.reset()
    core.on_state(2 * PERIOD, Q0, np.array([0, 0, 0, 0, 0, 16.0, 0]))
    cmd = core.tick(2 * PERIOD)
    assert cmd.state == "fault" and "joint 6 measured at +16.00 rad/s" in cmd.reason


def test_time_going_backwards_is_a_fault(core):
    holding_core(core, t_ns=10 * PERIOD)
    core.on_state(10 * PERIOD, Q0, ZERO)
    cmd = core.tick(9 * PERIOD)
    assert cmd.state == "fault" and "time went backwards" in cmd.reason


def test_torques_are_clamped_and_saturations_counted_per_joint(core, arm):
    holding_core(core)
    q = Q0.copy()
    q[0] += 0.5  # 0.5 rad off the hold: Kp 200 * 0.5 = 100 N m > 62.6 on joint 1
    core.on_state(PERIOD, q, ZERO)
    cmd = core.tick(PERIOD)
    assert cmd.tau[0] == pytest.approx(-arm.tau_max[0])
    assert abs(cmd.tau_requested[0]) > arm.tau_max[0]
    assert cmd.saturated[0] and not cmd.saturated[1:].any()
    assert cmd.counters["saturated_j1"] == 1 and cmd.counters["saturated_ticks"] == 1


def test_status_messages_are_valid(core):
    cmd = core.tick(0)
    status = cmd.wam_status()
    assert isinstance(status, WamStatus) and status.state == "idle"
    holding_core(core)
    for _ in range(3):
        core.on_trajectory(move(PERIOD, Q0 + 1.0, Q0), PERIOD)  # refused, long reasons
    cmd = core.tick(PERIOD)
    state = cmd.wam_state(tau_sent=cmd.tau)
    assert isinstance(state, WamState)
    np.testing.assert_allclose(state.tracking_error, cmd.q_desired - cmd.q)
    assert cmd.wam_status().state in WAM_STATES
    assert len(cmd.reason.encode()) <= 256
    assert core.status(PERIOD).state == "holding"


# ---- feed-forward ----------------------------------------------------------------------------------
def test_feed_forward_equals_mujoco_inverse_dynamics(core):
    """On the desired path (no PD error) the torque is MuJoCo's inverse dynamics of the same MJCF."""
    m = mujoco.MjModel.from_xml_path(str(DEFAULT_WAM_MJCF))
    d = mujoco.MjData(m)
    holding_core(core)
    qd1 = np.array([1.5, -1.0, 2.0, 1.0, -2.0, 2.5, 3.0])
    traj = move(PERIOD, Q0, Q0 + np.array([0.4, -0.2, 0.3, 0.3, -0.4, 0.3, 0.5]), T=0.4, qd1=qd1)
    assert core.on_trajectory(traj, PERIOD).accepted
    worst = 0.0
    for t in range(PERIOD, traj.segments[0].end_ns, 10 * PERIOD):
        q, qd, qdd = evaluate(traj, t)
        core.on_state(t, q, qd)
        cmd = core.tick(t)
        d.qpos[:], d.qvel[:], d.qacc[:] = q, qd, qdd
        mujoco.mj_inverse(m, d)
        worst = max(worst, np.abs(cmd.tau_requested - d.qfrc_inverse).max())
    assert worst < 1e-6


def test_tracks_a_trajectory_on_the_fake_arm(arm):
    config = DriverConfig()
    core = DriverCore(config, arm)
    backend = FakeBackend(config, arm=arm)
    backend.open()
    backend.activate()
    for _ in range(5):
        tick_with_backend(core, backend, backend.stamp_ns)
        backend.advance()
    traj = move(backend.stamp_ns + PERIOD, Q0, Q0 + np.array([0.5, 0.3, -0.4, 0.4, 0.3, 0.2, 0.5]), T=0.5)
    assert core.on_trajectory(traj, backend.stamp_ns).accepted
    worst = 0.0
    while backend.stamp_ns <= traj.segments[-1].end_ns + 20 * PERIOD:
        cmd, sent = tick_with_backend(core, backend, backend.stamp_ns)
        np.testing.assert_array_equal(sent, cmd.tau)
        worst = max(worst, np.abs(cmd.q_desired - cmd.q).max())
        backend.advance()
    assert cmd.state == "holding"
    assert worst < 2e-3
    np.testing.assert_allclose(backend.read().q, evaluate(traj, traj.segments[-1].end_ns)[0], atol=1e-3)
