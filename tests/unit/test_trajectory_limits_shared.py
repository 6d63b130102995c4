"""What the planner's and the driver's limit checks share: the feed-forward torque, the racket position for
many postures at once, the check grid, and the exact first time beyond a limit."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest

from interfaces.trajectory import eval_quintic, first_times_beyond, polynomial_extrema, quintic_coeffs, sample_times_s
from services.arm_model import FramePositions, feedforward_torque, quintic_feedforward_torque

RNG = np.random.default_rng(3)


def test_feedforward_torque_is_rnea_plus_damping_row_by_row(arm):
    q = RNG.uniform(arm.q_min, arm.q_max, size=(50, 7))
    qd, qdd = RNG.normal(0.0, 3.0, (50, 7)), RNG.normal(0.0, 40.0, (50, 7))
    data = arm.new_data()
    want = np.array([pin.rnea(arm.model, data, q[k], qd[k], qdd[k]) for k in range(50)]) + arm.model.damping * qd
    np.testing.assert_array_equal(feedforward_torque(arm, q, qd, qdd, arm.new_pool()), want)
    np.testing.assert_array_equal(feedforward_torque(arm, q, qd, qdd), want)  # a pool of its own
    assert feedforward_torque(arm, q[:0], qd[:0], qdd[:0]).shape == (0, 7)
    pool = arm.new_pool()  # one row (the driver's tick) takes plain RNEA: the same numbers as the batch
    for k in range(3):
        np.testing.assert_array_equal(feedforward_torque(arm, q[k:k + 1], qd[k:k + 1], qdd[k:k + 1], pool)[0], want[k])


def test_quintic_feedforward_torque_is_that_of_the_evaluated_quintic(arm):
    c = quintic_coeffs(arm.q_min + 0.5, RNG.normal(size=7), 0.0, arm.q_max - 0.5, 0.0, 0.0, 0.4)
    t = np.linspace(0.0, 0.4, 9)
    q, qd, qdd = eval_quintic(c, t[:, None])
    np.testing.assert_array_equal(quintic_feedforward_torque(arm, c, t), feedforward_torque(arm, q, qd, qdd))


def test_frame_positions_match_pinocchio_forward_kinematics(arm):
    positions = FramePositions(arm.model, arm.racket_frame)
    q = RNG.uniform(arm.q_min - 0.5, arm.q_max + 0.5, size=(200, 7))
    data = arm.new_data()
    want = []
    for row in q:
        pin.forwardKinematics(arm.model, data, row)
        pin.updateFramePlacements(arm.model, data)
        want.append(data.oMf[arm.racket_frame].translation.copy())
    np.testing.assert_allclose(positions(q), np.array(want), rtol=0, atol=1e-12)
    flange = FramePositions(arm.model, arm.flange_frame)(q[:3])
    assert flange.shape == (3, 3) and not np.allclose(flange, positions(q[:3]))


@pytest.mark.parametrize(("ta", "tb", "step", "n"), [(0.0, 0.4, 0.002, 201), (0.0, 0.0011, 0.002, 2),
                                                      (0.1, 0.35, 0.004, 64), (0.0, 0.4001, 0.002, 202)])
def test_check_grid_includes_both_ends_at_most_a_step_apart(ta, tb, step, n):
    t = sample_times_s(ta, tb, step)
    assert len(t) == n and t[0] == ta and t[-1] == tb
    assert np.all(np.diff(t) <= step * (1 + 1e-12))


def test_first_time_beyond_a_limit_of_a_rest_to_rest_move():
    # 0 -> 1 in 1 s at rest: q = 10 s^3 - 15 s^4 + 6 s^5 is 0.5 at 0.5 s exactly, and rises throughout
    c = quintic_coeffs(np.zeros(3), 0.0, 0.0, 1.0, 0.0, 0.0, 1.0)
    t = first_times_beyond(c, [0.5, 1.0 + 1e-9, 0.5], [True, True, False], 0.0, 1.0)
    assert t[0] == pytest.approx(0.5, abs=1e-12)
    assert np.isnan(t[1])  # never above 1 (at the end, a triple root of q - 1, rounding decides: not tested)
    assert t[2] == 0.0  # below 0.5 from the start
    # from 0.6 s on it is beyond 0.5 from the start of the interval
    assert first_times_beyond(c[:, :1], 0.5, True, 0.6, 1.0)[0] == 0.6


def test_extrema_of_a_non_finite_polynomial_do_not_raise():
    c = np.zeros((6, 2))
    c[3, 0] = np.nan
    c[1, 1] = 1.0
    lo, t_lo, hi, t_hi = polynomial_extrema(c, 0.0, 2.0)
    assert np.isnan(lo[0]) and np.isnan(hi[0])
    assert (lo[1], t_lo[1], hi[1], t_hi[1]) == (0.0, 0.0, 2.0, 2.0)


def test_quintic_extrema_in_one_pass_are_those_of_position_and_velocity():
    """quintic_extrema solves q and qd side by side (qd as a quintic with a zero top coefficient): the same
    numbers, bit for bit, as polynomial_extrema of each, also for lower degrees and non-finite columns."""
    from interfaces.trajectory import polynomial_derivative, quintic_extrema

    rng = np.random.default_rng(4)
    for k in range(400):
        n = int(rng.integers(1, 22))
        c = rng.normal(size=(6, n)) * rng.choice([1e-12, 1e-3, 1.0, 1e3], size=(6, 1))
        if k % 5 == 0:
            c[5] = 0.0  # quartics (a follow-through segment)
        if k % 7 == 0:
            c[4:] = 0.0
        if k % 11 == 0:
            c[:, 0] = 0.0
        if k % 13 == 0:
            c[2, -1] = np.nan
        T = rng.uniform(0.001, 2.0, n) if k % 2 else float(rng.uniform(0.001, 2.0))
        t0 = (0.0, float(rng.uniform(0.0, 0.001)), rng.uniform(0.0, 0.5, n) * T)[k % 3]  # per column: the driver's
        q_ext, qd_ext = quintic_extrema(c, t0, T)
        for got, want in ((q_ext, polynomial_extrema(c, t0, T)),
                          (qd_ext, polynomial_extrema(polynomial_derivative(c), t0, T))):
            for a, b in zip(got, want, strict=True):
                assert np.array_equal(a, b, equal_nan=True)
