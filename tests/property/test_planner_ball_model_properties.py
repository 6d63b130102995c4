"""Property tests of the flight model: event accuracy, splitting invariance, Jacobian, energy."""

import math

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from services.planner import ball_model as bm

P = bm.BallModelParams()
NO_DRAG = bm.BallModelParams(drag_coeff=0.0)

# Incoming balls somewhere over the opponent's half, heading to the robot's court.
incoming_states = st.tuples(
    st.floats(-0.5, 0.5),
    st.floats(0.3, 1.5),
    st.floats(0.1, 0.6),
    st.floats(-0.8, 0.8),
    st.floats(-7.0, -3.0),
    st.floats(-2.0, 3.0),
).map(np.array)


@settings(max_examples=60, deadline=None)
@given(x=incoming_states)
def test_bounce_point_exact_on_a_parabola(x):
    """Without drag the contact instant has a closed form; the integrator must hit it."""
    b = bm.find_bounce(x[:3], x[3:], params=NO_DRAG)
    g, r = NO_DRAG.g, NO_DRAG.ball_radius
    t_c = (x[5] + math.sqrt(x[5] ** 2 + 2 * g * (x[2] - r))) / g
    p_c = x[:3] + x[3:] * t_c - [0, 0, 0.5 * g * t_c**2]
    on_table = abs(p_c[0]) <= NO_DRAG.half_width and abs(p_c[1]) <= NO_DRAG.half_length
    assert (b is not None) == on_table
    if b is not None:
        assert abs(b.t - t_c) < 1e-10 and np.allclose(b.p_WB, p_c, atol=1e-9)


@settings(max_examples=40, deadline=None)
@given(x=incoming_states, split=st.floats(0.01, 0.99))
def test_propagation_independent_of_how_time_is_split(x, split):
    T = 0.8
    p_a, v_a, b_a = bm.propagate(x[:3], x[3:], T, P)
    p_1, v_1, b_1 = bm.propagate(x[:3], x[3:], split * T, P)
    p_b, v_b, b_2 = bm.propagate(p_1, v_1, (1 - split) * T, P)
    if len(b_a) == len(b_1) + len(b_2):  # (a split at the very contact instant may count it twice)
        assert np.allclose(p_a, p_b, atol=1e-7) and np.allclose(v_a, v_b, atol=1e-6)


@settings(max_examples=30, deadline=None)
@given(x=incoming_states, duration=st.floats(0.01, 0.5))
def test_jacobian_matches_finite_differences(x, duration):
    p, v, Phi, bounces = bm.propagate_with_jacobian(x[:3], x[3:], duration, P)
    eps = 1e-6
    J = np.empty((6, 6))
    for j in range(6):
        d = np.zeros(6)
        d[j] = eps
        pp, vp, bp = bm.propagate(x[:3] + d[:3], x[3:] + d[3:], duration, P)
        pm, vm, bm_ = bm.propagate(x[:3] - d[:3], x[3:] - d[3:], duration, P)
        if len(bp) != len(bounces) or len(bm_) != len(bounces):
            return  # the contact is at the end of the interval: not differentiable there
        J[:, j] = (np.concatenate([pp, vp]) - np.concatenate([pm, vm])) / (2 * eps)
    assert np.allclose(Phi, J, rtol=1e-4, atol=1e-5)


@settings(max_examples=40, deadline=None)
@given(x=incoming_states)
def test_drag_and_bounce_only_take_energy(x):
    """Mechanical energy per unit mass never increases (drag and the table are dissipative)."""
    tr = bm.predict_trajectory(x[:3], x[3:], 0.0, 1.0, 0.01, P)
    energy = 0.5 * np.sum(tr.v_WB**2, axis=1) + P.g * tr.p_WB[:, 2]
    assert np.all(np.diff(energy) <= 1e-9)
