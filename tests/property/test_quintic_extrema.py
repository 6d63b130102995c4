"""The shared exact extrema (and first times beyond a limit) of quintics against a dense brute-force evaluation.

The planner and the driver both decide joint position and speed limits with these functions, so they must
find every peak that a 20001-point grid finds, and the values they report must be values the polynomial
really takes (so they are never worse than the grid, and never invent an excess).
"""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from interfaces.trajectory import (
    first_times_beyond,
    polynomial_derivative,
    polynomial_extrema,
    quintic_coeffs,
    quintic_extrema,
)

N_DENSE = 20001
SETTINGS = settings(max_examples=150, deadline=None)


def vec(bound: float) -> st.SearchStrategy[np.ndarray]:
    return hnp.arrays(np.float64, (7,), elements=st.floats(-bound, bound))


@st.composite
def quintics(draw) -> tuple[np.ndarray, float]:
    """(coefficients (6, 7), duration T [s]) of quintics between random boundary states, as the planner
    builds them; some joints degenerate (at rest, a follow-through quartic, a straight line)."""
    T = draw(st.floats(0.02, 2.0))
    q0, q1 = draw(vec(3.0)), draw(vec(3.0))
    qd0, qd1 = draw(vec(10.0)), draw(vec(10.0))
    qdd0 = draw(vec(100.0)) * draw(st.sampled_from([0.0, 1.0]))
    c = quintic_coeffs(q0, qd0, qdd0, q1, qd1, np.zeros(7), T)
    kind = draw(hnp.arrays(np.int64, (7,), elements=st.integers(0, 3)))
    c[1:, kind == 1] = 0.0  # at rest
    c[5, kind == 2] = 0.0  # quartic (a follow-through: its a5 vanishes)
    c[2:, kind == 3] = 0.0  # linear
    return c, T


@st.composite
def intervals(draw, T: float) -> tuple[float, float]:
    """A part [ta, tb] of [0, T]: the whole segment (planner) or what is still to run (driver)."""
    if draw(st.booleans()):
        return 0.0, T
    a, b = sorted((draw(st.floats(0.0, T)), draw(st.floats(0.0, T))))
    return a, b


def dense(c: np.ndarray, ta: float, tb: float) -> tuple[np.ndarray, np.ndarray]:
    """(times (N,), values (N, n)) of the polynomials c (k, n) on a dense grid of [ta, tb]."""
    t = np.linspace(ta, tb, N_DENSE)
    return t, np.polynomial.polynomial.polyval(t, c).T


def horner(c: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Each polynomial (column of c) at its own time t (n,)."""
    v = np.zeros(c.shape[1])
    for a in c[::-1]:
        v = v * t + a
    return v


def assert_exact_extrema(c: np.ndarray, ta: float, tb: float) -> None:
    lo, t_lo, hi, t_hi = polynomial_extrema(c, ta, tb)
    _, v = dense(c, ta, tb)
    scale = 1.0 + np.abs(v).max(axis=0)
    # never beaten by the grid: the exact extremes lie beyond every sample
    assert np.all(lo <= v.min(axis=0) + 1e-12 * scale)
    assert np.all(hi >= v.max(axis=0) - 1e-12 * scale)
    # and they are real values of the polynomial, at times inside the interval
    assert np.all((ta <= t_lo) & (t_lo <= tb) & (ta <= t_hi) & (t_hi <= tb))
    np.testing.assert_allclose(horner(c, t_lo), lo, rtol=0, atol=1e-12 * scale.max())
    np.testing.assert_allclose(horner(c, t_hi), hi, rtol=0, atol=1e-12 * scale.max())
    # close to the grid's (which can only miss by the curvature between its points)
    np.testing.assert_allclose(lo, v.min(axis=0), rtol=0, atol=1e-6 * scale.max())
    np.testing.assert_allclose(hi, v.max(axis=0), rtol=0, atol=1e-6 * scale.max())


@SETTINGS
@given(data=st.data(), quintic=quintics())
def test_position_and_speed_extrema_are_exact(data: st.DataObject, quintic: tuple[np.ndarray, float]) -> None:
    c, T = quintic
    ta, tb = data.draw(intervals(T))
    assert_exact_extrema(c, ta, tb)
    assert_exact_extrema(polynomial_derivative(c), ta, tb)
    # quintic_extrema is exactly these two, also with the segments' columns side by side
    q_ext, qd_ext = quintic_extrema(np.concatenate([c, c], axis=1), np.repeat([0.0, ta], 7), np.repeat([T, tb], 7))
    for got, want in zip(q_ext, polynomial_extrema(c, ta, tb), strict=True):
        np.testing.assert_array_equal(got[7:], want)
    for got, want in zip(qd_ext, polynomial_extrema(polynomial_derivative(c), 0.0, T), strict=True):
        np.testing.assert_array_equal(got[:7], want)


@SETTINGS
@given(data=st.data(), c=hnp.arrays(np.float64, (6, 7), elements=st.floats(-50.0, 50.0)),
       mask=hnp.arrays(np.bool_, (6, 7)))
def test_extrema_of_arbitrary_polynomials_with_vanishing_coefficients(data: st.DataObject, c: np.ndarray,
                                                                      mask: np.ndarray) -> None:
    c = np.where(mask, c, 0.0)  # any coefficient may vanish, the leading ones included
    T = data.draw(st.floats(0.01, 3.0))
    ta, tb = data.draw(intervals(T))
    assert_exact_extrema(c, ta, tb)


@SETTINGS
@given(data=st.data(), quintic=quintics(), u=hnp.arrays(np.float64, (7,), elements=st.floats(0.0, 1.0)),
       upper=hnp.arrays(np.bool_, (7,)))
def test_first_time_beyond_a_limit_is_exact(data: st.DataObject, quintic: tuple[np.ndarray, float], u: np.ndarray,
                                            upper: np.ndarray) -> None:
    c, T = quintic
    ta, tb = data.draw(intervals(T))
    lo, _, hi, _ = polynomial_extrema(c, ta, tb)
    limit = lo - 0.1 + u * (hi - lo + 0.2)  # inside the range of the values or a little outside it
    t_first = first_times_beyond(c, limit, upper, ta, tb)
    t, v = dense(c, ta, tb)
    excess = np.where(upper, v - limit, limit - v)  # > 0: beyond
    tol = 1e-9 * (1.0 + np.abs(v).max(axis=0))
    for j in range(7):
        beyond = excess[:, j] > tol[j]
        if np.isnan(t_first[j]):
            assert not beyond.any(), f"joint {j}: beyond the limit at {t[beyond][0]} s, but reported never"
            continue
        assert ta <= t_first[j] <= tb
        # nothing beyond (more than rounding) before the reported time
        assert np.all(excess[t < t_first[j] - 1e-9, j] <= tol[j])
        # the extreme on that side is beyond (up to rounding), and the grid's first time beyond is not earlier
        assert (hi[j] - limit[j] if upper[j] else limit[j] - lo[j]) > -tol[j]
        if beyond.any():
            assert t_first[j] <= t[beyond][0] + 1e-12
