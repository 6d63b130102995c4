"""Property tests of the goal solver: for plausible hits and targets, the return goes where it should."""

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from services.planner import ball_model as bm
from services.planner import goal_solver as gs

P = bm.BallModelParams()
NO_DRAG = bm.BallModelParams(drag_coeff=0.0)
DIST = gs.GoalDistribution()

# Plausible virtual hitting points: forehand side, behind the robot's end, around table height.
hitting_points = st.tuples(st.floats(-0.2, 0.9), st.floats(-2.2, -1.6), st.floats(-0.1, 0.5)).map(np.array)
# Targets are drawn from the goal distribution itself, with a hypothesis-chosen seed.
targets = st.integers(0, 2**32 - 1).map(lambda seed: DIST.sample(np.random.default_rng(seed)))
velocities = st.tuples(st.floats(-10, 10), st.floats(-10, 10), st.floats(-10, 10)).map(np.array)
incoming = st.tuples(st.floats(-1.5, 1.5), st.floats(-7.0, -1.5), st.floats(-4.0, 2.0)).map(np.array)


@settings(max_examples=60, deadline=None)
@given(p_e=hitting_points, target=targets, I_W=incoming)
def test_drag_corrected_return_crosses_the_net_and_lands_on_target(p_e, target, I_W):
    goal = gs.solve_goal(p_e, I_W, target, P)
    assert goal.feasible, goal.reason
    # Fly the solved O through the full model (drag and table), independently of the solver.
    net = bm.find_net_crossing(p_e, goal.O_W, params=P)
    bounce = bm.find_bounce(p_e, goal.O_W, params=P)
    assert net is not None and bounce is not None
    assert abs(net.p_WB[2] - target.z_n) < 0.01  # requirement
    assert np.hypot(bounce.p_WB[0] - target.x_b, bounce.p_WB[1] - target.y_b) < 0.02  # requirement
    # What the solver actually achieves (its tolerance is 1 um):
    assert abs(net.p_WB[2] - target.z_n) < 1e-5
    assert np.hypot(bounce.p_WB[0] - target.x_b, bounce.p_WB[1] - target.y_b) < 1e-5
    assert net.n_bounces == 0 and net.clears_net and bounce.on_opponent_court
    assert goal.lands_on_table and goal.clears_net
    assert goal.iterations <= 10


@settings(max_examples=100, deadline=None)
@given(p_e=hitting_points, target=targets)
def test_dragfree_formula_is_exact_in_the_dragfree_model(p_e, target):
    O_W, t_b = gs.dragfree_outgoing_velocity(p_e, target.x_b, target.y_b, target.z_n, z_t=P.ball_radius)
    net = bm.find_net_crossing(p_e, O_W, params=NO_DRAG)
    # Table-free flight: the closed form knows no table, so the bounce is the first descent to z = r.
    _, land = bm.fly_outgoing(p_e, O_W, params=NO_DRAG, t_max=3.0, table=False)
    assert abs(net.p_WB[2] - target.z_n) < 1e-9
    assert abs(land.p_WB[0] - target.x_b) < 1e-9 and abs(land.p_WB[1] - target.y_b) < 1e-9
    assert abs(land.t - t_b) < 1e-9


@settings(max_examples=100, deadline=None)
@given(O_W=velocities, I_W=velocities, eps_R=st.floats(0.5, 0.95), tangential=velocities)
def test_restitution_algebra_gives_back_O(O_W, I_W, eps_R, tangential):
    if np.linalg.norm(O_W - I_W) < 0.1:
        return
    n = gs.racket_normal(O_W, I_W)
    v = gs.racket_speed(O_W, I_W, n, eps_R)
    assert np.allclose(gs.mirror_law(I_W, n, v * n, eps_R), O_W, atol=1e-9)
    # Only the normal racket velocity matters in the mirror law: any tangential part leaves O alone.
    v_t = tangential - (tangential @ n) * n
    assert np.allclose(gs.mirror_law(I_W, n, v * n + v_t, eps_R), O_W, atol=1e-9)
    # The ball approaches the racket along -n before the hit and leaves along +n relative to it.
    assert (I_W - v * n) @ n < 0 < (O_W - v * n) @ n
    # eq. (3) as written in the paper: O.n = -eps_R I.n + (1 + eps_R) v
    assert np.isclose(O_W @ n, -eps_R * (I_W @ n) + (1 + eps_R) * v)
