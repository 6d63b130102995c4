"""Unit tests of services.planner.ball_model: drag law, bounce, event timing, predictions, Jacobian."""

import math

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from services.planner import ball_model as bm

P = bm.BallModelParams()
NO_DRAG = bm.BallModelParams(drag_coeff=0.0)
# A serve from behind the opponent's end that bounces on the robot's court (y about -1).
SERVE_P = np.array([0.1, 1.57, 0.15])
SERVE_V = np.array([-0.2, -6.0, 2.5])


def test_terminal_velocity_matches_closed_form():
    v_t = math.sqrt(2 * P.ball_mass * P.g / (P.air_density * P.drag_coeff * math.pi * P.ball_radius**2))
    assert P.terminal_speed == pytest.approx(v_t, rel=1e-12)
    assert v_t == pytest.approx(8.38, abs=0.01)
    assert np.allclose(bm.acceleration([0.0, 0.0, -v_t], P), 0.0, atol=1e-12)
    # Fall for 10 s beside the table (no bounce): the speed settles at v_t.
    _, v, bounces = bm.propagate([5.0, 0.0, 100.0], [0.0, 0.0, 0.0], 10.0, P)
    assert bounces == []
    assert -v[2] == pytest.approx(v_t, rel=1e-6)


def test_acceleration_vectorised_and_scalar_paths_agree():
    rng = np.random.default_rng(0)
    v = rng.normal(0, 5, size=(20, 3))
    params = bm.BallModelParams(magnus_coeff=0.001)
    w = np.array([-300.0, 20.0, 50.0])
    fl = bm._Flight(params, w)
    a_vec = bm.acceleration(v, params, w)
    a_sca = np.array([fl.acc(*row) for row in v])
    assert np.allclose(a_vec, a_sca, rtol=1e-13, atol=1e-13)
    # Magnus is the lumped k_M (w x v): topspin (w_x < 0) on a ball going to +y pushes it down.
    a_spin = bm.acceleration([0, 5.0, 0], params, [-300.0, 0, 0]) - bm.acceleration([0, 5.0, 0], params)
    assert np.allclose(a_spin, [0, 0, -0.001 * 300 * 5.0])


def test_bounce_restitution_and_ittf_drop():
    # Drop from 30 cm (ball bottom) onto the table without drag: the rebound is e_n^2 * 30 cm.
    r = P.ball_radius
    b = bm.find_bounce([0.2, -0.5, 0.30 + r], [0.0, 0.0, 0.0], params=NO_DRAG)
    assert b is not None
    assert b.v_out_WB[2] == pytest.approx(-NO_DRAG.table_restitution * b.v_in_WB[2], rel=1e-12)
    apex_t = b.v_out_WB[2] / NO_DRAG.g
    p_apex, _, _ = bm.propagate(b.p_WB, b.v_out_WB, apex_t, NO_DRAG)
    assert p_apex[2] - r == pytest.approx(0.88**2 * 0.30, abs=1e-9)  # 0.232 m, ITTF "about 23 cm"
    # Tangential multipliers of the RL no-spin model.
    b = bm.find_bounce(SERVE_P, SERVE_V, params=P)
    assert np.allclose(b.v_out_WB[:2], 0.7 * b.v_in_WB[:2], rtol=1e-12)
    assert np.allclose(bm.bounce_velocity(b.v_in_WB, P), b.v_out_WB)


def test_bounce_point_exact_without_drag():
    """RK4 is exact on a parabola and the contact instant is solved inside the step."""
    p0 = np.array([0.1, 1.57, 0.15])
    v0 = np.array([-0.2, -4.0, 2.0])
    b = bm.find_bounce(p0, v0, t=1.0, params=NO_DRAG)
    g, r = NO_DRAG.g, NO_DRAG.ball_radius
    # z0 + vz t - g t^2 / 2 = r
    t_c = (v0[2] + math.sqrt(v0[2] ** 2 + 2 * g * (p0[2] - r))) / g
    assert b.t - 1.0 == pytest.approx(t_c, abs=1e-12)
    assert np.allclose(b.p_WB, [p0[0] + v0[0] * t_c, p0[1] + v0[1] * t_c, r], atol=1e-10)


def _reference_flight(p0, v0, params, t_end, y_plane=None):
    """Independent reference: scipy's adaptive RK45 with events (bounce, plane crossing), tight tol."""
    k, g, r = params.drag_k, params.g, params.ball_radius

    def f(t, s):
        v = s[3:]
        a = -k * np.linalg.norm(v) * v
        a[2] -= g
        return np.concatenate([v, a])

    def hit_table(t, s):
        return s[2] - r

    hit_table.terminal = True
    hit_table.direction = -1

    def plane(t, s):
        return s[1] - y_plane

    plane.terminal = True
    plane.direction = -1
    events = [hit_table] + ([plane] if y_plane is not None else [])
    s, t0, bounces = np.concatenate([p0, v0]), 0.0, []
    while True:
        sol = solve_ivp(f, (t0, t_end), s, events=events, rtol=1e-12, atol=1e-12, method="DOP853")
        if sol.t_events[0].size:  # table plane reached: bounce if over the table
            t0, s = sol.t_events[0][0], sol.y_events[0][0].copy()
            bounces.append((t0, s[:3].copy()))
            s[3:] *= [params.table_tangential_x, params.table_tangential_y, -params.table_restitution]
            s[2] = r + 1e-12
            continue
        if y_plane is not None and sol.t_events[1].size:
            return sol.t_events[1][0], sol.y_events[1][0], bounces
        return sol.t[-1], sol.y[:, -1], bounces


def test_bounce_point_with_drag_vs_reference_integrator():
    t_ref, s_ref, bounces = _reference_flight(SERVE_P, SERVE_V, P, 2.0)
    t_b_ref, p_b_ref = bounces[0]
    b = bm.find_bounce(SERVE_P, SERVE_V, params=P)
    assert b.t == pytest.approx(t_b_ref, abs=1e-7)
    assert np.linalg.norm(b.p_WB - p_b_ref) < 1e-6  # requirement: 1 mm


def test_plane_crossing_vs_reference_integrator():
    y_plane = -1.9
    t_ref, s_ref, bounces = _reference_flight(SERVE_P, SERVE_V, P, 3.0, y_plane=y_plane)
    assert len(bounces) == 1 and bounces[0][1][1] < 0  # bounced on the robot's court first
    c = bm.predict_plane_crossing(SERVE_P, SERVE_V, 0.5, y_plane, params=P)
    assert c is not None
    assert c.n_bounces == 1
    assert c.t - 0.5 == pytest.approx(t_ref, abs=1e-7)
    assert c.p_WB[1] == pytest.approx(y_plane, abs=1e-9)
    assert np.linalg.norm(c.p_WB - s_ref[:3]) < 1e-6
    assert np.linalg.norm(c.v_WB - s_ref[3:]) < 1e-6
    assert c.v_WB[1] < 0


def test_plane_crossing_requires_robot_court_bounce():
    # A plane over the robot's court, crossed before the bounce: after_bounce=False finds it, the
    # default waits for a crossing after the bounce, and there is none.
    b = bm.find_bounce(SERVE_P, SERVE_V, params=P)
    y_plane = b.p_WB[1] + 0.3
    early = bm.predict_plane_crossing(SERVE_P, SERVE_V, 0.0, y_plane, after_bounce=False, params=P)
    assert early is not None and early.n_bounces == 0 and early.t < b.t
    assert bm.predict_plane_crossing(SERVE_P, SERVE_V, 0.0, y_plane, params=P) is None
    # A ball going away from the robot never crosses toward it.
    assert bm.predict_plane_crossing([0, -1.0, 0.3], [0, 3.0, 1.0], 0.0, -1.9, params=P) is None
    # A ball that misses the table falls to the floor: no crossing after a bounce.
    assert bm.predict_plane_crossing([2.0, 1.0, 0.3], [0, -3.0, 0.0], 0.0, -1.9, params=P) is None


def test_propagate_split_and_trajectory_sampling_consistent():
    p_a, v_a, b_a = bm.propagate(SERVE_P, SERVE_V, 0.9, P)
    p_1, v_1, b_1 = bm.propagate(SERVE_P, SERVE_V, 0.3337, P)
    p_b, v_b, b_2 = bm.propagate(p_1, v_1, 0.9 - 0.3337, P)
    assert len(b_a) == len(b_1) + len(b_2) == 1
    assert np.allclose(p_a, p_b, atol=1e-9) and np.allclose(v_a, v_b, atol=1e-8)
    tr = bm.predict_trajectory(SERVE_P, SERVE_V, 2.0, 3.0, 1 / 60, P)
    assert tr.t[0] == 2.0 and tr.t[-1] <= 3.0 and len(tr.t) == 61
    for i in (0, 7, 33, 60):
        p, v, _ = bm.propagate(SERVE_P, SERVE_V, tr.t[i] - 2.0, P)
        assert np.allclose(tr.p_WB[i], p, atol=1e-12) and np.allclose(tr.v_WB[i], v, atol=1e-12)


def _fd_jacobian(x, duration, params, spin=None, eps=1e-6):
    J = np.empty((6, 6))
    for j in range(6):
        d = np.zeros(6)
        d[j] = eps
        pp, vp, _ = bm.propagate(x[:3] + d[:3], x[3:] + d[3:], duration, params, spin)
        pm, vm, _ = bm.propagate(x[:3] - d[:3], x[3:] - d[3:], duration, params, spin)
        J[:, j] = (np.concatenate([pp, vp]) - np.concatenate([pm, vm])) / (2 * eps)
    return J


@pytest.mark.parametrize("duration", [0.0167, 0.2, 0.6])  # the last two go through the bounce
def test_jacobian_matches_finite_differences(duration):
    x = np.concatenate([SERVE_P, SERVE_V])
    x = np.concatenate(bm.propagate(x[:3], x[3:], 0.4, P)[:2])  # about 0.13 s before the bounce
    p, v, Phi, bounces = bm.propagate_with_jacobian(x[:3], x[3:], duration, P)
    assert len(bounces) == (0 if duration < 0.1 else 1)
    p_ref, v_ref, _ = bm.propagate(x[:3], x[3:], duration, P)
    assert np.array_equal(p, p_ref) and np.array_equal(v, v_ref)
    J = _fd_jacobian(x, duration, P)
    assert np.allclose(Phi, J, rtol=1e-5, atol=1e-6)


def test_jacobian_with_magnus_matches_finite_differences():
    params = bm.BallModelParams(magnus_coeff=0.001)
    w = np.array([-200.0, 30.0, 10.0])
    x = np.array([0.0, 1.0, 0.4, 0.3, -5.0, 1.0])
    _, _, Phi, _ = bm.propagate_with_jacobian(x[:3], x[3:], 0.3, params, w)
    assert np.allclose(Phi, _fd_jacobian(x, 0.3, params, w), rtol=1e-5, atol=1e-6)


def test_penetrating_state_bounces_at_once():
    # An estimate 3 mm below the surface level, moving down over the table: bounce now, not fall through.
    p, v, bounces = bm.propagate([0.0, -0.5, 0.017], [0.0, -2.0, -2.0], 0.01, P)
    assert len(bounces) == 1 and v[2] > 0 and p[2] > 0.017


def test_no_bounce_beside_the_table():
    b = bm.find_bounce([0.9, -0.5, 0.3], [0.0, 0.0, 0.0], params=P)  # x beyond the side line
    assert b is None


def test_net_crossing_of_an_outgoing_ball():
    p_e, O_W = np.array([0.2, -1.9, 0.2]), np.array([-0.3, 6.0, 1.5])
    n = bm.find_net_crossing(p_e, O_W, t=0.0, params=NO_DRAG)
    t_n = 1.9 / 6.0
    assert n.t == pytest.approx(t_n, abs=1e-12)
    assert n.p_WB[2] == pytest.approx(0.2 + 1.5 * t_n - 0.5 * 9.81 * t_n**2, abs=1e-10)
    assert n.n_bounces == 0 and n.within_net_span
    assert n.clears_net == (n.p_WB[2] - 0.02 > 0.1525)
    low = bm.find_net_crossing(p_e, [0.0, 6.0, 0.3], params=P)
    assert low.n_bounces == 1 or not low.clears_net  # hits own side or goes into the net
    b = bm.find_bounce(p_e, O_W, params=P)
    assert b.on_opponent_court


def test_params_validation():
    with pytest.raises(ValueError):
        bm.BallModelParams(dt=0.0)
    with pytest.raises(ValueError):
        bm.BallModelParams(table_restitution=1.2)
    with pytest.raises(ValueError):
        bm.propagate(SERVE_P, SERVE_V, -1.0)
    with pytest.raises(ValueError):
        bm.propagate([np.nan, 0, 0], SERVE_V, 1.0)
