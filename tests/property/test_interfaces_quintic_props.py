"""Quintic segments meet their boundary conditions, and trajectories are continuous across segments."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from interfaces.messages import JointTrajectory
from interfaces.trajectory import eval_quintic, evaluate, evaluate_segment, quintic_coeffs, quintic_segment

FAST = settings(max_examples=60, deadline=None)
TOL = 1e-9


def vec(bound: float) -> st.SearchStrategy[np.ndarray]:
    return hnp.arrays(np.float64, (7,), elements=st.floats(-bound, bound))


waypoints = st.tuples(vec(3.0), vec(5.0), vec(50.0))  # (q [rad], qd [rad/s], qdd [rad/s^2])
durations = st.floats(0.05, 3.0)


@FAST
@given(start=waypoints, end=waypoints, T=durations)
def test_quintic_meets_boundary_conditions(start: tuple[np.ndarray, ...], end: tuple[np.ndarray, ...],
                                           T: float) -> None:
    coeffs = quintic_coeffs(*start, *end, T)
    assert coeffs.shape == (6, 7)
    for got, want in zip(eval_quintic(coeffs, 0.0), start, strict=True):
        np.testing.assert_allclose(got, want, rtol=0, atol=TOL)
    for got, want in zip(eval_quintic(coeffs, T), end, strict=True):
        np.testing.assert_allclose(got, want, rtol=0, atol=TOL)


@FAST
@given(points=st.lists(waypoints, min_size=2, max_size=6), data=st.data(),
       t0_ns=st.integers(0, 2**62))
def test_trajectory_is_continuous_across_segments(points: list[tuple[np.ndarray, ...]], data: st.DataObject,
                                                  t0_ns: int) -> None:
    segments = []
    for a, b in zip(points, points[1:], strict=False):
        seg = quintic_segment(t0_ns, data.draw(durations), *a, *b)
        segments.append(seg)
        t0_ns = seg.end_ns
    traj = JointTrajectory(stamp_ns=0, seq=0, segments=segments)
    for left, right, point in zip(segments, segments[1:], points[1:], strict=False):
        t_b = right.t0_ns
        from_left = evaluate_segment(left, t_b)
        at = evaluate(traj, t_b)
        before = evaluate(traj, t_b - 1)
        assert from_left is not None and at is not None and before is not None
        for got_left, got, want in zip(from_left, at, point, strict=True):
            np.testing.assert_allclose(got_left, want, rtol=0, atol=TOL)
            np.testing.assert_allclose(got, want, rtol=0, atol=TOL)
        # one nanosecond earlier, q has moved by about qd * 1 ns and no more
        np.testing.assert_allclose(at[0] - before[0], at[1] * 1e-9, rtol=0, atol=1e-12)
    for got, want in zip(evaluate(traj, segments[-1].end_ns), points[-1], strict=True):
        np.testing.assert_allclose(got, want, rtol=0, atol=TOL)
    assert evaluate(traj, segments[-1].end_ns + 1) is None
    assert evaluate(traj, segments[0].t0_ns - 1) is None
