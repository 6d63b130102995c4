"""The tick's cheaper arithmetic gives the same answers as the reference functions it replaces: the stacked
Horner against eval_quintic and evaluate, the float-comparison state check against state_fault, the one-row
feed-forward against feedforward_torque, the clamp against np.clip."""

from __future__ import annotations

import numpy as np
import pytest

from interfaces.messages import JointTrajectory
from interfaces.trajectory import eval_quintic, evaluate, quintic_segment
from services.arm_model import feedforward_torque
from services.wam_driver.backends.fake import Q_REST_RIGHT
from services.wam_driver.config import DriverConfig
from services.wam_driver.core import DriverCore, _Entry, _Quintic
from services.wam_driver.safety import StateLimits, clamp_torque, state_fault

Q0 = np.array(Q_REST_RIGHT)
ZERO = np.zeros(7)


def test_stacked_horner_is_eval_quintic_bit_for_bit():
    rng = np.random.default_rng(7)
    for _ in range(3000):
        c = rng.normal(size=(6, 7)) * rng.choice([1e-3, 1.0, 1e3])
        c[rng.random((6, 7)) < 0.15] = 0.0
        t = float(rng.choice([0.0, rng.random() * 2.0, rng.random() * 1e-6, 17.3]))
        for want, got in zip(eval_quintic(c, t), _Quintic(c).at(t), strict=True):
            assert np.array_equal(want, got)  # equal values (a zero's sign aside), not just close


def test_entry_sample_is_evaluate_at_every_time_that_matters():
    """Segment boundaries (the later wins), a 1 us gap (the earlier extends), before the start, after the end."""
    s1 = quintic_segment(1_000_000, 0.3, Q0, ZERO, ZERO, Q0 + 0.1, ZERO + 0.2, ZERO)
    s2 = quintic_segment(s1.end_ns + 1000, 0.2, Q0 + 0.1, ZERO + 0.2, ZERO, Q0, ZERO, ZERO)
    traj = JointTrajectory(stamp_ns=0, seq=1, segments=(s1, s2))
    entry = _Entry(traj, s1.t0_ns, s2.end_ns, 1, recheck=False)
    times = [0, s1.t0_ns - 1, s1.t0_ns, s1.t0_ns + 777, s1.end_ns, s1.end_ns + 500, s2.t0_ns, s2.t0_ns + 3,
             s2.end_ns - 1, s2.end_ns, s2.end_ns + 1, *range(s1.t0_ns, s2.end_ns, 1_999_999)]
    for t in times:
        want, got = evaluate(traj, t), entry.sample(t)
        assert (want is None) == (got is None), t
        if want is not None:
            for a, b in zip(want, got, strict=True):
                assert np.array_equal(a, b), t


def test_state_limits_judge_as_state_fault(arm):
    cfg = DriverConfig()
    limits = StateLimits(arm, cfg)
    rng = np.random.default_rng(3)
    lo, hi = arm.q_min - cfg.fault_q_beyond_limit_rad, arm.q_max + cfg.fault_q_beyond_limit_rad
    qd_max = cfg.fault_qd_factor * arm.qd_max
    seen_fault = 0
    for _ in range(4000):
        q = rng.uniform(lo - 0.01, hi + 0.01)
        qd = rng.uniform(-qd_max - 0.5, qd_max + 0.5)
        if rng.random() < 0.2:  # exactly on a bound: not a fault (state_fault's comparisons are strict)
            j = rng.integers(7)
            q[j] = lo[j] if rng.random() < 0.5 else hi[j]
            qd[j] = qd_max[j] if rng.random() < 0.5 else -qd_max[j]
        if rng.random() < 0.7:  # most states inside, so that both paths are taken
            q, qd = np.clip(q, lo, hi), np.clip(qd, -qd_max, qd_max)
        want = state_fault(q, qd, arm, cfg)
        assert limits.fault(q, qd) == want
        seen_fault += want is not None
    assert 100 < seen_fault < 3900


def test_clamp_is_np_clip():
    rng = np.random.default_rng(5)
    tau_max = np.abs(rng.normal(size=7)) * 50
    for _ in range(200):
        tau = rng.normal(size=7) * 80
        clamped, saturated = clamp_torque(tau, tau_max)
        assert np.array_equal(clamped, np.clip(tau, -tau_max, tau_max))
        assert np.array_equal(saturated, np.abs(tau) > tau_max)


@pytest.mark.parametrize("phase", ["holding", "tracking"])
def test_the_ticks_torque_is_the_control_law_with_feedforward_torque(arm, phase):
    """tau = clamp(feedforward_torque(q_d, qd_d, qdd_d) + Kp (q_d - q) + Kd (qd_d - qd)), bit for bit."""
    cfg = DriverConfig()
    core = DriverCore(cfg, arm)
    q = Q0 + 0.01
    qd = ZERO + 0.05
    core.on_state(0, q, qd)
    core.tick(0)
    if phase == "tracking":
        start = core.tick(2_000_000)  # from the hold's desired state, so that it splices on
        seg = quintic_segment(2_000_000, 0.5, start.q_desired, start.qd_desired, ZERO, Q0 + 0.3, ZERO, ZERO)
        assert core.on_trajectory(JointTrajectory(stamp_ns=0, seq=1, segments=(seg,)), 2_000_000).accepted
        q_d, qd_d, qdd_d = evaluate(JointTrajectory(stamp_ns=0, seq=1, segments=(seg,)), 100_000_000)
    for t in range(4_000_000, 100_000_001, 2_000_000):
        core.on_state(t, q, qd)
        cmd = core.tick(t)
    if phase == "holding":
        q_d, qd_d, qdd_d = core._hold.at(100_000_000)
    assert cmd.state == ("active" if phase == "tracking" else "holding")
    want = (feedforward_torque(arm, q_d[None], qd_d[None], qdd_d[None])[0]
            + np.array(cfg.kp) * (q_d - q) + np.array(cfg.kd) * (qd_d - qd))
    assert np.array_equal(cmd.tau_requested, want)
    assert np.array_equal(cmd.tau, np.clip(want, -arm.tau_max, arm.tau_max))
    assert np.array_equal(cmd.q_desired, q_d)
