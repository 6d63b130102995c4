"""Quintic joint trajectories: the planner builds them, the driver evaluates them, both with this code.

A segment is q(t) = sum_j a_j (t - t0)^j for t in [t0, t0 + T], t in seconds. Absolute times are
integer ns; a time inside a segment is computed as an integer difference first and only then turned
into seconds, so no precision is lost far from t = 0.

Both the planner (before it sends a plan) and the driver (before it runs one) check a trajectory's
joint positions and speeds against the limits with `quintic_extrema` (exact, not sampled), so that the
two cannot disagree about what a plan does between samples.
"""

from __future__ import annotations

import bisect
import math
import operator
from typing import NamedTuple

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


def sample_times_s(t_start_s: float, t_end_s: float, max_step_s: float) -> np.ndarray:
    """Evenly spaced local times [s] from t_start_s to t_end_s, both included, at most max_step_s apart.

    The grid of the sampled checks (feed-forward torque, racket clearance). Both ends are included
    because a segment boundary is where the acceleration, and so the torque, jumps.
    """
    n = max(1, math.ceil((t_end_s - t_start_s) / max_step_s))
    return np.linspace(t_start_s, t_end_s, n + 1)


def polynomial_derivative(coeffs: np.ndarray) -> np.ndarray:
    """Ascending coefficients (k - 1, n) of d/dt of the polynomials with ascending coefficients (k, n)."""
    return coeffs[1:] * np.arange(1, coeffs.shape[0], dtype=np.float64)[:, None]


class Extrema(NamedTuple):
    """Per polynomial (column): its smallest and largest value on the interval, and the local times [s] of both."""

    lo: np.ndarray  #: (n,) smallest value
    t_lo: np.ndarray  #: (n,) local time of lo [s]
    hi: np.ndarray  #: (n,) largest value
    t_hi: np.ndarray  #: (n,) local time of hi [s]


def polynomial_extrema(coeffs: np.ndarray, t_start_s: ArrayLike, t_end_s: ArrayLike) -> Extrema:
    """Exact extrema of polynomials (ascending coefficient rows (k, n)) on [t_start_s, t_end_s] [s].

    The interval may differ per column (t_start_s, t_end_s scalars or (n,)). A polynomial's extremes on a
    closed interval lie at an end or at a root of its derivative, so the polynomial is evaluated at both
    ends and at the real parts of all the derivative's roots (clipped to the interval): exact up to
    rounding, where a time grid can miss a peak between its points. The real part of a complex root only
    adds a candidate, and a double root that rounding made complex is not lost. On ties the earliest
    candidate in the order (start, end, roots) wins.
    """
    coeffs = np.asarray(coeffs, dtype=np.float64)
    n = coeffs.shape[1]
    ta = np.broadcast_to(np.asarray(t_start_s, dtype=np.float64), (n,))
    tb = np.broadcast_to(np.asarray(t_end_s, dtype=np.float64), (n,))
    t = np.concatenate([ta[:, None], tb[:, None], _real_roots_in(polynomial_derivative(coeffs), ta, tb)], axis=1)
    v = np.zeros_like(t)
    for a in coeffs[::-1]:  # Horner at every candidate time
        v = v * t + a[:, None]
    rows = np.arange(n)
    i_lo, i_hi = v.argmin(axis=1), v.argmax(axis=1)
    return Extrema(v[rows, i_lo], t[rows, i_lo], v[rows, i_hi], t[rows, i_hi])


def quintic_extrema(coeffs: np.ndarray, t_start_s: ArrayLike, t_end_s: ArrayLike) -> tuple[Extrema, Extrema]:
    """Exact extrema of position q [rad] and velocity qd [rad/s] of quintics (6, n) on local [t_start_s, t_end_s].

    Columns may be the joints of several segments side by side (each with its own interval), so that a
    whole trajectory costs one batched eigenvalue call per degree. Returns (q extrema, qd extrema).

    The same numbers as `polynomial_extrema` of q and of qd, in one pass: the velocities are put beside the
    positions as quintics with a zero leading coefficient (solved at their own degree, see _real_roots_in;
    the extra root candidate is the start, which ties with the start and loses to it), so the roots, the
    Horner evaluation and the arg-extrema run once for both.
    """
    coeffs = np.asarray(coeffs, dtype=np.float64)
    n = coeffs.shape[1]
    both = np.zeros((coeffs.shape[0], 2 * n))
    both[:, :n] = coeffs
    both[:-1, n:] = polynomial_derivative(coeffs)
    ta = np.broadcast_to(np.asarray(t_start_s, dtype=np.float64), (n,))
    tb = np.broadcast_to(np.asarray(t_end_s, dtype=np.float64), (n,))
    e = polynomial_extrema(both, np.concatenate([ta, ta]), np.concatenate([tb, tb]))
    return Extrema(*(x[:n] for x in e)), Extrema(*(x[n:] for x in e))


def first_times_beyond(coeffs: np.ndarray, limit: ArrayLike, upper: ArrayLike, t_start_s: ArrayLike,
                       t_end_s: ArrayLike) -> np.ndarray:
    """First local time [s] in [t_start_s, t_end_s] at which each polynomial (ascending rows (k, n)) is beyond
    its limit: strictly above it where upper, strictly below it elsewhere; NaN where it never is.

    Exact like `polynomial_extrema`: between consecutive candidates (the ends, the roots of p - limit and
    of p') the sign of p - limit cannot change, so the candidates and the midpoints between them are
    tested in time order; the first one beyond is the answer, or the candidate before it if it is a
    midpoint (there p crosses the limit). limit, upper and the interval: scalars or (n,).
    """
    coeffs = np.asarray(coeffs, dtype=np.float64)
    n = coeffs.shape[1]
    sign = np.where(np.broadcast_to(upper, (n,)), 1.0, -1.0)
    g = coeffs * sign  # g = sign (p - limit) > 0: beyond
    g[0] -= sign * np.broadcast_to(np.asarray(limit, dtype=np.float64), (n,))
    ta = np.broadcast_to(np.asarray(t_start_s, dtype=np.float64), (n,))
    tb = np.broadcast_to(np.asarray(t_end_s, dtype=np.float64), (n,))
    cand = np.sort(np.concatenate([ta[:, None], tb[:, None], _real_roots_in(g, ta, tb),
                                   _real_roots_in(polynomial_derivative(g), ta, tb)], axis=1), axis=1)
    points = np.empty((n, 2 * cand.shape[1] - 1))
    points[:, 0::2] = cand
    points[:, 1::2] = 0.5 * (cand[:, :-1] + cand[:, 1:])
    v = np.zeros_like(points)
    for a in g[::-1]:
        v = v * points + a[:, None]
    beyond = v > 0.0
    k = beyond.argmax(axis=1)
    rows = np.arange(n)
    t = np.where(k % 2 == 0, points[rows, k], points[rows, np.maximum(k - 1, 0)])
    return np.where(beyond.any(axis=1), t, np.nan)


def _real_roots_in(dc: np.ndarray, ta: np.ndarray, tb: np.ndarray) -> np.ndarray:
    """Real parts of the roots of the polynomials dc (ascending, (d+1, n)), clipped to [ta, tb] -> (n, d).

    Batched eigenvalues of the companion matrices, in time scaled by tb (conditioning). A column whose
    top coefficients vanish (below 1e-9 of its largest, e.g. a follow-through quintic, really a quartic)
    is solved at its lower degree, in one batch per degree, and its missing roots stay at ta; dropping
    such a term moves only roots outside the interval, which are clipped to an end anyway. A column that
    is identically zero or not finite has no roots.
    """
    d = dc.shape[0] - 1
    out = np.repeat(ta[:, None], max(d, 0), axis=1)
    if d < 1:
        return out
    scale = np.where(tb > 0, tb, 1.0)
    u = dc * scale[None, :] ** np.arange(d + 1)[:, None]
    big = np.abs(u) > 1e-9 * np.abs(u).max(axis=0)  # all False for a zero or non-finite column
    degree = np.where(big.any(axis=0), d - np.argmax(big[::-1], axis=0), 0)
    for k in range(1, d + 1):
        cols = np.flatnonzero(degree == k)
        if cols.size == 0:
            continue
        monic = u[:k, cols] / u[k, cols]  # (k, g)
        companion = np.zeros((cols.size, k, k))
        companion[:, np.arange(1, k), np.arange(k - 1)] = 1.0
        companion[:, :, -1] = -monic.T
        out[cols, :k] = np.linalg.eigvals(companion).real * scale[cols, None]
    return np.clip(out, ta[:, None], tb[:, None])
