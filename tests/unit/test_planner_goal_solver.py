"""Unit tests of services.planner.goal_solver: closed form, infeasibility, shooting, racket, goals."""

import numpy as np
import pytest

from services.planner import ball_model as bm
from services.planner import goal_solver as gs

P = bm.BallModelParams()
NO_DRAG = bm.BallModelParams(drag_coeff=0.0)
P_E = np.array([0.3, -1.9, 0.2])  # a forehand hitting point behind the robot's end
I_IN = np.array([0.1, -3.0, -1.0])  # incoming ball velocity there
TARGET = gs.GoalTarget(x_b=-0.2, y_b=0.8, z_n=0.3)


def test_dragfree_closed_form_hits_its_targets_in_the_dragfree_model():
    O_W, t_b = gs.dragfree_outgoing_velocity(P_E, TARGET.x_b, TARGET.y_b, TARGET.z_n)
    net = bm.find_net_crossing(P_E, O_W, params=NO_DRAG)
    bounce = bm.find_bounce(P_E, O_W, params=NO_DRAG)
    assert net.p_WB[2] == pytest.approx(TARGET.z_n, abs=1e-10)
    assert bounce.p_WB[0] == pytest.approx(TARGET.x_b, abs=1e-10)
    assert bounce.p_WB[1] == pytest.approx(TARGET.y_b, abs=1e-10)
    assert bounce.t == pytest.approx(t_b, abs=1e-10)
    alpha = (0 - P_E[1]) / (TARGET.y_b - P_E[1])
    assert net.t == pytest.approx(alpha * t_b, abs=1e-10)


@pytest.mark.parametrize(
    ("p_e", "target", "why"),
    [
        ([0.3, 0.1, 0.2], TARGET, gs.Infeasible.NOT_BEHIND_NET),
        (P_E, gs.GoalTarget(0.0, -0.2, 0.3), gs.Infeasible.TARGET_NOT_BEYOND_NET),
        # the net-crossing height under the straight line from a high hitting point to the bounce
        ([0.3, -1.9, 1.5], gs.GoalTarget(0.0, 0.3, 0.2), gs.Infeasible.NET_TOO_LOW),
    ],
)
def test_infeasible_goals_are_named(p_e, target, why):
    with pytest.raises(gs.InfeasibleGoalError) as exc:
        gs.dragfree_outgoing_velocity(p_e, target.x_b, target.y_b, target.z_n)
    assert exc.value.reason is why
    goal = gs.solve_goal(p_e, I_IN, target, P)
    assert not goal.feasible and goal.infeasible is why
    assert goal.reason.startswith(why.value)
    assert np.all(np.isnan(goal.O_W)) and np.all(np.isnan(goal.v_racket_W))


def test_non_finite_input_is_infeasible_not_an_exception():
    goal = gs.solve_goal([np.nan, -1.9, 0.2], I_IN, TARGET, P)
    assert not goal.feasible and goal.infeasible is gs.Infeasible.NOT_FINITE


def test_shooting_corrects_for_drag():
    O_df, _ = gs.dragfree_outgoing_velocity(P_E, TARGET.x_b, TARGET.y_b, TARGET.z_n)
    miss = bm.find_bounce(P_E, O_df, params=P)
    assert TARGET.y_b - miss.p_WB[1] > 0.2  # drag makes the drag-free aim land well short
    shot = gs.shoot_outgoing_velocity(P_E, TARGET, P)
    assert shot.converged and shot.iterations <= 10
    assert np.max(np.abs(shot.residual)) < 1e-6
    net = bm.find_net_crossing(P_E, shot.O_W, params=P)
    bounce = bm.find_bounce(P_E, shot.O_W, params=P)
    assert abs(net.p_WB[2] - TARGET.z_n) < 1e-6
    assert np.linalg.norm(bounce.p_WB[:2] - [TARGET.x_b, TARGET.y_b]) < 1e-6
    assert np.linalg.norm(shot.O_W) > np.linalg.norm(O_df)  # drag: the return must be hit harder


def test_shooting_with_magnus_spin():
    params = bm.BallModelParams(magnus_coeff=0.001)
    topspin = np.array([-300.0, 0.0, 0.0])  # forward rotation of a ball going to +y
    goal = gs.solve_goal(P_E, I_IN, TARGET, params, spin_W=topspin)
    assert goal.feasible and np.max(np.abs(goal.residual)) < 1e-5
    plain = gs.solve_goal(P_E, I_IN, TARGET, P)
    assert goal.O_W[2] > plain.O_W[2]  # topspin dips the ball: aim higher


def test_solve_goal_racket_and_flags():
    goal = gs.solve_goal(P_E, I_IN, TARGET, P)
    assert goal.feasible and goal.reason is None and goal.converged
    assert goal.clears_net and goal.lands_on_table and goal.clears_table_end
    assert np.max(np.abs(goal.residual)) < 1e-6
    assert np.linalg.norm(goal.n_W) == pytest.approx(1.0)
    assert np.allclose(goal.n_W, (goal.O_W - I_IN) / np.linalg.norm(goal.O_W - I_IN))
    eps = gs.GoalSolverConfig().racket_restitution
    assert goal.racket_speed == pytest.approx((goal.O_W @ goal.n_W + eps * I_IN @ goal.n_W) / (1 + eps))
    assert np.allclose(goal.v_racket_W, goal.racket_speed * goal.n_W)
    assert np.allclose(gs.mirror_law(I_IN, goal.n_W, goal.v_racket_W, eps), goal.O_W, atol=1e-12)
    assert goal.t_net < goal.t_bounce < goal.t_b + 0.1
    assert goal.n_W[1] > 0.5  # the racket faces the opponent


def test_drag_correction_off_returns_closed_form():
    goal = gs.solve_goal(P_E, I_IN, TARGET, P, gs.GoalSolverConfig(drag_correction=False))
    assert goal.feasible and np.array_equal(goal.O_W, goal.O_dragfree_W) and goal.iterations == 0
    assert goal.residual[2] < -0.2  # flown with drag it lands short, and the residual says so


def test_low_hitting_point_flags_the_table_end():
    # From below the surface, close behind the table, aiming low: the path cuts through the table end.
    goal = gs.solve_goal([0.3, -1.45, -0.1], I_IN, gs.GoalTarget(0.0, 1.2, 0.2), P)
    assert goal.feasible and not goal.clears_table_end


def test_racket_normal_degenerate():
    with pytest.raises(gs.InfeasibleGoalError):
        gs.racket_normal([1.0, 2.0, 3.0], [1.0, 2.0, 3.0])


def test_goal_distribution_is_seeded_and_bounded():
    dist = gs.GoalDistribution()
    a = [dist.sample(np.random.default_rng(7)) for _ in range(3)]
    np.random.seed(1)  # global randomness must not matter
    b = [dist.sample(np.random.default_rng(7)) for _ in range(3)]
    assert a == b
    rng = np.random.default_rng(3)
    xs = np.array([[t.x_b, t.y_b, t.z_n] for t in (dist.sample(rng) for _ in range(500))])
    assert np.all(xs.min(axis=0) >= [-0.45, 0.55, 0.25]) and np.all(xs.max(axis=0) <= [0.45, 1.0, 0.40])
    custom = gs.GoalDistribution(x_b_range=(0.1, 0.1), y_b_range=(0.9, 0.9), z_n_range=(0.3, 0.3))
    assert custom.sample(rng) == gs.GoalTarget(0.1, 0.9, 0.3)
    with pytest.raises(ValueError):
        gs.GoalDistribution(y_b_range=(-0.5, 0.5))
    with pytest.raises(ValueError):
        gs.GoalDistribution(x_b_range=(0.5, -0.5))
