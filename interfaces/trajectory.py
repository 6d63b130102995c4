"""Quintic joint trajectories: the planner builds them, the driver evaluates them, both with this code.

A segment is q(t) = sum_j a_j (t - t0)^j for t in [t0, t0 + T], t in seconds. Absolute times are
integer ns; a time inside a segment is computed as an integer difference first and only then turned
into seconds, so no precision is lost far from t = 0.
"""

from __future__ import annotations

import bisect
import math
import operator

import numpy as np
from numpy.typing import ArrayLike

from interfaces.messages import JointTrajectory, TrajectorySegment

JointSample = tuple[np.ndarray, np.ndarray, np.ndarray]
"""(q [rad], qd [rad/s], qdd [rad/s^2])"""


def quintic_coeffs(q0: ArrayLike, qd0: ArrayLike, qdd0: ArrayLike,
                   q1: ArrayLike, qd1: ArrayLike, qdd1: ArrayLike, T: float) -> np.ndarray:
    """Coefficients (6, n) of the quintic through position, velocity and acceleration at 0 and at T [s].

    Closed form of the 6x6 boundary-value system; all joints at once (inputs broadcast to (n,)).
    """
    T = float(T)
    if not (math.isfinite(T) and T > 0):
        raise ValueError(f"T must be finite and positive, got {T}")
    q0, qd0, qdd0, q1, qd1, qdd1 = np.broadcast_arrays(
        *(np.asarray(x, dtype=np.float64) for x in (q0, qd0, qdd0, q1, qd1, qdd1)))
    h = q1 - q0
    T2, T3 = T * T, T * T * T
    a3 = (20 * h - (8 * qd1 + 12 * qd0) * T - (3 * qdd0 - qdd1) * T2) / (2 * T3)
    a4 = (-30 * h + (14 * qd1 + 16 * qd0) * T + (3 * qdd0 - 2 * qdd1) * T2) / (2 * T3 * T)
    a5 = (12 * h - 6 * (qd1 + qd0) * T + (qdd1 - qdd0) * T2) / (2 * T3 * T2)
    return np.stack([q0, qd0, qdd0 / 2, a3, a4, a5])


def eval_quintic(coeffs: np.ndarray, t: float) -> JointSample:
    """(q, qd, qdd) of a quintic with coefficients (6, n) at time t [s] after its start (Horner)."""
    a0, a1, a2, a3, a4, a5 = coeffs
    q = ((((a5 * t + a4) * t + a3) * t + a2) * t + a1) * t + a0
    qd = (((5 * a5 * t + 4 * a4) * t + 3 * a3) * t + 2 * a2) * t + a1
    qdd = ((20 * a5 * t + 12 * a4) * t + 6 * a3) * t + 2 * a2
    return q, qd, qdd


def quintic_segment(t0_ns: int, T: float, q0: ArrayLike, qd0: ArrayLike, qdd0: ArrayLike,
                    q1: ArrayLike, qd1: ArrayLike, qdd1: ArrayLike) -> TrajectorySegment:
    """A TrajectorySegment from t0_ns [ns] lasting T [s] that meets the given boundary conditions.

    T is rounded to whole ns first, so the end conditions hold exactly at the segment's end_ns.
    """
    T = float(T)
    if not math.isfinite(T):
        raise ValueError(f"T must be finite and positive, got {T}")
    T = round(T * 1e9) / 1e9
    coeffs = quintic_coeffs(q0, qd0, qdd0, q1, qd1, qdd1, T)
    return TrajectorySegment(t0_ns=t0_ns, duration_s=T, coeffs=coeffs)


def evaluate_segment(seg: TrajectorySegment, t_ns: int) -> JointSample | None:
    """(q, qd, qdd) of one segment at absolute time t_ns, or None outside [t0_ns, end_ns]."""
    t_ns = operator.index(t_ns)
    if not seg.t0_ns <= t_ns <= seg.end_ns:
        return None
    return eval_quintic(seg.coeffs, (t_ns - seg.t0_ns) / 1e9)


def evaluate(traj: JointTrajectory, t_ns: int) -> JointSample | None:
    """(q, qd, qdd) of a trajectory at absolute time t_ns, or None before its start or after its end.

    At a boundary the later segment wins; in a gap of at most CONTIGUITY_NS between two segments the
    earlier one is extended, so every time from the first start to the last end is covered.
    """
    t_ns = operator.index(t_ns)
    segments = traj.segments
    i = bisect.bisect_right([s.t0_ns for s in segments], t_ns) - 1
    if i < 0 or (i == len(segments) - 1 and t_ns > segments[i].end_ns):
        return None
    return eval_quintic(segments[i].coeffs, (t_ns - segments[i].t0_ns) / 1e9)


def time_span_ns(traj: JointTrajectory) -> tuple[int, int]:
    """(start, end) of a trajectory in absolute ns."""
    return traj.segments[0].t0_ns, traj.segments[-1].end_ns
