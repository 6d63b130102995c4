"""Quintic coefficients and trajectory evaluation at absolute integer-ns times."""

from __future__ import annotations

import numpy as np
import pytest

from interfaces.messages import JointTrajectory, TrajectorySegment
from interfaces.trajectory import (
    eval_quintic,
    evaluate,
    evaluate_segment,
    quintic_coeffs,
    quintic_segment,
    time_span_ns,
)

RNG = np.random.default_rng(0)
WALL_CLOCK_NS = 1_734_000_000_000_000_000  # a 2024 wall-clock time: far from 0, as in the lab


def linear(t0_ns: int, duration_s: float, slope: float = 1.0) -> TrajectorySegment:
    coeffs = np.zeros((6, 7))
    coeffs[1] = slope
    return TrajectorySegment(t0_ns=t0_ns, duration_s=duration_s, coeffs=coeffs)


def test_closed_form_matches_the_6x6_solve() -> None:
    T = 0.7
    bc = [RNG.normal(size=7) for _ in range(6)]
    A = np.array([[1, 0, 0, 0, 0, 0], [0, 1, 0, 0, 0, 0], [0, 0, 2, 0, 0, 0],
                  [1, T, T**2, T**3, T**4, T**5], [0, 1, 2 * T, 3 * T**2, 4 * T**3, 5 * T**4],
                  [0, 0, 2, 6 * T, 12 * T**2, 20 * T**3]])
    expected = np.linalg.solve(A, np.array([bc[0], bc[1], bc[2], bc[3], bc[4], bc[5]]))
    np.testing.assert_allclose(quintic_coeffs(*bc, T), expected, rtol=1e-12, atol=1e-12)


def test_scalar_inputs_broadcast() -> None:
    coeffs = quintic_coeffs(np.zeros(7), 0, 0, 1.0, 0, 0, 2.0)
    assert coeffs.shape == (6, 7)
    q, qd, qdd = eval_quintic(coeffs, 1.0)
    np.testing.assert_allclose(q, 0.5)  # symmetric rest-to-rest move is halfway at half time
    np.testing.assert_allclose(qd, 15 / 16)


@pytest.mark.parametrize("T", [0.0, -1.0, float("nan"), float("inf")])
def test_bad_duration_is_refused(T: float) -> None:
    with pytest.raises(ValueError, match="T must be finite and positive"):
        quintic_coeffs(0, 0, 0, 1, 0, 0, T)
    with pytest.raises(ValueError, match="T must be finite and positive"):
        quintic_segment(0, T, 0, 0, 0, 1, 0, 0)


def test_segment_duration_is_rounded_to_whole_ns() -> None:
    seg = quintic_segment(WALL_CLOCK_NS, 0.1234567891234, np.zeros(7), 0, 0, np.ones(7), 0, 0)
    assert seg.end_ns - seg.t0_ns == 123_456_789
    q, qd, qdd = evaluate_segment(seg, seg.end_ns)
    np.testing.assert_allclose(q, 1.0, atol=1e-12)
    np.testing.assert_allclose(qd, 0.0, atol=1e-9)


def test_far_from_zero_one_ns_is_one_ns() -> None:
    traj = JointTrajectory(stamp_ns=WALL_CLOCK_NS, seq=0, segments=[linear(WALL_CLOCK_NS, 1.0)])
    assert evaluate(traj, WALL_CLOCK_NS)[0][0] == 0.0
    assert evaluate(traj, WALL_CLOCK_NS + 1)[0][0] == 1e-9
    assert evaluate(traj, WALL_CLOCK_NS + 1_000_000_000)[0][0] == 1.0


def test_coverage_and_boundaries() -> None:
    t0 = 5_000
    first = linear(t0, 1e-3, slope=1.0)
    second = linear(first.end_ns + 700, 2e-3, slope=2.0)  # a 700 ns gap: within tolerance
    traj = JointTrajectory(stamp_ns=0, seq=0, segments=[first, second])
    assert time_span_ns(traj) == (t0, second.end_ns)
    assert evaluate(traj, t0 - 1) is None
    assert evaluate(traj, second.end_ns + 1) is None
    assert evaluate(traj, second.end_ns) is not None
    assert evaluate(traj, first.end_ns + 300)[1][0] == 1.0  # in the gap, the earlier segment goes on
    assert evaluate(traj, second.t0_ns)[1][0] == 2.0  # at a boundary, the later segment wins
    assert evaluate_segment(first, first.end_ns + 1) is None
    assert evaluate_segment(first, t0 - 1) is None


def test_times_must_be_integers() -> None:
    traj = JointTrajectory(stamp_ns=0, seq=0, segments=[linear(0, 1.0)])
    with pytest.raises(TypeError):
        evaluate(traj, 0.5e9)  # type: ignore[arg-type]
    assert evaluate(traj, np.int64(500_000_000))[0][0] == 0.5
